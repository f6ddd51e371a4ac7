"""E-step and the paper's M-step against references (scipy.stats, finite differences)."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from estimation.gmm import e_step, log_densities, orientation_gradient, paper_orientation_step
from handkin.rotations import euler_to_matrix


def _random_mixture(rng, k=4):
    means = rng.normal(scale=0.05, size=(k, 3)) + np.array([1.0, -2.0, 0.5])  # far from the origin
    R = euler_to_matrix(rng.uniform(-np.pi, np.pi, (k, 3)))
    lam = rng.uniform(0.003, 0.02, (k, 3)) ** 2
    cov = np.einsum("kij,kj,klj->kil", R, lam, R)
    return means, cov


def test_log_densities_match_scipy():
    rng = np.random.default_rng(0)
    means, cov = _random_mixture(rng)
    points = means[0] + rng.normal(scale=0.03, size=(200, 3))
    ours = log_densities(points, means, cov)
    ref = np.column_stack([multivariate_normal(means[k], cov[k]).logpdf(points) for k in range(len(means))])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-7)


def test_e_step_weights_and_statistics():
    rng = np.random.default_rng(1)
    means, cov = _random_mixture(rng)
    points = means[1] + rng.normal(scale=0.04, size=(300, 3))
    log_w = np.log(np.full(4, 0.25))
    E = e_step(points, means, cov, log_w)
    np.testing.assert_allclose(E.resp.sum(axis=1), 1.0, atol=1e-12)
    lp = log_densities(points, means, cov) + log_w
    np.testing.assert_allclose(E.resp, np.exp(lp - np.logaddexp.reduce(lp, axis=1)[:, None]), atol=1e-10)
    assert E.log_likelihood == pytest.approx(np.logaddexp.reduce(lp, axis=1).sum(), abs=1e-6)
    counts = E.resp.sum(axis=0)
    m = (E.resp.T @ points) / counts[:, None]
    np.testing.assert_allclose(E.counts, counts, atol=1e-9)
    np.testing.assert_allclose(E.means, m, atol=1e-12)
    for k in range(4):
        d = points - m[k]
        np.testing.assert_allclose(E.scatter[k], (E.resp[:, k, None] * d).T @ d / counts[k], atol=1e-12)


def test_e_step_stable_far_away():
    rng = np.random.default_rng(2)
    means, cov = _random_mixture(rng)
    points = rng.normal(size=(50, 3)) + 1000.0  # a kilometre away: every density underflows in linear space
    E = e_step(points, means, cov, np.log(np.full(4, 0.25)))
    assert np.all(np.isfinite(E.resp)) and np.isfinite(E.log_likelihood)
    np.testing.assert_allclose(E.resp.sum(axis=1), 1.0, atol=1e-12)


def test_outlier_component_takes_far_voxels():
    rng = np.random.default_rng(3)
    means, cov = _random_mixture(rng, k=2)
    inliers = means[0] + rng.multivariate_normal(np.zeros(3), cov[0], 200)
    ghosts = means[0] + rng.uniform(-0.3, 0.3, (20, 3)) + 0.5
    points = np.vstack([inliers, ghosts])
    E = e_step(points, means, cov, np.log([0.49, 0.49]), outlier_log_weight=np.log(0.02),
               outlier_log_density=-np.log(0.6**3))
    assert E.outlier[200:].min() > 0.99
    assert np.median(E.outlier[:200]) < 0.01
    np.testing.assert_allclose(E.resp.sum(axis=1) + E.outlier, 1.0, atol=1e-12)


def _objective(theta, inv_lam, S):
    R = euler_to_matrix(theta)
    return -0.5 * np.trace(R @ np.diag(inv_lam) @ R.T @ S)


def test_orientation_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    theta = rng.uniform(-1.2, 1.2, (5, 3))
    inv_lam = 1.0 / rng.uniform(1e-5, 4e-4, (5, 3))
    A = rng.normal(size=(5, 3, 3)) * 0.01
    S = np.einsum("kij,klj->kil", A, A) * 100
    g = orientation_gradient(theta, inv_lam, S)
    eps = 1e-6
    for k in range(5):
        fd = [(_objective(theta[k] + eps * e, inv_lam[k], S[k]) - _objective(theta[k] - eps * e, inv_lam[k], S[k]))
              / (2 * eps) for e in np.eye(3)]
        np.testing.assert_allclose(g[k], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_paper_orientation_step_ascends_and_finds_the_scatter_axes():
    rng = np.random.default_rng(5)
    lam = np.array([[4e-4, 2.5e-5, 2.5e-5]])
    R_true = euler_to_matrix(np.array([[0.2, -0.3, 0.5]]))
    S = 80 * np.einsum("kij,kj,klj->kil", R_true, lam, R_true)  # 80 voxels' scatter of that shape
    theta0 = np.array([[0.25, -0.22, 0.42]])
    theta, iters = paper_orientation_step(theta0, 1.0 / lam, S)
    assert _objective(theta[0], 1 / lam[0], S[0]) > _objective(theta0[0], 1 / lam[0], S[0])
    axis = euler_to_matrix(theta)[0][:, 0]
    assert abs(axis @ R_true[0][:, 0]) > np.cos(np.radians(1.0))
    assert 1 <= iters[0] <= 50
    del rng


@pytest.mark.parametrize("variances", [[4e-4, 2.5e-5, 2.5e-5], [3e-4, 5e-4, 3e-5]])  # a cylinder, a box
def test_soft_solid_densities_integrate_to_one(variances):
    from estimation.gmm import box_log_densities

    lam = np.array([variances])
    R = euler_to_matrix(np.array([[0.3, -0.2, 0.7]]))
    mu = np.array([[0.1, -0.05, 0.2]])
    step = 0.0008
    axis = np.arange(-0.06, 0.06 + step / 2, step)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3) + mu
    for beta in (4.0, 6.0):
        total = np.exp(box_log_densities(grid, mu, R, lam, beta)).sum() * step**3
        assert total == pytest.approx(1.0, abs=0.01)
