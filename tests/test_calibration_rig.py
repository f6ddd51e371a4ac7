"""Calibration from a multi-camera rig (estimation.calibration.rig): the outline's rays, the outline gap, and
``handpose calibrate RIG_DIR --calibration`` on a rendered hand of other proportions."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.calibration import calibration_poses, random_hand
from estimation.calibration.rig import outline_gap, outline_rays
from estimation.cameras import Camera
from handkin import HandModel


def _camera() -> Camera:
    K = np.array([[500.0, 0.0, 160.0], [0.0, 500.0, 120.0], [0.0, 0.0, 1.0]])
    return Camera(K=K, dist=np.zeros(5), R=np.eye(3), t=np.zeros(3), width=320, height=240)


def test_outline_rays_graze_a_disc():
    """A disc of radius 40 pixels about the principal point: every ray starts at the camera's centre, is a unit
    vector, and meets the image plane within a pixel of the disc's edge (outward of the pixel centres inside);
    a camera without a mask adds none, a mask of the wrong size is refused."""
    cam = _camera()
    v, u = np.mgrid[:240, :320]
    disc = (u - 160.0) ** 2 + (v - 120.0) ** 2 <= 40.0**2
    origins, dirs = outline_rays([cam, cam], [disc, None], per_camera=100)
    assert 50 <= len(origins) <= 150
    np.testing.assert_allclose(origins, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    radius = 500.0 * np.hypot(dirs[:, 0], dirs[:, 1]) / dirs[:, 2]
    assert np.all(np.abs(radius - 40.0) < 1.0), (radius.min(), radius.max())
    assert np.mean(radius) > 39.9  # outward of the boundary pixels' centres (which lie within 40)
    assert outline_rays([cam], [np.zeros((240, 320), bool)])[0].shape == (0, 3)
    with pytest.raises(ValueError, match="320"):
        outline_rays([cam], [disc[:100]])


def test_outline_gap_prefers_the_pose_the_images_show():
    """The rays of a rendered hand's outline pass nearer the model at its true pose than with the index finger
    bent away from it (by half a millimetre on average over all the hand's rays, of which the index holds a
    tenth)."""
    from estimation.rig import SilhouettePipeline, SyntheticRig

    hand = HandModel()
    rig = SyntheticRig(seed=0, width=320, height=240)
    rng = np.random.default_rng(0)
    silhouettes = SilhouettePipeline().fit(*rig.backgrounds(rng, 5))
    q = rig.place(hand, hand.neutral())
    frame = next(rig.frames(hand, q[None], rng))
    rays = outline_rays(rig.rig, silhouettes.masks(frame.color, frame.thermal))
    bent = q.copy()
    bent[hand.joint_index("index_mcp_flexion")] += np.radians(50.0)
    assert outline_gap(hand, q, *rays) + 0.0005 < outline_gap(hand, bent, *rays)


def _joints(hand: HandModel) -> np.ndarray:
    """The 15 digit segments' joint centres and the 5 fingertips at the rest pose, (20, 3)."""
    q = hand.neutral()
    links = hand.link_placements(q)
    return np.vstack([[links[n][0] for n in hand.segment_names[1:]], hand.fingertips(q)])


def test_calibrate_command_on_a_rig_folder(tmp_path, capsys):
    """handpose calibrate on a recorded rig folder of a hand of other proportions (seed 1, rendered through its
    calibration sequence by the 4-camera rig) writes a URDF whose joint centres and fingertips at the rest pose lie
    less than half as far from the truth's as the adult hand's, and prints the per-parameter table; --intrinsics
    with --calibration, one frame, or a calibration that is not there are one clear error each, with nothing
    written."""
    from estimation.cli import main
    from estimation.rig import SyntheticRig

    dims = random_hand(1)
    hand = HandModel.from_dimensions(dims)
    rig = SyntheticRig(seed=0)
    qs = np.array([rig.place(hand, q) for q in calibration_poses(hand)])
    folder = tmp_path / "calibration"
    rig.write_folder(folder, hand, qs, np.random.default_rng(0), n_backgrounds=20)
    out = tmp_path / "own.urdf"
    assert main(["calibrate", str(folder), "--calibration", str(folder / "calibration"), "--init", "first-truth",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "palm_width" in printed and "20 frames of 4 cameras" in printed
    truth = _joints(hand)
    own = np.sqrt(np.mean(np.sum((_joints(HandModel(out)) - truth) ** 2, axis=1)))
    adult = np.sqrt(np.mean(np.sum((_joints(HandModel.adult()) - truth) ** 2, axis=1)))
    assert own < 0.5 * adult, (own, adult)
    for extra in (["--intrinsics", str(folder / "rig.json")], ["--frames", "1"]):
        assert main(["calibrate", str(folder), "--calibration", str(folder / "calibration"), *extra,
                     "--out", str(tmp_path / "x.urdf")]) == 2
    assert main(["calibrate", str(folder), "--calibration", str(tmp_path / "missing"), "--out",
                 str(tmp_path / "x.urdf")]) == 2
    assert "missing" in capsys.readouterr().err
    assert not (tmp_path / "x.urdf").exists()
