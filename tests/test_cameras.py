"""Cameras: projection against cv2.projectPoints, back-projection, calibration files, the ring rig."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from estimation.cameras import Camera, CameraError, CameraRig, look_at, ring_rig

DATA = Path(__file__).parents[1].parent / "shared" / "data" / "uu_4cam_person"

# small but non-trivial coefficients for each length OpenCV accepts
DIST = {
    0: [],
    4: [-0.2, 0.05, 1e-3, -5e-4],
    5: [-0.3, 0.12, 8e-4, -3e-4, -0.02],
    8: [-0.25, 0.08, 5e-4, 2e-4, -0.01, 0.02, -0.01, 0.003],
    12: [-0.25, 0.08, 5e-4, 2e-4, -0.01, 0.02, -0.01, 0.003, 1e-3, -2e-4, 5e-4, 1e-4],
    14: [-0.25, 0.08, 5e-4, 2e-4, -0.01, 0.02, -0.01, 0.003, 1e-3, -2e-4, 5e-4, 1e-4, 0.01, -0.02],
}


def _random_camera(rng, n_dist: int) -> Camera:
    rvec = rng.normal(size=3)
    K = np.array([[rng.uniform(400, 700), 0, rng.uniform(300, 340)], [0, rng.uniform(400, 700), rng.uniform(220, 260)],
                  [0, 0, 1]])
    return Camera.from_rvec(K, DIST[n_dist], rvec, rng.normal(size=3) * 0.2, 640, 480, name=f"d{n_dist}")


def _points_in_front(rng, cam: Camera, n: int = 500) -> np.ndarray:
    pc = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n), rng.uniform(0.6, 3.0, n)])
    return (pc - cam.t) @ cam.R  # camera -> world


@pytest.mark.parametrize("n_dist", sorted(DIST))
def test_project_matches_cv2_project_points(n_dist):
    rng = np.random.default_rng(10 + n_dist)
    cam = _random_camera(rng, n_dist)
    pts = np.concatenate([_points_in_front(rng, cam), rng.uniform(-5, 5, (200, 3))])
    ref, _ = cv2.projectPoints(pts, cam.rvec, cam.t, cam.K, cam.dist)
    ref = ref.reshape(-1, 2)
    ours = cam.project(pts)
    scale = np.maximum(1.0, np.abs(ref).max(axis=1, keepdims=True))
    np.testing.assert_allclose(ours / scale, ref / scale, rtol=0, atol=1e-9)


def test_undistort_and_rays_invert_projection():
    rng = np.random.default_rng(3)
    cam = _random_camera(rng, 5)
    pts = _points_in_front(rng, cam)
    seen = cam.in_view(pts)
    pts = pts[seen]
    px = cam.project(pts)
    xy = cam.undistort_points(px)
    pc = cam.to_camera(pts)
    np.testing.assert_allclose(xy, pc[:, :2] / pc[:, 2:], atol=1e-10)
    origins, dirs = cam.pixel_to_ray(px)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    depth = np.linalg.norm(pts - origins, axis=1)
    np.testing.assert_allclose(origins + dirs * depth[:, None], pts, atol=1e-9)


def test_in_view_rejects_points_folded_back_by_strong_barrel_distortion():
    # k1 = -0.37 (as in the Utrecht calibration): r (1 + k1 r^2 + ...) turns over near r = 1.2
    K = np.array([[490.0, 0, 322], [0, 490, 243], [0, 0, 1]])
    cam = Camera(K=K, dist=[-0.37, 0.2, 0, 0, -0.07], R=np.eye(3), t=np.zeros(3), width=644, height=486)
    assert 1.1 < cam.fold_radius < 1.3
    far_off_axis = np.array([[1.5, 0.0, 1.0]])  # 56 degrees off axis, far outside the field of view
    u, v = cam.project(far_off_axis)[0]
    assert 0 <= u < 644 and 0 <= v < 486  # cv2.projectPoints lands it in the image ...
    assert not cam.in_view(far_off_axis)[0]  # ... but it is not seen
    assert cam.in_view([[0.2, 0.1, 1.0]])[0]
    assert not cam.in_view([[0.0, 0.0, -1.0]])[0]  # behind
    assert not cam.in_front([[0.0, 0.0, -1.0]])[0]


def test_opencv_filestorage_round_trip_in_millimetres(tmp_path):
    rng = np.random.default_rng(4)
    cam = _random_camera(rng, 5)
    for name in ("config.xml", "config.yml", "config.json"):
        path = tmp_path / name
        cam.save_opencv(path, scale=1e-3)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        np.testing.assert_allclose(fs.getNode("Translation").mat().ravel(), cam.t * 1e3)  # written in mm
        fs.release()
        back = Camera.load_opencv(path, scale=1e-3, name=cam.name)
        assert back.isclose(cam, rtol=1e-12, atol=1e-12)
        assert (back.width, back.height) == (640, 480)


def test_save_opencv_writes_whole_files_or_none(tmp_path):
    """A missing folder or a format OpenCV does not write is a CameraError, and no file is left behind."""
    cam = _random_camera(np.random.default_rng(1), 0)
    with pytest.raises(CameraError, match="does not exist"):
        cam.save_opencv(tmp_path / "absent" / "config.xml")
    with pytest.raises(CameraError, match="FileStorage"):
        cam.save_opencv(tmp_path / "config.txt")
    cam.save_opencv(tmp_path / "config.xml")
    assert [p.name for p in tmp_path.iterdir()] == ["config.xml"]


def test_load_opencv_reads_the_config_xml_layout(tmp_path):
    # the Utrecht layout: float32 CameraMatrix and 1x5 DistortionCoeffs, Rodrigues Rotation, mm Translation,
    # no image size in the file
    path = tmp_path / "cam7" / "config.xml"
    path.parent.mkdir()
    K = np.array([[490.75, 0, 334.69], [0, 493.26, 222.4], [0, 0, 1]], np.float32)
    rvec = np.array([[-1.37], [0.496], [0.614]])
    tvec = np.array([[289.0], [1008.0], [5836.4]])
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("CameraMatrix", K)
    fs.write("DistortionCoeffs", np.array([[-0.3687, 0.2032, 3.3e-4, 1.8e-5, -0.0712]], np.float32))
    fs.write("Rotation", rvec)
    fs.write("Translation", tvec)
    fs.release()
    with pytest.raises(CameraError, match="width"):
        Camera.load_opencv(path, scale=1e-3)
    cam = Camera.load_opencv(path, width=644, height=486, scale=1e-3)
    assert cam.name == "cam7"
    np.testing.assert_allclose(cam.t, tvec.ravel() * 1e-3)
    np.testing.assert_allclose(cam.rvec, rvec.ravel(), atol=1e-12)
    np.testing.assert_allclose(cam.K, K.astype(np.float64))
    cam.save_opencv(tmp_path / "sized.xml")  # writes image_width / image_height
    assert Camera.load_opencv(tmp_path / "sized.xml").shape == (486, 644)
    with pytest.raises(CameraError, match="disagrees"):
        Camera.load_opencv(tmp_path / "sized.xml", width=640, height=486)


@pytest.mark.skipif(not DATA.is_dir(), reason=f"real calibration not found at {DATA}")
def test_real_utrecht_configs_round_trip_and_agree(tmp_path):
    rig = CameraRig.load_folder(DATA, width=644, height=486, scale=1e-3)
    assert rig.names == ("cam1", "cam2", "cam3", "cam4")
    # README check: the world origin and points 1 m above it (-Z up) are seen by every camera
    for cam in rig:
        assert cam.in_view([[0, 0, 0], [0, 0, -1.0]]).all()
        assert 480 < cam.K[0, 0] < 495
        ref, _ = cv2.projectPoints(np.array([[0.0, 0, 0], [0.5, 0.3, -0.8]]), cam.rvec, cam.t, cam.K, cam.dist)
        np.testing.assert_allclose(cam.project([[0.0, 0, 0], [0.5, 0.3, -0.8]]), ref.reshape(-1, 2), atol=1e-9)
    # cam1's calibration does not reach its image corners (k1 = -0.37 folds over before them): no ray there
    xy = rig[0].undistort_points([[322.0, 243.0], [0.0, 485.0]])
    assert np.isfinite(xy[0]).all() and np.isnan(xy[1]).all()
    rig.save_folder(tmp_path, scale=1e-3)
    back = CameraRig.load_folder(tmp_path, scale=1e-3)
    assert all(a.isclose(b, rtol=1e-12, atol=1e-12) for a, b in zip(rig, back, strict=True))
    rig.save_json(tmp_path / "rig.json")
    assert CameraRig.load_json(tmp_path / "rig.json") == rig


def test_json_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(5)
    rig = CameraRig(tuple(_random_camera(rng, n) for n in (0, 5, 8, 14)))
    rig.save_json(tmp_path / "rig.json")
    assert CameraRig.load_json(tmp_path / "rig.json") == rig
    rig[1].save_json(tmp_path / "cam.json")
    assert Camera.load_json(tmp_path / "cam.json") == rig[1]
    data = json.loads((tmp_path / "cam.json").read_text())
    assert set(data) == {"name", "width", "height", "K", "dist", "R", "t"}


def test_ring_rig_places_cameras_around_and_above_the_workspace():
    center = np.array([0.1, -0.2, 0.3])
    rig = ring_rig(center, 1.0, n=4, elevation_deg=30.0, width=640, height=480, fov_deg=50.0)
    assert len(rig) == 4
    for i, cam in enumerate(rig):
        np.testing.assert_allclose(np.linalg.norm(cam.center - center), 1.0, atol=1e-12)
        np.testing.assert_allclose(cam.center[2] - center[2], np.sin(np.radians(30.0)), atol=1e-12)
        np.testing.assert_allclose(cam.project(center), [[319.5, 239.5]], atol=1e-9)  # looks at the centre
        above = cam.project(center + [0, 0, 0.05])[0]
        assert above[1] < 239.5  # world up is image up
        np.testing.assert_allclose(cam.K[0, 0], 320 / np.tan(np.radians(25.0)))
        az = np.degrees(np.arctan2(*(cam.center - center)[[1, 0]]))
        np.testing.assert_allclose((az - 45.0 - 90.0 * i + 180) % 360 - 180, 0.0, atol=1e-9)
    # a 30 cm cube about the centre is inside every view
    corners = center + 0.15 * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    assert all(cam.in_view(corners).all() for cam in rig)


def test_look_at_is_a_proper_rotation():
    R, t = look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R @ np.array([1.0, 2.0, 3.0]) + t, 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"K": np.eye(2)}, "K must have shape"),
        ({"K": [[500, 1, 320], [0, 500, 240], [0, 0, 1]]}, "no skew"),
        ({"dist": [0.1, 0.2, 0.3]}, "dist must hold"),
        ({"R": np.diag([1.0, 1.0, -1.0])}, "rotation"),
        ({"t": [0, 0]}, "t must have shape"),
        ({"width": 0}, "positive integers"),
    ],
)
def test_bad_cameras_raise_typed_errors(kwargs, match):
    args = dict(K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], dist=[], R=np.eye(3), t=[0, 0, 1], width=640, height=480)
    args.update(kwargs)
    with pytest.raises(CameraError, match=match):
        Camera(**args)
    assert issubclass(CameraError, ValueError)


def test_bad_points_and_files_raise(tmp_path):
    cam = ring_rig([0, 0, 0], 1.0, n=1)[0]
    with pytest.raises(CameraError, match=r"\(N, 3\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(CameraError, match="does not exist"):
        Camera.load_opencv(tmp_path / "missing.xml", width=1, height=1)
    with pytest.raises(CameraError, match="no calibration"):
        CameraRig.load_folder(tmp_path)
