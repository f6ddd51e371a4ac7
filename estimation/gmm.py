"""The Gaussian mixture over the voxels: E-step in log space, sufficient statistics, the paper's M-step.

The E-step of every estimator here returns, besides the membership weights, each component's sufficient
statistics (weighted count, first and second moments) from one matrix product ``resp.T @ features`` with the
quadratic features ``(1, x, y, z, x^2, y^2, z^2, xy, xz, yz)`` of the voxels. So the M-step's cost does not grow
with the number of voxels: the expected complete-data log-likelihood of component s at any pose is

    Q_s = -1/2 tr(Sigma_s^-1 S_s(mu_s)) - N_s/2 log det(2 pi Sigma_s),   S_s(mu) = sum_n r_ns (x_n - mu)(x_n - mu)^T

which needs only ``N_s``, ``sum r x`` and ``sum r x x^T``. Coordinates are shifted by a reference point (the
voxels' centroid) before squaring, so far-away world coordinates cost no precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handkin.rotations import euler_to_matrix, hat

__all__ = [
    "EStep",
    "box_e_step",
    "box_log_densities",
    "e_step",
    "log_densities",
    "orientation_gradient",
    "paper_orientation_step",
    "quadratic_features",
]

_LOG_2PI = np.log(2.0 * np.pi)


def quadratic_features(points: np.ndarray) -> np.ndarray:
    """(N, 10) features ``(1, x, y, z, x^2, y^2, z^2, xy, xz, yz)`` of (N, 3) points."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return np.column_stack([np.ones(len(points)), x, y, z, x * x, y * y, z * z, x * y, x * z, y * z])


def _coefficients(means: np.ndarray, precisions: np.ndarray, log_norm: np.ndarray) -> np.ndarray:
    """(10, K) so that ``quadratic_features(x) @ W`` is each component's log-density at x."""
    Pm = np.einsum("kij,kj->ki", precisions, means)
    W = np.empty((10, len(means)))
    W[0] = log_norm - 0.5 * np.einsum("ki,ki->k", means, Pm)
    W[1:4] = Pm.T
    W[4] = -0.5 * precisions[:, 0, 0]
    W[5] = -0.5 * precisions[:, 1, 1]
    W[6] = -0.5 * precisions[:, 2, 2]
    W[7] = -precisions[:, 0, 1]
    W[8] = -precisions[:, 0, 2]
    W[9] = -precisions[:, 1, 2]
    return W


