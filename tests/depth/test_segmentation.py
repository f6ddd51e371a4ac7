"""Hand segmentation: the nearest blob or a box, walls refused, digits kept, the seen points.

The real frames live beside the repository in ``../shared/data/sr305_hand_depth`` and are never copied
into it; those tests skip when the folder is absent. Run with ``pytest -s`` to see the measured figures."""

from __future__ import annotations

import numpy as np
import pytest
from _sr305 import BENT, OPEN, SR305, needs_sr305

from estimation.depth import (
    SR305_INTRINSICS,
    DepthError,
    DepthFrameError,
    backproject,
    load_depth_sequence,
    load_intrinsics,
    segment_hand,
    visible_points,
)

INTR = SR305_INTRINSICS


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
    # the points are kept with the segmentation (read-only); taken afresh, the subset is the same pixels'
    fresh = dataclasses.replace(seg)
    np.testing.assert_array_equal(visible_points(fresh, INTR, max_points=500), some)
    assert visible_points(seg, INTR) is points and not points.flags.writeable
    shifted = dataclasses.replace(INTR, cx=INTR.cx + 1.0)  # other intrinsics: lifted again
    assert visible_points(seg, shifted)[:, 0].mean() < points[:, 0].mean()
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
def video(hand):
    """Six consecutive rendered frames of the wave (1 mm noise, turning 1 deg a frame), raw depth."""
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    rng = np.random.default_rng(3)
    truth = place_before_camera(hand, make_sequence("wave", hand)[60:66], roll_step=1.0)
    return [render_depth(hand, q, INTR, noise=0.001, rng=rng) for q in truth]


def _same(a, b) -> bool:
    return (np.array_equal(a.mask, b.mask) and np.array_equal(a.blob, b.blob)
            and np.array_equal(a.palm_centre, b.palm_centre) and a.palm_radius == b.palm_radius
            and np.array_equal(a.finger_direction, b.finger_direction) and a.forearm_direction == b.forearm_direction)


def test_the_window_around_the_previous_hand_gives_the_whole_images_segmentation(video, monkeypatch):
    """Video: each frame segmented in a window around the previous frame's hand gives the pixels, palm and digits'
    direction of the whole image's segmentation, to the bit; the window is a part of the image."""
    from estimation.depth import segmentation

    regions = []
    whole = segmentation._segment

    def recorded(z, intrinsics, region, **options):
        regions.append(region)
        return whole(z, intrinsics, region, **options)

    monkeypatch.setattr(segmentation, "_segment", recorded)
    previous = None
    for depth in video:
        regions.clear()
        seg = segment_hand(depth, INTR, near=previous)
        searched = list(regions)
        assert _same(seg, segment_hand(depth, INTR))
        if previous is not None:  # found in the window: one search, of a quarter of the image or less
            (rows, cols), = searched
            assert (rows.stop - rows.start) * (cols.stop - cols.start) < INTR.width * INTR.height / 4
        previous = seg


@pytest.mark.parametrize("shift", [8, 40, 120])
def test_a_hand_that_left_the_window_is_found_in_the_whole_image(video, shift, monkeypatch):
    """The hand moved partly or wholly out of the previous frame's window (it touches the window's side, or is
    beyond it): the whole image is searched, and gives the whole image's segmentation."""
    from estimation.depth import segmentation

    previous = segment_hand(video[0], INTR)
    moved = np.zeros_like(video[1])
    moved[:, shift:] = video[1][:, :-shift]
    searched = []
    whole = segmentation._segment
    monkeypatch.setattr(segmentation, "_segment",
                        lambda z, intrinsics, region, **o: searched.append(region) or whole(z, intrinsics, region, **o))
    seg = segment_hand(moved, INTR, near=previous)
    sizes = [(rows.stop - rows.start, cols.stop - cols.start) for rows, cols in searched]
    assert _same(seg, segment_hand(moved, INTR))
    if shift == 8:  # still well inside the window
        assert len(sizes) == 1 and sizes[0] != (INTR.height, INTR.width)
    else:
        assert len(sizes) == 2 and sizes[1] == (INTR.height, INTR.width)


def test_a_window_keeps_the_hand_when_something_nearer_appears_elsewhere():
    """Tracking semantics: a nearer blob outside the previous hand's window is not taken for the hand (the whole
    image's search would take it); one that enters the window is."""
    v, u = np.mgrid[:INTR.height, :INTR.width]
    hand = (u - 160) ** 2 + (v - 240) ** 2 < 45**2
    other = (u - 500) ** 2 + (v - 240) ** 2 < 60**2
    depth = np.zeros((INTR.height, INTR.width), np.uint16)
    depth[hand] = round(0.6 / INTR.depth_scale)
    previous = segment_hand(depth, INTR, cut_forearm=False)
    depth[other] = round(0.45 / INTR.depth_scale)
    assert (segment_hand(depth, INTR, cut_forearm=False).mask == other).all()
    assert (segment_hand(depth, INTR, cut_forearm=False, near=previous).mask == hand).all()


def test_row_lengths_are_numpys_norm_to_the_bit():
    from estimation.depth.parts import _lengths

    rng = np.random.default_rng(9)
    for scale in (1e-3, 1.0, 1e3):
        rows = rng.normal(size=(20000, 3)) * scale
        np.testing.assert_array_equal(_lengths(rows), np.linalg.norm(rows, axis=1))
