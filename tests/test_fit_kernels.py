"""The compiled loops of the ECM fit (estimation._fit_kernels) against their NumPy forms."""

import numpy as np
import pytest

from estimation._fit_kernels import mixture_residuals, point_rows
from estimation.gmm import box_e_step, box_log_densities, e_step
from handkin import HandModel
from handkin.rotations import euler_to_matrix, hat


@pytest.fixture(scope="module")
def hand():
    return HandModel()


def _solids(rng, k=5):
    """k components: soft cylinders (two equal variances) and soft boxes, far from the origin."""
    means = rng.normal(scale=0.02, size=(k, 3)) + np.array([0.4, -0.3, 0.8])
    R = euler_to_matrix(rng.uniform(-np.pi, np.pi, (k, 3)))
    variances = rng.uniform(0.004, 0.015, (k, 3)) ** 2
    variances[::2, 1] = variances[::2, 2]  # every other one a cylinder along its first axis
    variances[::2, 0] = 4.0 * variances[::2, 1]
    variances[1, 2] = variances[1, 0]  # a cylinder along its second axis
    variances[1, 1] = 5.0 * variances[1, 0]
    return means, R, variances


@pytest.mark.parametrize(("beta", "outlier", "round_sections"),
                         [(4.0, None, True), (4.0, (np.log(0.3), -np.log(1e-3)), True),
                          (6.0, (np.log(0.5), -np.log(2e-3)), True), (4.0, None, False)])
def test_box_e_step_matches_the_numpy_e_step(beta, outlier, round_sections):
    rng = np.random.default_rng(3)
    means, R, variances = _solids(rng)
    points = np.concatenate([m + rng.normal(scale=0.012, size=(300, 3)) for m in means])
    points = np.concatenate([points, means.mean(axis=0) + rng.uniform(-0.06, 0.06, (100, 3))])  # stray voxels
    log_w = np.log(rng.dirichlet(np.ones(len(means))) * (1.0 - (np.exp(outlier[0]) if outlier else 0.0)))
    cov = np.einsum("sij,sj,skj->sik", R, variances, R)
    kw = {"outlier_log_weight": outlier[0], "outlier_log_density": outlier[1]} if outlier else {}
    ref = e_step(points, means, cov, log_w, log_dens=box_log_densities(points, means, R, variances, beta,
                                                                       round_sections=round_sections), **kw)
    ours = box_e_step(points, means, R, variances, log_w, beta, round_sections=round_sections, **kw)
    assert ours.resp is None
    # the reference's densities are float32 about the centroid: agreement to about 1e-6 of a weight
    np.testing.assert_allclose(ours.log_likelihood, ref.log_likelihood, rtol=1e-7)
    np.testing.assert_allclose(ours.counts, ref.counts, rtol=0, atol=1e-3)  # of about 300 voxels each
    np.testing.assert_allclose(ours.means, ref.means, rtol=0, atol=1e-7)  # metres
    np.testing.assert_allclose(ours.scatter, ref.scatter, rtol=0, atol=1e-9)  # m^2, of about 1e-4
    if outlier is None:  # every voxel's weights sum to 1 (those skipped below 1e-30 of its largest aside)
        assert abs(ours.counts.sum() - len(points)) < 1e-9


def test_box_e_step_statistics_of_the_first_components_only():
    rng = np.random.default_rng(4)
    means, R, variances = _solids(rng)
    points = np.concatenate([m + rng.normal(scale=0.01, size=(100, 3)) for m in means])
    log_w = np.log(np.full(len(means), 1.0 / len(means)))
    full = box_e_step(points, means, R, variances, log_w, 4.0)
    first = box_e_step(points, means, R, variances, log_w, 4.0, n_stats=3)
    np.testing.assert_allclose(first.counts, full.counts[:3], rtol=1e-12)
    np.testing.assert_allclose(first.scatter, full.scatter[:3], rtol=1e-10, atol=1e-16)
    with pytest.raises(ValueError, match="n_stats"):
        box_e_step(points, means, R, variances, log_w, 4.0, n_stats=6)


