"""Retargeting: per frame, the robot joint angles whose key vectors best match the human hand's.

The key vectors run from the palm origin to each fingertip and from the thumb tip to each other fingertip, in
the palm frame, the human's turned into the robot's palm frame (:attr:`HandMapping.palm_rotation`) and scaled to
the robot's size. Per frame ``t`` the robot's free joints ``x`` (those neither fixed nor coupled) minimise

    sum_k w_k |v_k(x) - s * v_k^human|^2 + lambda |x - x_{t-1}|^2        within the joint limits,

the palm-to-fingertip vectors weighing ``palm_weight`` and the thumb-to-fingertip ones 1, with DexPilot's
pinch-aware weighting (Handa et al. 2020, "DexPilot: vision-based teleoperation of dexterous robotic hand-arm
system", eq. 1): while the human thumb tip is within ``pinch_distance`` of a fingertip (and until it is further than
``release_distance``: a hysteresis), that pair's target vector is zero, so the robot's tips meet, and its weight
is ``pinch_weight``.

The solver is one CasADi ``Function`` built once per robot: a fixed number of projected, damped Gauss-Newton steps
(the active set of the joint limits held, each step clipped into the limits, the best of a few step lengths kept),
warm-started from the previous frame, run over a whole chunk of frames by ``Function.mapaccum`` in one call.
:meth:`Retargeter.solve_ipopt` minimises the same objective with IPOPT, to check it. The robot's forward
kinematics are CasADi expressions of the Pinocchio model's own joint placements and axes (:mod:`~.kinematics`).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
import pinocchio as pin

from .exceptions import RetargetError, RobotModelError
from .kinematics import frame_placements
from .mapping import DIGITS
from .robots import RobotHand

__all__ = ["RetargetResult", "Retargeter", "human_keypoints"]

log = logging.getLogger(__name__)

#: Frames solved by one call of the chunk Function (a shorter rest is padded with its last frame).
CHUNK = 64
#: Step lengths tried by each Gauss-Newton step's line search.
STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125)
#: Starts tried for the first frame of a sequence.
FIRST_FRAME_STARTS = 8


def human_keypoints(track, hand) -> np.ndarray:
    """The human palm origin and five fingertips in the palm frame, per frame of a pose file.

    A fingertip is a point fixed in its distal segment, so it is read from the segment frames the file holds:
    ``tip = position + rotation @ offset``, with the offset taken once from the hand's own
    :meth:`handkin.HandModel.fingertips` at its neutral pose (the same numbers as ``hand.fingertips(q)`` per frame,
    for all frames at once). A track that refined the hand's size per frame (``extras["scale"]``) holds frames of
    the hand scaled by it about the palm, and the offsets are scaled alike.

    Parameters
    ----------
    track : handkin.io.PoseTrack
        Poses of ``hand`` (as ``handpose track`` or ``handpose synth`` write them).
    hand : handkin.HandModel

    Returns
    -------
    (T, 6, 3) float, metres
        Row 0 the palm link's origin (zeros), then thumb, index, middle, ring and little fingertip, in the palm
        link frame (x along the fingers, y toward the thumb, z out of the back of the hand).
    """
    q = np.asarray(track.q, dtype=float)
    if q.ndim != 2 or q.shape[1] != hand.nq:
        raise RetargetError(f"the poses have {q.shape[-1]} coordinates, the hand model {hand.nq}: the pose file was "
                            "made with another hand model")
    distal = [f"{d}_distal" for d in DIGITS]
    q0 = hand.neutral()
    mu0, R0 = hand.segment_frames(q0)
    rows = [hand.segment_index(s) for s in distal]
    offsets = np.einsum("dji,dj->di", R0[rows], hand.fingertips(q0) - mu0[rows])  # (5, 3), distal frames
    columns = [track.segment_index(s) for s in distal]
    refine = np.asarray(track.extras.get("scale", np.ones(len(q))), dtype=float)
    tips = track.positions[:, columns] + refine[:, None, None] * np.einsum("tdij,dj->tdi", track.rotations[:, columns],
                                                                            offsets)
    palm = np.array([pin.XYZQUATToSE3(row[:7]).rotation for row in q])  # (T, 3, 3), world from palm link
    out = np.zeros((len(q), 6, 3))
    out[:, 1:] = np.einsum("tji,tdj->tdi", palm, tips - q[:, None, :3])
    return out


@dataclass(frozen=True)
class RetargetResult:
    """Robot joint trajectories.

    Attributes
    ----------
    joint_names : tuple of str
        Every robot joint (Pinocchio order).
    q : (T, J) float
        Joint values, radians (metres for prismatic joints), one column per name.
    targets : (T, K, 3) float, metres
        The key-vector targets in the robot's palm frame (scaled human vectors; zero for a pinching pair).
    weights : (T, K) float
    pinch : (T, P) bool
        Per thumb-finger pair (``Retargeter.pinch_pairs``), whether DexPilot's pinch mode held.
    scale : float
        Robot size over human size applied to the human vectors.
    keypoints : (T, 6, 3) float, metres
        The human keypoints the targets were made from (:func:`human_keypoints`), for :func:`.metrics.figures`.
    """

    joint_names: tuple[str, ...]
    q: np.ndarray
    targets: np.ndarray
    weights: np.ndarray
    pinch: np.ndarray
    scale: float
    keypoints: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.q.shape[0])


class Retargeter:
    """Retarget human hand poses onto one robot hand (see the module's docstring).

    Parameters
    ----------
    robot : RobotHand
        From :func:`~.robots.load_robot`.
    scale : float, optional
        Robot size over human size; default the mapping's ``scale``, else the ratio of the summed palm-to-tip
        distances of the robot at its rest pose (every free joint at 0, clipped into its limits) and of the
        human hand at its neutral pose (fingers straight).
    smoothness : float, 1 / rad^2 in m^2
        Weight lambda of ``|x - x_{t-1}|^2`` against the key-vector errors (metres^2).
    iterations : int
        Gauss-Newton steps per frame.
    warmup : int
        Frames' worth of steps spent on the first frame (from the rest pose).
    damping : float
        Levenberg-Marquardt damping added to the Gauss-Newton matrix.
    pinch_distance, release_distance : float, metres
        DexPilot's pinch hysteresis on the human thumb-fingertip distance.
    pinch_weight : float
        Weight of a pinching pair's vector (the other thumb-finger vectors weigh 1).
    palm_weight : float
        Weight of the palm-to-fingertip vectors (15, as dex-retargeting's DexPilot weighs them for five fingers:
        the fingertip directions follow the human's more closely than at 1, and the thumb's redundant joints
        stray less).
    jit : bool
        Compile the frame Function to machine code (CasADi's ``jit`` with the system's C compiler, ``-O1``): a
        few seconds once, then about ten times faster per frame. Off by default.
    """

    def __init__(self, robot: RobotHand, *, scale: float | None = None, smoothness: float = 2e-3,
                 iterations: int = 4, warmup: int = 20, damping: float = 1e-8, pinch_distance: float = 0.02,
                 release_distance: float = 0.03, pinch_weight: float = 200.0, palm_weight: float = 15.0,
                 jit: bool = False):
        if not isinstance(robot, RobotHand):
            raise TypeError(f"robot must be a RobotHand (load_robot), got {type(robot).__name__}")
        for label, value in (("smoothness", smoothness), ("damping", damping), ("pinch_weight", pinch_weight),
                             ("palm_weight", palm_weight)):
            if not np.isfinite(value) or value < 0:
                raise RetargetError(f"{label} must be a finite number >= 0, got {value!r}")
        if not 0 < pinch_distance <= release_distance:
            raise RetargetError(f"need 0 < pinch_distance <= release_distance, got {pinch_distance} and "
                                f"{release_distance}")
        for label, value in (("iterations", iterations), ("warmup", warmup)):
            if int(value) != value or value < 1:
                raise RetargetError(f"{label} must be an integer >= 1, got {value!r}")
        self.robot = robot
        self.smoothness, self.damping = float(smoothness), float(damping)
        self.iterations, self.warmup = int(iterations), int(warmup)
        self.pinch_distance, self.release_distance = float(pinch_distance), float(release_distance)
        self.pinch_weight, self.palm_weight = float(pinch_weight), float(palm_weight)
        self.jit = bool(jit)
        if self.jit and shutil.which("gcc") is None:  # CasADi's shell compiler calls gcc
            raise RetargetError("jit=True compiles with gcc, which is not on PATH; install a C compiler or use "
                                "jit=False")

        mapping, model = robot.mapping, robot.model
        names = robot.joint_names
        index = {n: model.joints[model.getJointId(n)].idx_q for n in names}
        #: The joints solved for (neither fixed nor coupled), Pinocchio order.
        self.free_joints = tuple(n for n in names if n not in mapping.fixed and n not in mapping.coupled)
        n, nq = len(self.free_joints), model.nq
        column = {name: i for i, name in enumerate(self.free_joints)}
        A, b = np.zeros((nq, n)), np.zeros(nq)
        lo, hi = robot.lower.copy(), robot.upper.copy()
        x_lo = np.array([lo[index[j]] for j in self.free_joints])
        x_hi = np.array([hi[index[j]] for j in self.free_joints])
        for j in self.free_joints:
            A[index[j], column[j]] = 1.0
        for j, value in mapping.fixed.items():
            if not lo[index[j]] - 1e-12 <= value <= hi[index[j]] + 1e-12:
                raise RobotModelError(f"the mapping holds {j} at {value}, outside its limits [{lo[index[j]]}, "
                                      f"{hi[index[j]]}]")
            b[index[j]] = value
        for j, (driver, ratio) in mapping.coupled.items():
            c = column[driver]
            A[index[j], c] = ratio
            if ratio != 0.0:  # the driver's range is narrowed so that the follower stays within its own
                bounds = sorted((lo[index[j]] / ratio, hi[index[j]] / ratio))
                x_lo[c], x_hi[c] = max(x_lo[c], bounds[0]), min(x_hi[c], bounds[1])
        if np.any(x_lo > x_hi):
            bad = self.free_joints[int(np.argmax(x_lo > x_hi))]
            raise RobotModelError(f"joint {bad}: no value keeps it and the joints coupled to it within their limits")
        self._A, self._b = A, b
        #: (n,) limits of the free joints (a driver's narrowed so that its coupled joints stay within theirs).
        self.lower, self.upper = x_lo, x_hi
        #: The rest pose of the free joints: 0 clipped into the limits.
        self.rest = np.clip(np.zeros(n), x_lo, x_hi)

        digits = mapping.digits
        #: Key vectors as (from, to) rows of the keypoints (0 the palm, then ``mapping.digits``).
        self.pairs = tuple([(0, 1 + i) for i in range(len(digits))]
                           + [(1 + digits.index("thumb"), 1 + i) for i, d in enumerate(digits) if d != "thumb"])
        #: Indices into :attr:`pairs` of the thumb-finger vectors.
        self.pinch_pairs = tuple(range(len(digits), len(self.pairs)))
        self._human_rows = [0] + [1 + DIGITS.index(d) for d in digits]
        self._scale = None if scale is None else float(scale)
        if self._scale is not None and not (np.isfinite(self._scale) and self._scale > 0):
            raise RetargetError(f"scale must be a positive number, got {scale!r}")
        self._build()

    # ------------------------------------------------------------------------------------ CasADi functions

    def _build(self) -> None:
        n, K = len(self.free_joints), len(self.pairs)
        x = ca.SX.sym("x", n)
        q = ca.DM(self._A) @ x + ca.DM(self._b)
        frames = [self.robot.palm_frame, *self.robot.tip_frames]
        placements = frame_placements(self.robot.model, frames, q)
        R_palm, p_palm = placements[0]
        points = [ca.SX.zeros(3, 1)]
        for digit, (R, p) in zip(self.robot.mapping.digits, placements[1:], strict=True):
            offset = self.robot.mapping.tip_offsets.get(digit)
            tip = p if offset is None else p + R @ ca.DM(offset)
            points.append(R_palm.T @ (tip - p_palm))
        vectors = ca.vertcat(*[points[j] - points[i] for i, j in self.pairs])  # (3K, 1), k-major
        self.key_vectors_function = ca.Function("key_vectors", [x], [vectors], ["x"], ["v"])

        x_prev, target, weight = ca.SX.sym("x_prev", n), ca.SX.sym("target", 3 * K), ca.SX.sym("weight", K)
        root_w = ca.vertcat(*[ca.sqrt(weight[k]) * ca.SX.ones(3, 1) for k in range(K)])
        residual = ca.vertcat(root_w * (vectors - target), np.sqrt(self.smoothness) * (x - x_prev))
        J = ca.jacobian(residual, x)
        g = J.T @ residual
        H = J.T @ J + self.damping * ca.SX.eye(n)
        lower, upper = ca.DM(self.lower), ca.DM(self.upper)
        # Active set of the bounds: a joint at a limit that the gradient pushes outward stays there this step.
        held = ca.logic_or(ca.logic_and(x <= lower + 1e-12, g > 0), ca.logic_and(x >= upper - 1e-12, g < 0))
        free = 1 - held
        H_free = (free @ free.T) * H + ca.diag(held)
        D, LT, perm = ca.ldl(H_free)  # sparse LDL^T: the fingers' blocks couple only through the thumb's
        step = -ca.ldl_solve(free * g, D, LT, perm)
        cost = ca.sumsqr(residual)
        cost_function = ca.Function("cost", [x, x_prev, target, weight], [cost])
        self._cost_function = cost_function
        # A backtracking line search unrolled: the best of the steps STEP_LENGTHS (each clipped into the limits)
        # and of staying, so that a step never raises the cost.
        x_next, best = x, cost
        for length in STEP_LENGTHS:
            trial = ca.fmin(ca.fmax(x + length * step, lower), upper)
            trial_cost = cost_function(trial, x_prev, target, weight)
            better = trial_cost < best
            x_next, best = ca.if_else(better, trial, x_next), ca.if_else(better, trial_cost, best)
        gn = ca.Function("gauss_newton_step", [x, x_prev, target, weight], [x_next])

        xi = x_prev
        for _ in range(self.iterations):
            xi = gn(xi, x_prev, target, weight)
        #: One frame: ``x = frame(x_prev, target (3K,), weight (K,))``.
        options = {}
        if self.jit:  # CasADi writes the generated C and the library in the temporary folder and removes them
            options = {"jit": True, "compiler": "shell", "jit_name": "handkin_retarget_frame", "jit_cleanup": True,
                       "jit_options": {"flags": ["-O1"], "directory": tempfile.gettempdir() + os.sep}}
        self.frame_function = ca.Function("retarget_frame", [x_prev, target, weight], [xi],
                                          ["x_prev", "target", "weight"], ["x"], options)
        #: :data:`CHUNK` frames in one call, each warm-started from the one before.
        self.chunk_function = self.frame_function.mapaccum("retarget_chunk", CHUNK)
        self._nlp = (x, x_prev, target, weight, cost)

    @cached_property
    def _ipopt(self):
        x, x_prev, target, weight, cost = self._nlp
        nlp = {"x": x, "p": ca.vertcat(x_prev, target, weight), "f": cost}
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12, "ipopt.max_iter": 500,
                   "ipopt.sb": "yes"}
        return ca.nlpsol("retarget_ipopt", "ipopt", nlp, options)

    # ------------------------------------------------------------------------------------ robot side

    def robot_configuration(self, x) -> np.ndarray:
        """Every robot joint's value (Pinocchio order) from the free joints' ``x`` (n,) or (T, n)."""
        x = np.asarray(x, dtype=float)
        return x @ self._A.T + self._b

    def free_values(self, q) -> np.ndarray:
        """The free joints' values of full robot configurations ``q`` (nq,) or (T, nq)."""
        q = np.asarray(q, dtype=float)
        return q[..., [self.robot.model.joints[self.robot.model.getJointId(n)].idx_q for n in self.free_joints]]

    def key_vectors(self, x) -> np.ndarray:
        """The robot's key vectors (K, 3), metres in its palm frame, at the free joints' values ``x`` (n,)."""
        return np.asarray(self.key_vectors_function(np.asarray(x, dtype=float))).reshape(-1, 3)

    def cost(self, x, x_prev, targets, weights) -> float:
        """The objective of one frame (see the module's docstring) at ``x``."""
        return float(self._cost_function(x, x_prev, np.ravel(targets), weights))

    # ------------------------------------------------------------------------------------ human side

    def scale_for(self, hand) -> float:
        """Robot size over the size of ``hand`` (see the ``scale`` parameter)."""
        if self._scale is not None:
            return self._scale
        if self.robot.mapping.scale is not None:
            return float(self.robot.mapping.scale)
        robot = self.key_vectors(self.rest)[: len(self.robot.mapping.digits)]
        q = hand.neutral()
        palm = pin.XYZQUATToSE3(q[:7])
        human = ((hand.fingertips(q) - palm.translation) @ palm.rotation)[[r - 1 for r in self._human_rows[1:]]]
        return float(np.linalg.norm(robot, axis=1).sum() / np.linalg.norm(human, axis=1).sum())

    def targets_from_keypoints(self, keypoints: np.ndarray, scale: float) -> tuple[np.ndarray, ...]:
        """Key-vector targets and weights from human keypoints, with DexPilot's pinch hysteresis.

        Parameters
        ----------
        keypoints : (T, 6, 3) float, metres
            :func:`human_keypoints`.
        scale : float

        Returns
        -------
        targets : (T, K, 3) float, metres, robot palm frame
        weights : (T, K) float
        pinch : (T, P) bool
        """
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (6, 3) or not np.all(np.isfinite(keypoints)):
            raise RetargetError(f"human keypoints must be (T, 6, 3) finite metres, got {keypoints.shape}")
        points = keypoints[:, self._human_rows] @ self.robot.mapping.palm_rotation.T
        start, end = np.array(self.pairs).T
        human = points[:, end] - points[:, start]  # (T, K, 3)
        targets = scale * human
        weights = np.ones(human.shape[:2])
        weights[:, : len(self.robot.mapping.digits)] = self.palm_weight
        distance = np.linalg.norm(human[:, list(self.pinch_pairs)], axis=2)
        pinch = np.zeros(distance.shape, dtype=bool)
        state = np.zeros(distance.shape[1], dtype=bool)
        for t in range(len(distance)):  # the hysteresis: a pinch holds until the tips are release_distance apart
            state = np.where(state, distance[t] <= self.release_distance, distance[t] < self.pinch_distance)
            pinch[t] = state
        for p, k in enumerate(self.pinch_pairs):
            targets[pinch[:, p], k] = 0.0
            weights[pinch[:, p], k] = self.pinch_weight
        return targets, weights, pinch

    # ------------------------------------------------------------------------------------ solving

    def solve(self, targets, weights=None, *, x0=None) -> np.ndarray:
        """The free joints' values frame by frame for given key-vector targets.

        Parameters
        ----------
        targets : (T, K, 3) float, metres, robot palm frame
        weights : (T, K) float, optional
            Default 1.
        x0 : (n,) float, optional
            The pose before the first frame; default: the first frame is solved from :attr:`rest` with
            ``warmup * iterations`` steps.

        Returns
        -------
        (T, n) float
            Within :attr:`lower` and :attr:`upper`.
        """
        K, n = len(self.pairs), len(self.free_joints)
        targets = np.asarray(targets, dtype=float)
        if targets.ndim != 3 or targets.shape[1:] != (K, 3) or len(targets) == 0:
            raise RetargetError(f"targets must be (T, {K}, 3) metres with T >= 1, got {targets.shape}")
        weights = np.ones(targets.shape[:2]) if weights is None else np.asarray(weights, dtype=float)
        if weights.shape != targets.shape[:2] or np.any(weights < 0):
            raise RetargetError(f"weights must be (T, {K}) non-negative, got {weights.shape}")
        if not (np.all(np.isfinite(targets)) and np.all(np.isfinite(weights))):
            raise RetargetError("targets and weights must be finite")
        T = len(targets)
        U = targets.reshape(T, 3 * K)
        if x0 is None:
            x = self._first_frame(U[0], weights[0])
        else:
            x = np.clip(np.asarray(x0, dtype=float).reshape(n), self.lower, self.upper)
        out = np.empty((T, n))
        for start in range(0, T, CHUNK):
            stop = min(start + CHUNK, T)
            pad = CHUNK - (stop - start)
            U_chunk = np.vstack([U[start:stop], np.repeat(U[stop - 1:stop], pad, axis=0)])
            W_chunk = np.vstack([weights[start:stop], np.repeat(weights[stop - 1:stop], pad, axis=0)])
            X = np.asarray(self.chunk_function(x, U_chunk.T, W_chunk.T))
            out[start:stop] = X[:, : stop - start].T
            x = out[stop - 1]
        return np.clip(out, self.lower, self.upper)  # the steps clip already; this removes rounding

    def _first_frame(self, target: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The first frame from several starts (the rest pose, the middle of the limits and a few seeded random
        poses within them): each runs a quarter of ``warmup`` frames' worth of steps, and the one of least cost
        the rest. The key vectors have local minima (a thumb folded the wrong way), which the frames after the
        first follow smoothly."""
        rng = np.random.default_rng(0)
        starts = [self.rest, 0.5 * (self.lower + self.upper)]
        starts += list(rng.uniform(self.lower, self.upper, (FIRST_FRAME_STARTS - 2, len(self.rest))))
        scout = max(1, self.warmup // 4)
        best, best_cost = None, np.inf
        for x in starts:
            for _ in range(scout):
                x = np.asarray(self.frame_function(x, target, weight)).ravel()
            cost = self.cost(x, x, target, weight)
            if cost < best_cost:
                best, best_cost = x, cost
        for _ in range(self.warmup - scout):
            best = np.asarray(self.frame_function(best, target, weight)).ravel()
        return best

    def solve_ipopt(self, targets, weights, x_prev) -> np.ndarray:
        """One frame's objective minimised by IPOPT from ``x_prev`` (the reference :meth:`solve` is checked
        against).

        Parameters
        ----------
        targets : (K, 3) float
        weights : (K,) float
        x_prev : (n,) float

        Returns
        -------
        (n,) float
        """
        x_prev = np.asarray(x_prev, dtype=float)
        p = np.concatenate([x_prev, np.ravel(targets), np.ravel(weights)])
        result = self._ipopt(x0=x_prev, p=p, lbx=self.lower, ubx=self.upper)
        return np.asarray(result["x"]).ravel()

    def retarget(self, track, hand=None) -> RetargetResult:
        """Robot joint angles for every frame of a pose file.

        Parameters
        ----------
        track : handkin.io.PoseTrack
        hand : handkin.HandModel, optional
            The hand that made the poses; default the adult hand the file was made with
            (:meth:`handkin.HandModel.for_track`).

        Returns
        -------
        RetargetResult
        """
        if hand is None:
            from handkin import HandModel

            hand = HandModel.for_track(track)
        scale = self.scale_for(hand)
        keypoints = human_keypoints(track, hand)
        targets, weights, pinch = self.targets_from_keypoints(keypoints, scale)
        x = self.solve(targets, weights)
        return RetargetResult(joint_names=self.robot.joint_names, q=self.robot_configuration(x), targets=targets,
                              weights=weights, pinch=pinch, scale=scale, keypoints=keypoints)
