"""The joint fit of a hand's proportions and its calibration frames' poses to the frames' surface points.

Unknowns: the parameters of :mod:`~estimation.calibration.parameters` (shared by all frames) and every frame's
pose (27 each). Cost: the squared signed distance of each frame's surface points to the model's surface (the union
of :mod:`~estimation.calibration.surface`'s primitives: the smallest of the points' closed-form distances to the 15
capsules and the palm ellipsoid, to first order for the ellipsoid), a Huber loss against outliers, in units of the
data's noise; plus the parameters' Gaussian prior and a weak prior holding each joint near its start (so that a
joint without data stays put). The points: a voxel image's boundary voxels (:func:`surface_points`), a depth
frame's seen points.

The solver is Levenberg-Marquardt on the normal equations, written here because the problem has the
block-arrow structure of bundle adjustment: the frames' poses couple only through the parameters, so each step
eliminates the 27 pose unknowns of every frame (a 27 x 27 solve each) and solves the parameters' Schur complement,
instead of a dense (27 F + 36)-square system; and that Schur complement, the information the data carry about the
parameters once the poses are free, is what says how well each parameter is constrained
(:class:`CalibrationResult`). The Jacobians are exact: the surface's by CasADi, the distances' in closed form.
A first pass fits the proportions' coarse shape only (a factor on each digit's lengths, one on the radii, the palm's
parameters), then every parameter: from poses tracked with the adult hand, a full first pass can let one segment
grow over its neighbour (a middle phalanx over a distal one folded inside it), a basin the coarse pass stays out
of. A parameter whose posterior standard deviation is more than :data:`UNCONSTRAINED_RATIO` of its prior's is held
at its prior value and reported unconstrained, and the rest fitted again.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from handkin.dimensions import HandDimensions
from handkin.model import HandModel

from .parameters import DIGIT_SEGMENTS, Parameters, palm_length
from .surface import N_CAPSULES, HandSurfaceModel, Primitives

__all__ = [
    "UNCONSTRAINED_RATIO",
    "CalibrationResult",
    "ParameterEstimate",
    "capsule_ends",
    "fit_calibration",
    "fit_size",
    "surface_distances",
    "surface_points",
]

log = logging.getLogger(__name__)

#: A parameter whose posterior standard deviation exceeds this fraction of its prior's has been told too little by
#: the data (less than three times the prior's information): it stays at its prior value, reported unconstrained.
UNCONSTRAINED_RATIO = 0.5
#: Standard deviation (radians) of the weak prior holding each joint angle near its start.
JOINT_PRIOR = 0.5
#: Spread (radians) of the anatomical coupling prior ``DIP = DIP_RATIO * PIP`` on the four fingers (Rijpkema and
#: Girard 1991, as :class:`estimation.ecm.ECM` ``dip_coupling``): a tenth of a radian, so that a distal segment the
#: data show poorly (a few voxels) does not fold into its middle one while that one grows over the whole finger (at
#: a quarter of a radian it still did, on rendered hands at 6 and 2.5 mm).
DIP_COUPLING = 0.1
DIP_RATIO = 2.0 / 3.0
#: The Huber loss is quadratic up to this many noise units.
HUBER = 2.0

_CACHE: dict[str, HandSurfaceModel] = {}


def _surface_model(side: str) -> HandSurfaceModel:
    if side not in _CACHE:
        _CACHE[side] = HandSurfaceModel(side)
    return _CACHE[side]


def surface_points(points: np.ndarray, voxel_size: float, max_points: int | None = None,
                   rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The two voxel layers that a voxel image's surface passes between, with where the surface lies from each.

    The inner layer is the filled voxels with an empty one among their six neighbours, the outer layer those empty
    neighbours. A voxel is filled when its centre is inside the solid, so the surface runs between the two layers:
    each inner centre lies about half a voxel inside it, each outer one half a voxel outside (the ``offsets``).
    Fitting both layers, rather than one at a fixed depth, keeps the surface midway whatever its slant across the
    lattice.

    Parameters
    ----------
    points : (N, 3) float, metres
        Voxel centres on a lattice of spacing ``voxel_size``.
    voxel_size : float, metres
    max_points : int, optional
        Keep at most this many of each layer, drawn at random (``rng``, default seeded 0).

    Returns
    -------
    points : (M, 3) float, metres
    offsets : (M,) float, metres
        Added to a point's signed distance to the surface: ``+voxel_size / 2`` for the inner layer, ``-voxel_size /
        2`` for the outer.
    """
    points = np.asarray(points, dtype=float)
    rng = rng or np.random.default_rng(0)
    base = points.min(axis=0) - 2 * voxel_size
    keys = np.round((points - base) / voxel_size).astype(np.int64)
    grid = np.zeros(tuple(keys.max(axis=0) + 3), dtype=bool)
    grid[keys[:, 0], keys[:, 1], keys[:, 2]] = True
    inner = np.zeros(len(keys), dtype=bool)
    outer = []
    for axis in range(3):
        for step in (-1, 1):
            k = keys.copy()
            k[:, axis] += step
            empty = ~grid[k[:, 0], k[:, 1], k[:, 2]]
            inner |= empty
            outer.append(k[empty])
    outer = np.unique(np.concatenate(outer), axis=0)
    layers = [points[inner], base + voxel_size * outer]
    if max_points is not None:
        layers = [p[np.sort(rng.choice(len(p), int(max_points), replace=False))] if len(p) > max_points else p
                  for p in layers]
    offsets = np.concatenate([np.full(len(layers[0]), 0.5 * voxel_size), np.full(len(layers[1]), -0.5 * voxel_size)])
    return np.concatenate(layers), offsets


