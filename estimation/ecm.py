"""Expectation-Constrained Maximization: the kinematically constrained Gaussian mixture fitted to a voxel image.

The loop lives once, in :meth:`ECM.fit`; the two methods differ in their M-step and projection hooks:

``method="paper"`` (Cheng & Trivedi, sections 3-4)
    E-step; closed-form priors alpha and means mu; orientations theta by steepest ascent with Lambda fixed
    (eq. 4, :func:`estimation.gmm.paper_orientation_step`); then the projection onto valid poses, Newton on
    C(Theta) = 0 (the paper's) or IPOPT with the joint limits. Terminates when the log-likelihood changes by less
    than 1 or after 20 iterations.

``method="joint"`` (default; beyond the paper)
    The M-step maximises the expected complete-data log-likelihood directly over the 27 joint-space coordinates q
    within the joint limits (the paper's suggested fix, "constrained optimization in the M-Step ... to limit the
    range of angles at the joints"), so every iterate is a valid pose and no projection is needed. It is a
    bounded Levenberg-Marquardt on the residuals whose squares sum to ``sum_s 1/2 tr(Lambda_s^-1 R_s^T S_s R_s)``,
    with Pinocchio's frame Jacobians; it needs only each segment's sufficient statistics, so its cost does not
    grow with the voxels. Options: fixed priors from the segments' volumes, a uniform outlier component, a
    temporal prior toward a predicted pose.

Non-convergence is a :class:`ConvergenceWarning`, never an exception.
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from handkin.constraints import Constraints
from handkin.io import VoxelImage
from handkin.model import HandModel
from handkin.rotations import euler_to_matrix

from ._fit_frames import FitFrames
from ._fit_kernels import largest_motion, mixture_residuals, place_points, point_rows, rotate_rows
from .gmm import box_e_step, e_step, paper_orientation_step, quadratic_features
from .projection import IpoptProjection, NewtonProjection

__all__ = ["ECM", "ConvergenceWarning", "FitResult", "VoxelInputError"]

log = logging.getLogger(__name__)


_blas = threading.local()


@contextmanager
def single_thread_blas():
    """A context in which BLAS runs on one thread.

    Every product here is tall and thin ((N, 3) @ (3, 48), (N, 48) @ (48, 16), (16, N) @ (N, 10)): on the
    2-core machines this project runs on, OpenBLAS's threads cost more to wake than they save, and with another
    process on the other core they make such products ten times slower (measured: 0.7 ms on one thread against
    8 ms on two for 15,000 voxels). Nested uses cost nothing: threadpoolctl's limit takes about 2 ms to set, as
    much as a whole fit of a small voxel image, so only the outermost one sets it.
    """
    if getattr(_blas, "held", False):
        yield
        return
    from threadpoolctl import threadpool_limits

    _blas.held = True
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        _blas.held = False


class ConvergenceWarning(UserWarning):
    """ECM stopped at its iteration limit before the log-likelihood settled."""


class VoxelInputError(ValueError):
    """A voxel image the estimator cannot use (empty, degenerate, non-finite)."""


@dataclass
class FitResult:
    """The fitted pose of one voxel image.

    Attributes
    ----------
    q : (nq,) pose (Pinocchio order)
    means : (16, 3) metres, covariances : (16, 3, 3) m^2, weights : (16,) priors alpha
    log_likelihood : (n_iter + 1,) or (n_iter,) trace, the first entry at the initial pose (one entry fewer when
        the fit stopped on a settled pose, ``pose_tol``, without the confirming E-step)
    n_iter : int, M-steps performed
    converged : bool
    constraint_residual : float
        max |C(to_maximal(q))| (metres for position rows): 0 to rounding for the joint method and after
        ``from_maximal`` for the paper's.
    flags : set of str
        "not-converged", "projection-failed", "nan-likelihood", "far-from-initial".
    timings : dict of seconds spent in "e_step", "m_step", "projection"
    scale : float
        The hand's estimated size relative to the model (1 unless ``estimate_scale``); ``means`` and
        ``covariances`` include it, q does not (joint angles and the wrist's pose are size-free).
    view_cost : float
        The model-to-data cost of a ``view`` (:class:`estimation.depth.DepthView`) at q, 0 without one; compare
        fits by :attr:`score`.
    """

    q: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    weights: np.ndarray
    log_likelihood: np.ndarray
    n_iter: int
    converged: bool
    constraint_residual: float
    flags: set = field(default_factory=set)
    timings: dict = field(default_factory=dict)
    scale: float = 1.0
    view_cost: float = 0.0

    @property
    def score(self) -> float:
        """The number fits of one voxel image are ranked by: the final log-likelihood minus ``view_cost``."""
        return float(self.log_likelihood[-1]) - self.view_cost

    @property
    def failed(self) -> bool:
        """True when the fit is unusable (NaN likelihood or failed projection)."""
        return bool(self.flags & {"projection-failed", "nan-likelihood"})


def _points_of(image) -> np.ndarray:
    points = image.points if isinstance(image, VoxelImage) else np.asarray(image, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise VoxelInputError(f"voxels must be (N, 3) float metres, got shape {points.shape}")
    if len(points) == 0:
        raise VoxelInputError("the voxel image is empty: nothing to fit")
    if not np.all(np.isfinite(points)):
        raise VoxelInputError("voxel coordinates must be finite, got NaN or inf")
    if len(points) < 16 or np.ptp(points, axis=0).max() <= 0:
        raise VoxelInputError(f"the voxel image is degenerate ({len(points)} voxels spanning "
                              f"{np.ptp(points, axis=0).max():.3g} m): 16 components need a spread-out volume")
    return points


class ECM:
    """Fit the hand's constrained Gaussian mixture to voxel images.

    Parameters
    ----------
    hand : HandModel
    method : {"joint", "paper"}
        The joint-space M-step within the joint limits (default), or the paper's M-step and projection.
    projection : {"newton", "ipopt"}
        The paper method's projection step.
    max_iter : int
        ECM iterations (the paper: 20).
    tol : float
        Stop when the log-likelihood changes by less than this (the paper: 1; a sum over voxels, so its scale
        grows with their number).
    update_weights : bool
        Re-estimate the priors alpha in closed form (the paper) or keep them at the segments' volume shares.
    outlier_weight : float
        Prior of a uniform outlier component over the voxels' bounding box (0: none).
    paper_step, paper_gradient_tol, paper_gradient_iter :
        The paper's steepest ascent for orientation: step 0.0005, stop at gradient norm 0.25 or 50 iterations.
    paper_voxel_size : float or None, metres
        The voxel size that ``paper_step`` and ``paper_gradient_tol`` are meant for (the paper's synthetic 6 mm).
        The orientation objective is a sum over voxels, so each voxel counts ``(voxel_size / paper_voxel_size)^3``
        in it: a volume, not a voxel count, and the step turns a component as far at any voxel size (a bare
        array's voxels count 1). None: the plain sum (with ``paper_safeguard=False``, eq. 4 verbatim).
    paper_safeguard : bool
        Refuse an orientation step that lowers the objective and halve that component's step
        (:func:`estimation.gmm.paper_orientation_step`); False: the paper's fixed step.
    newton_step_tol, newton_max_iter :
        The paper's Newton projection: step norm (mm, rad) below 1 or 10 iterations.
    lm_iter : int
        Levenberg-Marquardt iterations per M-step of the joint method.
    prior_sigma : float, None or "auto", radians
        Joint method: a Gaussian prior of this spread on each joint angle around the prior pose handed to
        :meth:`fit` (the tracker passes the previous frame's pose); None for no prior. "auto": 0.2 rad for the
        joint method (it holds the twist of the thumb, which the round cylinders cannot show, and barely biases
        what the voxels do show), none for the paper's.
    membership : {"auto", "gaussian", "box"}
        The densities of the E-step's membership weights: the Gaussians themselves, or soft boxes of the same
        second moments (:func:`estimation.gmm.box_log_densities`), which hand the voxels near a joint to the
        segment whose solid holds them. "auto": box for the joint method, Gaussian (the paper's) for the paper's.
    box_beta : float
        Edge sharpness of the soft boxes (2 is Gaussian-like); 4 fits the paper's sequences best as a whole.
    wrist_weight : float or "auto"
        Prior of a wrist component (a soft box behind the palm that takes the forearm's voxels and is not fitted);
        "auto": 0.5 with box membership, else 0 (none): it holds a forearm joined to the palm and barely moves
        the fit of a hand without one. The single-view depth path uses 0.2 (:data:`estimation.depth.WRIST_WEIGHT`).
    locked_joints : tuple of str or "auto"
        Joint method: URDF joints held at their initial value (the previous frame's when tracking), e.g.
        ``("thumb_cmc_rotation",)`` for the 2-DOF thumb CMC the paper suggests (section 5). "auto": none: holding
        the twist helps sequences whose thumb never twists and costs those whose thumb does (the fist-and-pinch
        stress row), so the twist prior of ``joint_prior_sigma`` holds it instead.
    joint_prior_sigma : dict of str -> float, or "auto", radians
        Per-joint spreads of the temporal prior replacing ``prior_sigma`` for those joints. "auto" for the joint
        method: ``{"thumb_cmc_rotation": 0.02}``: the thumb's twist about its own axis, which round cylinders
        show only through the bending plane of the thumb's MCP and IP, may move about a degree a frame, so that
        it does not drift while the thumb is straight.
    pose_tol : float, None or "auto", metres
        Joint method: also stop once an M-step moves no centroid (nor, by its rotation, a point 5 cm away) by more
        than this; it saves the E-steps that would only confirm convergence. "auto": a 25th of the voxel size for
        the joint method (0.24 mm at 6 mm, 0.1 mm at 2.5 mm; tighter gains next to nothing for more time), None
        (the paper's likelihood rule alone) for the paper's.
    dip_coupling : float or None, radians
        Joint method: a prior ``DIP = dip_ratio * PIP`` of this spread on the four fingers, the anatomical coupling
        of the two joints (the DIP follows about two thirds of the PIP in free motion; Rijpkema and Girard 1991,
        "Computer animation of knowledge-based human grasping", SIGGRAPH). Off by default: on the synthetic
        sequences it would earn accuracy for free, and the PIP-DIP stress sequence shows it cannot; it is for
        data that show the distal segments poorly (single-view depth).
    dip_ratio : float
        The DIP's share of the PIP in that prior.
    scale_from : {"centroids", "likelihood"}
        How the scale is estimated: weighted least squares of the component centroids about the wrist (default;
        more robust to ghost voxels on the surface, which widen the segments but barely move their centroids), or
        the closed-form maximum of the expected log-likelihood, spreads included.
    estimate_scale : bool, optional
        Joint method: also estimate the hand's overall size (uniform scale about the wrist) in closed form after
        each M-step (:meth:`_update_scale`), for hands larger or smaller than the model. Default: on for the joint
        method: a hand 10 % off the model's size is otherwise lost, at a small price where the hand is the
        model's size.

    The measurements behind these defaults are in ``docs/benchmarks.md`` ("Why the defaults: the ECM options").
    """

    def __init__(self, hand: HandModel, *, method: str = "joint", projection: str = "newton", max_iter: int = 20,
                 tol: float = 1.0, update_weights: bool | None = None, outlier_weight: float = 0.0,
                 paper_step: float = 0.0005, paper_gradient_tol: float = 0.25, paper_gradient_iter: int = 50,
                 paper_voxel_size: float | None = 0.006, paper_safeguard: bool = True,
                 newton_step_tol: float = 1.0, newton_max_iter: int = 10, lm_iter: int = 3,
                 prior_sigma: float | None | str = "auto", far_threshold: float = 0.05, membership: str = "auto",
                 box_beta: float = 4.0, wrist_weight: float | str = "auto", estimate_scale: bool | None = None,
                 locked_joints: tuple[str, ...] | str = "auto", pose_tol: float | str = "auto",
                 scale_from: str = "centroids", joint_prior_sigma: dict | str | None = "auto",
                 dip_coupling: float | None = None, dip_ratio: float = 2.0 / 3.0):
        if method not in ("joint", "paper"):
            raise ValueError(f"method must be 'joint' or 'paper', got {method!r}")
        if projection not in ("newton", "ipopt"):
            raise ValueError(f"projection must be 'newton' or 'ipopt', got {projection!r}")
        if not 0.0 <= outlier_weight < 1.0:
            raise ValueError(f"outlier_weight must be in [0, 1), got {outlier_weight!r}")
        if membership == "auto":
            membership = "box" if method == "joint" else "gaussian"
        if isinstance(prior_sigma, str):
            if prior_sigma != "auto":
                raise ValueError(f"prior_sigma must be a number of radians, None or 'auto', got {prior_sigma!r}")
            prior_sigma = 0.2 if method == "joint" else None
        if membership not in ("gaussian", "box"):
            raise ValueError(f"membership must be 'gaussian' or 'box', got {membership!r}")
        self.membership = membership
        self.box_beta = float(box_beta)
        self.hand = hand
        self.method = method
        self.projection_name = projection
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.update_weights = (method == "paper") if update_weights is None else bool(update_weights)
        self.outlier_weight = float(outlier_weight)
        self.paper_step, self.paper_gradient_tol = float(paper_step), float(paper_gradient_tol)
        self.paper_gradient_iter = int(paper_gradient_iter)
        if paper_voxel_size is not None and not (isinstance(paper_voxel_size, (int, float))
                                                 and np.isfinite(paper_voxel_size) and paper_voxel_size > 0):
            raise ValueError(f"paper_voxel_size must be a positive number of metres or None, got {paper_voxel_size!r}")
        self.paper_voxel_size = None if paper_voxel_size is None else float(paper_voxel_size)
        self.paper_safeguard = bool(paper_safeguard)
        self.lm_iter = int(lm_iter)
        self.prior_sigma = prior_sigma
        self.far_threshold = float(far_threshold)
        self.lam = hand.component_variances  # (16, 3) Lambda diagonals, m^2
        volumes = np.zeros(16)
        for s in hand.solids:
            volumes[s.segment] += np.pi * s.radius**2 * s.length
        self.volume_weights = volumes / volumes.sum()
        # The wrist component: what the paper calls "wrist mass", voxels of the forearm joined to the palm. It takes
        # part in the membership weights only (no M-step), as a soft box behind the wrist centre along the
        # forearm, from 1 to 7 palm-cylinder radii (11 to 76 mm) back, 0.7 hand breadths wide, 3 radii thick. Starting
        # it at the wrist centre instead let its soft edge take the heel of the palm (2.5 mm wave: 0.33 mm RMS
        # against 0.15 mm).
        carpal = hand.description.link("palm").collisions[0]
        rp, breadth = carpal.radius, carpal.length
        self._wrist_centre = np.array([-4.0 * rp, 0.0, 0.0])
        self._wrist_var = np.array([3.0 * rp, 0.35 * breadth, 1.5 * rp]) ** 2 / 3.0
        if wrist_weight == "auto":
            wrist_weight = 0.5 if (method == "joint" and membership == "box") else 0.0
        if not 0.0 <= float(wrist_weight) < 1.0:
            raise ValueError(f"wrist_weight must be in [0, 1), got {wrist_weight!r}")
        if wrist_weight and membership != "box":
            raise ValueError("the wrist component needs membership='box'")
        self.wrist_weight = float(wrist_weight)
        self._lam_with_wrist = np.vstack([self.lam, self._wrist_var])
        if estimate_scale is None:
            estimate_scale = method == "joint"
        if estimate_scale and method != "joint":
            raise ValueError("estimate_scale needs method='joint'")
        self.estimate_scale = bool(estimate_scale)
        if isinstance(locked_joints, str):
            if locked_joints != "auto":
                raise ValueError(f"locked_joints must be a tuple of joint names or 'auto', got {locked_joints!r}")
            locked_joints = ()
        self.locked_joints = tuple(locked_joints)
        if scale_from not in ("centroids", "likelihood"):
            raise ValueError(f"scale_from must be 'centroids' or 'likelihood', got {scale_from!r}")
        self.scale_from = scale_from

        if isinstance(joint_prior_sigma, str):
            if joint_prior_sigma != "auto":
                raise ValueError(f"joint_prior_sigma must be a dict, None or 'auto', got {joint_prior_sigma!r}")
            joint_prior_sigma = {"thumb_cmc_rotation": 0.02} if method == "joint" else None
        inv = np.ones(len(hand.joint_names))
        for name, sigma in (joint_prior_sigma or {}).items():
            inv[hand.joint_names.index(name) if name in hand.joint_names else hand.joint_index(name)] = (
                (prior_sigma or 1.0) / float(sigma))
        self._prior_gain = inv
        self.dip_coupling, self.dip_ratio = dip_coupling, float(dip_ratio)
        self._coupling = None
        if dip_coupling:
            fingers = ("index", "middle", "ring", "little")
            self._coupling = (
                np.array([hand.joint_index(f"{f}_dip_flexion") for f in fingers]),
                np.array([hand.joint_index(f"{f}_pip_flexion") for f in fingers]),
                np.array([hand.velocity_index(f"{f}_dip_flexion") for f in fingers]),
                np.array([hand.velocity_index(f"{f}_pip_flexion") for f in fingers]),
            )
        if isinstance(pose_tol, str):
            if pose_tol != "auto":
                raise ValueError(f"pose_tol must be a number of metres, None or 'auto', got {pose_tol!r}")
            pose_tol = "voxel" if method == "joint" else None
        self.pose_tol = pose_tol
        self._free = np.ones(hand.nv, bool)
        for name in self.locked_joints:
            self._free[hand.velocity_index(name)] = False
        self._projection = None
        if method == "paper":
            if projection == "newton":
                self._projection = NewtonProjection(hand, step_tol=newton_step_tol, max_iter=newton_max_iter)
            else:
                self._projection = IpoptProjection(hand)
        #: The paper's constraint equations, to report each fit's residual.
        self.constraints = self._projection.constraints if self._projection is not None else Constraints(hand)
        joint_v = np.array([hand.velocity_index(n) for n in hand.joint_names])
        self._joint_v = joint_v
        self._joint_q = np.array([hand.joint_index(n) for n in hand.joint_names])

    # ------------------------------------------------------------------ the loop

    def fit(self, image, q0, *, q_prior=None, scale: float = 1.0, view=None,
            estimate_scale: bool | None = None) -> FitResult:
        """Fit the model to one voxel image, starting from pose ``q0``.

        Parameters
        ----------
        image : VoxelImage or (N, 3) array, metres
        q0 : (nq,) initial pose (the previous frame's estimate when tracking)
        q_prior : (nq,), optional
            Centre of the joint-angle prior (``prior_sigma``); default q0.
        scale : float
            The hand's size relative to the model (the previous frame's estimate when tracking); re-estimated
            when ``estimate_scale``.
        estimate_scale : bool, optional
            Override the estimator's ``estimate_scale`` for this fit (False: fit at exactly ``scale``, as a
            tracker does once it has settled the hand's size).
        view : optional
            Model-to-data terms of the camera that saw the voxels, e.g. :class:`estimation.depth.DepthView`
            (free space and silhouette of a depth camera): any object whose ``residuals(points, radii)``
            returns residuals ``(n, k)`` and their gradients ``(n, k, 3)`` at points on the model's axes. The
            joint method's M-step minimises them with the mixture's terms.
        """
        if view is not None and self.method != "joint":
            raise ValueError("a view needs method='joint' (the paper's M-step has no place for it)")
        with single_thread_blas():
            return self._fit(image, q0, q_prior, float(scale), view, estimate_scale)

    def _fit(self, image, q0, q_prior, scale: float, view=None, estimate_scale: bool | None = None) -> FitResult:
        if estimate_scale is None:
            estimate_scale = self.estimate_scale
        elif estimate_scale and self.method != "joint":
            raise ValueError("estimate_scale needs method='joint'")
        points = _points_of(image)
        pose_tol = self.pose_tol
        if pose_tol == "voxel":  # a 25th of a voxel (the voxel size of a bare array taken as 6 mm)
            pose_tol = 0.04 * (image.voxel_size if isinstance(image, VoxelImage) else 0.006)
        voxel_weight = 1.0  # the paper's orientation step: each voxel's volume in the paper's voxels
        if self.paper_voxel_size is not None and isinstance(image, VoxelImage):
            voxel_weight = (float(image.voxel_size) / self.paper_voxel_size) ** 3
        q = self.hand.validate(q0).copy()
        q_prior = q if q_prior is None else self.hand.validate(q_prior)
        ref = points.mean(axis=0)
        features = quadratic_features(points - ref) if self.membership == "gaussian" else None
        centred = np.ascontiguousarray((points - ref).T) if self.membership == "box" else None
        outlier = None
        if self.outlier_weight > 0:
            # metres^3, 1 cm margin (the extent along the rows of ``centred``: a contiguous reduction)
            box = np.prod((np.ptp(centred, axis=1) if centred is not None else np.ptp(points, axis=0)) + 0.02)
            outlier = (np.log(self.outlier_weight), -np.log(box))
        weights = self.volume_weights.copy()
        timings = {"e_step": 0.0, "m_step": 0.0, "projection": 0.0}
        flags: set[str] = set()
        trace = []
        x = self.hand.to_maximal(q) if self.method == "paper" else None
        converged = False
        n_iter = 0
        mu0, _ = self._frames(q)
        if np.linalg.norm(points.mean(axis=0) - mu0.mean(axis=0)) > self.far_threshold:
            flags.add("far-from-initial")
            log.info("the voxels' centroid is %.0f mm from the initial pose's; the fit may not converge",
                     1000 * np.linalg.norm(points.mean(axis=0) - mu0.mean(axis=0)))
        for n_iter in range(1, self.max_iter + 2):  # noqa: B007
            t0 = time.perf_counter()
            if self.method == "paper":
                means, R = x[:, :3], euler_to_matrix(x[:, 3:])
            else:
                means, R = self._frames(q)
                if scale != 1.0:
                    means = q[:3] + scale * (means - q[:3])
            log_w = np.log(weights) + (np.log1p(-self.outlier_weight) if outlier else 0.0)
            if self.membership == "box":  # one compiled pass (estimation._fit_kernels says why)
                variances = self.lam
                if self.wrist_weight > 0:  # a 17th, membership-only component for the wrist and forearm
                    means, R, log_w = self._with_wrist(means, R, log_w, scale)
                    variances = self._lam_with_wrist
                E = box_e_step(points, means, R, variances, log_w, self.box_beta, size=scale,
                               outlier_log_weight=outlier[0] if outlier else None,
                               outlier_log_density=outlier[1] if outlier else None, n_stats=16, reference=ref,
                               centred=centred)
            else:
                cov = np.einsum("sij,sj,skj->sik", R, self.lam * scale**2, R)
                E = e_step(points, means, cov, log_w, outlier_log_weight=outlier[0] if outlier else None,
                           outlier_log_density=outlier[1] if outlier else None, features=features, reference=ref)
            timings["e_step"] += time.perf_counter() - t0
            if not np.isfinite(E.log_likelihood):
                flags.add("nan-likelihood")
                break
            trace.append(E.log_likelihood)
            if len(trace) > 1 and abs(trace[-1] - trace[-2]) < self.tol:
                converged = True
                break
            if n_iter > self.max_iter:
                break
            if self.update_weights:
                weights = np.maximum(E.counts, 1e-9) / max(E.counts.sum(), 1e-9)
            if self.method == "paper":
                x, ok = self._paper_step(x, E, timings, voxel_weight)
                if not ok:
                    flags.add("projection-failed")
                    break
            else:
                t1 = time.perf_counter()
                q_before, scale_before = q, scale
                # The view's surface points are matched to the model at this E-step's pose and held through the
                # M-step, as ICP does.
                matches = (view.correspondences(self.hand, means[:16], R[:16], scale)
                           if view is not None and getattr(view, "points", None) is not None else None)
                q = self._joint_m_step(q, E, q_prior, scale, view, matches)
                if estimate_scale:
                    scale = self._update_scale(q, E)
                timings["m_step"] += time.perf_counter() - t1
                if pose_tol and self._moved(q_before, q, scale_before, scale) < pose_tol:
                    converged = True  # the pose has settled: another E-step would only confirm it
                    break
        n_iter = max(len(trace) - 1, 0) if not (converged and pose_tol) else len(trace)
        if self.method == "paper" and "projection-failed" not in flags and "nan-likelihood" not in flags:
            q = self.hand.clip_to_limits(self.hand.from_maximal(x))  # a pose of the hand it is given
        if not converged:
            flags.add("not-converged")
            if not flags & {"projection-failed", "nan-likelihood"}:
                warnings.warn(f"ECM stopped after {self.max_iter} iterations without the log-likelihood settling "
                              f"(last change {abs(trace[-1] - trace[-2]) if len(trace) > 1 else float('nan'):.3g})",
                              ConvergenceWarning, stacklevel=2)
        if "nan-likelihood" in flags or "projection-failed" in flags:
            q = self.hand.validate(q0).copy()
        residual = float(np.abs(self.constraints(self.hand.to_maximal(q))).max())
        means, R = self._frames(q)
        if scale != 1.0:
            means = q[:3] + scale * (means - q[:3])
        cov = np.einsum("sij,sj,skj->sik", R, self.lam * scale**2, R)
        view_cost = 0.0
        if view is not None:
            r_view = self._view_residuals(view, q, means, R, None, scale)
            view_cost = 0.5 * float(r_view @ r_view)
        return FitResult(q, means, cov, weights, np.array(trace), n_iter, converged, residual, flags, timings,
                         scale, view_cost)

    # ------------------------------------------------------------------ kinematics
    @cached_property
    def _kinematics(self) -> FitFrames:
        """The component frames at the fit's poses (:mod:`estimation._fit_frames` says why not the hand's own)."""
        return FitFrames(self.hand)

    def _frames(self, q) -> tuple[np.ndarray, np.ndarray]:
        return self._kinematics.frames(q)

    def _frames_and_jacobians(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._kinematics.frames_and_jacobians(q)

    def _moved(self, q0, q1, s0: float, s1: float) -> float:
        """Largest displacement of a component's centroid (metres) from (q0, s0) to (q1, s1), rotation included
        as the arc it moves a point 5 cm from the centroid."""
        m0, R0 = self._frames(q0)
        m1, R1 = self._frames(q1)
        return largest_motion(m0, R0, m1, R1, q0[:3].copy(), float(s0), q1[:3].copy(), float(s1), 0.05)

    def _with_wrist(self, means, R, log_w, scale: float = 1.0):
        """Append the wrist component: a soft box proximal to the palm link frame (the wrist centre); its
        variances are the 17th row of ``_lam_with_wrist``."""
        p0, C0 = self.hand.component_offsets[0]
        R_link = R[0] @ C0.T
        centre = means[0] + scale * (R_link @ (self._wrist_centre - p0))
        means17, R17 = np.empty((17, 3)), np.empty((17, 3, 3))
        means17[:16], means17[16] = means, centre
        R17[:16], R17[16] = R, R_link
        log_w17 = np.empty(17)
        log_w17[:16] = log_w + np.log1p(-self.wrist_weight)
        log_w17[16] = np.log(self.wrist_weight)
        return means17, R17, log_w17

    # ------------------------------------------------------------------ the paper's M-step and projection

    def _paper_step(self, x: np.ndarray, E, timings: dict, voxel_weight: float = 1.0) -> tuple[np.ndarray, bool]:
        t1 = time.perf_counter()
        mu = E.means
        # Each voxel weighs its volume in units of the paper's voxels (``paper_voxel_size``): the summed gradient,
        # and so the fixed step, would otherwise grow with the voxel count, (6 / 2.5)^3 = 14 times at 2.5 mm, where
        # the palm's first step reaches pi radians and lands on the half-turn about a principal axis that leaves
        # its Gaussian unchanged (the safeguard accepts it, the projection then hangs the fingers on an upside-down
        # palm).
        S = voxel_weight * E.scatter_about(mu)
        theta, _ = paper_orientation_step(x[:, 3:], 1.0 / self.lam, S, step=self.paper_step,
                                          gradient_tol=self.paper_gradient_tol, max_iter=self.paper_gradient_iter,
                                          safeguard=self.paper_safeguard)
        # A component that lost all its voxels keeps its previous place.
        empty = E.counts < 1e-6
        mu = np.where(empty[:, None], x[:, :3], mu)
        x_hat = np.hstack([mu, theta])
        t2 = time.perf_counter()
        timings["m_step"] += t2 - t1
        result = self._projection(x_hat, np.maximum(E.counts, 1e-3))
        timings["projection"] += time.perf_counter() - t2
        if not result.success or not np.all(np.isfinite(result.x)):
            return x, False
        # Newton's iterate is the projected pose as the constraints give it, limits aside (as in the paper):
        # clipping every iterate into the joint limits holds a finger that passes a limit on its way to the data
        # there, and loses frames (2.5 mm fold-turn: 0 lost unclipped, 17 clipped). The fit's result is clipped,
        # below; IPOPT's iterates are within the limits already.
        return self.hand.to_maximal(result.q), True

    # ------------------------------------------------------------------ the joint-space M-step

    @cached_property
    def _axis_samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(segment (n,), point in the component frame (n, 3), radius (n,)) of points along every solid's axis,
        at the centres of pieces of at most 15 mm (at least 2 per solid): where a ``view`` looks at the model."""
        seg, local, radius = [], [], []
        for s in self.hand.solids:
            k = max(2, int(np.ceil(s.length / 0.015)))
            for t in (np.arange(k) + 0.5) / k - 0.5:
                seg.append(s.segment)
                local.append(s.centre + t * s.length * s.axis)
                radius.append(s.radius)
        return np.array(seg), np.array(local), np.array(radius)

    def _view_residuals(self, view, q, mu, R, Jf, scale: float, matches=None):
        """A view's residuals (mu already scaled), and with ``Jf`` their Jacobian (m, nv): its model-to-data terms
        at the axis samples, then, when it holds surface points, its data-to-model term at the surface points
        ``matches`` gives (:meth:`DepthView.correspondences`; matched afresh at this pose without it)."""
        seg, local, radius = self._axis_samples
        points, offset = np.empty((len(seg), 3)), np.empty((len(seg), 3))
        place_points(mu, R, seg, local, scale, points, offset)  # compiled: estimation._fit_kernels says why
        r, G = view.residuals(points, scale * radius)
        r = r.reshape(-1)
        with_points = getattr(view, "points", None) is not None
        if with_points:
            p_seg, p_local, p_normal = matches if matches is not None else view.correspondences(self.hand, mu, R,
                                                                                                 scale)
            p_seg = np.asarray(p_seg, dtype=np.int64)
            p_points, p_offset, normal = (np.empty((len(p_seg), 3)) for _ in range(3))
            place_points(mu, R, p_seg, np.ascontiguousarray(p_local, dtype=float), scale, p_points, p_offset)
            rotate_rows(R, p_seg, np.ascontiguousarray(p_normal, dtype=float), normal)
            r_p, G_p = view.point_residuals(p_points, normal)
            r = np.concatenate([r, r_p])
        if Jf is None:
            return r
        # G_n @ (Jv - [offset_n]x Jw) of every model point: one compiled call (estimation._fit_kernels)
        Jv, Jw = np.ascontiguousarray(self._centroid_jacobian(R, Jf, scale)), np.ascontiguousarray(Jf[:, 3:, :])
        J = np.empty((len(r), self.hand.nv))
        n_axis = G.shape[0] * G.shape[1]
        point_rows(np.ascontiguousarray(G, dtype=float), seg, np.ascontiguousarray(offset), Jv, Jw, J[:n_axis])
        if with_points:
            point_rows(np.ascontiguousarray(G_p[:, None, :], dtype=float), p_seg, p_offset, Jv, Jw, J[n_axis:])
        return r, J

    def _centroid_jacobian(self, R, Jf, scale: float):
        """(16, 3, nv): d/dv of the scaled centroids ``p0 + scale (mu - p0)``; ``dp0 = R_palm dv[0:3]`` (the palm's
        local linear velocity)."""
        if scale == 1.0:
            return Jf[:, :3, :]
        Jv = scale * Jf[:, :3, :]
        Jv[:, :, :3] += (1.0 - scale) * (R[0] @ self.hand.component_offsets[0][1].T)
        return Jv

    def _residuals(self, q, E, C_half, with_jacobian: bool, q_prior=None, scale: float = 1.0, view=None,
                   matches=None):
        """Residuals r (and Jacobian J, (n, 27)) with 1/2 |r|^2 = -(expected log-likelihood) + const.

        ``scale`` sizes the hand about its wrist: centroids ``p0 + scale (mu - p0)``, variances ``scale^2 Lambda``.
        """
        if with_jacobian:
            mu, R, Jf = self._frames_and_jacobians(q)
        else:
            mu, R = self._frames(q)
        if scale != 1.0:
            mu = q[:3] + scale * (mu - q[:3])
        n = np.sqrt(np.maximum(E.counts, 0.0))  # (16,)
        inv_sqrt_lam = 1.0 / (scale * np.sqrt(self.lam))  # (16, 3)
        # position rows n R^T (m - mu) / sqrt(lambda), then orientation rows n C^1/2 u_k with u_k = R e_k /
        # sqrt(lambda_k), and their Jacobian: one compiled call (estimation._fit_kernels says why)
        S, nv = len(mu), self.hand.nv
        r_mix = np.empty(12 * S)
        J_mix = np.empty((12 * S, nv)) if with_jacobian else np.empty((0, nv))
        if with_jacobian:
            Jv, Jw = self._centroid_jacobian(R, Jf, scale), Jf[:, 3:, :]
        else:
            Jv = Jw = np.empty((0, 3, nv))
        mixture_residuals(mu, R, E.means, n, inv_sqrt_lam, C_half, np.ascontiguousarray(Jv),
                          np.ascontiguousarray(Jw), with_jacobian, r_mix, J_mix)
        parts = [r_mix]
        if q_prior is not None and self.prior_sigma:
            parts.append(self._prior_gain * (q[self._joint_q] - q_prior[self._joint_q]) / self.prior_sigma)
        if self._coupling is not None:
            dip_q, pip_q, _, _ = self._coupling
            parts.append((q[dip_q] - self.dip_ratio * q[pip_q]) / self.dip_coupling)
        view_J = None
        if view is not None:
            if with_jacobian:
                r_view, view_J = self._view_residuals(view, q, mu, R, Jf, scale, matches)
            else:
                r_view = self._view_residuals(view, q, mu, R, None, scale, matches)
            parts.append(r_view)
        r = np.concatenate(parts)
        if not with_jacobian:
            return r
        blocks = [J_mix]
        if q_prior is not None and self.prior_sigma:
            blocks.append(self._prior_jacobian)
        if self._coupling is not None:
            blocks.append(self._coupling_jacobian)
        if view_J is not None:
            blocks.append(view_J)
        return r, np.vstack(blocks)

    @cached_property
    def _prior_jacobian(self) -> np.ndarray:
        """The joint-angle prior's rows of the Jacobian (joints, nv): constant."""
        Jp = np.zeros((len(self._joint_v), self.hand.nv))
        Jp[np.arange(len(self._joint_v)), self._joint_v] = self._prior_gain / self.prior_sigma
        return Jp

    @cached_property
    def _coupling_jacobian(self) -> np.ndarray:
        """The DIP-PIP coupling's rows of the Jacobian (4, nv): constant."""
        _, _, dip_v, pip_v = self._coupling
        Jc = np.zeros((len(dip_v), self.hand.nv))
        Jc[np.arange(len(dip_v)), dip_v] = 1.0 / self.dip_coupling
        Jc[np.arange(len(dip_v)), pip_v] = -self.dip_ratio / self.dip_coupling
        return Jc

    def _update_scale(self, q, E) -> float:
        """The hand's scale at pose q, in closed form (``scale_from``).

        "centroids": ``s = B / sum N_i l_i^T P_i l_i``, the weighted least-squares fit of the voxel means ``m_i``
        by ``p0 + s l_i``. "likelihood": with ``mu_i(s) = p0 + s l_i`` and ``Sigma_i(s) = s^2 R_i Lambda_i R_i^T``,
        the negative expected
        log-likelihood is ``A / (2 s^2) - B / s + const + 3 N log s`` with ``A = sum N_i (tr(P_i C_i) + a_i^T P_i
        a_i)``, ``B = sum N_i l_i^T P_i a_i``, ``a_i = m_i - p0``, ``P_i = R_i Lambda_i^-1 R_i^T``; its minimum is
        the positive root of ``3 N s^2 + B s - A = 0``. Clipped to [0.7, 1.4].
        """
        mu, R = self._frames(q)
        p0 = q[:3]
        P = np.einsum("sij,sj,skj->sik", R, 1.0 / self.lam, R)
        a, l = E.means - p0, mu - p0
        N_i = E.counts
        B = np.sum(N_i * np.einsum("si,sij,sj->s", l, P, a))
        if self.scale_from == "centroids":
            Cc = np.sum(N_i * np.einsum("si,sij,sj->s", l, P, l))
            return float(np.clip(B / Cc, 0.7, 1.4)) if Cc > 0 else 1.0
        A = np.sum(N_i * (np.einsum("sij,sji->s", P, E.scatter) + np.einsum("si,sij,sj->s", a, P, a)))
        N = N_i.sum()
        if N <= 0 or A <= 0:
            return 1.0
        s = (-B + np.sqrt(B * B + 12.0 * N * A)) / (6.0 * N)
        return float(np.clip(s, 0.7, 1.4))

    def _joint_m_step(self, q, E, q_prior, scale: float = 1.0, view=None, matches=None):
        vals, vecs = np.linalg.eigh(E.scatter)
        C_half = (vecs * np.sqrt(np.clip(vals, 0.0, None))[:, None, :]) @ np.swapaxes(vecs, 1, 2)
        prior = q_prior if self.prior_sigma else None
        lam = 1e-3
        r, J = self._residuals(q, E, C_half, True, prior, scale, view, matches)
        f = 0.5 * r @ r
        lower, upper = self.hand.joint_lower, self.hand.joint_upper
        for it in range(self.lm_iter):
            g = J.T @ r
            H = J.T @ J
            # Joints at a limit whose descent direction points outward are held (bounded LM, active set).
            free = self._free.copy()
            qj = q[self._joint_q]
            at_lo = (qj <= lower + 1e-10) & (g[self._joint_v] > 0)
            at_hi = (qj >= upper - 1e-10) & (g[self._joint_v] < 0)
            free[self._joint_v[at_lo | at_hi]] = False
            accepted = False
            for _ in range(6):
                Hf = H[np.ix_(free, free)]
                A = Hf + lam * (np.diag(np.diag(Hf)) + 1e-9 * np.eye(len(Hf)))
                step = np.zeros(self.hand.nv)
                step[free] = -np.linalg.solve(A, g[free])
                q_new = self._kinematics.step(q, step)
                r_new = self._residuals(q_new, E, C_half, False, prior, scale, view, matches)
                f_new = 0.5 * r_new @ r_new
                if f_new < f:
                    q, f = q_new, f_new
                    lam = max(lam / 3.0, 1e-7)
                    accepted = True
                    break
                lam *= 4.0
            if not accepted or it + 1 == self.lm_iter:
                break  # (the Jacobian at the last accepted pose would not be used)
            r, J = self._residuals(q, E, C_half, True, prior, scale, view, matches)
        return q
