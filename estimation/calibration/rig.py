"""Calibrating a hand from a multi-camera rig: the silhouettes' outlines, not the visual hull's surface.

A visual hull from a few views is larger than the hand: between fingers that curl together, under the palm, along
every edge no camera looks across. Fitted to the hull's surface (:func:`~estimation.calibration.calibrate_voxels`),
the proportions take that phantom volume up, and the calibrated hand comes out worse than the adult one. The
silhouettes themselves are exact where the hull is not: the ray through every pixel of a silhouette's outline grazes
the hand (it is tangent to the hand's surface, wherever along the ray that is). So the rig's calibration fits the
hand's surface to the outline rays of every camera: each ray's point nearest the model (matched again a few times,
as ICP does, since the nearest point moves with the model) is a surface point of the frame, at distance 0 from it.
The frames are tracked first by the rig pipeline's own tracker (hull voxels and silhouette view terms,
:meth:`estimation.pipeline.RigPipeline.tracker`, the adult hand at an estimated size).

The outline's pixels and their rays are OpenCV's (the silhouette view's distance transform,
:func:`estimation.multiview.signed_distance`, and :meth:`~estimation.cameras.Camera.pixel_to_ray`);
the ray-to-model match is the silhouette view's compiled one (:func:`estimation._multiview_kernels.nearest_solids`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Sequence

import numpy as np

from handkin.dimensions import HandDimensions
from handkin.model import HandModel

from ..multiview import signed_distance
from .fit import CalibrationResult, fit_calibration
from .parameters import LENGTH_PRIOR, RADIUS_PRIOR, Parameters
from .sequence import _result

__all__ = ["OUTLINE_NOISE", "OUTLINE_RAYS", "OUTWARD", "calibrate_rig", "outline_gap", "outline_rays", "ray_points"]

log = logging.getLogger(__name__)

#: Outline pixels cast as rays per camera and frame, at most (an even stride along the outline's pixels).
OUTLINE_RAYS = 400
#: The unit (metres) of an outline point's residual: about half a pixel at the rig's working distance (the
#: combined silhouettes follow the thermal edge to within a pixel), plus the rendered hand's departure from capsules.
OUTLINE_NOISE = 0.0008
#: A ray whose nearest point is farther than this from the model at the match is left out of that round: an
#: outline the model does not explain (the wrist's cut, a hand-sized blob of noise).
MAX_GAP = 0.015
#: Pixels outward of an outline pixel's centre that its ray goes through: half a pixel to the mask's edge, and a
#: quarter more since the rig's combined silhouettes follow the thermal optics' blurred edge, inside the hand's
#: image (:class:`estimation.rig.SilhouettePipeline`). Measured on two rendered hands of other proportions: at 0.5
#: the calibrated radii came out 0.25 mm thin on average, at 1.0 0.2 mm thick.
OUTWARD = 0.75


def outline_rays(cameras: Sequence, masks: Sequence, *, per_camera: int = OUTLINE_RAYS, outward: float = OUTWARD
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The rays through the outline pixels of every camera's silhouette.

    An outline pixel is a silhouette pixel with a background pixel among its four neighbours; its ray goes through
    the point ``outward`` pixels out of its centre (along the signed distance's gradient; half a pixel is where the
    mask's edge runs between the pixel centres inside and outside, :data:`OUTWARD` says why the default is more).

    Parameters
    ----------
    cameras : sequence of Camera
    masks : sequence of (H, W) bool or None, one per camera (None: the camera saw nothing this frame)
    per_camera : int
        At most about this many rays per camera.
    outward : float, pixels

    Returns
    -------
    origins, directions : (M, 3) float, world frame (unit directions)
    """
    if len(masks) != len(cameras):
        raise ValueError(f"need one mask (or None) per camera: {len(cameras)} cameras, got {len(masks)} masks")
    origins, directions = [], []
    for cam, mask in zip(cameras, masks, strict=True):
        if mask is None:
            continue
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != tuple(cam.shape):
            raise ValueError(f"a mask must be its camera's {tuple(cam.shape)}, got {mask.shape}")
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size == 0:
            continue
        cols = np.flatnonzero(mask.any(axis=0))
        r0, c0 = max(int(rows[0]) - 2, 0), max(int(cols[0]) - 2, 0)
        r1, c1 = min(int(rows[-1]) + 3, mask.shape[0]), min(int(cols[-1]) + 3, mask.shape[1])
        win = np.ascontiguousarray(mask[r0:r1, c0:c1], dtype=np.uint8)
        sdf, du, dv = signed_distance(win)
        vv, uu = np.nonzero((win > 0) & (sdf >= -0.5))  # the inside pixels with an outside 4-neighbour
        if uu.size == 0:
            continue
        stride = max(1, int(math.ceil(uu.size / max(int(per_camera), 1))))
        vv, uu = vv[::stride], uu[::stride]
        g = np.stack([du[vv, uu], dv[vv, uu]], axis=1).astype(np.float64)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        pixels = np.stack([uu + c0, vv + r0], axis=1) + float(outward) * g
        o, d = cam.pixel_to_ray(pixels)
        ok = np.all(np.isfinite(d), axis=1)
        origins.append(o[ok])
        directions.append(d[ok])
    if not origins:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(origins), np.concatenate(directions)


