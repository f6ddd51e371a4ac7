"""Frame-to-frame tracking: each frame's fit starts from the previous estimate (the paper, section 5).

Initialisation:

* ``"first-truth"``: the first frame's true pose (the benchmark's stand-in for the paper's manual start);
* a pose (nq,) or a pose file (its first frame);
* ``"auto"`` (beyond the paper): the reference pose placed at the voxels' centroid, the palm oriented by the
  voxels' principal axes (longest extent along the fingers, shortest along the palm normal); the four sign
  choices of those axes are each fitted and the one of highest log-likelihood kept.

A frame whose fit fails (NaN likelihood, failed projection) is flagged and the previous pose kept.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Iterable

import numpy as np

from handkin.io import PoseTrack, VoxelImage
from handkin.model import HandModel

from .ecm import ECM, ConvergenceWarning, FitResult, single_thread_blas

__all__ = ["FLAG_BITS", "MIN_EXPLAINED", "Tracker", "auto_initial_pose", "explained_fraction"]

log = logging.getLogger(__name__)

#: Bits of the per-frame ``flags`` array of a tracking result.
FLAG_BITS = {
    "not-converged": 1,
    "projection-failed": 2,
    "nan-likelihood": 4,
    "far-from-initial": 8,
    "kept-previous": 16,
    "poor-fit": 32,
    "re-detected": 64,
}

#: A fit that explains fewer than this fraction of its frame's voxels (:func:`explained_fraction`) has lost the
#: hand: the tracker re-detects it, and flags the frame ``"poor-fit"`` if that does not help. Clean synthetic fits
#: explain all of them, noisy rendered and real ones 0.8 and more.
MIN_EXPLAINED = 0.5
#: :func:`explained_fraction` looks at no more voxels than this (an even stride through them).
_EXPLAINED_SAMPLE = 1000


def _flag_value(flags: set) -> int:
    return sum(FLAG_BITS[f] for f in flags if f in FLAG_BITS)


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
    seg, radius, half, centre, axis = _solid_arrays(hand)
    reach = max(image.voxel_size, 0.006)
    c = mu[seg] + scale * np.einsum("sij,sj->si", R[seg], centre)
    a = np.einsum("sij,sj->si", R[seg], axis)
    t = points @ a.T - np.sum(c * a, axis=1)  # (N, solids): along each axis from its centre
    dist2 = np.sum(points**2, axis=1)[:, None] - 2.0 * points @ c.T + np.sum(c**2, axis=1)
    rho2 = dist2 - t * t  # squared distance from each axis
    near = (np.abs(t) <= scale * half + reach) & (rho2 <= (scale * radius + reach) ** 2)
    return float(np.mean(near.any(axis=1)))


def _solid_arrays(hand: HandModel):
    """The model's solids as arrays: segment, radius, half length, centre and axis in the component frame."""
    solids = hand.solids
    return (np.array([s.segment for s in solids]), np.array([s.radius for s in solids]),
            0.5 * np.array([s.length for s in solids]), np.array([s.centre for s in solids]),
            np.array([s.axis for s in solids]))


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


