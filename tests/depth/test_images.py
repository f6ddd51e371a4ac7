"""Depth images: back-projection against the pinhole model and OpenCV's undistortion, size checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, DepthError, Intrinsics, backproject

INTR = SR305_INTRINSICS


def test_backproject_matches_pinhole_and_projects_back():
    rng = np.random.default_rng(0)
    depth = rng.integers(2000, 8000, size=(INTR.height, INTR.width)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.3] = 0
    points = backproject(depth, INTR)
    assert points.shape == (np.count_nonzero(depth), 3)
    v, u = np.nonzero(depth)
    z = depth[v, u] * INTR.depth_scale
    np.testing.assert_allclose(points[:, 2], z, rtol=0, atol=1e-12)
    pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), INTR.camera_matrix, None)
    np.testing.assert_allclose(pixels.reshape(-1, 2), np.column_stack([u, v]), atol=1e-9)


def test_backproject_undistorts_with_opencv():
    intr = Intrinsics(fx=500.0, fy=510.0, cx=320.0, cy=240.0, width=640, height=480, depth_scale=0.001,
                      distortion=(-0.2, 0.05, 0.001, -0.001, 0.0))
    depth = np.zeros((480, 640), np.uint16)
    depth[::37, ::41] = 600
    points = backproject(depth, intr)
    pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), intr.camera_matrix, np.array(intr.distortion))
    v, u = np.nonzero(depth)
    np.testing.assert_allclose(pixels.reshape(-1, 2), np.column_stack([u, v]), atol=1e-3)


def test_image_size_must_match_intrinsics():
    with pytest.raises(DepthError, match="wrong intrinsics"):
        backproject(np.ones((10, 10), np.uint16), INTR)
