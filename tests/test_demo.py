"""``handpose demo``: the whole system on the synthetic rig writes a complete report folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimation.demo import run_demo
from handkin.io import load_poses, open_sequence


def test_demo_writes_the_report(tmp_path):
    out = run_demo(tmp_path / "report", frames=3, quiet=True)
    assert out == tmp_path / "report"
    for name in ("poses.npz", "poses.csv", "accuracy.txt", "accuracy.json", "capture.png",
                 "figures/fig3.png", "figures/fig6_progression.png", "figures/fig7_errors.png",
                 "figures/joint_angles.png", "sequence/meta.json", "sequence/truth.npz"):
        assert (out / name).is_file(), name
    report = json.loads((out / "accuracy.json").read_text())
    assert {"wave", "hull_iou", "seconds_per_frame", "frames_per_second", "wall_seconds", "frames", "voxel_size",
            "combine"} <= set(report)
    assert {"rms_deg", "rms_cm", "rms_geodesic_deg", "rms_distance_mm", "lost_frames", "frames"} <= set(report["wave"])
    assert report["wave"]["frames"] == report["frames"] == 3
    assert set(report["seconds_per_frame"]) == {"render", "silhouettes", "carving", "view", "tracking"}
    assert all(v > 0 for v in report["seconds_per_frame"].values()) and report["frames_per_second"] > 0
    assert 0.5 < report["hull_iou"]["mean"] <= 1.0
    assert np.isfinite(report["wave"]["rms_distance_mm"])  # 3 frames sample the wave too coarsely to track it
    track = load_poses(out / "poses.npz")
    assert track.q.shape[0] == 3
    sequence = open_sequence(out / "sequence")
    assert len(sequence) == 3 and np.isclose(sequence[0].voxel_size, 0.0025)
    text = (out / "accuracy.txt").read_text()
    assert "handpose demo" in text and "carved hull vs rendered solid: IoU" in text


def test_harder_sequence_rolls_the_palm_through_a_fist_and_a_pinch():
    """demo_poses' fist-pinch-turn: the stress sequence's joint angles, the palm rolled TURN_DEG about the fingers'
    direction by the last frame, about the hand's centre (which stays put)."""
    import pinocchio as pin

    from estimation.demo import TURN_DEG, demo_poses
    from estimation.rig import SyntheticRig
    from handkin import HandModel
    from handkin.rotations import geodesic_angle
    from handkin.stress import fist_pinch_sequence

    hand, rig = HandModel(), SyntheticRig(seed=0, width=64, height=48)
    qs = demo_poses(hand, rig, "fist-pinch-turn", 5)
    plain = np.array([rig.place(hand, q) for q in fist_pinch_sequence(hand, 200)[[0, 50, 100, 149, 199]]])
    np.testing.assert_allclose(qs[:, 7:], plain[:, 7:])
    np.testing.assert_allclose(qs[0], plain[0], atol=1e-12)
    for k, expected in ((2, TURN_DEG / 2), (4, TURN_DEG)):
        turned = pin.XYZQUATToSE3(qs[k, :7]).rotation @ pin.XYZQUATToSE3(plain[k, :7]).rotation.T
        assert np.degrees(geodesic_angle(turned[None], np.eye(3)[None]))[0] == pytest.approx(expected, abs=1e-6)
        np.testing.assert_allclose(turned @ [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], atol=1e-9)  # about the x axis
        np.testing.assert_allclose(hand.segment_frames(qs[k])[0].mean(axis=0),
                                   hand.segment_frames(plain[k])[0].mean(axis=0), atol=1e-9)
    with pytest.raises(ValueError, match="sequence must be one of"):
        demo_poses(hand, rig, "fold", 5)
