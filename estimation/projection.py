"""The projection step of ECM: from the M-step's free components onto the kinematically valid poses.

Two projections of maximal coordinates ``x`` (16 x (mu, theta), see :meth:`HandModel.to_maximal`), both built on
:class:`handkin.constraints.Constraints`:

* :class:`NewtonProjection`, the paper's (section 4.1): Newton's method on ``C(x) = 0`` from the M-step
  estimate, each step the minimum-norm solution ``dx = -J^+ C(x)``, the pseudo-inverse dropping singular values
  below 1e-3 of the largest: the Euler chart of eq. 1 is singular at theta_y = +-90 degrees, which the bent
  fingers of the paper's sequences pass through, and a plain inverse there sends Newton far away. Units:
  positions in millimetres and angles in radians, so the paper's stopping rule "step norm < 1" means a step
  below about a millimetre; at most 10 iterations. The joint limits are not enforced (the paper does not);
  :class:`estimation.ecm.ECM` clips its fit's result into them.
* :class:`IpoptProjection`: the feasible pose closest to the M-step estimate, each segment weighted by its
  voxel count, subject to ``C(x) = 0`` and the URDF joint limits on the relative joint angles, solved by IPOPT
  (CasADi ``nlpsol``, built once, estimate and weights as parameters).

Both return q through :meth:`HandModel.from_maximal`, so the returned pose satisfies the constraints exactly
(to rounding); :attr:`ProjectionResult.residual` reports ``max |C(x)|`` of the projected maximal coordinates
before that final conversion (position rows in metres).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

from handkin.constraints import Constraints, casadi_euler_to_matrix
from handkin.model import HandModel

__all__ = ["IpoptProjection", "NewtonProjection", "ProjectionError", "ProjectionResult"]

log = logging.getLogger(__name__)


class ProjectionError(RuntimeError):
    """The projection failed (IPOPT reported no success); carries the solver's status."""

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


@dataclass
class ProjectionResult:
    """Result of a projection.

    Attributes
    ----------
    q : (nq,) the projected pose, exactly on the manifold
    x : (16, 6) the projected maximal coordinates (metres, radians)
    residual : float, max |C(x)| (metres for position rows) before the conversion to q
    iterations : int
    success : bool
    """

    q: np.ndarray
    x: np.ndarray
    residual: float
    iterations: int
    success: bool


_MM = 1000.0


class NewtonProjection:
    """The paper's Newton projection (minimum-norm steps; units mm and rad).

    Parameters
    ----------
    hand : HandModel
    step_tol : float
        Stop when the norm of the step (mm, rad) is below this; the paper's 1.
    max_iter : int
        The paper's 10.
    rcond : float
        Singular values of the scaled Jacobian below ``rcond`` times the largest are dropped.
    """

    def __init__(self, hand: HandModel, *, step_tol: float = 1.0, max_iter: int = 10, rcond: float = 1e-3,
                 constraints: Constraints | None = None):
        self.rcond = float(rcond)
        self.hand = hand
        self.step_tol = float(step_tol)
        self.max_iter = int(max_iter)
        self.constraints = constraints or Constraints(hand)
        scale = np.ones(96)
        for s in range(16):
            scale[6 * s: 6 * s + 3] = _MM
        self._scale = scale
        mm_rows = np.array([_MM if k == "position" else 1.0 for k in self.constraints.equation_kinds])
        self._row_scale = mm_rows

    def __call__(self, x_hat: np.ndarray, weights: np.ndarray | None = None) -> ProjectionResult:
        """Project (16, 6) maximal coordinates; ``weights`` is accepted for interface parity and unused."""
        x = np.asarray(x_hat, float).reshape(96).copy()
        C = self.constraints
        it = 0
        for it in range(1, self.max_iter + 1):  # noqa: B007 - the count is reported
            c = C(x) * self._row_scale  # mm for position rows
            J = C.jacobian(x) * self._row_scale[:, None] / self._scale[None, :]  # d c_mm / d x_scaled
            step = -np.linalg.lstsq(J, c, rcond=self.rcond)[0]  # minimum-norm solution of J step = -c
            x += step / self._scale
            if np.linalg.norm(step) < self.step_tol:
                break
        residual = float(np.abs(C(x)).max())
        q = self.hand.from_maximal(x)
        return ProjectionResult(q, x.reshape(16, 6), residual, it, bool(np.isfinite(residual)))