def log_densities(points: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Gaussian log-densities (N, K) of (N, 3) points under K components (metres; densities per m^3)."""
    points = np.asarray(points, float)
    ref = points.mean(axis=0)
    precisions = np.linalg.inv(covariances)
    _, logdet = np.linalg.slogdet(covariances)
    W = _coefficients(means - ref, precisions, -0.5 * (3 * _LOG_2PI + logdet))
    return quadratic_features(points - ref) @ W


_LAYOUTS: dict = {}


def _solid_layout(variances: np.ndarray, beta: float, round_sections: bool):
    """Per-axis scales (K, 3), the group-sum matrices G (3K, n) and H (n, K), log-normalisers (K,) and the axis of
    each cylinder (K,) (:func:`_axial`) of the soft solids of :func:`box_log_densities`; cached, since a fit calls
    it with the same variances every time."""
    key = (variances.tobytes(), variances.shape, beta, round_sections)
    cached = _LAYOUTS.get(key)
    if cached is not None:
        return cached
    from scipy.special import gammaln

    K = len(variances)
    scale = np.sqrt(3.0 * variances)  # (K, 3) box half-widths
    # Group the three axes of each component: a cylinder's two equal radial axes form one group.
    groups = []  # (component, axes, kind)
    for s in range(K):
        v = variances[s]
        order = np.argsort(v)
        if round_sections and np.isclose(v[order[0]], v[order[1]], rtol=1e-6) and v[order[2]] > v[order[1]] * 1.01:
            radial = [int(order[0]), int(order[1])]
            scale[s, radial] = 2.0 * np.sqrt(v[radial])
            groups += [(s, [int(order[2])], "axis"), (s, radial, "disc")]
        else:
            groups += [(s, [k], "axis") for k in range(3)]
    G = np.zeros((3 * K, len(groups)))  # sums the squares of each group's axes
    H = np.zeros((len(groups), K))  # sums the groups of each component
    log_norm = np.zeros(K)
    for g, (s, axes, kind) in enumerate(groups):
        G[[3 * s + k for k in axes], g] = 1.0
        H[g, s] = 1.0
        if kind == "axis":
            log_norm[s] -= np.log(2.0 * scale[s, axes[0]]) + gammaln(1.0 + 1.0 / beta)
        else:  # integral of exp(-(rho/r)^beta) over the plane: pi r^2 Gamma(1 + 2/beta)
            log_norm[s] -= np.log(np.pi * scale[s, axes[0]] ** 2) + gammaln(1.0 + 2.0 / beta)
    if len(_LAYOUTS) > 64:  # a few hand models at most; keep the cache small all the same
        _LAYOUTS.clear()
    _LAYOUTS[key] = (scale, G, H, log_norm, _axial(G, K))
    return _LAYOUTS[key]


def box_log_densities(points: np.ndarray, means: np.ndarray, rotations: np.ndarray, variances: np.ndarray,
                      beta: float = 6.0, *, round_sections: bool = True, size: float = 1.0) -> np.ndarray:
    """Log-densities (N, K) of "soft solids": generalised normals of shape ``beta`` with each solid's extent.

    A component whose two smallest variances are equal (a segment cylinder) is a soft cylinder,
    ``exp(-|t_a / h|^beta - (rho / r)^beta)`` with the axial coordinate ``t_a``, half-length ``h = sqrt(3
    lambda_a)`` (a uniform density on ``[-h, h]`` has variance ``h^2 / 3``), the radial distance ``rho`` and
    radius ``r = 2 sqrt(lambda_r)`` (a uniform disc of radius r has variance ``r^2 / 4`` across). Any other
    component (the palm, the wrist) is a soft box, ``prod_k exp(-|t_k / h_k|^beta)`` with ``h_k = sqrt(3
    lambda_k)``. ``t = R^T (x - mu)``. So each component has its solid's extent, nearly flat inside with a sharp
    edge: beta = 2 is Gaussian-like, beta -> infinity the uniform solid. Used for the membership weights only:
    near a joint the voxels then go to the segment whose solid holds them, not half to each as with two Gaussian
    tails. ``round_sections=False`` makes every component a box (a cylinder's square section then has the
    half-width ``0.87 r``).

    Parameters
    ----------
    points : (N, 3), means : (K, 3), rotations : (K, 3, 3), variances : (K, 3) the Lambda diagonals
        Points given as float32 are taken as already centred (and ``means`` in the same centred frame).
    beta : float > 0
    size : float
        Every solid scaled by this (variances times ``size**2``); the layout of the solids, computed once per set of
        variances and cached, is shared by all sizes.
    """
    K = len(means)
    scale, G, H, log_norm, _ = _solid_layout(np.asarray(variances, float), float(beta), bool(round_sections))
    if size != 1.0:
        scale = scale * size
        log_norm = log_norm - 3.0 * np.log(size)
    # t_k / scale_k for every voxel and component axis in one product: columns (s, k) of R_s e_k / scale_sk.
    # In single precision about the voxels' centroid (a micrometre at 10 cm; these densities only share the voxels
    # out): half the bytes, half the time of the products that dominate the E-step.
    A = (rotations / scale[:, None, :]).transpose(1, 0, 2).reshape(3, 3 * K)
    if points.dtype == np.float32:  # already centred and cast by the caller, once per fit
        ref = np.zeros(3)
    else:
        ref = points.mean(axis=0)
        points = (points - ref).astype(np.float32)
    T = points @ A.astype(np.float32)
    T -= np.einsum("sj,sjk->sk", means - ref, rotations / scale[:, None, :]).reshape(-1).astype(np.float32)
    np.multiply(T, T, out=T)  # squares
    # Matrix products sum over the short axes (much faster than reductions); (sum of squares)^(beta/2) per group.
    S = T @ G.astype(np.float32)
    if float(beta) == 4.0:  # the default: a squaring beats a general power several times over
        np.multiply(S, S, out=S)
    else:
        np.power(S, beta / 2.0, out=S)
    out = (S @ H.astype(np.float32)).astype(np.float64)
    out *= -1.0
    out += log_norm
    return out


@dataclass
class EStep:
    """Result of an E-step.

    Attributes
    ----------
    resp : (N, K) float or None
        Membership weights of the K components (rows sum to 1 minus the outlier share); None when the E-step did
        not keep them (:func:`box_e_step`).
    log_likelihood : float
        ``sum_n log sum_k alpha_k p_k(x_n)`` (outlier component included when used).
    counts : (K,) float
        ``N_s = sum_n r_ns``.
    means : (K, 3) float, metres
        Weighted means ``sum r x / N_s`` (the closed-form M-step for mu; the reference point added back).
    scatter : (K, 3, 3) float, m^2
        Weighted covariance about those means, ``sum r (x - m)(x - m)^T / N_s``.
    outlier : (N,) float or None
        Membership weight of the uniform outlier component.
    """

    resp: np.ndarray
    log_likelihood: float
    counts: np.ndarray
    means: np.ndarray
    scatter: np.ndarray
    outlier: np.ndarray | None = None

    def scatter_about(self, mu: np.ndarray) -> np.ndarray:
        """``S_s(mu_s) = sum_n r_ns (x_n - mu_s)(x_n - mu_s)^T`` (K, 3, 3) for other centres mu (K, 3)."""
        d = self.means - mu
        return self.counts[:, None, None] * (self.scatter + d[:, :, None] * d[:, None, :])


def e_step(points: np.ndarray, means: np.ndarray, covariances: np.ndarray, log_weights: np.ndarray, *,
           outlier_log_weight: float | None = None, outlier_log_density: float | None = None,
           features: np.ndarray | None = None, reference: np.ndarray | None = None,
           log_dens: np.ndarray | None = None) -> EStep:
    """E-step in log space (stable for voxels far from every component).

    Parameters
    ----------
    points : (N, 3) float, metres
    means : (K, 3), covariances : (K, 3, 3)
    log_weights : (K,) log priors alpha (they need not sum to 1 when an outlier component takes a share)
    outlier_log_weight, outlier_log_density : float, optional
        A uniform outlier component: log of its prior and of its density (per m^3).
    features, reference : optional
        ``quadratic_features(points - reference)`` and ``reference``, when the caller caches them across
        iterations (the voxels do not change within a frame).
    log_dens : (N, K), optional
        Component log-densities to use for the membership weights instead of the Gaussians' (e.g.
        :func:`box_log_densities`); the sufficient statistics are the same either way.
    """
    if reference is None:
        reference = points.mean(axis=0)
    if features is None:
        features = quadratic_features(points - reference)
    if log_dens is None:
        precisions = np.linalg.inv(covariances)
        _, logdet = np.linalg.slogdet(covariances)
        W = _coefficients(means - reference, precisions, -0.5 * (3 * _LOG_2PI + logdet))
        log_dens = features @ W
    log_p = log_dens + log_weights
    top = log_p.max(axis=1, keepdims=True)
    log_p -= top
    np.maximum(log_p, -700.0, out=log_p)  # exp below about -708 is subnormal and many times slower; 1e-304 is 0 here
    ones = np.ones(log_p.shape[1])
    if outlier_log_weight is not None:
        lo = outlier_log_weight + outlier_log_density
        shift = np.maximum(0.0, lo - top)  # so that neither the components nor the outlier overflow
        log_p -= shift
        top = top + shift
        resp = np.exp(log_p)
        eo = np.exp(np.maximum(lo - top[:, 0], -700.0))
        total = resp @ ones + eo
        resp *= (1.0 / total)[:, None]
        outlier = eo / total
    else:
        resp = np.exp(log_p)
        total = resp @ ones
        resp *= (1.0 / total)[:, None]
        outlier = None
    log_likelihood = float(np.sum(np.log(total) + top[:, 0]))
    stats = resp.T @ features  # (K, 10): counts, first and second moments, all from one product
    counts, m, scatter = _moments(stats)
    return EStep(resp, log_likelihood, counts, m + reference, scatter, outlier)


def _moments(stats: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counts (K,), means (K, 3) and scatters (K, 3, 3) about those means from (K, 10) weighted sums of the
    quadratic features."""
    counts = stats[:, 0]
    safe = np.maximum(counts, 1e-12)
    m = stats[:, 1:4] / safe[:, None]
    second = np.empty((len(counts), 3, 3))
    second[:, 0, 0], second[:, 1, 1], second[:, 2, 2] = stats[:, 4], stats[:, 5], stats[:, 6]
    second[:, 0, 1] = second[:, 1, 0] = stats[:, 7]
    second[:, 0, 2] = second[:, 2, 0] = stats[:, 8]
    second[:, 1, 2] = second[:, 2, 1] = stats[:, 9]
    scatter = second / safe[:, None, None] - m[:, :, None] * m[:, None, :]
    return counts, m, scatter


