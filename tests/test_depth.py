"""Depth input: back-projection, segmentation, voxels, surface distance; real SR305 frames when present.

The real frames live beside the repository in ``../shared/data/sr305_hand_depth`` and are never copied into
it; those tests skip when the folder is absent. Run with ``pytest -s`` to see the measured figures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from estimation.depth import (
    SR305_INTRINSICS,
    DepthError,
    DepthFrameError,
    DepthView,
    Intrinsics,
    IntrinsicsError,
    backproject,
    chord_thickness,
    depth_ecm,
    depth_to_voxels,
    fit_finger_lengths,
    initial_pose_from_depth,
    list_depth_images,
    load_depth_sequence,
    load_intrinsics,
    model_silhouette,
    model_surface_bends,
    nearest_surface,
    palm_faces_camera,
    palm_roll,
    save_intrinsics,
    segment_hand,
    segment_support,
    silhouette_agreement,
    surface_bends,
    surface_distance,
    track_depth_sequence,
    visible_points,
)
from handkin import HandModel
from handkin.rotations import orthonormal_complement

SR305 = Path(__file__).parents[1].parent / "shared" / "data" / "sr305_hand_depth"
OPEN = SR305 / "20210326-230536"
BENT = SR305 / "20210326-231615"
needs_sr305 = pytest.mark.skipif(not SR305.is_dir(), reason=f"SR305 depth frames not found at {SR305}")

INTR = SR305_INTRINSICS
FINGERS = ("index", "middle", "ring", "little")


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture
def intrinsics_file(tmp_path):
    path = tmp_path / "sr305.json"
    save_intrinsics(path, INTR)
    return path


def _plane_depth(intr: Intrinsics, z: float, mask=None) -> np.ndarray:
    depth = np.full((intr.height, intr.width), round(z / intr.depth_scale), np.uint16)
    if mask is not None:
        depth[~mask] = 0
    return depth


# ------------------------------------------------------------------ intrinsics


def test_intrinsics_json_round_trip(intrinsics_file):
    assert load_intrinsics(intrinsics_file) == INTR


def test_intrinsics_from_dataset_readme_text(tmp_path):
    path = tmp_path / "readme.txt"
    path.write_text("resolution of images is\n640×480 pixels\nprincipal point = (313.683, 242.755)\n"
                    "focal length = 476.007\ndepth unit = 0.125 mm\n", encoding="utf-8")
    assert load_intrinsics(path) == INTR


@needs_sr305
def test_intrinsics_from_shared_readme():
    assert load_intrinsics(SR305 / "readme.txt") == INTR


@pytest.mark.parametrize("content, match", [
    ('{"fx": 1}', "missing key"),
    ('{"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 4, "height": 4, "depth_scale": 0.001}', "fx must be a positive"),
    ('{"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4.5, "height": 4, "depth_scale": 0.001}', "width"),
    ("{not json", "not valid JSON"),
    ("hello", "lacks principal point"),
])
def test_bad_intrinsics_file(tmp_path, content, match):
    path = tmp_path / ("bad.json" if content.startswith("{") else "bad.txt")
    path.write_text(content, encoding="utf-8")
    with pytest.raises(IntrinsicsError, match=match):
        load_intrinsics(path)
    with pytest.raises(IntrinsicsError, match="not found"):
        load_intrinsics(tmp_path / "missing.json")


# ------------------------------------------------------------------ back-projection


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


# ------------------------------------------------------------------ segmentation and voxels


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


def test_nearest_blob_and_box():
    v, u = np.mgrid[:INTR.height, :INTR.width]
    near = (u - 200) ** 2 + (v - 240) ** 2 < 60**2
    far = (u - 480) ** 2 + (v - 240) ** 2 < 35**2  # 6 cm in radius at 0.8 m, as wide as a palm
    depth = np.zeros((INTR.height, INTR.width), np.uint16)
    depth[far] = round(0.8 / INTR.depth_scale)
    depth[near] = round(0.5 / INTR.depth_scale)
    seg = segment_hand(depth, INTR, cut_forearm=False)
    assert (seg.mask == near).all()
    pts = backproject(depth, INTR, mask=far)
    box = np.array([pts.min(axis=0) - 0.01, pts.max(axis=0) + 0.01])
    seg = segment_hand(depth, INTR, box=box, cut_forearm=False)
    assert (seg.mask == far).all()
    with pytest.raises(DepthFrameError, match="outside the box") as info:
        segment_hand(depth, INTR, box=[[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    assert info.value.reason == "outside-box"


def test_a_wall_is_not_a_hand(hand):
    """A blob far wider than a palm about its palm-wide places (a wall, the body) is no hand, whether it fills the
    image or not; a hand in front of the same wall is found."""
    from estimation.rig import place_before_camera, render_depth

    wall = np.full((INTR.height, INTR.width), round(3.0 / INTR.depth_scale), np.uint16)
    for depth in (wall, np.where(np.pad(np.ones((280, 440), bool), ((100, 100), (100, 100))), wall // 3, 0)):
        with pytest.raises(DepthFrameError, match="wall or the body") as info:
            segment_hand(depth, INTR)
        assert info.value.reason == "no-hand"
    q = place_before_camera(hand, [hand.neutral()])[0]
    rendered = render_depth(hand, q, INTR)
    seg = segment_hand(np.where(rendered > 0, rendered, round(0.9 / INTR.depth_scale)).astype(np.uint16), INTR)
    assert (seg.mask & (rendered > 0)).sum() > 0.9 * (rendered > 0).sum() and not seg.mask[rendered == 0].any()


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


def test_segmentation_keeps_a_finger_curled_toward_the_camera(hand):
    """A digit curled toward the camera is cut off from the palm by its own depth jump; it stays in the hand."""
    from estimation.rig import place_before_camera, render_depth

    curl = {f"middle_{j}_flexion": 1.0 for j in ("mcp", "pip", "dip")}
    q = place_before_camera(hand, hand.configuration(joints=curl))[0]
    depth = render_depth(hand, q, INTR)
    seg = segment_hand(depth, INTR)
    z = depth * INTR.depth_scale
    palm_z = seg.palm_centre[2]
    finger = (z > 0) & (z < palm_z - 0.04)  # the curled finger: 4 cm and more in front of the palm
    assert finger.sum() > 100
    assert seg.mask[finger].mean() > 0.99
    assert seg.mask.sum() > 0.95 * np.count_nonzero(depth)


def test_visible_points_are_the_hands_pixels(hand):
    import dataclasses

    from estimation.rig import place_before_camera, render_depth

    depth = render_depth(hand, place_before_camera(hand, hand.neutral()[None])[0], INTR)
    seg = segment_hand(depth, INTR)
    points = visible_points(seg, INTR)
    np.testing.assert_array_equal(points, backproject(depth, INTR, mask=seg.mask))
    assert len(points) > 1000
    some = visible_points(seg, INTR, max_points=500)
    assert 250 < len(some) <= 500 and np.isin(some[:, 0], points[:, 0]).all()  # evenly taken of the same points
    with pytest.raises(DepthError, match="no depth image"):
        visible_points(dataclasses.replace(seg, depth=None), INTR)


def test_segmentation_keeps_fingers_side_by_side(hand):
    """Four half-curled fingers side by side are as wide as a forearm, but end within reach of the palm: they are
    not cut off as one (the fold-turn frame that showed it: 38% of the hand's pixels, all four fingers, were)."""
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    q = place_before_camera(hand, make_sequence("fold-turn", hand)[::4][:14], roll_step=4.0)[13]
    depth = render_depth(hand, q, INTR)
    seg = segment_hand(depth, INTR)
    assert seg.forearm_direction is None
    assert seg.mask.sum() > 0.99 * np.count_nonzero(depth)


def test_synthetic_depth_tracking_against_ground_truth(hand, tmp_path):
    """The depth path end to end on rendered frames with known poses: the wave as one SR305-like camera sees it
    (capsules and an ellipsoid palm, not the model's cylinders; 1 mm noise), palm toward the camera, turning 10 deg
    a frame, every 10th frame of the sequence while the digits curl toward the camera. ``bench/bench_depth.py``
    gives the whole table."""
    from estimation.metrics import evaluate_tracks
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("wave", hand)[70:130:10], roll_step=10.0)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    track, _, flags = track_depth_sequence(tmp_path, INTR, hand=hand)
    acc = evaluate_tracks(track, truth_track(hand, truth))
    support = track.extras["support"]  # the hand's pixels backing each segment of the fit
    print(f"\nsynthetic depth, wave: {acc.rms_geodesic_deg:.2f} deg geodesic, {acc.rms_distance_mm:.2f} mm, "
          f"{acc.lost_frames} of {len(truth)} lost; least support per segment {support.min(axis=0).tolist()}")
    assert support.shape == (len(truth), 16) and support.dtype.kind == "i"
    assert support.min() >= 20  # measured at least 61 pixels a segment: the palm faces the camera
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert acc.lost_frames == 0
    assert acc.rms_distance_mm < 5.0  # measured 1.6 mm (2.9 with the constant 16 mm fill, no view)
    assert acc.rms_geodesic_deg < 8.0  # measured 5.1 deg (4.4 with the MCP joints half as far toward the back)