def surface_distances(prims: Primitives, points: np.ndarray, gradient: bool = False):
    """Signed distance of points to the union of the surface's primitives (negative inside), and its gradient.

    Parameters
    ----------
    prims : Primitives
    points : (N, 3) float, metres
    gradient : bool

    Returns
    -------
    d : (N,) float, metres
    k : (N,) int
        The nearest primitive (0-14 the capsules, 15 the palm ellipsoid).
    grad : (N, 15) float, only with ``gradient``
        d(d)/d(the primitive's values): a capsule's (a, b, r) in its first 7 columns; the ellipsoid's (centre,
        axes column-major, semi) in all 15.
    """
    from ._kernels import primitive_distances  # one compiled pass over the points (its module says why)

    p = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
    n = len(p)
    d, k = np.empty(n), np.empty(n, dtype=np.int64)
    grad = np.empty((n, 15) if gradient else (0, 15))
    c = np.ascontiguousarray
    primitive_distances(p, c(prims.a, dtype=float), c(prims.b, dtype=float), c(prims.r, dtype=float),
                        c(prims.centre, dtype=float), c(prims.axes, dtype=float), c(prims.semi, dtype=float),
                        bool(gradient), d, k, grad)
    if not gradient:
        return d, k
    return d, k, grad


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter's calibration.

    Attributes
    ----------
    name : str
    value, prior : float, metres
    prior_sigma, sigma : float, metres
        The prior's standard deviation and the posterior's (the Schur complement's, the poses free).
    constrained : bool
        Whether the data told the parameter (``sigma <= UNCONSTRAINED_RATIO * prior_sigma``); if not, ``value`` is
        the prior's.
    held : bool
        Held at the prior by the caller (``fit_calibration(hold=...)``), not fitted.
    """

    name: str
    value: float
    prior: float
    prior_sigma: float
    sigma: float
    constrained: bool
    held: bool = False


@dataclass
class CalibrationResult:
    """What :func:`fit_calibration` found.

    Attributes
    ----------
    dimensions : HandDimensions
        The calibrated hand.
    parameters : list of ParameterEstimate
    q : (F, nq) float
        The calibration frames' poses, of the calibrated hand.
    rms : float, metres
        The points' RMS distance to the calibrated surface.
    iterations : int
    seconds : float
    start_rms : float, metres
        The same at the start.
    """

    dimensions: HandDimensions
    parameters: list[ParameterEstimate]
    q: np.ndarray
    rms: float
    iterations: int
    seconds: float
    start_rms: float
    timings: dict = field(default_factory=dict)

    def estimate(self, name: str) -> ParameterEstimate:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    @property
    def unconstrained(self) -> list[str]:
        """Names of the parameters the data did not tell (those held by the caller aside)."""
        return [p.name for p in self.parameters if not p.constrained and not p.held]

    def table(self) -> str:
        """The per-parameter table: value, prior, posterior and prior standard deviations (mm), status."""
        rows = [f"{'parameter':<24} {'value mm':>9} {'prior mm':>9} {'+- mm':>7} {'prior +-':>8}  status"]
        for p in self.parameters:
            status = "held (prior)" if p.held else "constrained" if p.constrained else "unconstrained (prior)"
            rows.append(f"{p.name:<24} {p.value * 1e3:9.2f} {p.prior * 1e3:9.2f} {p.sigma * 1e3:7.2f} "
                        f"{p.prior_sigma * 1e3:8.2f}  {status}")
        rows.append(f"{'palm_length (derived)':<24} {palm_length(self.dimensions) * 1e3:9.2f}")
        return "\n".join(rows)


class _Problem:
    """The frames' points and the cost's pieces; evaluates residuals and the reduced normal equations."""

    def __init__(self, surface: HandSurfaceModel, points: list[np.ndarray], noise: list[float],
                 offsets: list[float], params: Parameters, q_start: np.ndarray, views=None):
        self.surface = surface
        self.points = points
        self.views = list(views) if views is not None else [None] * len(points)
        self.noise = np.asarray(noise, float)
        self.offsets = offsets
        self.params = params
        self.q_start = q_start  # (F, 21) joint angles at the start
        names = surface.joint_names
        fingers = ("index", "middle", "ring", "little")
        dip = [names.index(f"{f}_dip_flexion") for f in fingers]
        pip = [names.index(f"{f}_pip_flexion") for f in fingers]
        # The joint priors as one linear residual in the 21 angles: (angles - start) / JOINT_PRIOR and the coupling.
        self._D = np.vstack([np.eye(21) / JOINT_PRIOR, np.zeros((4, 21))])
        for i, (d, p) in enumerate(zip(dip, pip, strict=True)):
            self._D[21 + i, d], self._D[21 + i, p] = 1.0 / DIP_COUPLING, -DIP_RATIO / DIP_COUPLING

    def _joint_residuals(self, X) -> np.ndarray:
        """(F, 25): every frame's joint-prior residuals (each angle from its start, then the four couplings)."""
        start = np.hstack([self.q_start / JOINT_PRIOR, np.zeros((len(X), 4))])
        return X[:, 6:] @ self._D.T - start

    def _residuals(self, theta, X, R0s, frame, gradient):
        v = self.surface.jacobian_function(theta, X[frame], R0s[frame]) if gradient else (
            self.surface.function(theta, X[frame], R0s[frame]),)
        prims = Primitives.from_vector(np.asarray(v[0]))
        out = surface_distances(prims, self.points[frame], gradient)
        r = (out[0] + self.offsets[frame]) / self.noise[frame]
        view = self.views[frame]
        if view is not None:  # the digits' tips inside every silhouette, in noise units
            r_view, G_view = view.residuals(capsule_ends(prims)[_TIP_ENDS], np.zeros(len(_TIP_ENDS)))
            r = np.concatenate([r, r_view.ravel()])
        if not gradient:
            return r, None
        k, grad = out[1], out[2]
        dv = np.hstack([np.asarray(v[1]), np.asarray(v[2])])  # (N_PRIMITIVE_VALUES, 27 + P)
        # each point's row: its distance's gradient in its nearest primitive's values, through their Jacobian
        J = np.empty((len(k), dv.shape[1]))
        for primitive in np.unique(k):
            sel = k == primitive
            if primitive < N_CAPSULES:
                J[sel] = grad[sel, :7] @ dv[7 * primitive:7 * primitive + 7]
            else:
                J[sel] = grad[sel] @ dv[7 * N_CAPSULES:]
        J /= self.noise[frame]
        if view is not None:
            d_ends = capsule_ends(prims, dv)[1][_TIP_ENDS]
            J = np.vstack([J, np.einsum("ncj,njp->ncp", G_view, d_ends).reshape(-1, dv.shape[1])])
        return r, J

    def cost(self, theta, X, R0s) -> tuple[float, float]:
        """Total cost and the points' RMS distance (metres)."""
        total, sq, n = 0.0, 0.0, 0
        for f in range(len(self.points)):
            r, _ = self._residuals(theta, X, R0s, f, False)
            total += _huber(r).sum()
            surface = r[: len(self.points[f])]  # the silhouettes' rows aside
            sq += float(np.sum((surface * self.noise[f]) ** 2))
            n += len(surface)
        total += self._prior_cost(theta, X)
        return total, float(np.sqrt(sq / max(n, 1)))

    def _prior_cost(self, theta, X) -> float:
        p = self.params
        c = float(np.sum(((theta - p.prior) / p.sigma) ** 2))
        return c + float(np.sum(self._joint_residuals(X) ** 2))

    def normal_equations(self, theta, X, R0s, basis):
        """Per frame (A_f, B_f, g_x) and the parameters' (C, C_prior, g) of the Gauss-Newton system (IRLS weights
        of the Huber loss), the prior included, in the coordinates z of the parameters' steps ``theta + basis @ z``
        (``basis`` (P, K))."""
        blocks, C, g_t = [], 0.0, 0.0
        joint_r = self._joint_residuals(X)
        for f in range(len(self.points)):
            r, J = self._residuals(theta, X, R0s, f, True)
            w = _huber_weight(r)
            Jx, Jt = J[:, :27], J[:, 27:] @ basis
            wJx, wJt = Jx * w[:, None], Jt * w[:, None]
            A = Jx.T @ wJx
            A[6:, 6:] += self._D.T @ self._D
            gx = -(wJx.T @ r)
            gx[6:] -= self._D.T @ joint_r[f]
            blocks.append((A, Jx.T @ wJt, gx))
            C = C + Jt.T @ wJt
            g_t = g_t - wJt.T @ r
        p = self.params
        C_prior = basis.T @ (basis / p.sigma[:, None] ** 2)
        g_t = g_t - basis.T @ ((theta - p.prior) / p.sigma**2)
        return blocks, C, C_prior, g_t


#: The rows of :func:`capsule_ends` that the silhouettes hold: each digit's tip (its distal capsule's far end).
#: Holding every capsule's ends and middle inside the hand's mask too shortened the SR305 open palm's proximal
#: phalanges to 0.6 of the prior's and grew its ring metacarpal to 1.3 (a real mask misses pixels along the
#: fingers' sides), while the tips alone tell where each digit ends.
_TIP_ENDS = np.array([N_CAPSULES + i for i, n in enumerate(DIGIT_SEGMENTS) if n.endswith("_distal")])


def capsule_ends(prims: Primitives, dv: np.ndarray | None = None):
    """Each digit capsule's far ends (its axis' ends moved a radius outward along it) and its axis' middle: (45,
    3), the 15 first ends, the 15 second ends, the 15 middles. With ``dv`` (N_PRIMITIVE_VALUES, K), the primitives'
    Jacobian in K variables, also theirs, (45, 3, K)."""
    axis = prims.b - prims.a
    length = np.maximum(np.linalg.norm(axis, axis=1), 1e-9)
    u = axis / length[:, None]
    ends = np.concatenate([prims.a - prims.r[:, None] * u, prims.b + prims.r[:, None] * u, 0.5 * (prims.a + prims.b)])
    if dv is None:
        return ends
    caps = dv[: 7 * N_CAPSULES].reshape(N_CAPSULES, 7, -1)
    da, db, dr = caps[:, 0:3], caps[:, 3:6], caps[:, 6]
    du = np.einsum("cij,cjp->cip", np.eye(3) - u[:, :, None] * u[:, None, :], db - da) / length[:, None, None]
    lean = u[:, :, None] * dr[:, None, :] + prims.r[:, None, None] * du  # d (r u)
    return ends, np.concatenate([da - lean, db + lean, 0.5 * (da + db)])


def _huber(r: np.ndarray) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= HUBER, r * r, 2 * HUBER * a - HUBER**2)


