"""Frame-to-frame tracking: each frame's fit starts from the previous estimate (the paper, section 5).

One loop for every source of frames: voxel folders, the multi-camera pipeline, depth images. A source gives
:class:`Observation` s (the frame's voxels, with the camera's model-to-data terms when it has them) and
:class:`FrameHooks` (how a lost hand is found again, how a fit is scored and refined, what diagnostics a frame
keeps); :class:`VoxelHooks` are those of plain voxel images, :class:`estimation.depth.DepthHooks` those of a depth
camera. :meth:`Tracker.stream` yields each frame's pose as soon as it is fitted; :meth:`Tracker.track` gathers
them into a :class:`~handkin.io.PoseTrack`.

Initialisation:

* ``"first-truth"``: the first frame's true pose (the benchmark's stand-in for the paper's manual start);
* a pose (nq,) or a pose file (its first frame);
* ``"auto"`` (beyond the paper): the reference pose placed at the voxels' centroid, the palm oriented by the
  voxels' principal axes (longest extent along the fingers, shortest along the palm normal); the four sign
  choices of those axes are each fitted and the one of highest log-likelihood kept.

A frame whose fit fails (NaN likelihood, failed projection) is flagged and the previous pose kept; a frame without
a usable hand (``Observation.image`` None) likewise, flagged ``no-hand``.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from handkin.io import PoseTrack, VoxelImage
from handkin.model import HandModel

from .ecm import ECM, ConvergenceWarning, FitResult, single_thread_blas

__all__ = [
    "FLAG_BITS",
    "MIN_EXPLAINED",
    "FrameHooks",
    "Observation",
    "TrackedFrame",
    "Tracker",
    "VoxelHooks",
    "auto_initial_pose",
    "explained_fraction",
    "moved_onto",
]

log = logging.getLogger(__name__)

#: Bits of the per-frame ``flags`` array of a tracking result.
FLAG_BITS = {
    "not-converged": 1,
    "projection-failed": 2,
    "nan-likelihood": 4,
    "far-from-initial": 8,
    "kept-previous": 16,
    "no-hand": 32,
    "poor-fit": 64,
    "re-detected": 128,
    "camera-missing": 256,
}

#: A fit that explains fewer than this fraction of its frame's voxels (:func:`explained_fraction`) has lost the
#: hand: the tracker re-detects it (:class:`VoxelHooks`), and flags the frame ``"poor-fit"`` if that does not
#: help. Clean synthetic fits explain all of them, noisy rendered and real ones 0.8 and more.
MIN_EXPLAINED = 0.5
#: :func:`explained_fraction` looks at no more voxels than this (an even stride through them).
_EXPLAINED_SAMPLE = 1000


def _flag_value(flags) -> int:
    return sum(FLAG_BITS[f] for f in flags if f in FLAG_BITS)


def _add(clock: dict, stage: str, seconds: float) -> None:
    clock[stage] = clock.get(stage, 0.0) + seconds


@dataclass(frozen=True)
class Observation:
    """One frame as the tracker sees it.

    Attributes
    ----------
    image : VoxelImage or None
        The frame's voxels; None when the frame holds no usable hand (it keeps the previous pose, flagged
        ``no-hand``).
    view : object, optional
        The camera's model-to-data terms for the joint method's M-step (:class:`estimation.depth.DepthView`).
    data : object, optional
        What the source's hooks need besides (a depth frame's :class:`estimation.depth.HandSegmentation`).
    name : str, optional
        Where the frame came from (a file), for messages.
    timings : dict of str to float, optional
        Seconds the source spent making it, by stage (a depth frame's segmentation, voxels, view).
    flags : frozenset of str, optional
        Names of :data:`FLAG_BITS` the source raises for the frame (a multi-camera frame that one camera
        missed: ``"camera-missing"``); the tracked frame carries them.
    """

    image: VoxelImage | None
    view: object | None = None
    data: object | None = None
    name: str | None = None
    timings: dict = field(default_factory=dict)
    flags: frozenset = frozenset()


@dataclass
class TrackedFrame:
    """One fitted frame, as :meth:`Tracker.stream` yields it.

    Attributes
    ----------
    index : int
    q : (nq,) float
    positions : (16, 3) float, metres
        Component centroids, at the track's size.
    rotations : (16, 3, 3) float
    scale : float
        The hand's size against the tracker's model.
    log_likelihood : float
    iterations : int
    constraint_residual : float
    seconds : float
    flags : frozenset of str
        Names of :data:`FLAG_BITS`.
    converged : bool
    explained : float
        :func:`explained_fraction` of the frame's voxels (0 without a hand).
    extras : dict of str to array
        The source's per-frame diagnostics (:meth:`FrameHooks.extras`).
    timings : dict of str to float
        Seconds by stage: the observation's own (:attr:`Observation.timings`), then ``fit`` (fits from the
        previous pose), ``detect`` (finding the hand afresh), ``refine``, ``score`` (loss tests) and
        ``diagnostics`` (explained fraction and extras); ``seconds`` is the tracker's part of them.
    """

    index: int
    q: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    scale: float
    log_likelihood: float
    iterations: int
    constraint_residual: float
    seconds: float
    flags: frozenset
    converged: bool
    explained: float
    extras: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    @property
    def flag_bits(self) -> int:
        """The flags as the pose file's bit set."""
        return _flag_value(self.flags)