def _axial(G: np.ndarray, K: int) -> np.ndarray:
    """(K,) int: the axis of each soft cylinder of a layout's group matrix G (3K, groups), -1 for a soft box."""
    group = G.argmax(axis=1).reshape(K, 3)
    axial = np.full(K, -1, dtype=np.int64)
    for s in range(K):
        alone = [k for k in range(3) if np.count_nonzero(group[s] == group[s, k]) == 1]
        if len(alone) == 1:  # one axis alone, the other two summed: a cylinder
            axial[s] = alone[0]
    return axial


def box_e_step(points: np.ndarray, means: np.ndarray, rotations: np.ndarray, variances: np.ndarray,
               log_weights: np.ndarray, beta: float = 6.0, *, size: float = 1.0, round_sections: bool = True,
               outlier_log_weight: float | None = None, outlier_log_density: float | None = None,
               n_stats: int | None = None, reference: np.ndarray | None = None,
               centred: np.ndarray | None = None) -> EStep:
    """The E-step with the soft-solid densities of :func:`box_log_densities`, in one compiled pass.

    The same as ``e_step(points, ..., log_dens=box_log_densities(points, means, rotations, variances, beta,
    size=size))`` but for rounding (float64 here, float32 there) and the weights below 1e-30 of a voxel's
    largest, which are 0 here (:func:`estimation._fit_kernels.box_e_step` says why it is compiled). The membership
    weights are not kept: ``resp`` is None.

    Parameters
    ----------
    points : (N, 3) float, metres
    means : (K, 3), rotations : (K, 3, 3), variances : (K, 3) the Lambda diagonals, metres
    log_weights : (K,) log priors
    beta, size, round_sections : as :func:`box_log_densities`
    outlier_log_weight, outlier_log_density : float, optional, as :func:`e_step`
    n_stats : int, optional
        Statistics of the first ``n_stats`` components only (the others take part in the weights), default all.
    reference : (3,), optional
        The point the quadratic statistics are taken about (default the voxels' centroid).
    centred : (3, N) float64, optional
        ``(points - reference).T`` (C-contiguous), when the caller keeps it across iterations.

    Returns
    -------
    EStep with ``resp`` None and ``outlier`` None.
    """
    from ._fit_kernels import box_e_step as kernel

    if reference is None:
        reference = points.mean(axis=0)
    if centred is None:
        centred = np.ascontiguousarray((np.asarray(points, dtype=float) - reference).T)
    K = len(means)
    n_stats = K if n_stats is None else int(n_stats)
    if not 0 < n_stats <= K:
        raise ValueError(f"n_stats must be in [1, {K}], got {n_stats}")
    scale, _, _, log_norm, axial = _solid_layout(np.asarray(variances, float), float(beta), bool(round_sections))
    if size != 1.0:
        scale = scale * size
        log_norm = log_norm - 3.0 * np.log(size)
    axes = rotations / scale[:, None, :]  # (K, 3, 3): columns R_s e_k / h_sk
    A = np.ascontiguousarray(axes.transpose(0, 2, 1).reshape(3 * K, 3))
    offset = np.einsum("sj,sjk->sk", means - reference, axes).reshape(-1)
    has_outlier = outlier_log_weight is not None
    lo = float(outlier_log_weight + outlier_log_density) if has_outlier else 0.0
    stats = np.empty((n_stats, 10))
    log_likelihood = kernel(centred, A, offset, axial, log_norm, np.asarray(log_weights, dtype=float),
                            0.5 * float(beta), lo, has_outlier, stats)
    counts, m, scatter = _moments(stats)
    return EStep(None, float(log_likelihood), counts, m + reference, scatter)