def _huber_weight(r: np.ndarray) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= HUBER, 1.0, HUBER / np.maximum(a, 1e-12))


def _schur(blocks, C, damping: float):
    """The parameters' reduced matrix and the per-frame factors: C - sum B^T A^-1 B, with A damped."""
    S = np.array(C, dtype=float)
    factors = []
    for A, B, gx in blocks:
        Ad = A + damping * np.diag(np.diag(A)) + 1e-12 * np.eye(27)
        AiB = np.linalg.solve(Ad, np.hstack([B, gx[:, None]]))
        S -= B.T @ AiB[:, :-1]
        factors.append((Ad, AiB))
    return S, factors


def fit_calibration(points: list[np.ndarray], q0: np.ndarray, params: Parameters, *, noise, offsets=None,
                    max_iter: int = 30, tol: float = 1e-6, theta0=None,
                    unconstrained_ratio: float = UNCONSTRAINED_RATIO, hold=(), silhouettes=None
                    ) -> CalibrationResult:
    """Fit the parameters and the frames' poses jointly (module docstring).

    Parameters
    ----------
    points : list of (N_f, 3) float, metres
        Each calibration frame's surface points (world frame).
    q0 : (F, nq) float
        Start poses, of the hand ``params.dimensions(theta0)`` (e.g. a tracker's, at the size it estimated).
    params : Parameters
        The parameters, their prior and bounds.
    noise : float or sequence of float, metres
        The points' noise (per frame): the unit of the residuals.
    offsets : sequence of float or of (N_f,) float, metres, optional
        Per frame (or per point), added to the points' signed distances: how far they lie inside the surface
        (:func:`surface_points`' layers, half a voxel either way; 0 for seen surface points, the default).
    max_iter : int
        Levenberg-Marquardt iterations (per pass).
    tol : float
        Stop when a step lowers the cost by less than this fraction.
    theta0 : (P,) float, optional
        Start values (default the prior's).
    unconstrained_ratio : float
        See :data:`UNCONSTRAINED_RATIO`.
    hold : iterable of str
        Parameters held at their prior values (reported unconstrained).
    silhouettes : sequence of (sequence of Camera, sequence of (H, W) bool or None), optional
        Per frame (None for none) its cameras and their silhouettes of the hand: each digit's tip (its distal
        capsule's axis end moved a radius outward along it) must project inside each of them, a squared penalty
        on the metric distance beyond the outline in ``noise`` units (the model-to-data term of
        :class:`estimation.multiview.SilhouetteView`). It tells what surface points cannot: where a digit ends
        when its last segment shows few points.

    Returns
    -------
    CalibrationResult

    Raises
    ------
    ValueError
        Inconsistent frame counts, a frame without points, or a non-positive noise.
    """
    from ..ecm import single_thread_blas

    with single_thread_blas():
        return _fit(points, q0, params, noise, offsets, max_iter, tol, theta0, unconstrained_ratio, hold,
                    silhouettes)