class IpoptProjection:
    """The closest valid pose within the joint limits, by IPOPT.

    Minimises ``sum_s w_s (|mu_s - mu_hat_s|^2 / sigma_p^2 + |R_s - R_hat_s|_F^2 / sigma_r^2)`` over maximal
    coordinates subject to ``C(x) = 0`` and ``lower <= angles(x) <= upper``, with ``w_s`` the segment's voxel count
    (normalised to mean 1).

    Parameters
    ----------
    hand : HandModel
    sigma_position : float, metres
        How far a centroid may move for the cost of ``sigma_rotation`` in chordal rotation distance.
    sigma_rotation : float
        Chordal distance ``|R - R_hat|_F`` (about sqrt(2) times the angle for small angles).
    tol : float
        IPOPT's tolerance on the scaled problem.
    """

    def __init__(self, hand: HandModel, *, sigma_position: float = 0.001, sigma_rotation: float = 0.05,
                 tol: float = 1e-10, max_iter: int = 100, constraints: Constraints | None = None):
        self.hand = hand
        self.constraints = constraints or Constraints(hand)
        x, c, angles = self.constraints.symbols
        p = ca.SX.sym("p", 16 * 6 + 16)  # x_hat, weights
        cost = 0
        for s in range(16):
            mu, th = x[6 * s: 6 * s + 3], x[6 * s + 3: 6 * s + 6]
            mu_hat, th_hat = p[6 * s: 6 * s + 3], p[6 * s + 3: 6 * s + 6]
            dR = casadi_euler_to_matrix(th) - casadi_euler_to_matrix(th_hat)
            w = p[96 + s]
            cost += w * (ca.sumsqr(mu - mu_hat) / sigma_position**2 + ca.sumsqr(dR) / sigma_rotation**2)
        g = ca.vertcat(c, angles)
        options = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": tol,
            "ipopt.constr_viol_tol": 1e-12,
            "ipopt.max_iter": int(max_iter),
            "ipopt.sb": "yes",
        }
        self.solver = ca.nlpsol("projection", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, options)
        n_c = self.constraints.n_equations
        self._lbg = np.concatenate([np.zeros(n_c), hand.joint_lower])
        self._ubg = np.concatenate([np.zeros(n_c), hand.joint_upper])

    def __call__(self, x_hat: np.ndarray, weights: np.ndarray | None = None, *,
                 x0: np.ndarray | None = None) -> ProjectionResult:
        """Project (16, 6) maximal coordinates ``x_hat``; ``x0`` is the starting point (default ``x_hat``)."""
        x_hat = np.asarray(x_hat, float).reshape(96)
        w = np.ones(16) if weights is None else np.asarray(weights, float).reshape(16)
        w = w / max(w.mean(), 1e-12)
        start = x_hat if x0 is None else np.asarray(x0, float).reshape(96)
        sol = self.solver(x0=start, p=np.concatenate([x_hat, w]), lbg=self._lbg, ubg=self._ubg)
        stats = self.solver.stats()
        x = np.asarray(sol["x"]).reshape(96)
        success = bool(stats["success"])
        if not success:
            log.warning("IPOPT projection did not succeed: %s", stats["return_status"])
        residual = float(np.abs(self.constraints(x)).max())
        q = self.hand.clip_to_limits(self.hand.from_maximal(x))
        return ProjectionResult(q, x.reshape(16, 6), residual, int(stats["iter_count"]), success)
