"""Voxels from depth: the back-side fill (constant and chord), unusable frames flagged in a folder."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from estimation.depth import (
    SR305_INTRINSICS,
    DepthError,
    DepthFrameError,
    Intrinsics,
    backproject,
    chord_thickness,
    depth_to_voxels,
    list_depth_images,
    load_depth_sequence,
    segment_hand,
)

INTR = SR305_INTRINSICS


def _sphere_depth(intr: Intrinsics, centre, radius: float) -> np.ndarray:
    """Depth image of the front surface of a sphere (camera frame), metres -> raw units."""
    v, u = np.mgrid[:intr.height, :intr.width]
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.asarray(centre)
    b = d @ c
    disc = b**2 - (c @ c - radius**2)
    t = b - np.sqrt(np.where(disc > 0, disc, 0))
    z = np.where(disc > 0, t * d[..., 2], 0.0)
    return np.round(z / intr.depth_scale).astype(np.uint16)


def test_sphere_surface_and_back_fill():
    centre, radius = np.array([0.02, -0.01, 0.5]), 0.05
    depth = _sphere_depth(INTR, centre, radius)
    points = backproject(depth, INTR)
    np.testing.assert_allclose(np.linalg.norm(points - centre, axis=1), radius, atol=2e-4)
    seg = segment_hand(depth, INTR, cut_forearm=False)
    assert seg.mask.sum() == np.count_nonzero(depth)
    surface = depth_to_voxels(depth, INTR, 0.004, segmentation=seg, fill_back=0.0)
    filled = depth_to_voxels(depth, INTR, 0.004, segmentation=seg, fill_back=0.016)
    assert filled.n_points > 2 * surface.n_points
    r = np.linalg.norm(surface.points - centre, axis=1)
    assert abs(np.median(r) - radius) < 0.004
    # the fill lies behind the surface, along the rays: nothing in front of the sphere
    assert filled.points[:, 2].min() >= surface.points[:, 2].min() - 1e-9
    assert np.median(np.linalg.norm(filled.points - centre, axis=1)) < radius - 0.002


def _cylinder_depth(intr: Intrinsics, centre, radius: float, length: float) -> np.ndarray:
    """Depth image of the front surface of a cylinder along the camera's x axis, metres -> raw units."""
    v, u = np.mgrid[:intr.height, :intr.width]
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], axis=-1)
    c = np.asarray(centre)
    a, b = d[..., 1] ** 2 + d[..., 2] ** 2, d[..., 1] * c[1] + d[..., 2] * c[2]  # |t d_yz - c_yz|^2 = r^2, z = t
    disc = b**2 - a * (c[1] ** 2 + c[2] ** 2 - radius**2)
    t = (b - np.sqrt(np.where(disc > 0, disc, 0))) / a
    hit = (disc > 0) & (np.abs(t * d[..., 0] - c[0]) < length / 2)
    return np.round(np.where(hit, t, 0.0) / intr.depth_scale).astype(np.uint16)


def test_chord_fill_puts_a_fingers_voxels_around_its_axis():
    centre, radius = np.array([0.0, 0.0, 0.5]), 0.008
    depth = _cylinder_depth(INTR, centre, radius, 0.08)
    mask = depth > 0
    thick = chord_thickness(depth, mask, INTR)
    rows = np.flatnonzero(mask[:, INTR.width // 2 - 20])  # one cross-section, away from the ends
    across = thick[rows, INTR.width // 2 - 20]
    assert abs(across.max() - 2 * radius) < 0.0015  # the full diameter along the middle
    assert max(across[0], across[-1]) < 0.75 * across.max()  # less at the outline
    assert thick[~mask].max() == 0.0
    seg = segment_hand(depth, INTR, cut_forearm=False, min_area=1e-4)
    off = {}
    for fill in ("chord", "constant"):
        image = depth_to_voxels(depth, INTR, 0.002, segmentation=seg, fill_back=2 * radius, fill=fill)
        off[fill] = np.linalg.norm(image.points[:, 1:].mean(axis=0) - centre[1:])
    # a constant fill of one diameter puts the centroid about 0.2 radii behind the axis; the chord fill on it
    assert off["chord"] < 0.0008 and off["constant"] > 0.0015
    with pytest.raises(DepthError, match="fill must be"):
        depth_to_voxels(depth, INTR, segmentation=seg, fill="solid")
    with pytest.raises(DepthError, match="differ in size"):
        chord_thickness(depth, mask[:-1], INTR)


def test_empty_depth_image_and_noise_are_flagged(tmp_path, intrinsics_file):
    empty = np.zeros((INTR.height, INTR.width), np.uint16)
    with pytest.raises(DepthFrameError, match="no valid pixels") as info:
        depth_to_voxels(empty, INTR)
    assert info.value.reason == "no-valid-pixels"
    speck = empty.copy()
    speck[100:103, 100:103] = 4000
    with pytest.raises(DepthFrameError, match="no blob"):
        segment_hand(speck, INTR)
    good = _sphere_depth(INTR, [0.0, 0.0, 0.5], 0.06)
    for name, image in (("2.png", good), ("10.png", empty), ("1.png", good)):
        cv2.imwrite(str(tmp_path / name), image)
    assert [p.name for p in list_depth_images(tmp_path)] == ["1.png", "2.png", "10.png"]
    images = load_depth_sequence(tmp_path, intrinsics_file)
    assert images[0] is not None and images[1] is not None and images[2] is None
    with pytest.raises(DepthError, match="no depth images"):
        list_depth_images(tmp_path / "sub" if (tmp_path / "sub").mkdir() is None else tmp_path)