def _views(silhouettes, noise: np.ndarray, F: int) -> list | None:
    """Per frame the :class:`~estimation.multiview.SilhouetteView` of its silhouettes (model-to-data term only, at
    the frame's noise, quadratic: the fit's own Huber loss applies), or None."""
    if silhouettes is None:
        return None
    from ..multiview import SilhouetteView

    if len(silhouettes) != F:
        raise ValueError(f"need one entry of silhouettes (or None) per frame: {F} frames, {len(silhouettes)}")
    views = []
    for f, entry in enumerate(silhouettes):
        view = None
        if entry is not None:
            cameras, masks = entry
            view = SilhouetteView(cameras, masks, sigma=float(noise[f]), inset=0.0, robust=1e6, ray_weight=0.0)
        views.append(view if view is not None and view.cameras else None)
    return views


def _fit(points, q0, params, noise, offsets, max_iter, tol, theta0, unconstrained_ratio, hold,
         silhouettes=None) -> CalibrationResult:
    t_start = time.perf_counter()
    q0 = np.atleast_2d(np.asarray(q0, dtype=float))
    F = len(points)
    if F == 0 or len(q0) != F:
        raise ValueError(f"need one start pose per frame: {F} frames of points, {len(q0)} poses")
    points = [np.asarray(p, dtype=float).reshape(-1, 3) for p in points]
    if any(len(p) == 0 for p in points):
        raise ValueError("every calibration frame needs surface points")
    noise = np.broadcast_to(np.asarray(noise, float), (F,)).copy()
    if not np.all(np.isfinite(noise) & (noise > 0)):
        raise ValueError(f"noise must be positive metres, got {noise}")
    if offsets is None:
        offsets = [0.0] * F
    if len(offsets) != F:
        raise ValueError(f"need one offset (or one per point) per frame: {F} frames, {len(offsets)} offsets")
    offsets = [np.broadcast_to(np.asarray(o, float), (len(p),)) for o, p in zip(offsets, points, strict=True)]
    surface = _surface_model(params.base.side)
    theta = np.array(params.prior if theta0 is None else theta0, dtype=float)
    problem, X, R0s, lo, hi = _problem(surface, HandModel.from_dimensions(params.dimensions(theta)), q0, points,
                                       noise, offsets, params, _views(silhouettes, noise, F))

    free = np.ones(len(params), dtype=bool)
    for name in hold:
        free[params.index(name)] = False
    theta[~free] = params.prior[~free]
    cost, start_rms = problem.cost(theta, X, R0s)
    iterations = 0
    # First the proportions' coarse shape (each digit's length, the palm, one factor on the radii), then each
    # parameter: a segment the start poses place badly can otherwise settle in a basin of its own (a middle
    # phalanx grown over its distal one).
    theta, X, R0s, cost, iterations = _levenberg_marquardt(problem, theta, X, R0s, cost,
                                                           _coarse_basis(params, theta, free), lo, hi, params,
                                                           max_iter, tol)
    sigma = np.array(params.sigma)
    for _pass in range(3):
        theta, X, R0s, cost, n = _levenberg_marquardt(problem, theta, X, R0s, cost, np.eye(len(params))[:, free],
                                                      lo, hi, params, max_iter, tol)
        iterations += n
        sigma = _posterior_sigma(problem, theta, X, R0s, free, params)
        weak = free & (sigma > unconstrained_ratio * params.sigma)
        if not weak.any():
            break
        log.info("unconstrained by the data, held at the prior: %s",
                 ", ".join(n for n, w in zip(params.names, weak, strict=True) if w))
        free &= ~weak
        theta[~free] = params.prior[~free]
        cost, _ = problem.cost(theta, X, R0s)
    _, rms = problem.cost(theta, X, R0s)
    dims = params.dimensions(theta)
    hand = HandModel.from_dimensions(dims)
    q = np.array([surface.configuration(hand, X[f], R0s[f]) for f in range(F)])
    held = set(hold)
    estimates = [ParameterEstimate(n, float(theta[i]), float(params.prior[i]), float(params.sigma[i]),
                                   float(sigma[i]), bool(free[i]), n in held) for i, n in enumerate(params.names)]
    seconds = time.perf_counter() - t_start
    log.info("calibrated %d parameters on %d frames in %d iterations, %.2f s: RMS %.2f -> %.2f mm",
             int(free.sum()), F, iterations, seconds, start_rms * 1e3, rms * 1e3)
    return CalibrationResult(dims, estimates, q, rms, iterations, seconds, start_rms)