def test_segment_support_counts_the_points_that_back_each_segment(hand):
    """``segment_support``: at the rendered hand's true pose every segment has the seen pixels' backing; with the
    index finger's pixels gone, its three segments have none; a fit an index length too far along the finger
    leaves the tips without support."""
    from estimation.depth import MIN_SUPPORT
    from estimation.rig import place_before_camera, render_depth

    q = place_before_camera(hand, [hand.neutral()])[0]
    points = backproject(render_depth(hand, q, INTR), INTR)
    support = segment_support(hand, q, points)
    assert support.shape == (16,) and support.sum() <= len(points)
    assert support.min() >= MIN_SUPPORT, dict(zip(hand.segment_names, support.tolist(), strict=True))
    index = [hand.segment_index(f"index_{p}") for p in ("proximal", "middle", "distal")]
    mu, R = hand.segment_frames(q)
    nearest = nearest_surface(hand, mu, R, points)[0]
    without = segment_support(hand, q, points[~np.isin(nearest, index)])
    assert without[index].max() == 0 and (np.delete(without, index) == np.delete(support, index)).all()
    moved = q.copy()  # the whole hand 3 cm toward the fingertips: the distal segments hang past the real ones
    moved[:3] += 0.03 * hand.link_placements(q)["palm"][1][:, 0]  # the palm link's x is distal
    past = segment_support(hand, moved, points)
    distal = [hand.segment_index(f"{f}_distal") for f in ("index", "middle", "ring", "little")]
    assert past[distal].max() < MIN_SUPPORT <= support[distal].min()
    with pytest.raises(ValueError, match="points must be"):
        segment_support(hand, q, points[:, :2])
    with pytest.raises(ValueError, match="tolerance"):
        segment_support(hand, q, points, tolerance=0.0)


