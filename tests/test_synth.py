"""Synthetic sequence folders: what make_synthetic_sequence writes reads back as the poses and voxels it made."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

import handkin
from handkin.io import REQUIRED_META_KEYS, open_sequence
from handkin.sequences import SEQUENCES, make_sequence
from handkin.synth import (
    SOURCE,
    SyntheticDataError,
    UnknownSequenceError,
    hand_scale,
    make_synthetic_sequence,
    truth_track,
)
from handkin.voxelize import voxelize


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.mark.parametrize("name", SEQUENCES)
def test_folder_holds_the_poses_truth_and_voxels(hand, tmp_path, name):
    frames, h = 7, 0.006
    out = make_synthetic_sequence(name, tmp_path / name, frames=frames, voxel_size=h, hand=hand)
    assert out == tmp_path / name
    seq = open_sequence(out)
    assert len(seq) == frames and seq.name == name and seq.voxel_size == h
    assert set(REQUIRED_META_KEYS) <= set(seq.meta)
    assert seq.meta["source"] == SOURCE and seq.meta["hand_scale"] == 1.0 and seq.meta["variant"] is None
    assert seq.meta["init"] == "first-truth" and seq.meta["seed"] == 0
    qs = make_sequence(name, hand, frames)
    truth = seq.truth
    np.testing.assert_array_equal(truth.q, qs)
    assert truth.joint_names == hand.joint_names and truth.segment_names == hand.segment_names
    for k, q in enumerate(qs):
        mu, R = hand.segment_frames(q)
        np.testing.assert_array_equal(truth.positions[k], mu)
        np.testing.assert_array_equal(truth.rotations[k], R)
        np.testing.assert_array_equal(seq[k].points, voxelize(hand, q, h).points)


def test_two_hundred_frames_at_6_mm_in_a_few_seconds(tmp_path):
    start = time.perf_counter()
    out = make_synthetic_sequence("wave", tmp_path / "wave")
    seconds = time.perf_counter() - start
    seq = open_sequence(out)
    assert len(seq) == 200 and seq.truth.frames == 200 and seq.voxel_size == 0.006
    assert seconds < 10.0, f"{seconds:.1f} s"  # about 1 s on a laptop; generous for shared CI machines


def test_meta_json_is_plain_json(hand, tmp_path):
    out = make_synthetic_sequence("fold", tmp_path / "s", frames=3, hand=hand, variant="wrist")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["variant"] == "wrist" and meta["name"] == "fold" and meta["frames"] == 3
    assert meta["stress"]["wrist_length"] == 0.05 and meta["stress"]["base"] == "fold"


@pytest.mark.parametrize(
    ("variant", "frames", "written", "name", "scale", "init"),
    [
        ("fast", 12, 3, "wave", 1.0, "first-truth"),
        ("artefacts", 4, 4, "wave", 1.0, "first-truth"),
        ("larger", 3, 3, "wave", 1.1, "first-truth"),
        ("smaller", 3, 3, "wave", 0.9, "first-truth"),
        ("turned-90", 3, 3, "wave", 1.0, "auto"),
        ("fist-pinch", 5, 5, "fist-pinch", 1.0, "first-truth"),
        ("pip-dip", 8, 8, "pip-dip", 1.0, "first-truth"),
    ],
)
def test_variants_are_written_with_their_settings(hand, tmp_path, variant, frames, written, name, scale, init):
    out = make_synthetic_sequence("wave", tmp_path / variant, frames=frames, hand=hand, variant=variant)
    seq = open_sequence(out)
    assert len(seq) == written and seq.truth.frames == written
    assert seq.meta["variant"] == variant and seq.name == name
    assert seq.meta["hand_scale"] == pytest.approx(scale) and seq.meta["init"] == init
    assert seq.meta["stress"]["model_hand_scale"] == 1.0
    for k in range(written):
        assert seq[k].n_points > 100


def test_artefacts_follow_the_seed(hand, tmp_path):
    a = open_sequence(make_synthetic_sequence("wave", tmp_path / "a", frames=2, hand=hand, variant="artefacts"))
    b = open_sequence(make_synthetic_sequence("wave", tmp_path / "b", frames=2, hand=hand, variant="artefacts"))
    c = open_sequence(make_synthetic_sequence("wave", tmp_path / "c", frames=2, hand=hand, variant="artefacts",
                                              seed=1))
    np.testing.assert_array_equal(a[1].points, b[1].points)
    assert a[1].n_points != c[1].n_points or not np.array_equal(a[1].points, c[1].points)
    assert c.meta["seed"] == 1


def test_hand_scale_and_custom_hand(tmp_path):
    for s in (0.9, 1.0, 1.1, 1.37):
        assert hand_scale(handkin.HandModel.from_dimensions(handkin.HandDimensions.adult(scale=s))) == s
    small = handkin.HandModel.from_dimensions(handkin.HandDimensions.adult(scale=0.9))
    seq = open_sequence(make_synthetic_sequence("wave", tmp_path / "s", frames=2, hand=small))
    assert seq.meta["hand_scale"] == 0.9
    np.testing.assert_array_equal(seq.truth.positions[0], small.segment_frames(seq.truth.q[0])[0])


def test_truth_track(hand):
    qs = make_sequence("wave", hand, 4)
    track = truth_track(hand, qs)
    assert track.positions.shape == (4, 16, 3) and track.rotations.shape == (4, 16, 3, 3)
    with pytest.raises(SyntheticDataError, match=r"qs must be \(T, nq\) = \(T, 28\)"):
        truth_track(hand, qs[:, :7])


def test_existing_folder_needs_overwrite(hand, tmp_path):
    make_synthetic_sequence("wave", tmp_path / "s", frames=2, hand=hand)
    with pytest.raises(FileExistsError, match="overwrite"):
        make_synthetic_sequence("wave", tmp_path / "s", frames=2, hand=hand)
    make_synthetic_sequence("fold", tmp_path / "s", frames=3, hand=hand, overwrite=True)
    assert len(open_sequence(tmp_path / "s")) == 3


def test_bad_arguments(hand, tmp_path):
    with pytest.raises(UnknownSequenceError, match="unknown sequence 'spin'; expected one of fold, fold-turn, wave"):
        make_synthetic_sequence("spin", tmp_path / "x", hand=hand)
    with pytest.raises(UnknownSequenceError, match="unknown stress variant 'slow'"):
        make_synthetic_sequence("wave", tmp_path / "x", hand=hand, variant="slow")
    for frames in (1, 2.0, True):
        with pytest.raises(SyntheticDataError, match="frames must be an integer >= 2"):
            make_synthetic_sequence("wave", tmp_path / "x", frames=frames, hand=hand)
    for h in (0.0, -1.0, float("nan"), "6mm"):
        with pytest.raises(SyntheticDataError, match="voxel_size must be a positive number of metres"):
            make_synthetic_sequence("wave", tmp_path / "x", voxel_size=h, hand=hand)
    err = UnknownSequenceError("sequence", "spin", SEQUENCES)
    assert isinstance(err, ValueError) and isinstance(err, handkin.HandkinError)
    assert err.name == "spin" and err.known == SEQUENCES
    assert not (tmp_path / "x").exists()  # nothing written for a bad call
