"""Batched forward kinematics against Pinocchio configuration by configuration, the sampled fingertip workspace
against what it must be in cases with a known answer, and tracking that keeps every pose within the limits of
the hand it is given, in every method."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pinocchio as pin
import pytest

import handkin
from estimation.ecm import ECM, ConvergenceWarning
from estimation.tracker import Tracker
from handkin.exceptions import ConfigurationError
from handkin.kinematics import BatchKinematics, pinocchio_fingertips
from handkin.stress import make_stress_sequence
from handkin.workspace import DIGITS, digit_joints, reachable_workspace

TOL = 1e-12  # metres, and rotation matrix entries


@pytest.fixture(scope="module")
def hand():
    return handkin.HandModel()


@pytest.mark.parametrize("which", ["right", "left", "scaled, narrowed"])
def test_batched_kinematics_equals_pinocchio_per_configuration(which):
    hands = {"right": lambda: handkin.HandModel(), "left": lambda: handkin.HandModel.adult(side="left"),
             "scaled, narrowed": lambda: handkin.HandModel.adult(scale=1.2).with_limits(
                 {"index_pip_flexion": (0.0, 0.5)})}
    hand = hands[which]()
    rng = np.random.default_rng(7)
    qs = np.array([hand.random_configuration(rng, position_range=0.5) for _ in range(60)])
    fk = BatchKinematics(hand)
    R, p = fk.joint_placements(qs)
    links = fk.link_positions(qs)
    tips = fk.fingertips(qs)
    assert R.shape == (60, hand.model.njoints, 3, 3) and links.shape == (60, len(hand.description.links), 3)
    for k, q in enumerate(qs):
        pin.framesForwardKinematics(hand.model, hand.data, q)
        for i in range(hand.model.njoints):
            np.testing.assert_allclose(p[k, i], hand.data.oMi[i].translation, rtol=0, atol=TOL)
            np.testing.assert_allclose(R[k, i], hand.data.oMi[i].rotation, rtol=0, atol=TOL)
        for j, link in enumerate(hand.description.links):
            np.testing.assert_allclose(links[k, j], hand.link_placements(q)[link.name][0], rtol=0, atol=TOL)
    np.testing.assert_allclose(tips, pinocchio_fingertips(hand, qs), rtol=0, atol=TOL)
    # component frames and points in them
    mu = np.array([hand.segment_frames(q)[0] for q in qs])
    names = [f"{s}_component" for s in hand.segment_names]
    np.testing.assert_allclose(fk.frame_points(qs, names), mu, rtol=0, atol=TOL)


def test_batched_kinematics_across_chunks(hand):
    """More configurations than one chunk (CHUNK): each still equals Pinocchio's, the chunks' seams included."""
    from handkin.kinematics import CHUNK

    rng = np.random.default_rng(11)
    few = np.array([hand.random_configuration(rng) for _ in range(37)])
    n = 2 * CHUNK + 5
    qs = np.resize(few, (n, hand.nq))
    expected = np.resize(pinocchio_fingertips(hand, few), (n, 5, 3))
    np.testing.assert_allclose(BatchKinematics(hand).fingertips(qs), expected, rtol=0, atol=TOL)


def test_batched_kinematics_refuses_bad_configurations(hand):
    fk = BatchKinematics(hand)
    with pytest.raises(ConfigurationError, match=r"\(N, 28\)"):
        fk.fingertips(np.zeros((3, 27)))
    qs = np.repeat(hand.neutral()[None], 2, axis=0)
    qs[1, 3:7] = 2.0
    with pytest.raises(ConfigurationError, match="configuration 1: .* unit quaternion"):
        fk.fingertips(qs)
    with pytest.raises(handkin.UnknownJointError, match="no_such_link"):
        fk.frame_points(qs[:1], ["no_such_link"])


def test_a_digit_held_still_reaches_one_point(hand):
    """Every joint of the index at a range of 1e-7 rad: every tip within a nanometre-wide cloud, one occupied
    voxel (or the few a cube boundary splits it into), no hull."""
    q = hand.configuration(joints={"index_mcp_flexion": 0.4, "index_pip_flexion": 0.7, "index_dip_flexion": 0.2})
    fixed = {j: (q[hand.joint_index(j)], q[hand.joint_index(j)] + 1e-7) for j in digit_joints("index")}
    w = reachable_workspace(hand, "index", samples=1000, repeats=2, limits=fixed)
    assert np.abs(w.points - hand.fingertips(q)[1]).max() < 1e-7 * 0.2  # at most 1e-7 rad on a < 20 cm lever
    assert w.volume in (w.voxel_size**3, 2 * w.voxel_size**3) and w.volume_std == 0.0
    assert np.all(w.extent < 1e-7)


def test_a_dip_alone_sweeps_an_arc_of_the_distal_segments_length(hand):
    base = hand.configuration(joints={"middle_mcp_flexion": 0.3, "middle_pip_flexion": 0.5})
    limits = {j: (base[hand.joint_index(j)], base[hand.joint_index(j)] + 1e-8) for j in digit_joints("middle")}
    limits["middle_dip_flexion"] = (-0.2, 1.2)
    w = reachable_workspace(hand, "middle", samples=2000, repeats=1, limits=limits)
    dip = hand.link_placements(base)["middle_distal"][0]
    length = hand.description.link("middle_distal").collisions[0].length
    np.testing.assert_allclose(np.linalg.norm(w.points - dip, axis=1), length, rtol=0, atol=1e-7)
    # a 1.4 rad arc of radius L: its cubes' volume is about arc length / voxel cubes
    cubes = w.volume / w.voxel_size**3
    assert 1.0 * 1.4 * length / w.voxel_size < cubes < 3.0 * 1.4 * length / w.voxel_size


def test_narrower_limits_shrink_the_workspace_beyond_its_sampling_error(hand):
    kinematics = BatchKinematics(hand)
    full = reachable_workspace(hand, "index", samples=20_000, repeats=3, kinematics=kinematics)
    stiff = reachable_workspace(hand, "index", samples=20_000, repeats=3, limits={"index_pip_flexion": (-10, 30)},
                                degrees=True)
    assert stiff.volume < full.volume - 5 * (full.volume_std + stiff.volume_std)
    assert 0 < full.volume_half < full.volume <= full.hull_volume
    assert full.volumes.shape == (3,) and full.volume_std > 0
    # every tip within the box, the box the clouds' own
    assert np.all(full.points >= full.lower) and np.all(full.points <= full.upper)
    # the narrowed set is a subset; the sampled boxes are both a little short of their sets' (by up to a few mm
    # at 20,000 samples)
    assert np.all(stiff.lower >= full.lower - 5e-3) and np.all(stiff.upper <= full.upper + 5e-3)
    assert DIGITS == ("thumb", "index", "middle", "ring", "little")
    with pytest.raises(handkin.UnknownJointError, match="wrist"):
        reachable_workspace(hand, "wrist")
    with pytest.raises(ValueError, match="samples"):
        reachable_workspace(hand, "index", samples=2)


def test_a_kinematics_of_another_hand_is_refused(hand):
    """The kinematics of a hand of other limits serves (limits do not move the fingertips); that of a hand of another
    size would place them wrong, and is refused."""
    kinematics = BatchKinematics(hand)
    stiff = hand.with_limits({"index_pip_flexion": (-10, 30)}, degrees=True)
    reused = reachable_workspace(stiff, "index", samples=2000, repeats=1, kinematics=kinematics)
    built = reachable_workspace(stiff, "index", samples=2000, repeats=1)
    np.testing.assert_array_equal(reused.points, built.points)
    with pytest.raises(ValueError, match="BatchKinematics of this hand"):
        reachable_workspace(handkin.HandModel.adult(scale=0.9), "index", samples=2000, kinematics=kinematics)


@pytest.fixture(scope="module")
def narrowed_fist():
    """The fist-pinch motion of the default hand (PIP to 100 deg) against a hand whose PIPs stop at 40 deg."""
    hand = handkin.HandModel()
    narrow = hand.with_limits({f"{f}_pip_flexion": (0.0, 40.0) for f in handkin.FINGERS}, degrees=True)
    qs, images, _ = make_stress_sequence("fist-pinch", hand, frames=16)
    return narrow, qs, images


@pytest.mark.parametrize(("method", "projection", "frames"), [("joint", "newton", 16), ("paper", "newton", 6),
                                                             ("paper", "ipopt", 6)])
def test_every_tracked_pose_is_within_the_given_hands_limits(narrowed_fist, method, projection, frames):
    narrow, qs, images = narrowed_fist
    pip = narrow.joint_index("index_pip_flexion")
    assert qs[:frames, pip].max() > math.radians(40.0) + 0.3  # the motion bends well past the narrowed limit
    ecm = ECM(narrow, method=method, projection=projection)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        track = Tracker(narrow, ecm).track(images[:frames], narrow.clip_to_limits(qs[0]))
    for q in track.q:
        narrow.check_limits(q)  # raises JointLimitError naming the joint
    # The methods that hold the limits inside the fit (the joint M-step, the IPOPT projection) hold the PIP at its
    # limit where the motion bends past it; the paper's Newton projection ignores the limits and only the fit's
    # result is clipped into them, so its PIP may lag below the limit.
    if not (method == "paper" and projection == "newton"):
        assert np.isclose(track.q[:, pip].max(), math.radians(40.0), atol=math.radians(1.0)), (
            "the PIP should be held at its limit where the motion bends past it")
