"""Calibrating a hand from a short sequence: voxel images or depth frames, tracked first, then fitted jointly.

The frames are tracked with the adult hand (:class:`estimation.tracker.Tracker`; voxel tracks estimate the hand's
overall size, depth tracks too, see :mod:`estimation.depth.tracking`), which gives each frame's start pose and the
prior's centre, the adult hand at that size. Then :func:`~estimation.calibration.fit.fit_calibration` fits the
proportions and the poses together to each frame's surface points: a voxel image's two boundary layers
(:func:`~estimation.calibration.fit.surface_points`), a depth frame's seen points.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence

import numpy as np

from handkin.dimensions import HandDimensions
from handkin.io import VoxelImage
from handkin.model import HandModel

from .fit import CalibrationResult, fit_calibration, surface_points
from .parameters import LENGTH_PRIOR, RADIUS_PRIOR, Parameters

__all__ = ["DEPTH_NOISE", "MAX_POINTS", "calibrate_depth", "calibrate_voxels", "voxel_noise"]

log = logging.getLogger(__name__)

#: Points per frame the fit uses at most (per boundary layer of a voxel image): at 2.5 mm a layer holds about
#: 6,000 voxels, and a thousand drawn at random tell the proportions as well at a sixth of the cost.
MAX_POINTS = 1000
#: The unit (metres) of a depth frame's residuals: the sensor's noise and the hand's departures from capsules.
DEPTH_NOISE = 0.0015


def voxel_noise(voxel_size: float) -> float:
    """The unit (metres) of a voxel image's residuals: a boundary voxel's centre is anywhere within its voxel of the
    surface, a spread of ``voxel_size / sqrt(12)``; at least half a millimetre."""
    return max(voxel_size / math.sqrt(12.0), 0.0005)


def _result(result: CalibrationResult, seconds: dict) -> CalibrationResult:
    result.timings = {**seconds, "fit": result.seconds}
    result.seconds = float(sum(result.timings.values()))
    return result


def calibrate_voxels(images: Sequence[VoxelImage], *, side: str = "right", q0="auto", track=None,
                     max_points: int = MAX_POINTS, length_prior: float = LENGTH_PRIOR,
                     radius_prior: float = RADIUS_PRIOR, max_iter: int = 30) -> CalibrationResult:
    """The proportions of the hand in a few voxel images (a calibration sequence: open, spread, each digit bent).

    Parameters
    ----------
    images : sequence of VoxelImage
        The calibration frames (about 20).
    side : {"right", "left"}
    q0 : "auto" or (nq,) float
        The first frame's start for the tracker (:meth:`estimation.tracker.Tracker.track`).
    track : PoseTrack, optional
        The frames already tracked with the adult hand of ``side`` (its size in ``extras["scale"]``): skips the
        tracking.
    max_points : int
        Points per frame and layer (:data:`MAX_POINTS`).
    length_prior, radius_prior : float
        The prior's spread, fractions of the adult hand's values at the tracked size.
    max_iter : int
        Levenberg-Marquardt iterations per pass.

    Returns
    -------
    CalibrationResult
        ``timings``: seconds of ``track``, ``points`` and ``fit``; ``seconds`` their sum.

    Raises
    ------
    ValueError
        No frames.
    """
    from ..tracker import Tracker

    images = list(images)
    if not images:
        raise ValueError("no calibration frames")
    adult = HandDimensions.adult(side=side)
    t0 = time.perf_counter()
    if track is None:
        track = Tracker(HandModel.adult(side=side)).track(images, q0)
    scale = float(np.asarray(track.extras.get("scale", [1.0]))[0])
    t1 = time.perf_counter()
    rng = np.random.default_rng(0)
    layers = [surface_points(im.points, im.voxel_size, max_points, rng) for im in images]
    t2 = time.perf_counter()
    params = Parameters.about(adult.scaled(scale), length_prior=length_prior, radius_prior=radius_prior)
    log.info("calibrating from %d voxel frames, the tracked size %.3f times the adult's", len(images), scale)
    result = fit_calibration([p for p, _ in layers], track.q, params,
                             noise=[voxel_noise(im.voxel_size) for im in images], offsets=[o for _, o in layers],
                             max_iter=max_iter)
    return _result(result, {"track": t1 - t0, "points": t2 - t1})


def calibrate_depth(observations, intrinsics, *, side: str = "right", track=None, max_points: int = MAX_POINTS,
                    noise: float = DEPTH_NOISE, length_prior: float = LENGTH_PRIOR,
                    radius_prior: float = RADIUS_PRIOR, max_iter: int = 30, hold_radii: bool = True,
                    silhouette: bool = True) -> CalibrationResult:
    """The proportions of the hand in a few depth frames.

    Parameters
    ----------
    observations : sequence of Observation
        The frames as :func:`estimation.depth.folder_observations` (or :func:`~estimation.depth.depth_observation`)
        makes them; frames without a hand are left out.
    intrinsics : Intrinsics
    side : {"right", "left"}
    track : PoseTrack, optional
        The frames already tracked (:func:`estimation.depth.track_depth_sequence` with the adult hand of
        ``side``; its size, if estimated, in ``extras["scale"]``); by default they are tracked here, the size
        estimated.
    max_points : int
        Seen points per frame.
    noise : float, metres
        The residuals' unit (:data:`DEPTH_NOISE`).
    hold_radii : bool
        Keep the radii at the prior (the default): one view sees the front of each segment only, and a fit to
        its seen points alone thickens the segments behind them (on the SR305 open palm the radii grew by up to
        30 % and the model's image covered the hand's pixels worse).
    silhouette : bool
        Hold the model inside each frame's hand mask too (the default; ``fit_calibration(silhouettes=...)``): the
        seen points tell where a finger's front is, not where it ends when its last segment shows few of them.
    Other parameters as :func:`calibrate_voxels`.

    Returns
    -------
    CalibrationResult
        Its ``q`` holds the poses of the frames with a hand, in order.

    Raises
    ------
    estimation.depth.DepthError
        No frame holds a usable hand.
    """
    from ..depth import DepthError, track_depth_sequence, visible_points

    observations = list(observations)
    t0 = time.perf_counter()
    if track is None:
        track, _, _ = track_depth_sequence(None, intrinsics, hand=HandModel.adult(side=side),
                                           observations=observations, size="estimate",
                                           dimensions=HandDimensions.adult(side=side))
    scale = float(np.asarray(track.extras.get("scale", [1.0]))[0])
    t1 = time.perf_counter()
    keep = [k for k, obs in enumerate(observations) if obs.image is not None and obs.data is not None]
    if not keep:
        raise DepthError("no calibration frame holds a usable hand")
    points = [visible_points(observations[k].data, intrinsics, max_points) for k in keep]
    t2 = time.perf_counter()
    params = Parameters.about(HandDimensions.adult(side=side).scaled(scale), length_prior=length_prior,
                              radius_prior=radius_prior)
    log.info("calibrating from %d depth frames, the tracked size %.3f times the adult's", len(keep), scale)
    hold = [n for n in params.names if n.startswith("radius:")] if hold_radii else []
    silhouettes = None
    if silhouette:
        camera = _depth_camera(intrinsics)
        silhouettes = [([camera], [observations[k].data.mask]) for k in keep]
    result = fit_calibration(points, track.q[keep], params, noise=noise, max_iter=max_iter, hold=hold,
                             silhouettes=silhouettes)
    return _result(result, {"track": t1 - t0, "points": t2 - t1})


def _depth_camera(intrinsics):
    """The depth camera as an :class:`estimation.cameras.Camera` whose world frame is the camera's own."""
    from ..cameras import Camera

    dist = np.zeros(5) if intrinsics.distortion is None else np.asarray(intrinsics.distortion, dtype=float)
    return Camera(K=intrinsics.camera_matrix, dist=dist, R=np.eye(3), t=np.zeros(3), width=intrinsics.width,
                  height=intrinsics.height, name="depth")