def explained_fraction(hand: HandModel, q, image: VoxelImage, *, scale: float = 1.0) -> float:
    """The fraction of the voxels that the model at pose q explains: those inside one of its solids grown by a voxel
    (at least 6 mm) in radius and at each end.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    image : VoxelImage
    scale : float
        The hand's size against ``hand``'s, about the palm's origin, as :class:`~estimation.ecm.ECM` fits it.
    """
    points = image.points[:: max(1, len(image.points) // _EXPLAINED_SAMPLE)]
    mu, R = hand.segment_frames(q)
    if scale != 1.0:
        mu = q[:3] + scale * (mu - q[:3])
    _, radius, half, c, a = hand.placed_solids(mu, R, scale)
    reach = max(image.voxel_size, 0.006)
    from ._fit_kernels import explained_count  # one compiled pass (estimation._fit_kernels says why)

    return explained_count(np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(c),
                           np.ascontiguousarray(a), half, radius, float(reach)) / len(points)


def moved_onto(hand: HandModel, q, points, scale: float = 1.0) -> np.ndarray:
    """Pose q translated so that the model's component centroids (at size ``scale``) are centred on ``points``:
    where a lost hand is looked for first, its joints as they were."""
    mu, _ = hand.segment_frames(q)
    centre = mu.mean(axis=0) if scale == 1.0 else q[:3] + scale * (mu.mean(axis=0) - q[:3])
    moved = np.array(q, dtype=float)
    moved[:3] += np.asarray(points).mean(axis=0) - centre
    return moved


def auto_initial_pose(hand: HandModel, points: np.ndarray, ecm: ECM | None = None) -> np.ndarray:
    """The reference pose placed on the voxels by their centroid and principal axes (see module docstring).

    Parameters
    ----------
    hand : HandModel
    points : (N, 3) float, metres
    ecm : ECM, optional
        Used to fit each candidate and pick the best; default a joint-space ECM.
    """
    points = np.asarray(points, float)
    centroid = points.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov(points.T))
    long_axis, normal = vecs[:, 2], vecs[:, 0]
    mu0, _ = hand.segment_frames(hand.neutral())
    w = np.zeros(16)
    for s in hand.solids:
        w[s.segment] += np.pi * s.radius**2 * s.length
    model_centroid = (w / w.sum()) @ mu0  # the neutral hand's centroid in the palm frame
    ecm = ecm or ECM(hand, max_iter=30, lm_iter=5)
    best = None
    for sx in (1.0, -1.0):
        for sz in (1.0, -1.0):
            x, z = sx * long_axis, sz * normal
            R = np.column_stack([x, np.cross(z, x), z])
            q = hand.configuration(position=centroid - R @ model_centroid, rotation=R)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(points, q)
            if not fit.failed and (best is None or fit.log_likelihood[-1] > best.log_likelihood[-1]):
                best = fit
    if best is None:
        raise RuntimeError("automatic initialisation failed for every orientation candidate")
    return best.q


class FrameHooks:
    """What tracking does that depends on the source of the frames. Subclass and override.

    Attributes
    ----------
    redetect : {"on-failure", "always", "never"}
        The source's default for :class:`Tracker` ``redetect``.
    quiet_flags : frozenset of str
        Fit flags the source does not report (a depth fit that re-detects every frame is often far from where
        the previous one started).
    """

    redetect = "on-failure"
    quiet_flags: frozenset = frozenset()

    def estimator(self, hand: HandModel) -> ECM:
        """The source's default per-frame estimator."""
        return ECM(hand)

    def detect(self, hand: HandModel, ecm: ECM, obs: Observation, previous, scale: float) -> np.ndarray:
        """A start pose for a frame found afresh: the first frame of an ``"auto"`` start, or a frame whose fit from
        the previous pose (``previous``, else None) was lost."""
        raise NotImplementedError

    def score(self, hand: HandModel, q, scale: float, obs: Observation) -> float:
        """How well the pose q (at size ``scale``) explains its frame, higher better (compared between a fit and
        its re-detection)."""
        raise NotImplementedError

    def lost(self, score: float) -> bool:
        """Whether a fit of this score has lost the hand."""
        raise NotImplementedError

    def refine(self, hand: HandModel, ecm: ECM, obs: Observation, fit: FitResult) -> FitResult:
        """Per-frame refinements of a fit made from a detected start (default: none)."""
        return fit

    def extras(self, hand: HandModel, q, obs: Observation) -> dict:
        """The source's per-frame diagnostics at the frame's final pose, each an array (default: none)."""
        return {}

    def no_extras(self, hand: HandModel) -> dict:
        """The diagnostics of a frame without a hand (zeros shaped as :meth:`extras`' arrays)."""
        return {}


class VoxelHooks(FrameHooks):
    """Voxel images (a sequence folder, the multi-camera pipeline): a fit is scored by the fraction of the voxels it
    explains and lost below :data:`MIN_EXPLAINED`; a lost hand is found again from the previous pose moved onto
    the voxels' centroid, then from :func:`auto_initial_pose`."""

    def detect(self, hand, ecm, obs, previous, scale):
        if previous is not None:
            moved = moved_onto(hand, previous, obs.image.points, scale)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(obs.image, moved, q_prior=moved, scale=scale, estimate_scale=False)
            if not fit.failed and not self.lost(explained_fraction(hand, fit.q, obs.image, scale=scale)):
                return fit.q
        return auto_initial_pose(hand, obs.image.points)

    def score(self, hand, q, scale, obs):
        return explained_fraction(hand, q, obs.image, scale=scale)

    def lost(self, score):
        return score < MIN_EXPLAINED


class Tracker:
    """Track a sequence of frames: voxel images, or the :class:`Observation` s of a source with its hooks.

    Parameters
    ----------
    hand : HandModel
    ecm : ECM, optional
        The per-frame estimator (default: the hooks' :meth:`FrameHooks.estimator`; for voxels ``ECM(hand)``,
        the joint-space method).
    hooks : FrameHooks, optional
        What depends on the source (default :class:`VoxelHooks`).
    predict : {"none", "constant-velocity"}
        The next frame's start: the previous estimate, or extrapolated by the last frame's motion.
    size : {"auto", "estimate", "fixed"}
        The hand's overall size against ``hand``'s. ``"estimate"``: one size for the whole track, the median of
        the per-frame estimates over the first ``size_frames`` frames whose fits settled (the estimator's
        ``estimate_scale``), those frames then fitted again at it and the rest tracked at it, so that the track is
        of one hand, ``hand.scaled(track.extras["scale"][0])``. One size rather than one per frame because a
        frame's estimate takes up the pose error of a fit that lags behind fast motion (up to 3 % on a
        model-sized hand), which the median over frames does not. ``"fixed"``: exactly ``hand``'s size.
        ``"auto"``: ``"estimate"`` when the estimator estimates the size (the joint method's default), else
        ``"fixed"``.
    size_frames : int
        How many frames the size is estimated from.
    redetect : {"auto", "on-failure", "always", "never"}
        ``"on-failure"``: each frame is fitted from the previous pose, and found afresh (:meth:`FrameHooks.detect`,
        then :meth:`FrameHooks.refine`) only when that fit fails or is lost (:meth:`FrameHooks.lost`); the better
        of the two is kept, flagged ``re-detected`` if it is the new one. ``"always"``: every frame is found
        afresh (frames far apart). ``"never"``. A frame whose fit is still lost is flagged ``poor-fit``.
        ``"auto"``: the hooks' default.
    """

    def __init__(self, hand: HandModel, ecm: ECM | None = None, *, hooks: FrameHooks | None = None,
                 predict: str = "none", size: str = "auto", size_frames: int = 10, redetect: str = "auto"):
        if predict not in ("none", "constant-velocity"):
            raise ValueError(f"predict must be 'none' or 'constant-velocity', got {predict!r}")
        if size not in ("auto", "estimate", "fixed"):
            raise ValueError(f"size must be 'auto', 'estimate' or 'fixed', got {size!r}")
        if int(size_frames) < 1:
            raise ValueError(f"size_frames must be a positive number of frames, got {size_frames!r}")
        if redetect not in ("auto", "on-failure", "always", "never"):
            raise ValueError(f"redetect must be 'auto', 'on-failure', 'always' or 'never', got {redetect!r}")
        self.hand = hand
        self.hooks = hooks if hooks is not None else VoxelHooks()
        self.ecm = ecm or self.hooks.estimator(hand)
        self.predict = predict
        if size == "auto":
            size = "estimate" if self.ecm.estimate_scale else "fixed"
        if size == "estimate" and self.ecm.method != "joint":
            raise ValueError("size='estimate' needs the joint method (the paper's method fits at the model's size)")
        self.size = size
        self.size_frames = int(size_frames)
        self.redetect = self.hooks.redetect if redetect == "auto" else redetect

    def track(self, frames: Iterable, q0, *, progress: Callable[[int], None] | None = None) -> PoseTrack:
        """Fit every frame, each from the previous estimate.

        Parameters
        ----------
        frames : iterable of VoxelImage or Observation
        q0 : (nq,) pose for the first frame with a hand (clipped into the hand's joint limits), or "auto"
        progress : callable, optional, called with the frame index after each frame is fitted

        Returns
        -------
        PoseTrack with q, positions, rotations and per frame log_likelihood, iterations,
        constraint_residual, seconds, flags (bits of :data:`FLAG_BITS`) and converged; ``extras["explained"]``
        (T,), the fraction of each frame's voxels within reach of the fitted model (:func:`explained_fraction`),
        the hooks' :meth:`FrameHooks.extras` stacked, and, when the size was estimated, ``extras["scale"]`` (T,),
        the track's one size against ``hand``'s.

        Raises
        ------
        ValueError
            No frames, or no frame with a hand.
        """
        out = list(self.stream(frames, q0, progress=progress))
        return self.pose_track(out)

    def stream(self, frames: Iterable, q0, *, progress: Callable[[int], None] | None = None
               ) -> Iterator[TrackedFrame]:
        """Fit the frames as they come, yielding each :class:`TrackedFrame` once it is final: a live camera's
        frames one at a time. While the hand's size is being estimated, the first ``size_frames`` frames are
        held back and yielded together once it is settled (they are fitted again at it); after that, each frame
        as soon as it is fitted. Same arguments as :meth:`track`.
        """
        with single_thread_blas():
            yield from self._stream(frames, q0, progress)

    def _stream(self, frames, q0, progress):
        estimating = self.size == "estimate"
        scale = 1.0
        held: list[tuple[dict, Observation]] = []  # frames not yet final: before the size, or before the first hand
        history: list[np.ndarray] = []  # the last two frames' poses, for the prediction
        k = -1
        for k, frame in enumerate(frames):  # k after the loop: the last frame's index
            obs = frame if isinstance(frame, Observation) else Observation(frame)
            if obs.image is None:
                record = self._no_hand(k, history[-1] if history else None, scale)
                record["flags"] |= set(obs.flags)
            elif not history:  # the first frame with a hand
                # A start pose outside the hand's limits (the adult's pose given to a hand of narrowed limits) is
                # clipped into them: every pose the tracker returns, a kept one included, is one of its hand.
                start = None if isinstance(q0, str) and q0 == "auto" else self.hand.clip_to_limits(q0)
                record = self._frame(k, obs, start, None, scale, estimate=estimating, detect=True)
                for r, _ in held:  # frames before it without a hand take its pose
                    r.update(q=record["q"], scale=record["scale"])
            elif self.redetect == "always":
                record = self._frame(k, obs, None, history[-1], scale, estimate=estimating, detect=True)
            else:
                record = self._frame(k, obs, self._predict(history), history[-1], scale, estimate=estimating,
                                     detect=False)
            if record["q"] is not None:
                history = (history + [record["q"]])[-2:]
            held.append((record, obs))
            if progress is not None:
                progress(k)
            if estimating:
                if sum(1 for _, o in held if o.image is not None) < self.size_frames:
                    if obs.image is not None and "kept-previous" not in record["flags"]:
                        scale = record["scale"]
                    continue
                scale = self._settle_size(held)
                estimating = False
            if not history:
                continue  # no hand yet
            yield from (self._final(r, scale) for r, _ in held)
            held = []
        if k < 0:
            raise ValueError("no frames to track")
        if not history:
            raise ValueError(f"none of the {k + 1} frames holds a usable hand")
        if held:
            if estimating:
                scale = self._settle_size(held)
            yield from (self._final(r, scale) for r, _ in held)

    def _predict(self, history: list[np.ndarray]) -> np.ndarray:
        q_prev = history[-1]
        if self.predict == "constant-velocity" and len(history) > 1:
            return self.hand.clip_to_limits(self.hand.integrate(q_prev, self.hand.difference(history[-2], q_prev)))
        return q_prev

    def _fit(self, obs, start, prior, scale: float, estimate: bool, clock: dict, stage: str = "fit"
             ) -> tuple[FitResult, float]:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = self.ecm.fit(obs.image, start, q_prior=prior, scale=scale, estimate_scale=estimate,
                               view=obs.view)
        _add(clock, stage, time.perf_counter() - t0)
        return fit, self._score(fit, obs, clock)

    def _score(self, fit: FitResult, obs, clock: dict) -> float:
        """The hooks' score of a fit (minus infinity for a failed one), timed as ``score``."""
        t0 = time.perf_counter()
        score = -np.inf if fit.failed else self.hooks.score(self.hand, fit.q, fit.scale, obs)
        _add(clock, "score", time.perf_counter() - t0)
        return score

    def _detected_fit(self, obs, previous, scale: float, estimate: bool, clock: dict, start=None):
        """The fit of a frame found afresh (or from ``start``), refined by the hooks; and its start."""
        if start is None:
            t0 = time.perf_counter()
            start = self.hooks.detect(self.hand, self.ecm, obs, previous, scale)
            _add(clock, "detect", time.perf_counter() - t0)
        fit, score = self._fit(obs, start, start, scale, estimate, clock, "detect")
        if not fit.failed:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = self.hooks.refine(self.hand, self.ecm, obs, fit)
            _add(clock, "refine", time.perf_counter() - t0)
            score = self._score(fit, obs, clock)
        return fit, score, start

    def _frame(self, k: int, obs, start, previous, scale: float, *, estimate: bool, detect: bool,
               clock: dict | None = None) -> dict:
        """Fit one frame (found afresh if ``detect``, from ``start`` if given); a record of what the pose file
        keeps of it."""
        clock = {} if clock is None else dict(clock)
        redetected = False
        found = detect and start is None  # the start is the hooks' own detection
        if detect:
            fit, score, start = self._detected_fit(obs, previous, scale, estimate, clock, start)
        else:
            fit, score = self._fit(obs, start, previous, scale, estimate, clock)
        if not found and self.redetect != "never" and (fit.failed or self.hooks.lost(score)):
            again, again_score, _ = self._detected_fit(obs, previous if previous is not None else start, scale,
                                                       estimate, clock)
            log.info("frame %d: the fit from the previous pose was lost (score %.3g); re-detected: %.3g", k,
                     score, again_score)
            if not again.failed and again_score > score:
                fit, score, redetected = again, again_score, True
        flags = (set(fit.flags) - self.hooks.quiet_flags) | set(obs.flags)
        if redetected:
            flags.add("re-detected")
        q, scale_out = fit.q, fit.scale
        residual = fit.constraint_residual
        if fit.failed:
            flags.add("kept-previous")
            q, scale_out = (previous if previous is not None else start), scale
            residual = float(np.abs(self.ecm.constraints(self.hand.to_maximal(q))).max())
            log.warning("frame %d: fit failed (%s); keeping the previous pose", k, ", ".join(sorted(fit.flags)))
        elif self.hooks.lost(score):
            flags.add("poor-fit")
            log.warning("frame %d: the fit is lost (score %.3g)", k, score)
            t0 = time.perf_counter()
            if previous is not None and self.hooks.score(self.hand, previous, scale, obs) > score:
                # the fit has left the hand that the previous pose still explains better: a jump, not a motion
                q, scale_out = previous, scale
                flags.add("kept-previous")
                residual = float(np.abs(self.ecm.constraints(self.hand.to_maximal(q))).max())
                log.warning("frame %d: the previous pose explains the frame better; keeping it", k)
            _add(clock, "score", time.perf_counter() - t0)
        t0 = time.perf_counter()
        explained = explained_fraction(self.hand, q, obs.image, scale=scale_out)
        extras = self.hooks.extras(self.hand, q, obs)
        _add(clock, "diagnostics", time.perf_counter() - t0)
        return {"index": k, "q": q, "scale": scale_out,
                "ll": fit.log_likelihood[-1] if len(fit.log_likelihood) else np.nan, "iterations": fit.n_iter,
                "residual": residual, "flags": flags, "converged": fit.converged, "explained": explained,
                "extras": extras, "clock": clock, "source_timings": obs.timings}

    def _no_hand(self, k: int, q_prev, scale: float) -> dict:
        """The record of a frame without a hand: the previous pose (filled in later for frames before the first
        hand)."""
        residual = 0.0 if q_prev is None else float(np.abs(self.ecm.constraints(self.hand.to_maximal(q_prev))).max())
        return {"index": k, "q": q_prev, "scale": scale, "ll": np.nan, "iterations": 0, "residual": residual,
                "flags": {"kept-previous", "no-hand"}, "converged": False, "explained": 0.0,
                "extras": self.hooks.no_extras(self.hand), "clock": {}, "source_timings": {}}

    def _settle_size(self, held: list[tuple[dict, Observation]]) -> float:
        """The track's size from the held frames' per-frame estimates; those frames fitted again at it."""
        fitted = [r for r, o in held if o.image is not None and not r["flags"] & {"kept-previous", "poor-fit"}]
        # A fit that started far from the voxels or did not settle has let the size take up its pose error.
        good = [r["scale"] for r in fitted if not r["flags"] & {"far-from-initial", "not-converged"}]
        good = good or [r["scale"] for r in fitted]
        scale = float(np.median(good)) if good else 1.0
        log.info("the hand's size: %.4f times the model's (median of %d frames' estimates)", scale, len(good))
        previous = None
        for i, (first_pass, obs) in enumerate(held):
            if obs.image is None:
                first_pass.update(q=previous, scale=scale)  # None before the first hand: filled in below
                continue
            prior = previous if previous is not None else first_pass["q"]
            record = self._frame(first_pass["index"], obs, first_pass["q"], prior, scale, estimate=False,
                                 detect=False, clock=first_pass["clock"])
            record["flags"] |= first_pass["flags"] & {"re-detected"}
            held[i] = (record, obs)
            previous = record["q"]
        first_hand = next((r["q"] for r, _ in held if r["q"] is not None), None)
        for r, _ in held:
            if r["q"] is None:
                r["q"] = first_hand
        return scale

    def _final(self, r: dict, scale: float) -> TrackedFrame:
        """A record made final at the track's size (1 unless it was estimated)."""
        q = r["q"]
        mu, R = self.hand.segment_frames(q)
        if scale != 1.0:
            mu = q[:3] + scale * (mu - q[:3])
        ll = r["ll"]
        return TrackedFrame(index=r["index"], q=q, positions=mu, rotations=R, scale=scale,
                            log_likelihood=float(ll) if np.isfinite(ll) else 0.0, iterations=int(r["iterations"]),
                            constraint_residual=float(r["residual"]), seconds=float(sum(r["clock"].values())),
                            flags=frozenset(r["flags"]), converged=bool(r["converged"]),
                            explained=float(np.nan_to_num(r["explained"])), extras=dict(r["extras"]),
                            timings={**r["source_timings"], **r["clock"]})

    def pose_track(self, frames: list[TrackedFrame]) -> PoseTrack:
        """The :class:`~handkin.io.PoseTrack` of streamed frames (what :meth:`track` returns)."""
        hand = self.hand
        if not frames:
            raise ValueError("no frames to track")
        extras = {"explained": np.array([f.explained for f in frames])}
        for name in frames[0].extras:
            extras[name] = np.array([f.extras[name] for f in frames])
        if self.size == "estimate":
            extras["scale"] = np.array([f.scale for f in frames])
        return PoseTrack(
            q=np.array([f.q for f in frames]), joint_names=np.array(hand.joint_names),
            segment_names=np.array(hand.segment_names), positions=np.array([f.positions for f in frames]),
            rotations=np.array([f.rotations for f in frames]),
            log_likelihood=np.array([f.log_likelihood for f in frames]),
            iterations=np.array([f.iterations for f in frames], int),
            constraint_residual=np.array([f.constraint_residual for f in frames]),
            seconds=np.array([f.seconds for f in frames]), flags=np.array([f.flag_bits for f in frames], int),
            converged=np.array([f.converged for f in frames], bool), extras=extras,
        )
