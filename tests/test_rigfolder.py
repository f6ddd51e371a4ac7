"""Recorded rig folders: written by the rendered rig, checked on opening, tracked through ``handpose track RIG_DIR
--calibration``; a missing or inconsistent calibration and a camera with missing frames give one clear error each,
a camera that drops out mid-sequence is tracked from the others and flagged."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from estimation.cameras import Camera
from estimation.cli import main
from estimation.metrics import evaluate_tracks
from estimation.rig import SyntheticRig
from estimation.rigfolder import RigFolderError, is_rig_folder, open_rig_folder
from estimation.tracker import FLAG_BITS
from handkin import HandModel
from handkin.io import load_poses
from handkin.sequences import make_sequence

FRAMES = 5


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, hand):
    """Five frames of the demo's wave from a small rendered rig (192 x 144 pixels), written as a rig folder."""
    rig = SyntheticRig(seed=0, width=192, height=144)
    qs = make_sequence("wave", hand, 200)[np.linspace(0, 199, 40).round().astype(int)][:FRAMES]
    qs = np.array([rig.place(hand, q) for q in qs])
    folder = tmp_path_factory.mktemp("rig") / "wave"
    rig.write_folder(folder, hand, qs, np.random.default_rng(1), n_backgrounds=5, voxel_size=0.006)
    return folder


def _copy(recorded, tmp_path):
    return shutil.copytree(recorded, tmp_path / "copy")


def test_written_folder_opens_with_its_calibration(recorded):
    assert is_rig_folder(recorded)
    rig = open_rig_folder(recorded, recorded / "calibration")
    assert rig.names == ("cam1", "cam2", "cam3", "cam4")
    assert rig.frame_numbers == list(range(FRAMES)) and rig.dropouts() == {}
    assert rig.truth.frames == FRAMES
    np.testing.assert_allclose(rig.workspace, SyntheticRig(seed=0, width=192, height=144).bounds)
    frames = list(rig.frames())
    assert len(frames) == FRAMES and frames[0].color[0].shape == (144, 192, 3)
    assert frames[0].color[0].dtype == np.uint8 and frames[0].thermal[0].dtype == np.float32
    # the thermal counts read back in degrees C: the hand inside the skin window somewhere in every view
    assert all(np.any((t > 26.0) & (t < 28.0)) for t in frames[0].thermal)
    color_bg, thermal_bg = rig.background_frames()
    assert color_bg[0].shape == (5, 144, 192, 3) and thermal_bg[0].shape == (5, 144, 192)


def test_handpose_track_rig_folder(recorded, tmp_path, hand, capsys):
    out = tmp_path / "poses.npz"
    code = main(["track", str(recorded), "--calibration", str(recorded / "calibration"), "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "frames/s end to end" in printed and "silhouettes" in printed and "carving" in printed
    track = load_poses(out)
    assert track.q.shape == (FRAMES, hand.nq)
    truth = open_rig_folder(recorded, recorded / "calibration").truth
    acc = evaluate_tracks(track, truth)
    assert acc.lost_frames == 0 and acc.rms_distance_mm < 5.0  # 6 mm voxels from 192 x 144 images


@pytest.mark.parametrize("damage, message", [
    ("missing", "no cam2/config.xml for camera cam2"),
    ("inconsistent", "calibration of camera cam3 is for 200 x 144 images"),
])
def test_bad_calibration_is_one_clear_error(recorded, tmp_path, damage, message, capsys):
    folder = _copy(recorded, tmp_path)
    if damage == "missing":
        (folder / "calibration" / "cam2" / "config.xml").unlink()
    else:
        path = folder / "calibration" / "cam3" / "config.xml"
        cam = Camera.load_opencv(path)
        Camera(K=cam.K, dist=cam.dist, R=cam.R, t=cam.t, width=200, height=144).save_opencv(path)
    with pytest.raises(RigFolderError, match=message):
        open_rig_folder(folder, folder / "calibration")
    code = main(["track", str(folder), "--calibration", str(folder / "calibration"), "--out",
                 str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.npz").exists()


def test_camera_folder_with_missing_frames_is_one_clear_error(recorded, tmp_path, capsys):
    folder = _copy(recorded, tmp_path)
    (folder / "cam2" / "thermal" / "000002.png").unlink()
    (folder / "cam2" / "thermal" / "000003.png").unlink()
    message = "camera cam2 has missing frames: cam2/thermal lacks frames 2-3"
    with pytest.raises(RigFolderError, match=message):
        open_rig_folder(folder, folder / "calibration")
    code = main(["track", str(folder), "--calibration", str(folder / "calibration"), "--out", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_frames_every_camera_lacks_are_a_hole(recorded, tmp_path):
    folder = _copy(recorded, tmp_path)
    for path in folder.glob("cam*/*/000002.*"):
        path.unlink()
    with pytest.raises(RigFolderError, match="frames 2 are missing in every camera"):
        open_rig_folder(folder, folder / "calibration")


def test_camera_dropping_out_is_tracked_from_the_others_and_flagged(recorded, tmp_path, hand, capsys):
    folder = _copy(recorded, tmp_path)
    for k in (3, 4):  # camera 4 stops delivering after frame 2
        for path in folder.glob(f"cam4/*/{k:06d}.*"):
            path.unlink()
    rig = open_rig_folder(folder, folder / "calibration")
    assert rig.dropouts() == {"cam4": [3, 4]}
    frames = list(rig.frames())
    assert frames[3].color[3] is None and frames[3].thermal[3] is None and frames[2].color[3] is not None
    out = tmp_path / "poses.npz"
    assert main(["track", str(folder), "--calibration", str(folder / "calibration"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "cam4 frames 3, 4" in printed and "camera-missing in frames 3, 4" in printed
    track = load_poses(out)
    bit = FLAG_BITS["camera-missing"]
    assert [bool(f & bit) for f in track.flags] == [False, False, False, True, True]
    seen = track.extras["cameras"]
    assert seen.shape == (FRAMES, 4) and seen[:3].all() and not seen[3:, 3].any() and seen[3:, :3].all()
    acc = evaluate_tracks(track, rig.truth)
    assert acc.lost_frames == 0 and acc.rms_distance_mm < 6.0  # three views still hold the hand


def test_rig_folder_options_are_checked(recorded, tmp_path, capsys):
    code = main(["track", str(recorded), "--calibration", str(recorded / "calibration"), "--out",
                 str(tmp_path / "p.npz"), "--intrinsics", str(recorded / "rig.json")])
    assert code == 2 and "--intrinsics is not for a rig folder" in capsys.readouterr().err
    code = main(["track", str(recorded), "--calibration", str(tmp_path / "nowhere"), "--out",
                 str(tmp_path / "p.npz")])
    assert code == 2 and "no such file or folder" in capsys.readouterr().err
    code = main(["track", str(recorded), "--out", str(tmp_path / "p.npz")])
    assert code == 2 and "is a recorded rig folder: give --calibration" in capsys.readouterr().err
