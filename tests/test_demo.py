"""``handpose demo``: the whole system on the synthetic rig writes a complete report folder."""

from __future__ import annotations

import json

import numpy as np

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