def test_unseen_segments_are_the_ones_to_distrust(hand, tmp_path):
    """The back of a folded hand toward the camera hides the fingertips: the track says so (``extras["support"]``),
    and the segments it says no data back are those far from the truth (``bench/bench_depth.py --views on`` gives
    the whole table)."""
    from estimation.depth import MIN_SUPPORT
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("fold", hand)[80:130:10], roll_step=10.0,
                                palm_toward_camera=False)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    track, _, _ = track_depth_sequence(tmp_path, INTR, hand=hand)
    off = 1e3 * np.linalg.norm(track.positions - truth_track(hand, truth).positions, axis=2)
    unseen = track.extras["support"] < MIN_SUPPORT
    rms = np.sqrt(np.mean(off[unseen] ** 2)), np.sqrt(np.mean(off[~unseen] ** 2))
    print(f"\nback of a folded hand: {unseen.sum()} unseen segment-frames of {unseen.size}, RMS {rms[0]:.1f} mm "
          f"against {rms[1]:.1f} for the seen ones; {np.sum(unseen & (off > 10))} of the {np.sum(off > 10)} over "
          "10 mm off")
    distal = [hand.segment_index(f"{f}_distal") for f in ("index", "middle", "ring", "little")]
    assert unseen[:, distal].mean() > 0.75  # the fingertips curled under (measured: all 20)
    assert rms[0] > 1.5 * rms[1]  # measured 16.5 against 8.4 mm
    assert np.sum(unseen & (off > 10)) >= 0.4 * np.sum(off > 10)  # measured 15 of 28


@pytest.mark.parametrize("true_factor, best", [(0.85, 0.8), (1.0, 1.0)])
def test_fit_finger_lengths_tells_a_short_fingered_hand(tmp_path, true_factor, best):
    """``fit_finger_lengths`` on rendered hands whose fingers are 0.85 times or exactly the model's: of 0.8 and 1,
    the nearer factor scores higher (the model's image against the hand's pixels)."""
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin import HandDimensions
    from handkin.sequences import make_sequence

    shown = HandModel.from_dimensions(HandDimensions.adult().with_digit_lengths(
        dict.fromkeys(("index", "middle", "ring", "little"), true_factor)))
    truth = place_before_camera(shown, make_sequence("wave", shown)[0:200:70], roll_step=40.0)
    write_depth_sequence(shown, truth, INTR, tmp_path, noise=0.001)
    seen = []
    found, scores = fit_finger_lengths(tmp_path, INTR, factors=(0.8, 1.0), progress=lambda k, s: seen.append(k))
    print(f"\nfingers {true_factor} times the model's: median IoU {scores}")
    assert found == best and seen == [0.8, 1.0] and set(scores) == {0.8, 1.0}
    with pytest.raises(DepthError, match="factors must be positive"):
        fit_finger_lengths(tmp_path, INTR, factors=())
    with pytest.raises(DepthError, match="factors must be positive"):
        fit_finger_lengths(tmp_path, INTR, factors=(0.9, -1.0))


def test_initialisation_screens_candidates_without_losing_the_pose(hand):
    """``initial_pose_from_depth`` fits only its 3 best candidates (after 5 iterations each) to the end: on a
    rendered frame it finds the pose as well as fitting every candidate to the end."""
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    truth = place_before_camera(hand, make_sequence("fold", hand)[60:61], roll_step=0.0)[0]
    raw = render_depth(hand, truth, INTR, noise=0.001, rng=np.random.default_rng(0))
    seg = segment_hand(raw, INTR)
    image = depth_to_voxels(raw, INTR, segmentation=seg)
    view = DepthView.from_segmentation(seg, INTR)
    mu_true, _ = hand.segment_frames(truth)
    off = {}
    for keep in (3, None):
        q = initial_pose_from_depth(hand, image, seg, view=view, keep=keep)
        off[keep] = 1e3 * np.linalg.norm(hand.segment_frames(q)[0] - mu_true, axis=1).max()
    print(f"\ninitialisation, worst segment off the truth: screened {off[3]:.1f} mm, all fitted {off[None]:.1f} mm")
    assert off[3] < 15.0 and off[None] < 15.0
    for bad in ({"keep": 0}, {"screen_iter": 0}, {"keep": 2.5}):
        with pytest.raises(ValueError, match="keep|screen_iter"):
            initial_pose_from_depth(hand, image, seg, **bad)


def test_point_term_brings_a_rendered_fit_nearer_the_truth(hand):
    """Fitted from a pose 1 cm and 0.2 rad off the truth (a rendered wave frame, palm toward the camera), the fit
    with the view's data-to-model term lands nearer the truth than the one without it."""
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    truth = place_before_camera(hand, make_sequence("wave", hand)[100:101], roll_step=0.0)[0]
    raw = render_depth(hand, truth, INTR, noise=0.001, rng=np.random.default_rng(1))
    seg = segment_hand(raw, INTR)
    image = depth_to_voxels(raw, INTR, segmentation=seg)
    rng = np.random.default_rng(2)
    v = np.zeros(hand.nv)
    v[:3] = [0.01, 0.0, 0.0]
    v[6:] = rng.normal(0.0, 0.2, hand.nv - 6)
    start = hand.clip_to_limits(hand.integrate(truth, v))
    mu_true, _ = hand.segment_frames(truth)
    ecm = depth_ecm(hand)
    off = {}
    for weight in (0.0, 1.0):
        view = DepthView.from_segmentation(seg, INTR, point_weight=weight)
        assert (view.points is None) == (weight == 0.0)
        fit = ecm.fit(image, start, view=view)
        off[weight] = 1e3 * np.sqrt(np.mean(np.sum((fit.means - mu_true) ** 2, axis=1)))
    print(f"\nRMS segment distance to the truth: {off[0.0]:.2f} mm without the point term, {off[1.0]:.2f} with it")
    assert off[1.0] < off[0.0]


