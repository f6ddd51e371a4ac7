"""Points against the model's solids: nearest surface, distance, the points backing each segment."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, backproject, nearest_surface, segment_support, surface_distance

INTR = SR305_INTRINSICS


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


def _nearest_surface_direct(hand, mu, R, points):
    """Reference for nearest_surface's choice: each point against each cylinder from their own difference."""
    keys, signed, segment = [], [], []
    for s in hand.solids:
        c, a = mu[s.segment] + R[s.segment] @ s.centre, R[s.segment] @ s.axis
        d = points - c
        t = d @ a
        dr = np.linalg.norm(d - t[:, None] * a, axis=1) - s.radius
        dt = np.abs(t) - 0.5 * s.length
        inside = (dr <= 0) & (dt <= 0)
        dist = np.where(inside, np.maximum(dr, dt), np.hypot(np.maximum(dr, 0.0), np.maximum(dt, 0.0)))
        keys.append(np.where(inside, dist - 1.0, dist))
        signed.append(dist)
        segment.append(s.segment)
    keys, signed = np.array(keys), np.array(signed)
    j = np.argmin(keys, axis=0)
    n = np.arange(len(points))
    ranked = np.sort(keys, axis=0)
    return np.array(segment)[j], signed[j, n], ranked[1] - ranked[0]


@pytest.mark.parametrize("offset", [0.0, 0.5, 3.0])
def test_nearest_surface_picks_the_cylinder_of_the_direct_differences(hand, offset):
    """The cylinder each point is matched to (a compiled loop over all point-cylinder pairs) is the one the
    whole-array differences give (nearest outside, deepest inside), and the distance the same to 1e-12 m, for
    points around a hand at the origin and half a metre or 3 m away (camera frames), on and off the axes."""
    rng = np.random.default_rng(11)
    q = hand.random_configuration(rng)
    q[:3] += offset * np.array([0.2, -0.1, 1.0])
    mu, R = hand.segment_frames(q)
    near = mu[rng.integers(0, 16, 3000)] + rng.normal(0.0, 0.012, (3000, 3))
    axes = [mu[s.segment] + (s.centre + rng.uniform(-0.6, 0.6, (200, 1)) * s.length * s.axis) @ R[s.segment].T
            for s in hand.solids]  # on each cylinder's axis, in and past its caps
    points = np.vstack([near, *axes, mu[0] + rng.normal(0.0, 0.2, (500, 3))])
    segment, signed, margin = _nearest_surface_direct(hand, mu, R, points)
    seg, _, _, d = nearest_surface(hand, mu, R, points)
    clear = margin > 1e-8  # not a tie between two cylinders
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(seg[clear], segment[clear])
    np.testing.assert_allclose(d, signed, rtol=0, atol=1e-12)
    np.testing.assert_allclose(surface_distance(hand, q, points), np.abs(signed), rtol=0, atol=1e-12)
    counts = segment_support(hand, q, points)
    np.testing.assert_array_equal(counts, np.bincount(segment[signed < 0.006], minlength=16))
