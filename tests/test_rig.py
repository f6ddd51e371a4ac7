"""The synthetic capture rig: rendered frames, their silhouettes, the carved hull against the rendered solid, and a
short render -> silhouettes -> carving -> tracking run against ground truth."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from estimation.carving import VoxelCarver, mask_iou
from estimation.metrics import evaluate_tracks
from estimation.render import _ray_capsules, _ray_ellipsoid
from estimation.rig import HandSurface, SilhouettePipeline, SyntheticRig, run_pipeline
from estimation.silhouettes import Label, ThermalSilhouette, clean_mask
from estimation.tracker import Tracker
from handkin import HandModel
from handkin.io import PoseTrack
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def rig():
    return SyntheticRig(seed=0)


@pytest.fixture(scope="module")
def poses(hand, rig):
    """The first three frames of the demo's 40-frame wave, placed in the workspace."""
    qs = make_sequence("wave", hand, 200)[np.linspace(0, 199, 40).round().astype(int)][:3]
    return np.array([rig.place(hand, q) for q in qs])


@pytest.fixture(scope="module")
def frame(hand, rig, poses):
    return rig.render_frame(hand, poses[0], np.random.default_rng(1))


@pytest.fixture(scope="module")
def silhouettes(rig):
    return SilhouettePipeline().fit(*rig.backgrounds(np.random.default_rng(2), 20))