def test_video_tracking_redetects_only_on_failure(hand, tmp_path, caplog):
    """``redetect="on-failure"`` on consecutive frames (every 2nd of the fold-turn while the fingers curl, turning
    2 deg a frame): fits from the previous pose are kept, and the track is as good as re-detecting every frame."""
    import logging

    from estimation.metrics import evaluate_tracks
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("fold-turn", hand)[20:60:2], roll_step=2.0)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    with caplog.at_level(logging.INFO, logger="estimation.depth"):
        track, _, flags = track_depth_sequence(tmp_path, INTR, hand=hand, redetect="on-failure")
    redetected = sum("re-detecting" in r.getMessage() for r in caplog.records)
    acc = evaluate_tracks(track, truth_track(hand, truth))
    print(f"\nvideo tracking, fold-turn: {acc.rms_geodesic_deg:.2f} deg geodesic, {acc.rms_distance_mm:.2f} mm, "
          f"{acc.lost_frames} of {len(truth)} lost, {redetected} re-detected")
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert redetected < len(truth) // 2
    assert acc.lost_frames <= 1
    assert acc.rms_geodesic_deg < 10.0
    with pytest.raises(ValueError, match="redetect must be"):
        track_depth_sequence(tmp_path, INTR, hand=hand, redetect="sometimes")
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="surface_refine"):
            track_depth_sequence(tmp_path, INTR, hand=hand, surface_refine=bad)


def test_palm_faces_camera(hand):
    toward = hand.configuration(position=(0.0, 0.0, 0.5))  # the back of the hand (+z) away from the camera
    flipped = hand.configuration(position=(0.0, 0.0, 0.5), rotation=np.diag([1.0, -1.0, -1.0]))
    assert palm_faces_camera(hand, toward) and not palm_faces_camera(hand, flipped)


# ------------------------------------------------------------------ the camera's view: free space and silhouette


def _disc_view(z: float = 0.5, radius_px: int = 80, **kwargs):
    v, u = np.mgrid[:INTR.height, :INTR.width]
    disc = (u - 320) ** 2 + (v - 240) ** 2 < radius_px**2
    depth = np.where(disc, z, 0.0)
    return DepthView(depth, disc, INTR, **kwargs), disc


def _at_pixel(u: float, v: float, z: float) -> np.ndarray:
    return np.array([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z])


def test_depth_view_penalises_free_space_and_leaving_the_silhouette():
    view, _ = _disc_view(robust=1e9)  # no Huber: the raw residuals
    behind = _at_pixel(320, 240, 0.52)  # occluded by the surface at 0.5 m: allowed
    front = _at_pixel(320, 240, 0.47)  # the camera saw through it to 0.5 m
    out = _at_pixel(320 + 80 + 20, 240, 0.5)  # 20 pixels beyond the disc's edge
    r, G = view.residuals(np.array([behind, front, out]), np.full(3, 0.005))
    np.testing.assert_array_equal(r[0], [0.0, 0.0])
    z_front = 0.47 * (1 - 0.005 / np.linalg.norm(front))
    assert r[1, 0] == pytest.approx((0.5 - view.margin - z_front) / view.sigma, rel=1e-6)
    assert r[1, 1] == 0.0
    assert r[2, 0] == 0.0
    assert r[2, 1] == pytest.approx(20 * 0.5 / INTR.fx / view.sigma, rel=0.1)  # distance transform, metres
    # gradients: moving the front point back and the outside point inward lower the residuals
    np.testing.assert_allclose(G[1, 0], [0, 0, -1 / view.sigma], atol=1e-9)
    assert G[2, 1, 0] > 0 and abs(G[2, 1, 1]) < 0.1 * G[2, 1, 0]
    step = np.array([-0.001, 0.0, 0.0])
    r2, _ = view.residuals((out + step)[None], np.array([0.005]))
    assert r2[0, 1] - r[2, 1] == pytest.approx(G[2, 1] @ step, rel=0.15)
    # Huber: linear growth beyond `robust` sigmas
    robust, _ = _disc_view(robust=3.0)
    rr, _ = robust.residuals(front[None], np.array([0.005]))
    assert rr[0, 0] == pytest.approx(np.sqrt(2 * 3.0 * r[1, 0] - 9.0))


def test_depth_view_rejects_mismatched_images():
    with pytest.raises(DepthError, match="intrinsics"):
        DepthView(np.zeros((10, 10)), np.zeros((10, 10), bool), INTR)
    with pytest.raises(ValueError, match="sigma"):
        _disc_view(sigma=0.0)


class _LinearView:
    """A smooth stand-in for a view: residuals linear in the points, to check the chain rule through the model."""

    def __init__(self, rng):
        self.A = rng.normal(size=(2, 3)) * 100.0

    def residuals(self, points, radii):
        r = points @ self.A.T + 10.0 * radii[:, None]
        return r, np.broadcast_to(self.A, (len(points), 2, 3)).copy()


@pytest.mark.parametrize("scale", [1.0, 0.9])
def test_ecm_view_jacobian_matches_finite_differences(hand, scale):
    from estimation.ecm import ECM

    rng = np.random.default_rng(3)
    ecm = ECM(hand)
    view = _LinearView(rng)
    q = hand.random_configuration(rng)
    mu, R, Jf = hand.frames_and_jacobians(q)
    mu_s = q[:3] + scale * (mu - q[:3])
    r, J = ecm._view_residuals(view, q, mu_s, R, Jf, scale)
    for _ in range(5):
        dv = 1e-6 * rng.normal(size=hand.nv)
        q2 = hand.integrate(q, dv)
        mu2, R2 = hand.segment_frames(q2)
        r2 = ecm._view_residuals(view, q2, q2[:3] + scale * (mu2 - q2[:3]), R2, None, scale)
        np.testing.assert_allclose(r2 - r, J @ dv, rtol=1e-3, atol=1e-9)


class _LinearPointView(_LinearView):
    """The linear stand-in with surface points: DepthView's own data-to-model term on them."""

    correspondences = DepthView.correspondences
    point_residuals = DepthView.point_residuals

    def __init__(self, rng, hand, q):
        super().__init__(rng)
        mu, R = hand.segment_frames(q)
        self.points = mu[rng.integers(0, 16, 300)] + rng.normal(0.0, 0.012, (300, 3))
        self.point_weight, self.sigma, self.robust = 2.0, 0.003, 3.0