_E = np.eye(3)


def orientation_gradient(theta: np.ndarray, inv_lambda: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Gradient of the expected log-likelihood with respect to each component's Euler angles.

    ``L_s(theta) = -1/2 tr(R Lambda^-1 R^T S_s)`` with ``R = Rz Ry Rx`` (eq. 1) and S_s the scatter about the
    updated mean, so ``dL/dtheta_k = -tr(dR/dtheta_k Lambda^-1 R^T S_s)`` (R Lambda^-1 R^T is symmetric), with
    ``dR/dtheta_x = Rz Ry [e_x] Rx``, ``dR/dtheta_y = Rz [e_y] Ry Rx``, ``dR/dtheta_z = [e_z] Rz Ry Rx``. This is
    eq. 5 of the paper derived again: as printed, eq. 5 uses Lambda for Lambda^-1 and drops the sign and the trace
    over voxels. The log-likelihood is a sum over voxels of Mahalanobis terms, so the gradient is dimensionless
    (per radian) whatever the length unit, and grows with the number of voxels in the component.

    Parameters
    ----------
    theta : (K, 3) radians
    inv_lambda : (K, 3) 1 / Lambda diagonal (any length unit, the same as S)
    S : (K, 3, 3) scatter matrices ``sum r (x - mu)(x - mu)^T``

    Returns
    -------
    (K, 3) float
    """
    tx, ty, tz = theta[:, 0], theta[:, 1], theta[:, 2]
    Rx = euler_to_matrix(np.column_stack([tx, 0 * tx, 0 * tx]))
    Ry = euler_to_matrix(np.column_stack([0 * ty, ty, 0 * ty]))
    Rz = euler_to_matrix(np.column_stack([0 * tz, 0 * tz, tz]))
    R = Rz @ Ry @ Rx
    A = (inv_lambda[:, :, None] * np.swapaxes(R, 1, 2)) @ S  # Lambda^-1 R^T S
    dRx = Rz @ Ry @ hat(_E[0]) @ Rx
    dRy = Rz @ hat(_E[1]) @ Ry @ Rx
    dRz = hat(_E[2]) @ R
    return -np.stack([np.einsum("kij,kji->k", dR, A) for dR in (dRx, dRy, dRz)], axis=1)


def _orientation_objective(theta: np.ndarray, inv_lambda: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``L_s = -1/2 tr(R Lambda^-1 R^T S_s)`` per component (K,)."""
    R = euler_to_matrix(theta)
    return -0.5 * np.einsum("kij,kj,klj,kli->k", R, inv_lambda, R, S)


def paper_orientation_step(theta: np.ndarray, inv_lambda: np.ndarray, S: np.ndarray, *, step: float = 0.0005,
                           gradient_tol: float = 0.25, max_iter: int = 50,
                           safeguard: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The paper's M-step for orientation: steepest ascent on L_s for every component at once (eq. 4).

    Each component stops on its own when its gradient norm falls below ``gradient_tol`` or after ``max_iter``
    steps. Eq. 4 prints ``theta - 0.0005 grad``, descent on a likelihood; we ascend, which is what maximises it.
    The step (radians per unit of the dimensionless summed gradient) and the tolerance are meaningful at the
    paper's voxel counts (6 mm voxels, tens to hundreds per segment); at other voxel sizes, pass S weighted by each
    voxel's volume in 6 mm voxels (as :class:`estimation.ecm.ECM` does). The fixed step is stable only while
    ``step * N_s * lambda_max / lambda_min < 2``; our palm at 6 mm (about 540 voxels, lambda ratio about 22)
    breaks that and would oscillate away. With ``safeguard`` (default) a step that lowers L_s is refused and that
    component's step halved, the textbook safeguard of steepest ascent; ``safeguard=False`` is eq. 4 verbatim.

    Returns
    -------
    theta : (K, 3) radians
    iterations : (K,) int, steps taken per component
    """
    theta = np.array(theta, dtype=float)
    steps = np.full(len(theta), float(step))
    active = np.ones(len(theta), bool)
    iterations = np.zeros(len(theta), int)
    value = _orientation_objective(theta, inv_lambda, S) if safeguard else None
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        g = orientation_gradient(theta[idx], inv_lambda[idx], S[idx])
        small = np.linalg.norm(g, axis=1) < gradient_tol
        active[idx[small]] = False
        idx, g = idx[~small], g[~small]
        if len(idx) == 0:
            break
        candidate = theta[idx] + steps[idx, None] * g
        iterations[idx] += 1
        if safeguard:
            new_value = _orientation_objective(candidate, inv_lambda[idx], S[idx])
            better = new_value >= value[idx]
            theta[idx[better]] = candidate[better]
            value[idx[better]] = new_value[better]
            steps[idx[~better]] *= 0.5
        else:
            theta[idx] = candidate
    return theta, iterations
