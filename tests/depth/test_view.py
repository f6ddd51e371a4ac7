"""The camera's view: free space, silhouette and point terms, their Jacobians through the estimator."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, DepthError, DepthView, depth_ecm, depth_to_voxels, segment_hand

INTR = SR305_INTRINSICS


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


def test_depth_view_keeps_its_maps_over_the_hands_window():
    """The distance transform is kept over the hand's window only: points projecting into it have the whole
    image's silhouette residual, points beyond it the window edge's distance plus the way there (an upper bound,
    within a few percent of the true distance), and the whole image's edge behaves as before."""
    import cv2

    view, disc = _disc_view(robust=1e9)
    full = cv2.distanceTransform((~disc).astype(np.uint8), cv2.DIST_L2, 5)
    assert view._dt.shape[0] < INTR.height and view._dt.shape[1] < INTR.width
    for u, v in ((320 + 80 + 20, 240), (320, 240 - 80 - 30), (320 + 60, 240 + 60)):  # inside the window
        r, _ = view.residuals(_at_pixel(u, v, 0.5)[None], np.array([0.005]))
        assert r[0, 1] == pytest.approx(full[v, u] * 0.5 / view._f / view.sigma, rel=1e-6)
    for u, v in ((600, 240), (320, 20), (620, 460)):  # beyond the window, inside the image
        r, G = view.residuals(_at_pixel(u, v, 0.5)[None], np.array([0.005]))
        true = full[v, u] * 0.5 / view._f / view.sigma
        assert true <= r[0, 1] * (1 + 1e-6) and r[0, 1] < 1.06 * true
        assert np.all(np.isfinite(G))


def _numpy_residuals(view, points, radii):
    """The view's penalties as whole arrays (the form :func:`estimation.depth._kernels.view_terms` replaces)."""
    import cv2

    n = len(points)
    r, G = np.zeros((n, 2)), np.zeros((n, 2, 3))
    ahead = points[:, 2] > 1e-3
    P = points[ahead]
    uv, jac = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), view._K, view._dist)
    uv = uv.reshape(-1, 2) - np.array([view._origin[1], view._origin[0]], dtype=float)
    duv_dP = jac[:, 3:6].reshape(-1, 2, 3)
    h, w = view._dt.shape
    iu = np.clip(np.rint(uv[:, 0]), 0, w - 1).astype(int)
    iv = np.clip(np.rint(uv[:, 1]), 0, h - 1).astype(int)
    outside = np.hypot(uv[:, 0] - iu, uv[:, 1] - iv) * ((uv[:, 0] < 0) | (uv[:, 0] > w - 1) | (uv[:, 1] < 0)
                                                        | (uv[:, 1] > h - 1))
    idx = np.flatnonzero(ahead)
    violation = view._front[iv, iu] - view.margin - P[:, 2] * (1.0 - radii[ahead] / np.linalg.norm(P, axis=1))
    hit = np.isfinite(violation) & (violation > 0)
    r[idx[hit], 0] = violation[hit] / view.sigma
    G[idx[hit], 0, 2] = -1.0 / view.sigma
    metres_per_px = P[:, 2] / view._f
    d_px = view._dt[iv, iu] + outside
    off = d_px > 0
    r[idx[off], 1] = d_px[off] * metres_per_px[off] / view.sigma
    grad = np.stack([view._dt_du[iv, iu], view._dt_dv[iv, iu]], axis=1)
    G[idx[off], 1] = (metres_per_px[off, None] / view.sigma) * np.einsum("na,nab->nb", grad[off], duv_dP[off])
    big = r > view.robust
    new = np.sqrt(2.0 * view.robust * r[big] - view.robust**2)
    G[big] *= (view.robust / new)[:, None]
    r[big] = new
    return r, G


def test_the_compiled_penalties_are_the_whole_array_ones(hand):
    """:meth:`DepthView.residuals` (compiled, :func:`view_terms`) against the whole-array form, to 1e-9 relative,
    on a rendered hand's view at axis points around and off it, behind the camera, beyond the window, Huber and
    not."""
    from estimation.rig import place_before_camera, render_depth

    q = place_before_camera(hand, [hand.neutral()])[0]
    seg = segment_hand(render_depth(hand, q, INTR), INTR)
    rng = np.random.default_rng(10)
    mu, _ = hand.segment_frames(q)
    points = np.concatenate([mu[rng.integers(0, 16, 300)] + rng.normal(scale=0.02, size=(300, 3)),
                             [[0.0, 0.0, -0.1], [0.0, 0.0, 0.0005], [0.4, 0.3, 0.5], [-0.5, -0.3, 0.6]]])
    radii = rng.uniform(0.005, 0.012, len(points))
    for robust in (1e9, 3.0):
        view = DepthView.from_segmentation(seg, INTR, robust=robust)
        r, G = view.residuals(points, radii)
        r0, G0 = _numpy_residuals(view, points, radii)
        assert (r0[:, 0] > 0).sum() > 10 and (r0[:, 1] > 0).sum() > 10 and (robust > 10 or (r0 > robust).any())
        np.testing.assert_allclose(r, r0, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(G, G0, rtol=1e-9, atol=1e-9)