def _problem(surface, hand: HandModel, q0, points, noise, offsets, params: Parameters, views=None):
    """The least-squares problem of the frames' points about ``hand`` posed at ``q0`` (F, nq): the problem, each
    frame's surface pose X (F, 27) and palm rotation (F, 3, 3), and the joints' lower and upper limits in the
    surface model's joint order."""
    F = len(points)
    X = np.empty((F, 27))
    R0s = np.empty((F, 3, 3))
    for f in range(F):
        X[f], R0s[f] = surface.pose_of(hand, q0[f])
    problem = _Problem(surface, points, noise, offsets, params, X[:, 6:].copy(), views)
    lo = np.array([hand.joint_lower[hand.joint_names.index(n)] for n in surface.joint_names])
    hi = np.array([hand.joint_upper[hand.joint_names.index(n)] for n in surface.joint_names])
    return problem, X, R0s, lo, hi


def _coarse_basis(params: Parameters, theta: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(P, K): the coarse steps of the proportions: a factor on each digit's segment lengths, on all the radii, and
    each palm parameter (metacarpals, width, carpal length) alone; held parameters take no part."""
    from .parameters import DIGIT_SEGMENTS

    columns = []
    for digit in ("thumb", "index", "middle", "ring", "little"):
        columns.append([theta[i] if n in DIGIT_SEGMENTS and n.startswith(digit + "_") else 0.0
                        for i, n in enumerate(params.names)])
    columns.append([theta[i] if n.startswith("radius:") else 0.0 for i, n in enumerate(params.names)])
    for i, n in enumerate(params.names):
        if n not in DIGIT_SEGMENTS and not n.startswith("radius:"):
            columns.append(np.eye(len(params))[i] * 1.0)
    basis = np.array(columns, dtype=float).T * free[:, None]
    return basis[:, np.abs(basis).sum(axis=0) > 0]


def _levenberg_marquardt(problem, theta, X, R0s, cost, basis, lo, hi, params, max_iter, tol):
    import pinocchio as pin

    damping = 1.0
    n = 0
    for n in range(1, max_iter + 1):  # noqa: B007 - n is the count of iterations made
        blocks, C, C_prior, g_t = problem.normal_equations(theta, X, R0s, basis)
        improved = False
        for _ in range(8):
            S, factors = _schur(blocks, C + C_prior + damping * np.diag(np.diag(C + C_prior)), damping)
            rhs = g_t - sum(B.T @ AiB[:, -1] for (_, B, _), (_, AiB) in zip(blocks, factors, strict=True))
            d_theta = np.linalg.solve(S, rhs)
            new_theta = np.clip(theta + basis @ d_theta, params.lower, params.upper)
            new_X, new_R = X.copy(), R0s.copy()
            for f, (_, AiB) in enumerate(factors):
                dx = AiB[:, -1] - AiB[:, :-1] @ d_theta
                new_X[f, 0:3] += dx[0:3]
                new_R[f] = pin.exp3(dx[3:6]) @ R0s[f]
                new_X[f, 6:] = np.clip(X[f, 6:] + dx[6:], lo, hi)
            new_cost, _ = problem.cost(new_theta, new_X, new_R)
            if new_cost < cost:
                improved = True
                break
            damping *= 4.0
        if not improved:
            break
        gain = (cost - new_cost) / max(cost, 1e-30)
        theta, X, R0s, cost = new_theta, new_X, new_R, new_cost
        damping = max(damping / 3.0, 1e-7)
        if gain < tol:
            break
    return theta, X, R0s, cost, n


def _posterior_sigma(problem, theta, X, R0s, free, params) -> np.ndarray:
    """Each parameter's posterior standard deviation (metres): the inverse of the Schur complement (poses
    eliminated) plus the prior, the residuals' unit rescaled to their weighted RMS; the prior's for held ones."""
    blocks, C, C_prior, _ = problem.normal_equations(theta, X, R0s, np.eye(len(params))[:, free])
    r = np.concatenate([problem._residuals(theta, X, R0s, f, False)[0] for f in range(len(problem.points))])
    w = _huber_weight(r)
    scale = float(np.sum(w * r * r) / max(np.sum(w), 1e-12))  # the residuals' variance in noise units
    S, _ = _schur(blocks, C, 0.0)
    cov = np.linalg.inv(S / max(scale, 1e-12) + C_prior)
    sigma = np.array(params.sigma, dtype=float)
    sigma[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return sigma


def fit_size(points: list[np.ndarray], q0: np.ndarray, dims: HandDimensions, *, noise, offsets=None,
             max_iter: int = 20, tol: float = 1e-6) -> tuple[float, np.ndarray]:
    """The hand's overall size against ``dims``, fitted jointly with the frames' poses: :func:`fit_calibration` with
    the one parameter that scales every length and radius (no prior on it).

    Parameters
    ----------
    points, noise, offsets, max_iter, tol
        As :func:`fit_calibration`.
    q0 : (F, nq) float
        Start poses of the hand ``dims``.
    dims : HandDimensions

    Returns
    -------
    scale : float
        Multiply ``dims`` by it (:meth:`HandDimensions.scaled`).
    q : (F, nq) float
        The frames' poses, of the hand at that size.
    """
    from ..ecm import single_thread_blas

    q0 = np.atleast_2d(np.asarray(q0, dtype=float))
    F = len(points)
    if F == 0 or len(q0) != F:
        raise ValueError(f"need one start pose per frame: {F} frames of points, {len(q0)} poses")
    points = [np.asarray(p, dtype=float).reshape(-1, 3) for p in points]
    noise = np.broadcast_to(np.asarray(noise, float), (F,)).copy()
    offsets = [np.broadcast_to(np.asarray(0.0 if offsets is None else o, float), (len(p),))
               for o, p in zip(offsets if offsets is not None else [0.0] * F, points, strict=True)]
    # A prior so wide that it says nothing: the size is the data's alone.
    params = Parameters.about(dims, length_prior=10.0, radius_prior=10.0)
    params = Parameters(params.names, params.prior, params.sigma, 0.5 * params.prior, 2.0 * params.prior, dims)
    surface = _surface_model(dims.side)
    problem, X, R0s, lo, hi = _problem(surface, HandModel.from_dimensions(dims), q0, points, noise, offsets, params)
    theta = np.array(params.prior)
    with single_thread_blas():
        cost, _ = problem.cost(theta, X, R0s)
        theta, X, R0s, _, _ = _levenberg_marquardt(problem, theta, X, R0s, cost, theta[:, None], lo, hi, params,
                                                   max_iter, tol)
    scale = float(theta[0] / params.prior[0])
    sized = HandModel.from_dimensions(dims.scaled(scale))
    return scale, np.array([surface.configuration(sized, X[f], R0s[f]) for f in range(F)])