class Tracker:
    """Track a sequence of voxel images.

    Parameters
    ----------
    hand : HandModel
    ecm : ECM, optional
        The per-frame estimator (default: ``ECM(hand)``, the joint-space method).
    predict : {"none", "constant-velocity"}
        The next frame's start: the previous estimate, or extrapolated by the last frame's motion.
    size : {"auto", "estimate", "fixed"}
        The hand's overall size against ``hand``'s. ``"estimate"``: one size for the whole track, the median of
        the per-frame estimates over the first ``size_frames`` frames (the estimator's ``estimate_scale``), those
        frames then fitted again at it and the rest tracked at it, so that the track is of one hand,
        ``hand.scaled(track.extras["scale"][0])``. One size rather than one per frame because a frame's estimate
        absorbs the pose error of a fit that lags behind fast motion (up to 3 % on a model-sized hand), which the
        median over frames does not. ``"fixed"``: exactly ``hand``'s size. ``"auto"``: ``"estimate"`` when the
        estimator estimates the size (the joint method's default), else ``"fixed"``.
    size_frames : int
        How many frames the size is estimated from.
    recover : bool
        When a fit explains fewer than :data:`MIN_EXPLAINED` of the frame's voxels (the hand has moved beyond the
        estimator's reach, e.g. several centimetres across the palm between frames), fit the frame again from the
        previous pose moved onto the voxels and from :func:`auto_initial_pose`, and keep the fit that explains
        most. A frame still below is flagged ``"poor-fit"``.
    """

    def __init__(self, hand: HandModel, ecm: ECM | None = None, *, predict: str = "none", size: str = "auto",
                 size_frames: int = 10, recover: bool = True):
        if predict not in ("none", "constant-velocity"):
            raise ValueError(f"predict must be 'none' or 'constant-velocity', got {predict!r}")
        if size not in ("auto", "estimate", "fixed"):
            raise ValueError(f"size must be 'auto', 'estimate' or 'fixed', got {size!r}")
        if int(size_frames) < 1:
            raise ValueError(f"size_frames must be a positive number of frames, got {size_frames!r}")
        self.hand = hand
        self.ecm = ecm or ECM(hand)
        self.predict = predict
        if size == "auto":
            size = "estimate" if self.ecm.estimate_scale else "fixed"
        if size == "estimate" and self.ecm.method != "joint":
            raise ValueError("size='estimate' needs the joint method (the paper's method fits at the model's size)")
        self.size = size
        self.size_frames = int(size_frames)
        self.recover = bool(recover)

    def track(self, frames: Iterable[VoxelImage], q0, *, progress: Callable[[int], None] | None = None
              ) -> PoseTrack:
        """Fit every frame, each from the previous estimate.

        Parameters
        ----------
        frames : iterable of VoxelImage
        q0 : (nq,) pose for the first frame, or "auto"
        progress : callable, optional, called with the frame index after each frame

        Returns
        -------
        PoseTrack with q, positions, rotations and per frame log_likelihood, iterations,
        constraint_residual, seconds, flags (bits of :data:`FLAG_BITS`) and converged; ``extras["explained"]``
        (T,), the fraction of each frame's voxels within reach of the fitted model (:func:`explained_fraction`),
        and, when the size was estimated, ``extras["scale"]`` (T,), the track's one size against ``hand``'s.
        """
        with single_thread_blas():
            return self._track(frames, q0, progress)

    def _track(self, frames, q0, progress) -> PoseTrack:
        estimating = self.size == "estimate"
        scale = 1.0
        records: list[dict] = []
        warm_images: list[VoxelImage] = []
        for k, image in enumerate(frames):
            if k == 0:
                start = auto_initial_pose(self.hand, image.points) if isinstance(q0, str) and q0 == "auto" else q0
                start = self.hand.validate(start)
            else:
                start = self._start(records)
            prior = records[-1]["q"] if records else start
            records.append(self._frame(k, image, start, prior, scale, estimate=estimating))
            if estimating:
                warm_images.append(image)
                if len(warm_images) == self.size_frames:
                    scale = self._settle_size(records, warm_images)
                    estimating, warm_images = False, []
                else:
                    scale = records[-1]["scale"]
            if progress is not None:
                progress(k)
        if not records:
            raise ValueError("no frames to track")
        if estimating:  # fewer frames than size_frames
            scale = self._settle_size(records, warm_images)
        return self._pose_track(records, scale if self.size == "estimate" else None)

    def _start(self, records) -> np.ndarray:
        q_prev = records[-1]["q"]
        if self.predict == "constant-velocity" and len(records) > 1:
            q_pp = records[-2]["q"]
            return self.hand.clip_to_limits(self.hand.integrate(q_prev, self.hand.difference(q_pp, q_prev)))
        return q_prev

    def _fit(self, image, start, prior, scale: float, estimate: bool) -> tuple[FitResult, float]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = self.ecm.fit(image, start, q_prior=prior, scale=scale, estimate_scale=estimate)
        explained = np.nan if fit.failed else explained_fraction(self.hand, fit.q, image, scale=fit.scale)
        return fit, explained

    def _frame(self, k: int, image, start, prior, scale: float, *, estimate: bool, seconds: float = 0.0) -> dict:
        """Fit one frame; a record of what the pose file keeps of it."""
        t0 = time.perf_counter()
        fit, explained = self._fit(image, start, prior, scale, estimate)
        flags = set(fit.flags)
        if self.recover and not fit.failed and explained < MIN_EXPLAINED:
            fit, explained, flags = self._recover(k, image, start, prior, scale, estimate, fit, explained)
        q = fit.q
        residual = fit.constraint_residual
        if fit.failed:
            flags.add("kept-previous")
            q = prior
            residual = float(np.abs(self.ecm.constraints(self.hand.to_maximal(q))).max())
            log.warning("frame %d: fit failed (%s); keeping the previous pose", k, ", ".join(sorted(fit.flags)))
        elif explained < MIN_EXPLAINED:
            flags.add("poor-fit")
            log.warning("frame %d: the fit explains %.0f %% of the voxels (the hand is lost)", k, 100 * explained)
        return {"q": q, "scale": scale if fit.failed else fit.scale, "ll": fit.log_likelihood[-1]
                if len(fit.log_likelihood) else np.nan, "iterations": fit.n_iter, "residual": residual,
                "flags": flags, "converged": fit.converged, "explained": explained,
                "seconds": seconds + time.perf_counter() - t0}

    def _recover(self, k, image, start, prior, scale, estimate, fit, explained):
        """Fits of a frame the first fit lost, from the previous pose moved onto the voxels and from the automatic
        initial pose; the one that explains most of the voxels, with the flags it earns."""
        best = (fit, explained, set(fit.flags))
        mu, _ = self.hand.segment_frames(start)
        moved = start.copy()
        moved[:3] += image.points.mean(axis=0) - (start[:3] + scale * (mu.mean(axis=0) - start[:3]))
        candidates = [moved]
        try:
            candidates.append(auto_initial_pose(self.hand, image.points))
        except RuntimeError as exc:
            log.info("frame %d: automatic initialisation failed: %s", k, exc)
        for q_start in candidates:
            f, e = self._fit(image, q_start, q_start, scale, estimate)
            if not f.failed and e > best[1]:
                best = (f, e, set(f.flags) | {"re-detected"})
            if best[1] >= MIN_EXPLAINED:
                break
        log.info("frame %d: the fit explained %.0f %% of the voxels; re-detected: %.0f %%", k, 100 * explained,
                 100 * best[1])
        return best

    def _settle_size(self, records: list[dict], images: list[VoxelImage]) -> float:
        """The track's size from the first frames' per-frame estimates; those frames fitted again at it."""
        first = len(records) - len(images)
        fitted = [r for r in records[first:] if not r["flags"] & {"kept-previous", "poor-fit"}]
        # A fit that started far from the voxels or did not settle has let the size take up its pose error.
        good = [r["scale"] for r in fitted if not r["flags"] & {"far-from-initial", "not-converged"}]
        good = good or [r["scale"] for r in fitted]
        scale = float(np.median(good)) if good else 1.0
        log.info("the hand's size: %.4f times the model's (median of %d frames' estimates)", scale, len(good))
        for k, image in enumerate(images, start=first):
            prior = records[k - 1]["q"] if k else records[k]["q"]
            first_pass = records[k]
            records[k] = self._frame(k, image, first_pass["q"], prior, scale, estimate=False,
                                     seconds=first_pass["seconds"])
            records[k]["flags"] |= first_pass["flags"] & {"re-detected"}
        return scale

    def _pose_track(self, records: list[dict], scale: float | None) -> PoseTrack:
        hand = self.hand
        pos, rot = [], []
        for r in records:
            mu, R = hand.segment_frames(r["q"])
            if scale is not None and scale != 1.0:
                mu = r["q"][:3] + scale * (mu - r["q"][:3])
            pos.append(mu)
            rot.append(R)
        ll = np.array([r["ll"] for r in records], float)
        ll[~np.isfinite(ll)] = 0.0  # pose files hold finite numbers; the flags say which frames failed
        explained = np.array([r["explained"] for r in records], float)
        extras = {"explained": np.nan_to_num(explained, nan=0.0)}
        if scale is not None:
            extras["scale"] = np.full(len(records), scale)
        return PoseTrack(
            q=np.array([r["q"] for r in records]), joint_names=np.array(hand.joint_names),
            segment_names=np.array(hand.segment_names), positions=np.array(pos), rotations=np.array(rot),
            log_likelihood=ll, iterations=np.array([r["iterations"] for r in records], int),
            constraint_residual=np.array([r["residual"] for r in records]),
            seconds=np.array([r["seconds"] for r in records]),
            flags=np.array([_flag_value(r["flags"]) for r in records], int),
            converged=np.array([r["converged"] for r in records], bool), extras=extras,
        )