def _nearest(hand: HandModel, q, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each ray's point nearest the model's surface at pose q (M, 3), and its gap from the surface (M,)."""
    from .._multiview_kernels import nearest_solids

    means, rotations = hand.segment_frames(q)
    _, radius, half, centre, axis = hand.placed_solids(means, rotations)
    m = len(origins)
    best = np.zeros(m, dtype=np.int64)
    on_axis, on_ray, gap = np.empty((m, 3)), np.empty((m, 3)), np.empty(m)
    ends, axes = centre - half[:, None] * axis, 2.0 * half[:, None] * axis
    nearest_solids(np.ascontiguousarray(origins, dtype=float), np.ascontiguousarray(directions, dtype=float),
                   np.ascontiguousarray(ends), np.ascontiguousarray(axes), np.ascontiguousarray(radius), best, on_axis,
                   on_ray, gap)
    return on_ray, gap


def ray_points(hand: HandModel, q, origins: np.ndarray, directions: np.ndarray, *, max_gap: float = MAX_GAP
               ) -> np.ndarray:
    """Each ray's point nearest the model's surface at pose q (rays farther than ``max_gap`` left out), (K, 3)."""
    points, gap = _nearest(hand, q, origins, directions)
    return points[np.abs(gap) <= max_gap]


def outline_gap(hand: HandModel, q, origins: np.ndarray, directions: np.ndarray, *, max_gap: float = MAX_GAP
                ) -> float:
    """How far the outline rays pass from the model at pose q: the mean of their gaps' magnitudes, each at most
    ``max_gap`` (metres; lower is better). Unlike the hull voxels a pose explains, it tells a finger placed in the
    hull's phantom volume from one where the images show it."""
    if len(origins) == 0:
        return math.inf
    _, gap = _nearest(hand, q, origins, directions)
    return float(np.mean(np.minimum(np.abs(gap), max_gap)))


def calibrate_rig(pipeline, frames: Iterable, *, side: str = "right", q0="auto", track=None,
                  rays: int = OUTLINE_RAYS, rounds: int = 2, noise: float = OUTLINE_NOISE,
                  length_prior: float = LENGTH_PRIOR, radius_prior: float = RADIUS_PRIOR, max_iter: int = 30
                  ) -> CalibrationResult:
    """The proportions of the hand seen by a calibrated rig in a few frames (a calibration sequence).

    Parameters
    ----------
    pipeline : estimation.pipeline.RigPipeline
        The rig's cameras and fitted silhouettes.
    frames : iterable of MultiFrame
        The calibration frames (about 20: open, spread, each digit bent).
    side : {"right", "left"}
    q0 : "auto" or (nq,) float
        The first frame's start for the tracker.
    track : PoseTrack, optional
        The frames already tracked by ``pipeline.tracker`` with the adult hand of ``side`` (its size in
        ``extras["scale"]``): skips the tracking (the frames are still segmented for their outlines).
    rays : int
        Outline rays per camera and frame (:data:`OUTLINE_RAYS`).
    rounds : int
        How many times the rays are matched to the model and the fit run from the last one's result.
    noise : float, metres
        The outline points' unit (:data:`OUTLINE_NOISE`).
    length_prior, radius_prior, max_iter : as :func:`~estimation.calibration.calibrate_voxels`

    Returns
    -------
    CalibrationResult
        ``q`` the poses of the frames with a hand, in order; ``timings``: seconds of ``track`` (segmentation,
        carving and tracking), ``points`` (the rays and their matches) and ``fit``.

    Raises
    ------
    ValueError
        No frame with a hand, or ``rounds`` below 1.
    """
    if int(rounds) < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds!r}")
    t0 = time.perf_counter()
    masks: list = []
    observations = list(pipeline.observations(frames, threads=False, keep_masks=masks))
    if track is None:
        track = pipeline.tracker(HandModel.adult(side=side), size="estimate").track(observations, q0)
    if len(track.q) != len(observations):
        raise ValueError(f"the track has {len(track.q)} frames, the calibration {len(observations)}")
    keep = [k for k, obs in enumerate(observations) if obs.image is not None]  # the others are flagged no-hand
    if not keep:
        raise ValueError("no calibration frame holds a hand")
    scale = float(np.asarray(track.extras.get("scale", [1.0]))[0])
    cams = tuple(pipeline.cameras)
    ray_sets = [outline_rays(cams, masks[k], per_camera=rays) for k in keep]
    hand = HandModel.adult(side=side).scaled(scale)
    q = _restart(pipeline, hand, [observations[k] for k in keep], np.asarray(track.q, dtype=float)[keep], ray_sets)
    t1 = time.perf_counter()
    params = Parameters.about(HandDimensions.adult(side=side).scaled(scale), length_prior=length_prior,
                              radius_prior=radius_prior)
    theta, t_points, t_fit, result = None, 0.0, 0.0, None
    log.info("calibrating from %d rig frames, %d outline rays each on average, the tracked size %.3f times the "
             "adult's", len(keep), int(np.mean([len(o) for o, _ in ray_sets])), scale)
    for _round in range(int(rounds)):
        t2 = time.perf_counter()
        points = [ray_points(hand, q[f], o, d) for f, (o, d) in enumerate(ray_sets)]
        t3 = time.perf_counter()
        result = fit_calibration(points, q, params, noise=noise, max_iter=max_iter, theta0=theta)
        t_points += t3 - t2
        t_fit += time.perf_counter() - t3
        theta = np.array([p.value for p in result.parameters])
        q = result.q
        hand = HandModel.from_dimensions(result.dimensions)
    result.seconds = t_fit  # every round's fit
    return _result(result, {"track": t1 - t0, "points": t_points})


def _restart(pipeline, hand: HandModel, observations: list, q: np.ndarray, ray_sets: list) -> np.ndarray:
    """The calibration frames' start poses: each frame fitted from the pose tracked into it and from the best of
    the first frame (the open hand the sequence starts from: every later frame is it with one digit bent or the
    fingers spread), whichever leaves the outline rays nearer the model (:func:`outline_gap`). A calibration
    sequence's frames are far apart; a digit bent in one frame and straight in the next loses the track, which the
    open hand's start recovers."""
    tracker = pipeline.tracker(hand, size="fixed")
    out = np.array(q, dtype=float)
    gaps = [outline_gap(hand, out[k], *ray_sets[k]) for k in range(len(out))]
    for k in range(1, len(out)):
        for start in (out[k - 1], out[0]):
            fit = tracker.track([observations[k]], start)
            gap = outline_gap(hand, fit.q[0], *ray_sets[k])
            if gap < gaps[k]:
                out[k], gaps[k] = fit.q[0], gap
    log.info("calibration frames' outline gaps after the restarts: %s mm", " ".join(f"{g * 1e3:.1f}" for g in gaps))
    return out
