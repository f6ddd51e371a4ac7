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

__all__ = ["FLAG_BITS", "Tracker", "auto_initial_pose"]

log = logging.getLogger(__name__)

#: Bits of the per-frame ``flags`` array of a tracking result.
FLAG_BITS = {
    "not-converged": 1,
    "projection-failed": 2,
    "nan-likelihood": 4,
    "far-from-initial": 8,
    "kept-previous": 16,
}


def _flag_value(flags: set) -> int:
    return sum(FLAG_BITS[f] for f in flags if f in FLAG_BITS)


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
    """

    def __init__(self, hand: HandModel, ecm: ECM | None = None, *, predict: str = "none"):
        if predict not in ("none", "constant-velocity"):
            raise ValueError(f"predict must be 'none' or 'constant-velocity', got {predict!r}")
        self.hand = hand
        self.ecm = ecm or ECM(hand)
        self.predict = predict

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
        constraint_residual, seconds, flags (bits of :data:`FLAG_BITS`) and converged.
        """
        with single_thread_blas():
            return self._track(frames, q0, progress)

    def _track(self, frames, q0, progress) -> PoseTrack:
        hand = self.hand
        qs, pos, rot, ll, iters, resid, secs, flags, conv, scales = [], [], [], [], [], [], [], [], [], []
        scale = 1.0
        q_prev = q_prevprev = None
        for k, image in enumerate(frames):
            t0 = time.perf_counter()
            if k == 0:
                start = auto_initial_pose(hand, image.points) if isinstance(q0, str) and q0 == "auto" else q0
                start = hand.validate(start)
            elif self.predict == "constant-velocity" and q_prevprev is not None:
                start = hand.clip_to_limits(hand.integrate(q_prev, hand.difference(q_prevprev, q_prev)))
            else:
                start = q_prev
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit: FitResult = self.ecm.fit(image, start, q_prior=q_prev if q_prev is not None else start,
                                              scale=scale)
            f = set(fit.flags)
            q = fit.q
            residual = fit.constraint_residual
            if fit.failed:
                f.add("kept-previous")
                q = q_prev if q_prev is not None else start
                residual = float(np.abs(self.ecm.constraints(hand.to_maximal(q))).max())
                log.warning("frame %d: fit failed (%s); keeping the previous pose", k, ", ".join(sorted(fit.flags)))
            secs.append(time.perf_counter() - t0)
            if not fit.failed:
                scale = fit.scale
            mu, R = hand.segment_frames(q)
            if scale != 1.0:
                mu = q[:3] + scale * (mu - q[:3])
            scales.append(scale)
            qs.append(q)
            pos.append(mu)
            rot.append(R)
            ll.append(fit.log_likelihood[-1] if len(fit.log_likelihood) else np.nan)
            iters.append(fit.n_iter)
            resid.append(residual)
            flags.append(_flag_value(f))
            conv.append(fit.converged)
            q_prevprev, q_prev = q_prev, q
            if progress is not None:
                progress(k)
        if not qs:
            raise ValueError("no frames to track")
        ll_arr = np.array(ll, float)
        ll_arr[~np.isfinite(ll_arr)] = 0.0  # pose files hold finite numbers; the flags say which frames failed
        return PoseTrack(
            q=np.array(qs), joint_names=np.array(hand.joint_names), segment_names=np.array(hand.segment_names),
            positions=np.array(pos), rotations=np.array(rot), log_likelihood=ll_arr,
            iterations=np.array(iters, int), constraint_residual=np.array(resid), seconds=np.array(secs),
            flags=np.array(flags, int), converged=np.array(conv, bool),
            extras={"scale": np.array(scales)} if any(s != 1.0 for s in scales) else {},
        )
