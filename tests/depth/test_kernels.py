"""The compiled loops of the depth path against the whole-array forms they replace."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from estimation.depth._kernels import band_sums, extruded_bounds, extruded_grid, extruded_keys, far_side, ring_sums
from estimation.depth.parts import _disc_bounds, _disc_filter, _disc_runs


@pytest.mark.parametrize("radius", [2, 7, 40, 117])
def test_ring_sums_are_the_disc_sums_of_opencvs_ellipse(radius):
    """Per pixel, the image's sum over OpenCV's elliptic disc about it (0 outside the image), to 1e-12 of the
    direct sum, at pixels inside the image and next to its edges."""
    rng = np.random.default_rng(radius)
    image = np.where(rng.random((90, 130)) < 0.3, rng.random((90, 130)) * 1e-3, 0.0)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)).astype(bool)
    lo, hi = _disc_runs(radius)
    for row, (a, b) in enumerate(zip(lo, hi, strict=True)):  # the runs are the disc's rows
        assert disc[row, a + radius:b + radius + 1].all() and disc[row].sum() == b - a + 1
    cumulative = np.zeros((90, 131))
    np.cumsum(image, axis=1, out=cumulative[:, 1:])
    rows = np.concatenate([rng.integers(0, 90, 200), [0, 89, 0, 89]])
    cols = np.concatenate([rng.integers(0, 130, 200), [0, 129, 129, 0]])
    padded = np.pad(image, radius)
    direct = [padded[r:r + 2 * radius + 1, c:c + 2 * radius + 1][disc].sum() for r, c in zip(rows, cols, strict=True)]
    np.testing.assert_allclose(ring_sums(cumulative, rows, cols, lo, hi), direct, rtol=0, atol=1e-12)


def test_band_sums_are_rectangle_sums_and_bound_the_disc_sums():
    """Each pixel's rectangles' sums (:func:`band_sums`, from a summed-area table) are the direct sums to 1e-12,
    within the image; the palm search's bounds (:func:`_disc_bounds`) hold each disc sum between them, and the
    pixels they keep hold the most."""
    rng = np.random.default_rng(8)
    image = np.where(rng.random((120, 150)) < 0.3, rng.random((120, 150)) * 1e-3, 0.0)
    table = np.zeros((121, 151))
    table[1:, 1:] = image.cumsum(axis=0).cumsum(axis=1)
    rows = np.concatenate([rng.integers(0, 120, 300), [0, 119]])
    cols = np.concatenate([rng.integers(0, 150, 300), [149, 0]])
    top, bottom, half = np.array([-5, 0, 3]), np.array([-1, 2, 30]), np.array([4, 0, 12])
    direct = [sum(image[max(r + t, 0):r + b + 1, max(c - h, 0):c + h + 1].sum() for t, b, h in zip(top, bottom, half,
                                                                                                  strict=True))
              for r, c in zip(rows, cols, strict=True)]
    np.testing.assert_allclose(band_sums(table, rows, cols, top, bottom, half), direct, rtol=0, atol=1e-12)
    cumulative = np.zeros((120, 151))
    np.cumsum(image, axis=1, out=cumulative[:, 1:])
    for radius in (3, 20, 60):
        lo, hi = _disc_runs(radius)
        exact = ring_sums(cumulative, rows, cols, lo, hi)
        lower, upper = _disc_bounds(cumulative, rows, cols, lo, hi)
        assert np.all(lower <= exact + 1e-12) and np.all(exact <= upper + 1e-12)
        assert np.all(upper[np.argmax(exact)] >= lower)  # the pixel of the most is never left out
        assert np.mean(upper < lower.max()) > 0.3 or radius == 3  # and most are, for a wide disc


def test_extruded_keys_are_the_lattice_keys_of_the_extruded_points():
    """Each surface point p, sample i < its count, at p (1 + i spacing / z): the lattice key of every sample, in
    order, as the whole-array form gives them (where a coordinate is not within 1e-9 of a voxel boundary)."""
    rng = np.random.default_rng(3)
    surface = np.column_stack([rng.uniform(-0.1, 0.1, (500, 2)), rng.uniform(0.3, 0.7, 500)])
    counts = rng.integers(1, 13, 500)
    keys = extruded_keys(surface, counts, 0.002, 0.004)
    which = np.repeat(np.arange(500), counts)
    step = np.arange(len(which)) - np.repeat(np.cumsum(counts) - counts, counts)
    points = surface[which] * (1.0 + step * 0.002 / surface[which, 2])[:, None]
    scaled = points / 0.004 + 0.5
    clear = np.all(np.abs(scaled - np.round(scaled)) > 1e-9, axis=1)
    assert keys.shape == (3, counts.sum()) and clear.mean() > 0.99
    np.testing.assert_array_equal(keys.T[clear], np.floor(scaled[clear]).astype(np.int64))


def test_extruded_grid_marks_the_extruded_keys():
    """The occupancy grid of the extruded samples (:func:`extruded_bounds`, :func:`extruded_grid`) holds exactly
    the distinct keys of :func:`extruded_keys`, in the sorted order of :func:`handkin.voxelize.unique_keys`."""
    from handkin.voxelize import unique_keys

    rng = np.random.default_rng(7)
    surface = np.column_stack([rng.uniform(-0.1, 0.1, (800, 2)), rng.uniform(0.3, 0.7, 800)])
    counts = rng.integers(1, 13, 800)
    keys = extruded_keys(surface, counts, 0.002, 0.004)
    lo, hi = extruded_bounds(surface, counts, 0.002, 0.004)
    np.testing.assert_array_equal(lo, keys.min(axis=1))
    np.testing.assert_array_equal(hi, keys.max(axis=1))
    span = hi - lo + 1
    grid = extruded_grid(surface, counts, 0.002, 0.004, lo, span)
    marked = np.column_stack(np.unravel_index(np.flatnonzero(grid), tuple(span))) + lo
    expected = unique_keys(keys.T)
    assert len(expected) < keys.shape[1]  # samples share voxels
    np.testing.assert_array_equal(marked, expected)


def test_far_side_is_behind_a_valid_neighbour():
    """The valid pixels more than the jump behind one of their valid 4-neighbours, as the whole-array shifts of
    the image give them (depths on a 1/1024 m grid, so no step is within rounding of the jump)."""
    rng = np.random.default_rng(4)
    z = np.round(rng.uniform(0.3, 0.5, (60, 80)) * 1024) / 1024
    z[rng.random((60, 80)) < 0.2] = 0.0
    z[20:40, 30:50] -= 100 / 1024  # a nearer block: its outer ring is jumped from
    z[z < 0.25] = 0.0
    expected = np.zeros(z.shape, bool)
    padded = np.pad(z, 1)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = padded[1 + dy:61 + dy, 1 + dx:81 + dx]
        expected |= (z > 0) & (nb > 0) & (z - nb > 0.03)
    assert expected.sum() > 50
    np.testing.assert_array_equal(far_side(z, 0.03), expected)


@pytest.mark.parametrize("radius", [3, 13, 15, 40])
def test_disc_filter_is_opencvs_dilation_and_erosion_by_the_ellipse(radius):
    """The disc's dilation and erosion, built from its rows' runs, are OpenCV's (max and min: no rounding)."""
    rng = np.random.default_rng(radius)
    values = rng.random((70, 90)).astype(np.float32)
    mask = (rng.random((70, 90)) < 0.7).astype(np.uint8)
    mask[:, :5] = 1  # runs into the image's edge
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    for image in (values, mask):
        np.testing.assert_array_equal(_disc_filter(image, radius, dilate=True), cv2.dilate(image, disc))
        np.testing.assert_array_equal(_disc_filter(image, radius, dilate=False), cv2.erode(image, disc))