def test_render_shapes_and_dtypes(hand, rig, poses, frame):
    color, thermal = rig.render(hand, poses[0], np.random.default_rng(3))
    assert len(color) == len(thermal) == len(rig.rig) == 4
    for c, t, m, s in zip(color, thermal, frame.hand_masks, frame.shadow_masks, strict=True):
        assert c.shape == (480, 640, 3) and c.dtype == np.uint8
        assert t.shape == (480, 640) and t.dtype == np.float32
        assert m.shape == s.shape == (480, 640) and m.dtype == s.dtype == np.bool_
        assert 5_000 < np.count_nonzero(m) < 60_000  # the hand is in view, and not filling it
        assert np.count_nonzero(s) > 1_000  # its shadow falls on the table
        assert not np.any(m & s)
    bg_color, bg_thermal = rig.backgrounds(np.random.default_rng(4), 3)
    assert len(bg_color) == len(bg_thermal) == 4
    assert bg_color[0].shape == (3, 480, 640, 3) and bg_color[0].dtype == np.uint8
    assert bg_thermal[0].shape == (3, 480, 640)
    near_mug = cv2.dilate(rig.warm_masks[0].astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    scene = bg_thermal[0][:, ~near_mug]
    assert 19.5 < float(scene.min()) and float(scene.max()) < 22.5
    assert 26.5 < float(np.median(bg_thermal[0][:, rig.warm_masks[0]])) < 27.5  # the mug
    # the hand is in the skin window in every camera (before the gain jump)
    for t, m, g in zip(frame.thermal, frame.hand_masks, frame.gains, strict=True):
        inner = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # away from the blurred edge
        skin = t[inner] / g
        assert 26.0 < float(np.percentile(skin, 0.1)) and float(np.percentile(skin, 99.9)) < 28.0


def test_render_speed(hand, rig, poses):
    rng = np.random.default_rng(5)
    rig.render(hand, poses[0], rng)
    t0 = time.perf_counter()
    for q in poses:
        rig.render(hand, q, rng)
    seconds = (time.perf_counter() - t0) / len(poses)
    print(f"render: {seconds * 1000:.0f} ms per frame of 4 color + 4 thermal cameras")
    assert seconds < 1.0  # ~0.06 s on an idle 2-core machine; generous for shared CI runners


def test_surface_is_not_the_estimators_cylinders(hand, rig, poses):
    surface = rig.surface(hand)
    assert isinstance(surface, HandSurface)
    assert surface.n_capsules == 15 and surface.n_primitives == 16
    cylinders = [s for s in hand.solids if hand.segment_names[s.segment] != "palm"]
    assert np.allclose(surface.cap_r, 0.95 * np.array([s.radius for s in cylinders]))
    vs = 0.0025
    ours = voxelize(hand, poses[0], vs)
    keys = np.round(ours.points / vs).astype(np.int64)
    origin = keys.min(axis=0) * vs - 0.02
    shape = np.ptp(keys, axis=0) + int(0.04 / vs) + 1
    solid = surface.volume_grid(hand, poses[0], origin, shape, vs)
    model = np.zeros(shape, dtype=bool)
    idx = np.round((ours.points - origin) / vs).astype(np.int64)
    model[tuple(idx.T)] = True
    iou = np.count_nonzero(solid & model) / np.count_nonzero(solid | model)
    print(f"rendered solid vs the estimator's cylinders: IoU {iou:.3f}")
    assert 0.5 < iou < 0.9  # the same hand, but a shape the estimator does not share


def test_ray_casting_matches_the_solids():
    rng = np.random.default_rng(6)
    o = np.tile([0.0, 0.0, 1.0], (50, 1))
    target = rng.uniform(-0.01, 0.01, size=(50, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a, b = np.array([-0.03, 0.0, 0.0]), np.array([0.03, 0.0, 0.0])
    t, n = _ray_capsules(o, d, np.tile(a, (50, 1)), np.tile(b, (50, 1)), np.full(50, 0.02))
    p = o + t[:, None] * d
    h = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    dist = np.linalg.norm(p - a - h[:, None] * (b - a), axis=1)
    assert np.allclose(dist, 0.02, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", n, d) < 0)  # normals face the ray
    axes = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    semi = np.array([0.02, 0.015, 0.01])
    t, n = _ray_ellipsoid(o, d, np.zeros(3), axes, semi)
    hit = np.isfinite(t)
    assert hit.sum() > 30
    p = (o + t[:, None] * d)[hit]
    assert np.all(np.einsum("ij,ij->i", n[hit], d[hit]) < 0)
    assert np.allclose(np.linalg.norm(p @ axes / semi, axis=1), 1.0, atol=1e-9)


def test_silhouettes_cover_the_hand_and_not_its_shadow(rig, silhouettes, frame):
    masks, color_masks, thermal_masks = silhouettes.masks(frame.color, frame.thermal, details=True)
    for c, (m, cm, tm, true, shadow, warm) in enumerate(zip(masks, color_masks, thermal_masks, frame.hand_masks,
                                                             frame.shadow_masks, rig.warm_masks, strict=True)):
        assert np.count_nonzero(warm) > 1000
        iou = mask_iou(m, true)
        color_iou = mask_iou(clean_mask(cm, opening=3, min_area=300, closing=5), true)  # each modality alone
        print(f"camera {c + 1}: IoU combined {iou:.3f}, color (raw {mask_iou(cm, true):.3f}) cleaned "
              f"{color_iou:.3f}, thermal {mask_iou(tm, true):.3f}")
        assert iou > 0.92  # the thermal optics' blur takes about half a pixel off the outline
        assert color_iou > 0.95
        assert np.mean(tm[true]) > 0.9 and mask_iou(tm & ~warm, true & ~warm) > 0.92  # thermal: the hand and the mug
        mug = warm & ~true  # where the mug is not behind the hand
        assert np.mean(tm[mug]) > 0.95 and np.mean(cm[mug]) < 0.01 and np.mean(m[mug]) < 0.005
        labels = silhouettes.color_[c].classify(frame.color[c])
        shade = labels[shadow]
        assert np.mean(shade == Label.SHADOW) > 0.9  # the cast shadow reads as shadow ...
        assert np.mean(shade == Label.FOREGROUND) < 0.02  # ... not as hand
        assert np.mean(m[shadow]) < 0.005


def test_thermal_gain_jumps_are_compensated(hand, poses):
    rig = SyntheticRig(seed=3, gain_jump_probability=1.0, n_cameras=1)
    _, thermal = rig.backgrounds(np.random.default_rng(7), 4)
    model = ThermalSilhouette().fit(thermal[0].mean(axis=0))
    plain = ThermalSilhouette(compensate_gain=False)
    rng = np.random.default_rng(8)
    gains = []
    for q in poses:
        f = rig.render_frame(hand, q, rng)
        m = float(f.gains[0])
        gains.append(m)
        assert model.estimate_gain(f.thermal[0]) == pytest.approx(m, rel=2e-3)
        scene = ~rig.warm_masks[0]
        assert mask_iou(model.segment(f.thermal[0]) & scene, f.hand_masks[0] & scene) > 0.93
        if abs(m - 1.0) > 0.05:
            assert mask_iou(plain.segment(f.thermal[0]) & scene, f.hand_masks[0] & scene) < 0.5
    assert all(0.8 <= g <= 1.2 for g in gains) and np.ptp(gains) > 0


def test_carved_hull_against_the_rendered_solid(hand, rig, poses, silhouettes, frame):
    carver = VoxelCarver(rig.rig, rig.bounds, 0.0025, cleanup="largest")
    image = carver.carve(silhouettes.masks(frame.color, frame.thermal))
    solid = rig.surface(hand).volume_grid(hand, poses[0], carver.origin, carver.shape, carver.voxel_size)
    inter = np.count_nonzero(image.grid & solid)
    iou = inter / np.count_nonzero(image.grid | solid)
    inside = inter / np.count_nonzero(solid)
    print(f"carved hull vs rendered solid: IoU {iou:.3f}, {inside:.3f} of the solid inside the hull, "
          f"{len(image)} voxels vs {np.count_nonzero(solid)}")
    assert iou > 0.7
    assert inside > 0.95  # a visual hull contains its object (up to the blurred thermal outline and the voxels)


def test_and_keeps_the_warm_object_out_of_the_hull(rig, silhouettes, frame):
    carver = VoxelCarver(rig.rig, rig.bounds, 0.0025)
    either = SilhouettePipeline(combine="or")
    either.color_, either.thermal_ = silhouettes.color_, silhouettes.thermal_
    x, y, r, height, _ = rig.warm_object
    for model, ghosts in ((silhouettes, False), (either, True)):
        points = carver.carve(model.masks(frame.color, frame.thermal)).points
        at_mug = np.count_nonzero((np.hypot(points[:, 0] - x, points[:, 1] - y) < r + 0.005)
                                  & (points[:, 2] < height + 0.005))
        print(f"combine={model.combine}: {len(points)} voxels, {at_mug} of them at the warm mug")
        assert (at_mug > 5000) if ghosts else (at_mug == 0)


def test_pipeline_and_tracking_smoke(hand, rig, poses, silhouettes):
    result = run_pipeline(rig, hand, poses, rng=np.random.default_rng(9), silhouettes=silhouettes)
    assert len(result.images) == 3 and all(im.voxel_size == 0.0025 for im in result.images)
    assert set(result.timings) == {"fit", "render", "silhouettes", "carving"}
    print("pipeline seconds per frame:", {k: round(v, 3) for k, v in result.per_frame().items()})
    track = Tracker(hand).track(result.images, poses[0])
    frames = [hand.segment_frames(q) for q in poses]
    truth = PoseTrack(q=poses, joint_names=np.array(hand.joint_names), segment_names=np.array(hand.segment_names),
                      positions=np.array([p for p, _ in frames]), rotations=np.array([r for _, r in frames]))
    acc = evaluate_tracks(track, truth)
    print(f"tracking on carved voxels: RMS distance {acc.rms_distance_mm:.2f} mm, "
          f"RMS geodesic {acc.rms_geodesic_deg:.2f} deg")
    assert acc.rms_distance_mm < 5.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="combine"):
        SilhouettePipeline(combine="xor")
    with pytest.raises(ValueError, match="not fitted"):
        SilhouettePipeline().masks([], [])
    with pytest.raises(ValueError, match="shadow_factor"):
        SyntheticRig(shadow_factor=1.5)
    with pytest.raises(ValueError, match="light"):
        SyntheticRig(light=(0.0, 0.0, 1.0))
