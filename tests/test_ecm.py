"""ECM: projection, joint-space M-step, the loop, and bad input."""

import warnings

import numpy as np
import pytest

from estimation.ecm import ECM, ConvergenceWarning, VoxelInputError
from estimation.gmm import e_step
from estimation.projection import IpoptProjection, NewtonProjection
from handkin import HandModel
from handkin.constraints import Constraints
from handkin.io import VoxelImage
from handkin.rotations import euler_to_matrix, geodesic_angle
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def constraints(hand):
    return Constraints(hand)


def _valid_pose(hand, rng):
    # 10 degrees inside every limit: the thumb's CMC twist spans 24 degrees
    return hand.random_configuration(rng, margin=np.radians(10), position_range=0.05)


def _displace(x, rng, mm=3.0, deg=3.0):
    x = np.array(x)
    x[:, :3] += rng.normal(scale=mm / 1000, size=(16, 3))
    x[:, 3:] += rng.normal(scale=np.radians(deg), size=(16, 3))
    return x


def _segment_errors(hand, q, q_true):
    mu, R = hand.segment_frames(q)
    mt, Rt = hand.segment_frames(q_true)
    return np.linalg.norm(mu - mt, axis=1), np.degrees(geodesic_angle(R, Rt))


@pytest.mark.parametrize("kind", ["newton", "ipopt"])
def test_projection_returns_a_valid_pose_near_the_truth(hand, constraints, kind):
    rng = np.random.default_rng(10)
    proj = NewtonProjection(hand, constraints=constraints) if kind == "newton" else IpoptProjection(
        hand, constraints=constraints)
    for _ in range(3):
        q_true = _valid_pose(hand, rng)
        x_hat = _displace(hand.to_maximal(q_true), rng)
        assert np.abs(constraints(x_hat)).max() > 1e-3  # the displaced pose is off the manifold
        res = proj(x_hat, np.ones(16))
        assert res.success
        assert np.abs(constraints(hand.to_maximal(res.q))).max() < 1e-8
        if kind == "ipopt":
            assert res.residual < 1e-8
            hand.check_limits(res.q, tol=1e-7)
        dist, ang = _segment_errors(hand, res.q, q_true)
        # Newton's minimum-norm steps in (mm, rad) count a radian like a millimetre, so they fix positions by
        # turning short segments: its orientations come back looser than IPOPT's weighted closest point.
        assert dist.max() < 0.015 and ang.max() < (35.0 if kind == "newton" else 10.0)


def test_ipopt_projection_holds_the_limits(hand, constraints):
    rng = np.random.default_rng(11)
    q = hand.neutral()
    q[hand.joint_index("index_pip_flexion")] = hand.joint_upper[hand.joint_names.index("index_pip_flexion")]
    x = hand.to_maximal(q)
    # Push the index middle phalanx further round than its PIP limit allows.
    s = hand.segment_index("index_middle")
    R = euler_to_matrix(x[s, 3:]) @ euler_to_matrix(np.array([0.0, np.radians(25), 0.0]))
    from handkin.rotations import matrix_to_euler

    x[s, 3:] = matrix_to_euler(R)
    res = IpoptProjection(hand, constraints=constraints)(x, np.ones(16))
    assert res.success
    hand.check_limits(res.q, tol=1e-7)
    del rng


def test_joint_m_step_residuals_and_jacobian(hand):
    """1/2 |r|^2 is -Q up to a constant, and the Jacobian matches finite differences on the manifold."""
    rng = np.random.default_rng(12)
    ecm = ECM(hand, prior_sigma=0.3)
    q_true = _valid_pose(hand, rng)
    image = voxelize(hand, q_true, 0.004)
    q = hand.integrate(q_true, rng.normal(scale=0.03, size=hand.nv))
    mu, R = hand.segment_frames(q)
    cov = np.einsum("sij,sj,skj->sik", R, ecm.lam, R)
    E = e_step(image.points, mu, cov, np.log(ecm.volume_weights))
    vals, vecs = np.linalg.eigh(E.scatter)
    C_half = (vecs * np.sqrt(np.clip(vals, 0, None))[:, None, :]) @ np.swapaxes(vecs, 1, 2)
    r, J = ecm._residuals(q, E, C_half, True, None)
    S = E.scatter_about(mu)
    expected = 0.5 * sum(np.trace(np.diag(1 / ecm.lam[s]) @ R[s].T @ S[s] @ R[s]) for s in range(16))
    assert 0.5 * r @ r == pytest.approx(expected, rel=1e-10)
    eps = 1e-7
    fd = np.column_stack([
        (ecm._residuals(hand.integrate(q, eps * e), E, C_half, False, None)
         - ecm._residuals(hand.integrate(q, -eps * e), E, C_half, False, None)) / (2 * eps)
        for e in np.eye(hand.nv)
    ])
    np.testing.assert_allclose(J, fd, atol=1e-5 * np.abs(fd).max())