@pytest.mark.parametrize("scale", [1.0, 0.9])
def test_ecm_point_term_jacobian_matches_finite_differences(hand, scale):
    """The data-to-model rows: matches held (as through an M-step), the Jacobian is exact to first order."""
    from estimation.ecm import ECM

    rng = np.random.default_rng(4)
    ecm = ECM(hand)
    q = hand.random_configuration(rng)
    view = _LinearPointView(rng, hand, q)
    mu, R, Jf = hand.frames_and_jacobians(q)
    mu_s = q[:3] + scale * (mu - q[:3])
    matches = view.correspondences(hand, mu_s, R, scale)
    r, J = ecm._view_residuals(view, q, mu_s, R, Jf, scale, matches)
    n = len(view.points)
    assert r.shape == (J.shape[0],) and np.abs(r[-n:]).max() > 1.0  # the point rows are there, and not all zero
    # held matches at the same pose give the fresh matches' residuals
    np.testing.assert_allclose(ecm._view_residuals(view, q, mu_s, R, None, scale), r, atol=1e-9)
    for _ in range(5):
        dv = 1e-6 * rng.normal(size=hand.nv)
        q2 = hand.integrate(q, dv)
        mu2, R2 = hand.segment_frames(q2)
        r2 = ecm._view_residuals(view, q2, q2[:3] + scale * (mu2 - q2[:3]), R2, None, scale, matches)
        np.testing.assert_allclose(r2 - r, J @ dv, rtol=2e-3, atol=1e-7)


def test_depth_view_matches_points_to_surfaces_facing_the_camera(hand):
    """A point can only have been seen on a surface facing the camera: one matched to the model's back side is
    left out (zero normal, no residual); one matched to the front side is kept."""
    q = hand.configuration(position=(0.0, 0.0, 0.5))  # the back of the hand (+z) away from the camera
    mu, R = hand.segment_frames(q)
    solid = next(s for s in hand.solids if hand.segment_names[s.segment] == "middle_middle")
    c = mu[solid.segment] + R[solid.segment] @ solid.centre
    back, front = c + 0.8 * solid.radius * R[0][:, 2], c - 0.8 * solid.radius * R[0][:, 2]
    assert back[2] > front[2]  # the back lies further from the camera
    view, _ = _disc_view(points=np.array([back, front]), point_weight=1.0, robust=1e9)
    seg, local, normal = view.correspondences(hand, mu, R)
    assert [hand.segment_names[k] for k in seg] == ["middle_middle"] * 2
    np.testing.assert_array_equal(normal[0], 0.0)
    np.testing.assert_allclose(R[seg[1]] @ normal[1], -R[0][:, 2], atol=1e-9)  # the front faces the camera
    closest = mu[seg] + np.einsum("nij,nj->ni", R[seg], local)
    r, _ = view.point_residuals(closest, np.einsum("nij,nj->ni", R[seg], normal))
    assert r[0] == 0.0 and r[1] == pytest.approx(-0.2 * solid.radius / view.sigma)


def test_depth_view_point_term():
    points = np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.51], [0.0, 0.0, 0.6]])
    view, disc = _disc_view(points=points, point_weight=4.0, robust=1e9)
    closest = np.array([[0.0, 0.0, 0.505], [0.0, 0.0, 0.502], [0.0, 0.0, 0.502]])
    normal = np.tile([0.0, 0.0, -1.0], (3, 1))  # the model's front faces the camera
    r, G = view.point_residuals(closest, normal)
    # sqrt(4) * n . (p - c) / sigma: 5 mm in front of the surface, 8 mm inside it, 98 mm inside
    np.testing.assert_allclose(r, 2.0 * np.array([0.005, -0.008, -0.098]) / view.sigma)
    np.testing.assert_allclose(G, np.tile([0.0, 0.0, 2.0 / view.sigma], (3, 1)))
    robust, _ = _disc_view(points=points, point_weight=4.0, robust=3.0)
    rr, GG = robust.point_residuals(closest, normal)
    assert rr[0] == pytest.approx(np.sqrt(2 * 3.0 * r[0] - 9.0))  # Huber beyond 3 sigma, sign kept
    assert rr[2] == pytest.approx(-np.sqrt(2 * 3.0 * abs(r[2]) - 9.0))
    assert abs(GG[2, 2]) < abs(G[2, 2])
    # a copy with other points shares the free space and silhouette; the original keeps its own
    other = view.with_points(points[:2], 1.0)
    assert other._dt is view._dt and len(other.points) == 2 and other.point_weight == 1.0
    assert len(view.points) == 3 and view.point_weight == 4.0
    assert view.with_points(points, 0.0).points is None
    with pytest.raises(ValueError, match="point_weight"):
        view.with_points(points, -1.0)
    # off: no points kept; bad input: typed errors
    assert _disc_view(points=points, point_weight=0.0)[0].points is None
    with pytest.raises(ValueError, match="point_weight"):
        _disc_view(points=points, point_weight=-1.0)
    with pytest.raises(ValueError, match="point_weight"):
        _disc_view(points=points, point_weight=float("nan"))
    with pytest.raises(DepthError, match="points"):
        _disc_view(points=np.zeros((4, 2)))
    with pytest.raises(DepthError, match="points"):
        _disc_view(points=np.full((4, 3), np.nan))


# ------------------------------------------------------------------ surface distance