def _mixture_reference(mu, R, means, n, inv_sqrt_lam, C_half, Jv, Jw):
    """The residuals and Jacobian of the joint-space M-step in NumPy (einsums)."""
    d = means - mu
    r_pos = (n[:, None] * inv_sqrt_lam) * np.einsum("sji,sj->si", R, d)
    U = R * inv_sqrt_lam[:, None, :]
    r_ori = n[:, None, None] * (C_half @ U)
    J_pos = (n[:, None, None] * inv_sqrt_lam[:, :, None]) * np.einsum("sji,sjv->siv", R, -Jv + hat(d) @ Jw)
    J_ori = -n[:, None, None, None] * np.einsum("sab,skbc,scv->sakv", C_half, hat(np.swapaxes(U, 1, 2)), Jw)
    nv = Jv.shape[2]
    return (np.concatenate([r_pos.ravel(), r_ori.ravel()]),
            np.vstack([J_pos.reshape(-1, nv), J_ori.reshape(-1, nv)]))


def test_mixture_residuals_match_numpy(hand):
    rng = np.random.default_rng(5)
    q = hand.random_configuration(rng, position_range=0.05)
    mu, R, Jf = hand.frames_and_jacobians(q)
    S, nv = len(mu), hand.nv
    means = mu + rng.normal(scale=0.004, size=mu.shape)
    n = np.sqrt(rng.uniform(0.0, 400.0, S))
    n[3] = 0.0  # a segment without voxels
    inv_sqrt_lam = 1.0 / (1.05 * np.sqrt(hand.component_variances))
    A = rng.normal(scale=0.005, size=(S, 3, 3))
    C_half = A @ np.swapaxes(A, 1, 2)
    Jv, Jw = np.ascontiguousarray(Jf[:, :3]), np.ascontiguousarray(Jf[:, 3:])
    r, J = np.empty(12 * S), np.empty((12 * S, nv))
    mixture_residuals(mu, R, means, n, inv_sqrt_lam, C_half, Jv, Jw, True, r, J)
    r_ref, J_ref = _mixture_reference(mu, R, means, n, inv_sqrt_lam, C_half, Jv, Jw)
    np.testing.assert_allclose(r, r_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(J, J_ref, rtol=1e-10, atol=1e-10 * np.abs(J_ref).max())
    r_only = np.empty(12 * S)
    mixture_residuals(mu, R, means, n, inv_sqrt_lam, C_half, np.empty((0, 3, nv)), np.empty((0, 3, nv)), False,
                      r_only, np.empty((0, nv)))
    np.testing.assert_allclose(r_only, r_ref, rtol=1e-12, atol=1e-12)


def test_point_rows_match_numpy(hand):
    rng = np.random.default_rng(6)
    q = hand.random_configuration(rng, position_range=0.05)
    _, _, Jf = hand.frames_and_jacobians(q)
    Jv, Jw = np.ascontiguousarray(Jf[:, :3]), np.ascontiguousarray(Jf[:, 3:])
    seg = rng.integers(0, 16, 40)
    offset = rng.normal(scale=0.01, size=(40, 3))
    G = rng.normal(size=(40, 4, 3))
    out = np.empty((40 * 4, hand.nv))
    point_rows(G, seg, offset, Jv, Jw, out)
    ref = np.einsum("nka,nav->nkv", G, Jv[seg] - hat(offset) @ Jw[seg]).reshape(-1, hand.nv)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_nearest_solids_matches_every_pair_tried():
    from estimation._multiview_kernels import nearest_solids

    rng = np.random.default_rng(7)
    S, M = 20, 300
    ends = rng.normal(scale=0.05, size=(S, 3))
    axes = rng.normal(scale=0.02, size=(S, 3))
    radius = rng.uniform(0.004, 0.01, S)
    origins = np.tile([0.0, 0.0, -0.5], (M, 1)) + rng.normal(scale=0.01, size=(M, 3))
    directions = np.column_stack([rng.normal(scale=0.15, size=(M, 2)), np.ones(M)])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # every ray against every solid: the capsule axis point nearest the line, then the line's point nearest it
    w = ends[None] - origins[:, None]  # (M, S, 3)
    ed = axes @ directions.T  # (S, M)
    ee = np.sum(axes**2, axis=1)
    we = np.einsum("msk,sk->ms", w, axes)
    wd = np.einsum("msk,mk->ms", w, directions)
    t = np.clip(-(we - wd * ed.T) / (ee[None] - ed.T**2), 0.0, 1.0)
    x = ends[None] + t[..., None] * axes[None]
    along = np.einsum("msk,mk->ms", x - origins[:, None], directions)
    p = origins[:, None] + along[..., None] * directions[:, None]
    g = np.linalg.norm(p - x, axis=2) - radius[None]
    want = g.argmin(axis=1)
    best = rng.integers(0, S, M)  # any first guess: the result does not depend on it
    on_axis, on_ray, gap = np.empty((M, 3)), np.empty((M, 3)), np.empty(M)
    nearest_solids(origins, directions, ends, axes, radius, best, on_axis, on_ray, gap)
    np.testing.assert_array_equal(best, want)
    np.testing.assert_allclose(gap, g.min(axis=1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(on_axis, x[np.arange(M), want], rtol=0, atol=1e-12)
    np.testing.assert_allclose(on_ray, p[np.arange(M), want], rtol=0, atol=1e-12)


def test_place_points_and_rotate_rows_match_numpy():
    from estimation._fit_kernels import place_points, rotate_rows

    rng = np.random.default_rng(8)
    mu = rng.normal(size=(16, 3))
    R = euler_to_matrix(rng.uniform(-np.pi, np.pi, (16, 3)))
    seg = rng.integers(0, 16, 50)
    local = rng.normal(scale=0.01, size=(50, 3))
    points, offset, turned = np.empty((50, 3)), np.empty((50, 3)), np.empty((50, 3))
    place_points(mu, R, seg, local, 1.1, points, offset)
    ref = 1.1 * np.einsum("nij,nj->ni", R[seg], local)
    np.testing.assert_allclose(offset, ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(points, mu[seg] + ref, rtol=0, atol=1e-15)
    rotate_rows(R, seg, local, turned)
    np.testing.assert_allclose(turned, np.einsum("nij,nj->ni", R[seg], local), rtol=0, atol=1e-15)


def test_explained_count_matches_numpy(hand):
    from estimation._fit_kernels import explained_count

    rng = np.random.default_rng(9)
    q = hand.random_configuration(rng, position_range=0.05)
    mu, R = hand.segment_frames(q)
    _, radius, half, c, a = hand.placed_solids(mu, R, 1.0)
    points = mu.mean(axis=0) + rng.normal(scale=0.05, size=(2000, 3))
    reach = 0.006
    t = points @ a.T - np.sum(c * a, axis=1)
    rho2 = np.sum((points[:, None] - c[None]) ** 2, axis=2) - t * t
    near = (np.abs(t) <= half + reach) & (rho2 <= (radius + reach) ** 2)
    assert 100 < near.any(axis=1).sum() < 1900  # both kinds of points in the sample
    assert explained_count(points, c, a, half, radius, reach) == near.any(axis=1).sum()


def test_match_rays_and_point_plane_match_numpy(hand):
    from estimation._multiview_kernels import match_rays, point_plane
    from estimation.multiview import _huber

    rng = np.random.default_rng(10)
    q = hand.random_configuration(rng, position_range=0.05)
    means, R = hand.segment_frames(q)
    scale = 1.08
    means = q[:3] + scale * (means - q[:3])
    seg_s, radius, _, _, _ = hand.placed_solids(means, R, scale)
    M = 60
    best = rng.integers(0, len(seg_s), M)
    on_axis = rng.normal(scale=0.05, size=(M, 3))
    on_ray = on_axis + rng.normal(scale=0.01, size=(M, 3))
    gap = rng.normal(size=M)
    seg, local, normal, points = np.empty(M, dtype=np.int64), np.empty((M, 3)), np.empty((M, 3)), np.empty((M, 3))
    k = match_rays(best, on_axis, on_ray, gap, radius, seg_s, R, means, scale, seg, local, normal, points)
    missed = gap > 0
    n_ref = on_ray[missed] - on_axis[missed]
    n_ref /= np.linalg.norm(n_ref, axis=1, keepdims=True)
    closest = on_axis[missed] + radius[best[missed], None] * n_ref
    s_ref = seg_s[best[missed]]
    assert k == missed.sum()
    np.testing.assert_array_equal(seg[:k], s_ref)
    np.testing.assert_allclose(local[:k], np.einsum("nji,nj->ni", R[s_ref], closest - means[s_ref]) / scale,
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(normal[:k], np.einsum("nji,nj->ni", R[s_ref], n_ref), rtol=0, atol=1e-14)
    np.testing.assert_allclose(points[:k], on_ray[missed], rtol=0, atol=0)

    gain, robust = 300.0, 3.0
    target = closest + rng.normal(scale=0.02, size=closest.shape)  # residuals on both sides of the Huber knee
    r, G = np.empty(k), np.empty((k, 3))
    point_plane(target, closest, n_ref, gain, robust, r, G)
    r_ref, G_ref = _huber(gain * np.einsum("ni,ni->n", n_ref, target - closest), -gain * n_ref, robust)
    assert np.any(np.abs(r_ref) > robust) and np.any(np.abs(r_ref) < robust)
    np.testing.assert_allclose(r, r_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(G, G_ref, rtol=1e-12, atol=1e-12)


def test_largest_motion_matches_numpy():
    from estimation._fit_kernels import largest_motion
    from handkin.rotations import geodesic_angle

    rng = np.random.default_rng(11)
    for spin in (1e-6, 0.3, 3.1):  # near 0, moderate and near pi
        m0, m1 = rng.normal(scale=0.05, size=(2, 16, 3))
        R0 = euler_to_matrix(rng.uniform(-np.pi, np.pi, (16, 3)))
        R1 = R0 @ euler_to_matrix(rng.uniform(-spin, spin, (16, 3)) / np.sqrt(3))
        p0, p1 = rng.normal(scale=0.05, size=(2, 3))
        a = p0 + 0.95 * (m0 - p0)
        b = p1 + 1.02 * (m1 - p1)
        ref = max(np.linalg.norm(b - a, axis=1).max(), 0.05 * geodesic_angle(R0, R1).max())
        np.testing.assert_allclose(largest_motion(m0, R0, m1, R1, p0, 0.95, p1, 1.02, 0.05), ref, rtol=1e-12)
        # with the centroids still, the rotation's arc decides
        rot = largest_motion(m0, R0, m0, R1, p0, 1.0, p0, 1.0, 0.05)
        np.testing.assert_allclose(rot, 0.05 * geodesic_angle(R0, R1).max(), rtol=1e-9, atol=1e-15)


def test_fit_frames_match_the_hand_model(hand):
    from estimation._fit_frames import FitFrames

    rng = np.random.default_rng(12)
    frames = FitFrames(hand, kept=2)
    qs = [hand.random_configuration(rng, position_range=0.05) for _ in range(3)]
    for q in qs + qs[::-1]:  # the second pass partly from what is remembered
        mu, R = frames.frames(q)
        mu_ref, R_ref = hand.segment_frames(q)
        np.testing.assert_allclose(mu, mu_ref, rtol=0, atol=1e-15)
        np.testing.assert_allclose(R, R_ref, rtol=0, atol=1e-15)
        mu, R, J = frames.frames_and_jacobians(q)
        np.testing.assert_allclose(J, hand.jacobians(q), rtol=0, atol=1e-14)
        assert not J.flags.writeable and not mu.flags.writeable
    v = rng.normal(scale=0.5, size=hand.nv)  # far enough to cross joint limits
    np.testing.assert_allclose(frames.step(qs[0], v), hand.clip_to_limits(hand.integrate(qs[0], v)), rtol=0,
                               atol=1e-15)
    with pytest.raises(ValueError, match="finite"):
        frames.step(qs[0], np.full(hand.nv, np.nan))