@pytest.mark.parametrize("method", ["joint", "paper"])
def test_fit_from_a_perturbed_pose_comes_back(hand, method):
    rng = np.random.default_rng(13)
    q_true = make_sequence("wave", hand, 200)[70]
    image = voxelize(hand, q_true, 0.006)
    q0 = q_true.copy()
    for name in hand.joint_names:  # 10 degrees on every joint, within the limits
        q0[hand.joint_index(name)] += np.radians(10) * rng.choice([-1, 1])
    q0 = hand.clip_to_limits(q0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = ECM(hand, method=method, max_iter=40).fit(image, q0)
    dist, ang = _segment_errors(hand, fit.q, q_true)
    dist0, ang0 = _segment_errors(hand, q0, q_true)
    assert np.sqrt(np.mean(ang**2)) < 0.5 * np.sqrt(np.mean(ang0**2))
    limit_mm, limit_deg = (3.0, 8.0) if method == "joint" else (8.0, 25.0)
    assert np.sqrt(np.mean(dist**2)) * 1000 < limit_mm
    assert np.sqrt(np.mean(ang**2)) < limit_deg
    assert fit.constraint_residual < 1e-8
    if method == "joint":
        hand.check_limits(fit.q)
        assert np.all(np.diff(fit.log_likelihood) > -1e-6 * np.abs(fit.log_likelihood).max())


def test_result_object_and_non_convergence_warning(hand):
    q = make_sequence("fold", hand, 20)[5]
    image = voxelize(hand, q, 0.006)
    with pytest.warns(ConvergenceWarning):
        fit = ECM(hand, max_iter=1, tol=1e-12).fit(image, hand.integrate(q, np.full(hand.nv, 0.02)))
    assert "not-converged" in fit.flags and not fit.converged
    assert fit.means.shape == (16, 3) and fit.covariances.shape == (16, 3, 3) and fit.weights.shape == (16,)
    assert len(fit.log_likelihood) in (fit.n_iter, fit.n_iter + 1)  # the last E-step is skipped on a settled pose
    assert set(fit.timings) == {"e_step", "m_step", "projection"}


@pytest.mark.parametrize(
    "points, match",
    [
        (np.empty((0, 3)), "empty"),
        (np.zeros((100, 3)), "degenerate"),
        (np.full((100, 3), np.nan), "finite"),
        (np.zeros((100, 2)), r"\(N, 3\)"),
    ],
)
def test_bad_voxel_input(hand, points, match):
    with pytest.raises(VoxelInputError, match=match):
        ECM(hand).fit(points, hand.neutral())


def test_far_voxels_are_flagged(hand, caplog):
    import logging

    caplog.set_level(logging.INFO, logger="estimation.ecm")
    q = hand.neutral()
    image = voxelize(hand, hand.configuration(position=(0.5, 0.0, 0.0)), 0.006)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = ECM(hand, max_iter=2).fit(image, q)
    assert "far-from-initial" in fit.flags
    assert "mm from the initial pose" in caplog.text


def test_voxel_image_input_accepted(hand):
    q = make_sequence("fold", hand, 10)[3]
    image = voxelize(hand, q, 0.006)
    fit = ECM(hand).fit(VoxelImage(image.points, 0.006), q)
    assert fit.converged


@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_scale_is_estimated_for_a_hand_of_another_size(hand, factor):
    from handkin import HandDimensions

    other = HandModel.from_dimensions(HandDimensions.adult(scale=factor))
    q = make_sequence("fold", other, 200)[40]
    image = voxelize(other, q, 0.004)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = ECM(hand, max_iter=40).fit(image, q)
    assert fit.scale == pytest.approx(factor, abs=0.02)
    mt, _ = other.segment_frames(q)
    assert np.sqrt(np.mean(np.sum((fit.means - mt) ** 2, axis=1))) < 0.0015


def test_wrist_component_keeps_the_palm_off_the_forearm(hand):
    from handkin.stress import add_wrist_stub

    q = make_sequence("wave", hand, 200)[30]
    image = add_wrist_stub(voxelize(hand, q, 0.006), hand, q)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        with_wrist = ECM(hand).fit(image, q)
        without = ECM(hand, wrist_weight=0.0).fit(image, q)
    mt, _ = hand.segment_frames(q)
    err = [np.linalg.norm(f.means[0] - mt[0]) for f in (with_wrist, without)]
    print(f"palm centroid error with the wrist component {1000 * err[0]:.2f} mm, without {1000 * err[1]:.2f} mm")
    assert err[0] < 0.004 and err[0] < 0.5 * err[1]


def test_joint_m_step_never_leaves_the_limits(hand):
    """Voxels of a finger bent past its PIP limit: the fitted PIP stops at the limit, every joint within."""
    q_true = make_sequence("fold", hand, 200)[60]
    k = hand.joint_names.index("index_pip_flexion")
    bent = q_true.copy()
    bent[hand.joint_index("index_pip_flexion")] = hand.joint_upper[k] + np.radians(25)  # beyond the URDF limit
    image = voxelize(hand, bent, 0.004)
    q0 = bent.copy()
    q0[hand.joint_index("index_pip_flexion")] = hand.joint_upper[k] - np.radians(10)  # a nearby valid start
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        fit = ECM(hand, max_iter=40).fit(image, q0)
    hand.check_limits(fit.q, tol=1e-12)
    assert fit.q[hand.joint_index("index_pip_flexion")] == pytest.approx(hand.joint_upper[k], abs=np.radians(1))


def test_per_joint_prior_weights_its_joint(hand):
    ecm = ECM(hand, prior_sigma=0.2, joint_prior_sigma={"thumb_cmc_rotation": 0.02})
    k = hand.joint_names.index("thumb_cmc_rotation")
    assert ecm._prior_gain[k] == pytest.approx(10.0)
    assert np.all(np.delete(ecm._prior_gain, k) == 1.0)
    q_prior = hand.neutral()
    q = q_prior.copy()
    q[hand.joint_index("thumb_cmc_rotation")] += 0.01
    image = voxelize(hand, q_prior, 0.006)
    mu, R = hand.segment_frames(q_prior)
    cov = np.einsum("sij,sj,skj->sik", R, ecm.lam, R)
    E = e_step(image.points, mu, cov, np.log(ecm.volume_weights))
    r = ecm._residuals(q, E, np.zeros((16, 3, 3)), False, q_prior)
    assert r[-len(hand.joint_names) + k] == pytest.approx(0.01 / 0.02)  # (q - q_prior) / 0.02 rad


def test_dip_coupling_prior_rows_and_jacobian(hand):
    rng = np.random.default_rng(21)
    ecm = ECM(hand, dip_coupling=0.05)
    q = _valid_pose(hand, rng)
    image = voxelize(hand, q, 0.006)
    mu, R = hand.segment_frames(q)
    cov = np.einsum("sij,sj,skj->sik", R, ecm.lam, R)
    E = e_step(image.points, mu, cov, np.log(ecm.volume_weights))
    C_half = np.zeros((16, 3, 3))
    r, J = ecm._residuals(q, E, C_half, True, None)
    fingers = ("index", "middle", "ring", "little")
    expected = [(q[hand.joint_index(f"{f}_dip_flexion")] - 2 / 3 * q[hand.joint_index(f"{f}_pip_flexion")]) / 0.05
                for f in fingers]
    np.testing.assert_allclose(r[-4:], expected, atol=1e-12)
    eps = 1e-7
    fd = np.column_stack([(ecm._residuals(hand.integrate(q, eps * e), E, C_half, False, None)[-4:]
                           - ecm._residuals(hand.integrate(q, -eps * e), E, C_half, False, None)[-4:]) / (2 * eps)
                          for e in np.eye(hand.nv)])
    np.testing.assert_allclose(J[-4:], fd, atol=1e-5)


def test_paper_method_holds_the_wave_at_fine_voxels(hand):
    # At 2.5 mm the summed orientation gradient is (6 / 2.5)^3 times the paper's: unweighted, the palm's first
    # step on frame 136 reaches pi radians, a half-turn its Gaussian cannot see, and the track is lost there.
    from estimation.tracker import Tracker

    qs = make_sequence("wave", hand, 200)[130:137]
    images = [voxelize(hand, q, 0.0025) for q in qs]
    track = Tracker(hand, ECM(hand, method="paper")).track(images, qs[0])
    for k, q in enumerate(qs):
        mu, R = hand.segment_frames(q)
        dist = np.linalg.norm(track.positions[k] - mu, axis=1)
        assert dist.max() < 0.008, f"frame {130 + k}: a centroid {1000 * dist.max():.1f} mm off"
        assert np.degrees(geodesic_angle(track.rotations[k], R)).max() < 25.0, f"frame {130 + k}"


@pytest.mark.parametrize("bad", [0.0, -0.006, float("nan"), "6mm"])
def test_paper_voxel_size_must_be_positive_metres(hand, bad):
    with pytest.raises(ValueError, match="paper_voxel_size must be a positive number of metres"):
        ECM(hand, method="paper", paper_voxel_size=bad)
