"""The paper's sequences: within limits, bending over -9..60 degrees, fold-turn's turn, wave's staggered starts."""

from __future__ import annotations

import numpy as np
import pytest

import handkin
from handkin.rotations import geodesic_angle
from handkin.sequences import BEND_RANGE_DEG, SEQUENCES, flexion_joints, make_sequence
from handkin.synth import SyntheticDataError, UnknownSequenceError

FRAMES = 200
DIGITS = ("thumb", "index", "middle", "ring", "little")
ANGLE_TOL_DEG = 0.05  # frames sample the raised cosine's extremes to within 0.02 degrees


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def sequences(hand):
    return {name: make_sequence(name, hand, FRAMES) for name in SEQUENCES}


def angles_deg(hand, qs, joint):
    return np.degrees(qs[:, hand.joint_index(joint)])


def palm_rotations(qs):
    import pinocchio as pin

    return np.array([pin.XYZQUATToSE3(q[:7]).rotation for q in qs])


@pytest.mark.parametrize("name", SEQUENCES)
def test_poses_are_valid_and_within_limits(hand, sequences, name):
    qs = sequences[name]
    assert qs.shape == (FRAMES, hand.nq)
    for q in qs:
        hand.check_limits(q)  # also checks shape, finiteness and the unit quaternion


@pytest.mark.parametrize("name", SEQUENCES)
def test_flexion_joints_bend_over_the_papers_range(hand, sequences, name):
    qs = sequences[name]
    lo, hi = BEND_RANGE_DEG
    bending = [j for d in DIGITS for j in flexion_joints(d)]
    assert len(bending) == 14
    for joint in bending:
        a = angles_deg(hand, qs, joint)
        assert a.min() == pytest.approx(lo, abs=ANGLE_TOL_DEG), joint
        assert a.max() == pytest.approx(hi, abs=ANGLE_TOL_DEG), joint
        assert a[0] == pytest.approx(lo, abs=1e-9) and a[-1] == pytest.approx(lo, abs=1e-9)
    for joint in set(hand.joint_names) - set(bending):  # abduction and thumb CMC stay at the rest pose
        np.testing.assert_array_equal(qs[:, hand.joint_index(joint)], 0.0)


def test_fold_bends_all_fingers_at_once_with_the_palm_still(hand, sequences):
    qs = sequences["fold"]
    columns = [hand.joint_index(j) for d in DIGITS for j in flexion_joints(d)]
    np.testing.assert_array_equal(qs[:, columns], qs[:, columns[:1]].repeat(len(columns), axis=1))
    np.testing.assert_array_equal(qs[:, :7], qs[:1, :7].repeat(FRAMES, axis=0))


def test_fold_turn_turns_the_hand_about_its_long_axis_over_the_same_range(hand, sequences):
    qs = sequences["fold-turn"]
    fold = sequences["fold"]
    np.testing.assert_array_equal(qs[:, 7:], fold[:, 7:])  # the same bending
    R = palm_rotations(qs)
    relative = np.einsum("ji,tjk->tik", R[0], R)  # palm at t in the palm frame of frame 0
    bend = np.radians(angles_deg(hand, qs, "index_mcp_flexion"))
    np.testing.assert_allclose(geodesic_angle(R[0][None], R), bend - bend[0], atol=1e-7)  # arccos near 0
    np.testing.assert_allclose(relative[:, :, 0], np.tile([1.0, 0.0, 0.0], (FRAMES, 1)), atol=1e-9)  # about x
    np.testing.assert_allclose(np.arctan2(relative[:, 2, 1], relative[:, 1, 1]), bend - bend[0], atol=1e-9)


def test_wave_fingers_start_in_turn(hand, sequences):
    qs = sequences["wave"]
    lo = BEND_RANGE_DEG[0]
    starts, peaks = [], []
    for digit in DIGITS:
        joints = flexion_joints(digit)
        a = angles_deg(hand, qs, joints[0])
        for j in joints[1:]:  # the joints of one digit move together
            np.testing.assert_array_equal(angles_deg(hand, qs, j), a)
        starts.append(int(np.argmax(a > lo + 1e-6)))
        peaks.append(int(np.argmax(a)))
    assert starts[0] <= 1
    assert all(b - a >= FRAMES // 10 for a, b in zip(starts, starts[1:], strict=False)), starts  # staggered
    assert all(b > a for a, b in zip(peaks, peaks[1:], strict=False)), peaks
    assert peaks[-1] < FRAMES - 1
    np.testing.assert_array_equal(qs[:, :7], qs[:1, :7].repeat(FRAMES, axis=0))  # the palm stays still


def test_sequences_are_deterministic_and_scale_free(hand):
    small = handkin.HandModel.from_dimensions(handkin.HandDimensions.adult(scale=0.9))
    for name in SEQUENCES:
        np.testing.assert_array_equal(make_sequence(name, hand, 20), make_sequence(name, hand, 20))
        np.testing.assert_array_equal(make_sequence(name, small, 20), make_sequence(name, hand, 20))


def test_bad_arguments(hand):
    with pytest.raises(UnknownSequenceError, match="unknown sequence 'spin'"):
        make_sequence("spin", hand)
    assert issubclass(SyntheticDataError, ValueError) and issubclass(SyntheticDataError, handkin.HandkinError)
    for frames in (1, 0, 2.5, -3):
        with pytest.raises(SyntheticDataError, match="frames must be an integer >= 2"):
            make_sequence("wave", hand, frames)