def test_model_silhouette_is_the_image_of_the_solids(hand):
    """Points filling the model's cylinders all land in its drawn image, and they cover it (convex hulls of the end
    circles are the exact image of a cylinder in a pinhole camera)."""
    from estimation.rig import place_before_camera
    from handkin.sequences import make_sequence

    rng = np.random.default_rng(3)
    q = place_before_camera(hand, make_sequence("fold", hand)[90:91], distance=0.45)[0]
    image = model_silhouette(hand, q, INTR)
    mu, R = hand.segment_frames(q)
    hits = np.zeros_like(image)
    for solid in hand.solids:
        n = 20000
        axis = R[solid.segment] @ solid.axis
        u, v = orthonormal_complement(axis).T
        r, phi = solid.radius * np.sqrt(rng.random(n)), 2 * np.pi * rng.random(n)
        t = (rng.random(n) - 0.5) * solid.length
        p = (mu[solid.segment] + R[solid.segment] @ solid.centre + t[:, None] * axis
             + (r * np.cos(phi))[:, None] * u + (r * np.sin(phi))[:, None] * v)
        uv = np.round(p[:, :2] / p[:, 2:] * [INTR.fx, INTR.fy] + [INTR.cx, INTR.cy]).astype(int)
        hits[uv[:, 1], uv[:, 0]] = True
    assert image[hits].mean() > 0.999  # every point of the solids inside the drawn image
    assert hits[image].mean() > 0.97  # and the image covered by them (a pixel of the rim may get no sample)
    assert not model_silhouette(hand, hand.neutral(), INTR).any()  # the neutral pose sits on the camera: left out


def test_silhouette_agreement_of_the_true_pose_and_an_offset_one(hand):
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    qs = place_before_camera(hand, make_sequence("wave", hand)[0:200:50], roll_step=10.0)
    for q in qs:
        seg = segment_hand(render_depth(hand, q, INTR, noise=0.001, rng=np.random.default_rng(0)), INTR)
        true = silhouette_agreement(hand, q, seg, INTR)
        moved = q.copy()
        moved[0] += 0.01
        off = silhouette_agreement(hand, moved, seg, INTR)
        # the rendered hand is capsules 5% thinner than the model's cylinders and an ellipsoid palm: measured 0.85
        # for the true pose, 0.55-0.64 a centimetre off
        assert true.iou > 0.8 and off.iou < true.iou - 0.15
        parts = (true.overlap, true.model_only, true.data_only)
        assert not any((a & b).any() for i, a in enumerate(parts) for b in parts[i + 1:])  # disjoint
        union = sum(int(a.sum()) for a in parts)
        assert true.iou == pytest.approx(true.overlap.sum() / union)
        assert off.model_only.sum() > true.model_only.sum()


def _fingers_flexed(hand, pip_deg: float, palm_toward_camera: bool = True) -> np.ndarray:
    """The four fingers together, PIP at pip_deg and DIP at 2/3 of it, the hand before the SR305 camera."""
    from estimation.rig import place_before_camera

    q = hand.neutral()
    for f in FINGERS:
        q[hand.joint_index(f"{f}_mcp_abduction")] = 0.0
        q[hand.joint_index(f"{f}_pip_flexion")] = np.radians(pip_deg)
        q[hand.joint_index(f"{f}_dip_flexion")] = np.radians(2.0 * pip_deg / 3.0)
    return place_before_camera(hand, q[None], roll_step=0.0, palm_toward_camera=palm_toward_camera)[0]


@pytest.mark.parametrize("side, palm_toward_camera", [("right", True), ("right", False), ("left", True)])
def test_surface_bends_read_a_rendered_fingers_flexion(side, palm_toward_camera):
    from estimation.rig import render_depth

    hand = HandModel.adult(side=side)
    # measured, palm / back toward the camera: -11.0 to -13.3 / -10.7 to -11.1 at -10, -1.5 to 1.2 / 1.3 to 2.0 at 0,
    # 24.0-25.9 / 24.1-26.4 at 20, 36.3-39.4 / 35.0-36.6 at 30: about 1.2 times the PIP whichever side is seen (the
    # left hand's palm: -9.5 to -13.4, -1.1 to 0.7, 23.7-26.2)
    for pip, low, high in ((-10.0, -17.0, -7.0), (0.0, -4.0, 4.0), (20.0, 20.0, 30.0), (30.0, 31.0, 43.0)):
        q = _fingers_flexed(hand, pip, palm_toward_camera)
        points = backproject(render_depth(hand, q, INTR, noise=0.001, rng=np.random.default_rng(1)), INTR)
        bends = surface_bends(hand, q, points)
        assert all(low < bends[f] < high for f in FINGERS), (pip, bends)
        model = model_surface_bends(hand, q, INTR)  # the same hand noise-free
        assert all(abs(model[f] - bends[f]) < 3.0 for f in FINGERS), (pip, bends, model)


def test_surface_bends_do_not_take_the_poses_flexion(hand):
    from estimation.rig import render_depth

    points = backproject(render_depth(hand, _fingers_flexed(hand, 20.0), INTR, noise=0.001,
                                      rng=np.random.default_rng(1)), INTR)
    # the pose says which points are a finger's and where its PIP is, not how bent it is: measured 20.3-26.6 with
    # the pose's PIPs at 0-40 deg, 24.0-25.9 at the true 20
    for guess in (0.0, 10.0, 30.0, 40.0):
        bends = surface_bends(hand, _fingers_flexed(hand, guess), points)
        assert all(18.0 < bends[f] < 30.0 for f in FINGERS), (guess, bends)
    assert all(np.isnan(v) for v in surface_bends(hand, _fingers_flexed(hand, 0.0), np.zeros((0, 3))).values())
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        surface_bends(hand, hand.neutral(), np.zeros((5, 2)))
    behind = hand.neutral()  # the neutral pose sits on the camera: no image to measure
    assert all(np.isnan(v) for v in model_surface_bends(hand, behind, INTR).values())


