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