def _points_about_a_pose(hand, rng, n, *, spread, ordered):
    """A random pose 0.5 m before the camera, its frames, and ``n`` points scattered ``spread`` metres about its
    segments' centres, in pixel-like order (runs of neighbours) when ``ordered``, else shuffled."""
    q = hand.random_configuration(rng)
    q[:3] = [0.0, 0.0, 0.5]
    mu, R = hand.segment_frames(q)
    points = mu[rng.integers(0, 16, n)] + rng.normal(scale=spread, size=(n, 3))
    if ordered:
        points = points[np.lexsort((points[:, 0], np.round(points[:, 1], 2)))]
    return q, mu, R, points


def test_support_counts_are_the_matched_points_near_their_surface(hand):
    """Per segment, the points within the tolerance of the surface of the solid they match
    (:func:`estimation.depth.surface._match`, the general match), the same counts, on points about a random pose
    in pixel-like order (runs of neighbours) and shuffled."""
    from estimation.depth import segment_support
    from estimation.depth.surface import _match

    rng = np.random.default_rng(5)
    for trial in range(6):
        q, mu, R, points = _points_about_a_pose(hand, rng, 6000, spread=(0.01, 0.03)[trial % 2], ordered=trial < 3)
        segment, _, (*_, signed) = _match(points, *hand.placed_solids(mu, R))
        expected = np.bincount(segment[signed < 0.006], minlength=16)
        assert expected.sum() > 500
        np.testing.assert_array_equal(segment_support(hand, q, points, tolerance=0.006), expected)


def test_surface_distances_are_those_of_the_general_match(hand):
    """The loss test's distances (:func:`surface_distances`) are :func:`estimation.depth.surface_distance`'s, to
    1e-12 m, on points about random poses in pixel-like order and shuffled; the mean is the tracker's score."""
    from estimation.depth import SR305_INTRINSICS, segment_hand, surface_distance, visible_points
    from estimation.depth._kernels import surface_distances
    from estimation.depth.surface import _surface_error
    from estimation.rig import place_before_camera, render_depth

    rng = np.random.default_rng(6)
    for trial in range(4):
        q, mu, R, points = _points_about_a_pose(hand, rng, 3000, spread=(0.01, 0.03)[trial % 2], ordered=trial < 2)
        _, radius, half, centre, axis = hand.placed_solids(mu, R)
        np.testing.assert_allclose(surface_distances(points, radius, half, centre, axis),
                                   surface_distance(hand, q, points), rtol=0, atol=1e-12)
    q = place_before_camera(hand, [hand.neutral()])[0]
    seg = segment_hand(render_depth(hand, q, SR305_INTRINSICS), SR305_INTRINSICS)
    seen = visible_points(seg, SR305_INTRINSICS, 1500)
    assert 1000 < len(seen) <= 1500
    assert _surface_error(hand, q, seg, SR305_INTRINSICS) == pytest.approx(surface_distance(hand, q, seen).mean(),
                                                                            abs=1e-12)