def test_surface_distance_of_known_points(hand):
    q = hand.neutral()
    mu, R = hand.segment_frames(q)
    solid = next(s for s in hand.solids if hand.segment_names[s.segment] == "middle_middle")
    c = mu[solid.segment] + R[solid.segment] @ solid.centre
    a = R[solid.segment] @ solid.axis
    side = np.cross(a, R[0][:, 2])
    side /= np.linalg.norm(side)
    normal = np.cross(a, side)  # across the finger, out of the palm plane: no other solid there
    points = np.array([c + (solid.radius + 0.01) * normal, c + 0.5 * solid.radius * normal, c])
    d = surface_distance(hand, q, points)
    np.testing.assert_allclose(d, [0.01, 0.5 * solid.radius, solid.radius], atol=1e-9)


def test_nearest_surface_points_normals_and_signs(hand):
    rng = np.random.default_rng(5)
    q = hand.random_configuration(rng)
    mu, R = hand.segment_frames(q)
    points = mu[rng.integers(0, 16, 2000)] + rng.normal(0.0, 0.015, (2000, 3))
    seg, closest, normal, signed = nearest_surface(hand, mu, R, points)
    np.testing.assert_allclose(points - closest, signed[:, None] * normal, atol=1e-12)  # p = c + d n
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(signed), surface_distance(hand, q, points), atol=1e-12)
    assert (signed < 0).any() and (signed > 0).any()
    # a point beyond the middle fingertip, on the distal's axis: matched to the flat cap, normal along the axis
    solid = next(x for x in hand.solids if hand.segment_names[x.segment] == "middle_distal")
    c = mu[solid.segment] + R[solid.segment] @ solid.centre
    a = R[solid.segment] @ solid.axis
    tip_side = a if (c + a * solid.length - mu[0]) @ a > (c - a * solid.length - mu[0]) @ a else -a
    p = c + tip_side * (0.5 * solid.length + 0.004)
    s1, c1, n1, d1 = nearest_surface(hand, mu, R, p[None])
    assert hand.segment_names[s1[0]] == "middle_distal" and d1[0] == pytest.approx(0.004)
    np.testing.assert_allclose(n1[0], tip_side, atol=1e-9)
    # sized about each component's centre, as the estimator sizes the model
    _, _, _, d2 = nearest_surface(hand, mu, R, p[None], scale=1.1)
    c2 = mu[solid.segment] + 1.1 * R[solid.segment] @ solid.centre
    assert d2[0] == pytest.approx((p - c2) @ tip_side - 1.1 * 0.5 * solid.length, abs=1e-9)
    with pytest.raises(ValueError, match="points"):
        nearest_surface(hand, mu, R, np.zeros(3))


# ------------------------------------------------------------------ real SR305 frames


@needs_sr305
def test_real_segmentation_finds_a_hand_in_every_frame():
    intr = load_intrinsics(SR305 / "readme.txt")
    for folder in (OPEN, BENT):
        for image, seg in load_depth_sequence(folder, intr, with_segmentation=True):
            assert image is not None
            area = np.sum((backproject(seg.mask.astype(np.uint16) * 4000, intr, mask=seg.mask)[:, 2] / 476.0) ** 2)
            assert 0.004 < area < 0.03  # m^2: a hand seen from the front, not the body or a finger
            assert 0.035 < seg.palm_radius < 0.06
            extent = np.ptp(image.points, axis=0)
            assert extent[:2].max() < 0.25



@pytest.fixture(scope="module")
def real_tracks(hand):
    """Both SR305 sequences tracked once, whole (about 40 s), with the bare surface points of every frame: the
    points' distance to the model (mm), the model's image against the hand's pixels (IoU) and each finger's surface
    bend, seen and the model's (about 10 s more)."""
    out = {}
    intr = load_intrinsics(SR305 / "readme.txt")
    for folder in (OPEN, BENT):
        track, _, flags = track_depth_sequence(folder, intr, hand=hand)
        pairs = load_depth_sequence(folder, intr, fill_back=0.0, with_segmentation=True)
        dists = np.array([1e3 * surface_distance(hand, q, s.points).mean() for q, (s, _) in zip(track.q, pairs,
                                                                                               strict=True)])
        ious = np.array([silhouette_agreement(hand, q, seg, intr).iou for q, (_, seg) in zip(track.q, pairs,
                                                                                            strict=True)])
        flexion = np.degrees([[[hand.joint_angles(q)[f"{f}_{j}_flexion"] for j in ("pip", "dip")] for f in FINGERS]
                              for q in track.q])  # (frames, 4 fingers, PIP/DIP)
        bends = []  # per frame and finger: the real surface's bend and the model's at the fit (surface_bends)
        for q, (_, seg) in zip(track.q, pairs, strict=True):
            seen = surface_bends(hand, q, visible_points(seg, intr))
            model = model_surface_bends(hand, q, intr)
            bends.append([[seen[f], model[f]] for f in FINGERS])
        out[folder.name] = track, flags, dists, flexion, ious, np.array(bends)  # bends (frames, 4, seen/model)
    return out


@needs_sr305
def test_real_open_palm_fingers_extended_and_spread(hand, real_tracks):
    track, flags, dists, flexion, ious, _ = real_tracks[OPEN.name]
    extended = np.all(np.abs(flexion) <= 15.0, axis=2)
    spread = []
    for q in track.q:
        _, R = hand.segment_frames(q)
        index, little = (R[hand.segment_index(f"{f}_proximal")][:, 0] for f in ("index", "little"))
        spread.append(np.degrees(np.arccos(np.clip(index @ little, -1, 1))))
    print("\nopen palm: surface distance mm", dists.round(1), "\n  PIP/DIP deg", flexion.round(0).tolist(),
          "\n  finger-frames within 15 deg %.0f%%" % (100 * extended.mean()), "index-little spread deg",
          np.round(spread, 0), "\n  model's image against the hand's pixels, IoU", ious.round(2))
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert dists.max() < 4.5  # measured 2.0-3.5 mm (2.1-3.5 with the MCP offset at 2/3, 2.3-3.7 before SURFACE_REFINE)
    # measured 0.78-0.81, 0.61 in frame 0, where the sensor lost much of the fingers; the rendered hand's true pose
    # scores 0.85 (test_silhouette_agreement_of_the_true_pose_and_an_offset_one), a centimetre off 0.55-0.64
    assert ious.min() > 0.55 and np.median(ious) > 0.72
    # measured 26 of 32. Out: the ring of frames 0-2 (PIP/DIP 29/21, 24/16, 31/19), whose surfaces bend 27, 19
    # and 18 deg, a PIP of about 15-22 (test_real_surfaces_bend_as_the_fits_say); the index and middle of frame 2
    # and the ring of frame 4 (PIP 16-18, their surfaces 10-13). 31 of 32 with the MCP joints at 2/3 of a palm
    # radius toward the back of the hand, which read every other finger straighter than its surface
    # (HandDimensions.mcp_dorsal_offset)
    assert extended.sum() >= 25
    assert np.abs(flexion).max() <= 35.0  # measured 31
    assert min(spread) >= 15.0  # measured 20-33 deg; the model's rest spread is 30, fingers together about 0


@needs_sr305
def test_real_fingers_are_shorter_than_the_models(real_tracks):
    """The subject's fingertips end 1-2 cm short of the adult model's: fingers 0.85 times as long cover the hand's
    pixels better (``fit_finger_lengths``, which picks 0.85 over 0.75-1.15; one factor here, the adult hand's
    score from the fixture's track)."""
    adult = float(np.median(real_tracks[OPEN.name][4]))
    _, scores = fit_finger_lengths(OPEN, load_intrinsics(SR305 / "readme.txt"), factors=(0.85,))
    print(f"\nopen palm, median IoU: fingers 0.85 times the adult's {scores[0.85]:.3f}, the adult's {adult:.3f}")
    assert scores[0.85] > adult + 0.01  # measured 0.808 against 0.785


@needs_sr305
def test_real_open_palm_roll_turns_smoothly(hand, real_tracks):
    track = real_tracks[OPEN.name][0]
    rolls = np.array([palm_roll(hand, q) for q in track.q])
    steps = (np.diff(rolls) + 180) % 360 - 180
    print("\nopen palm: roll", rolls.round(0), "steps", steps.round(0))
    # the hand turns clockwise in the image, about 330 deg over the 8 frames (20 raw frames apart): every step
    # turns the same way, none by more than a quarter turn (measured 5-71 deg)
    assert np.all(steps > 0) and np.all(steps < 90)
    assert 270 < steps.sum() < 400


@needs_sr305
def test_real_bent_fingers_pip_flexed(real_tracks):
    _, flags, dists, flexion, ious, _ = real_tracks[BENT.name]
    pip = flexion[:, :, 0]
    print("\nbent fingers PIP deg", pip.round(0).tolist(), "surface distance mm", dists.round(1), "IoU",
          ious.round(2))
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    # flexed: well outside the 15 deg the open palm is held to (measured median 36 deg over all 11 frames, open
    # palm 2; 28.5 with the MCP joints at 2/3 of a palm radius toward the back of the hand, 39 before the chord fill
    # and the camera's view, which the rendered ground truth both favours)
    assert np.median(pip) > 25.0
    assert np.all(pip.max(axis=1) > 30.0)  # in every frame at least one finger is clearly flexed (measured 42-110)
    assert dists.max() < 4.5  # measured 2.4-3.0 mm
    assert ious.min() > 0.65  # measured 0.74-0.84


@needs_sr305
def test_real_surfaces_bend_as_the_fits_say(real_tracks):
    """The fits' flexion against what the real surfaces show without the model's say (surface_bends): a check the
    tests above, which read the fitted angles, cannot make."""
    open_bends, bent_bends = (real_tracks[folder.name][5] for folder in (OPEN, BENT))
    print("\nopen palm surface bends deg, seen / model at the fit:\n", np.round(open_bends, 0).tolist(),
          "\nbent fingers:\n", np.round(bent_bends, 0).tolist())
    seen, model = open_bends[..., 0], open_bends[..., 1]
    assert np.isfinite(seen).all() and np.isfinite(model).all()
    # the open palm's surfaces are nearly straight (measured median 4 deg; a straight rendered finger reads -2 to 2,
    # one at PIP 20 reads 24-26), the ring's the most bent of them: 27, 19, 18 deg in frames 0-2, about 1.2 times a
    # PIP of 15-22, at or past the 15 deg the fitted angles are held to
    assert np.median(seen) < 10.0
    ring = FINGERS.index("ring")
    others = np.delete(seen, ring, axis=1)
    assert seen[:3, ring].min() > np.percentile(others, 90)
    # the fits bend the open-palm fingers as their surfaces do: measured -0.8 deg on average, RMS 7.0, median 3.5
    # (the measure is good to about 6 deg a finger-frame), the ring of frames 0-2 over-bent by 8-19. With the MCP
    # joints at 2/3 of a palm radius toward the back of the hand -8 on average, RMS 11, median 9.6, the fingers at
    # the PIP's -10 deg limit by 10-25 (HandDimensions.mcp_dorsal_offset)
    gap = model - seen
    assert abs(gap.mean()) < 4.0 and np.sqrt(np.mean(gap**2)) < 10.0 and np.median(np.abs(gap)) < 6.0
    # the bent sequence's surfaces confirm the flexed PIPs without the model: measured median 32.5 deg
    assert np.nanmedian(bent_bends[..., 0]) > 20.0
