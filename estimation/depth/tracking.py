"""Tracking a folder of depth images, and fitting the hand's finger lengths to one.

:func:`track_depth_sequence` tracks a folder of depth images: per frame a re-detection (fresh candidates
against the previous pose), the fit, and :func:`~estimation.depth.search_digits`, which re-fits each finger
straight and curled. :func:`fit_finger_lengths` scores tracks of the folder made with longer and shorter
fingers by the model's image against the hand's pixels.
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings

import numpy as np

from handkin.dimensions import FINGERS, HandDimensions
from handkin.io import PoseTrack
from handkin.model import HandModel

from .detection import depth_ecm, initial_pose_from_depth, palm_faces_camera, search_digits
from .exceptions import DepthError
from .intrinsics import Intrinsics, load_intrinsics
from .segmentation import VIEW_POINTS, visible_points
from .silhouette import silhouette_agreement
from .surface import _surface_error, segment_support
from .view import POINT_WEIGHT, DepthView
from .voxels import DEFAULT_FILL_BACK, DEFAULT_VOXEL_SIZE, load_depth_sequence

__all__ = [
    "DEPTH_FLAG_BITS",
    "FINGER_LENGTH_FACTORS",
    "REDETECT_DISTANCE",
    "SURFACE_REFINE",
    "fit_finger_lengths",
    "track_depth_sequence",
]

log = logging.getLogger(__name__)


#: Flag bits this module adds to a tracking result's ``flags`` (beside :data:`estimation.tracker.FLAG_BITS`).
DEPTH_FLAG_BITS = {"no-hand": 32}
#: :func:`track_depth_sequence` ``redetect="on-failure"``: a fit from the previous pose whose visible points lie
#: further than this from the model's surface on average (metres) is re-detected. Good fits measure 1.4-3.6 mm
#: (rendered frames and the SR305 set).
REDETECT_DISTANCE = 0.004
#: :func:`track_depth_sequence` ``surface_refine``: the weight of :class:`~estimation.depth.DepthView`'s
#: data-to-model term in one last fit of each frame whose palm faces the camera (the side whose shape the model's
#: cylinders follow; the rendered hand's domed back and the curled fingers hidden behind it are where the term
#: hurts).
SURFACE_REFINE = 1.0


def track_depth_sequence(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                         voxel_size: float = DEFAULT_VOXEL_SIZE, box=None, hand: HandModel | None = None,
                         fill_back: float = DEFAULT_FILL_BACK, fill: str = "chord", q0="auto", ecm=None, progress=None,
                         free_space: bool = True, digit_search: bool = True, redetect: str = "always",
                         redetect_distance: float = REDETECT_DISTANCE,
                         point_weight: float = POINT_WEIGHT,
                         surface_refine: float = SURFACE_REFINE) -> tuple[PoseTrack, list, list[set[str]]]:
    """Track the hand over a folder of depth images (files in numeric order).

    Parameters
    ----------
    folder : path-like
        Depth PNGs (see :func:`list_depth_images`).
    intrinsics : Intrinsics or path-like
        Or a file for :func:`load_intrinsics`.
    voxel_size : float, metres
    box : (2, 3) float, metres, optional
        Camera-frame box holding the hand; default the nearest blob.
    hand : HandModel, optional
        Default the default right hand.
    fill_back : float, metres
        Back-side extrusion, see :func:`depth_to_voxels`.
    fill : {"chord", "constant"}
        How thick the extrusion is behind each pixel, see :func:`depth_to_voxels`.
    q0 : "auto" or (nq,) float
        First frame's start: "auto" = :func:`initial_pose_from_depth`.
    ecm : ECM, optional
        Per-frame estimator (default :func:`depth_ecm`).
    progress : callable, optional
        Called with the index of each tracked (usable) frame.
    free_space : bool
        Fit each frame with its :class:`DepthView` (free space in front of the surface, silhouette; the default,
        see its figures); False fits the voxels alone.
    digit_search : bool
        After each frame's fit, try every finger straight and curled (:func:`search_digits`).
    redetect : {"always", "on-failure"}
        "always" (default): every frame after the first starts from the best of fresh candidates
        (:func:`initial_pose_from_depth`) and the previous pose, which frames far apart need (the SR305 set is
        20 raw frames apart, the hand moving up to 9 cm a frame). "on-failure", for video: a frame is fitted from
        the previous pose alone and kept if the fit is good (its visible points on average within
        ``redetect_distance`` of the model's surface); only the others are re-detected and digit-searched. On
        consecutive frames it is about eight times faster and nearly as accurate ("always" gives every
        palm-facing frame the last fit against the surface points, ``surface_refine``, "on-failure" only the
        frames it re-detects); on frames far apart, such as the SR305 set's, the roll lags.
    redetect_distance : float, metres
        The "on-failure" test.
    point_weight : float
        Weight of the view's data-to-model term (:meth:`DepthView.point_residuals`) in every fit; 0 leaves the
        view its free space and silhouette only.
    surface_refine : float
        Weight of that term in one last fit of each re-detected frame whose palm faces the camera
        (:func:`palm_faces_camera`), from the frame's pose; 0 = no such fit. See :data:`SURFACE_REFINE`. (With
        ``redetect="on-failure"``, the frames kept from the previous pose are not refined: that path stays fast.)

    Returns
    -------
    track : PoseTrack
        One pose per depth image, camera frame. A frame without a usable hand keeps the previous pose (the
        next one at the start) and has ``flags`` bits ``kept-previous`` (16) and ``no-hand`` (32,
        :data:`DEPTH_FLAG_BITS`). ``extras["support"]`` (T, 16) int: per frame and segment, how many of the
        hand's pixels back the fit there (:func:`segment_support`; 0 in frames without a hand).
    images : list of VoxelImage or None
        The voxel images (None for unusable frames).
    flags : list of set of str
        Per frame, the names of its flag bits (empty when all went well).

    Raises
    ------
    DepthError
        No usable frame at all, a missing folder, a bad image; IntrinsicsError for a bad intrinsics file.
    """
    from ..tracker import FLAG_BITS

    hand = hand or HandModel()
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    pairs = load_depth_sequence(folder, intrinsics, voxel_size, box=box, fill_back=fill_back, fill=fill,
                                with_segmentation=True)
    images = [image for image, _ in pairs]
    good = [k for k, image in enumerate(images) if image is not None]
    if not good:
        raise DepthError(f"{folder}: no frame holds a usable hand ({len(images)} depth images)")
    if isinstance(q0, str) and q0 != "auto":
        raise ValueError(f"q0 must be 'auto' or a pose (nq,), got {q0!r}")
    if redetect not in ("always", "on-failure"):
        raise ValueError(f"redetect must be 'always' or 'on-failure', got {redetect!r}")
    if not (math.isfinite(surface_refine) and surface_refine >= 0):
        raise ValueError(f"surface_refine must be finite and >= 0, got {surface_refine!r}")
    if not (math.isfinite(redetect_distance) and redetect_distance > 0):
        raise ValueError(f"redetect_distance must be positive finite metres, got {redetect_distance!r}")
    from ..ecm import ConvergenceWarning

    ecm = ecm or depth_ecm(hand)
    qs, ll, iters, resid, secs, bits, conv = [], [], [], [], [], [], []
    for n, k in enumerate(good):
        t0 = time.perf_counter()
        image, seg = pairs[k]
        view = DepthView.from_segmentation(seg, intrinsics, point_weight=point_weight) if free_space else None
        fit = None
        if qs and redetect == "on-failure":  # video: the fit from the previous pose, kept unless it fails
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(image, qs[-1], q_prior=qs[-1], view=view)
            distance = _surface_error(hand, fit.q, seg, intrinsics)
            if fit.failed or distance > redetect_distance:
                log.info("frame %d: the fit from the previous pose is %.1f mm off the surface; re-detecting", k,
                         1e3 * distance)
                fit = None
        if fit is None:
            if n == 0 and not isinstance(q0, str):
                start = hand.validate(q0)
            else:
                # Re-detection: the previous pose, and moved onto these voxels, compete with fresh candidates; the
                # frames of a real capture can be far apart (the SR305 set moves the hand up to 9 cm a frame).
                starts = []
                if qs:
                    moved = qs[-1].copy()
                    mu, _ = hand.segment_frames(moved)
                    moved[:3] += image.points.mean(axis=0) - mu.mean(axis=0)
                    starts = [qs[-1], moved]
                start = initial_pose_from_depth(hand, image, seg, starts=starts, view=view)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(image, start, q_prior=start, view=view)
                if digit_search and not fit.failed:
                    fit = search_digits(hand, image, fit, ecm, view=view)
                if view is not None and surface_refine > 0 and not fit.failed and palm_faces_camera(hand, fit.q):
                    points = view.points if view.points is not None else visible_points(seg, intrinsics, VIEW_POINTS)
                    fine = view.with_points(points, surface_refine)
                    refined = ecm.fit(image, fit.q, q_prior=fit.q, view=fine)
                    if not refined.failed:
                        fit = refined
        f = set(fit.flags) - {"far-from-initial"}
        q = fit.q
        if fit.failed:
            f.add("kept-previous")
            q = qs[-1] if qs else start
            log.warning("frame %d: fit failed (%s); keeping the previous pose", k, ", ".join(sorted(fit.flags)))
        qs.append(q)
        ll.append(fit.log_likelihood[-1] if len(fit.log_likelihood) else 0.0)
        iters.append(fit.n_iter)
        resid.append(fit.constraint_residual)
        bits.append(sum(FLAG_BITS[name] for name in f if name in FLAG_BITS))
        conv.append(fit.converged)
        secs.append(time.perf_counter() - t0)
        if progress is not None:
            progress(n)
    frames = [hand.segment_frames(q) for q in qs]
    support = np.array([segment_support(hand, q, visible_points(pairs[k][1], intrinsics)) for q, k in zip(qs, good,
                                                                                                        strict=True)])
    track = PoseTrack(
        q=np.array(qs), joint_names=np.array(hand.joint_names), segment_names=np.array(hand.segment_names),
        positions=np.array([p for p, _ in frames]), rotations=np.array([r for _, r in frames]),
        log_likelihood=np.nan_to_num(np.array(ll, float)), iterations=np.array(iters, int),
        constraint_residual=np.array(resid, float), seconds=np.array(secs), flags=np.array(bits, int),
        converged=np.array(conv, bool))
    index = np.searchsorted(good, np.arange(len(images)), side="right") - 1  # the previous usable frame
    index = np.maximum(index, 0)
    missing = np.array([image is None for image in images])
    bits = track.flags[index] if track.flags is not None else np.zeros(len(images), int)
    bits = np.where(missing, FLAG_BITS["kept-previous"] | DEPTH_FLAG_BITS["no-hand"], bits)
    names = {**FLAG_BITS, **DEPTH_FLAG_BITS}
    flags = [{name for name, bit in names.items() if b & bit} for b in bits]

    def per_frame(values):
        return None if values is None else np.asarray(values)[index]

    full = PoseTrack(
        q=track.q[index], joint_names=track.joint_names, segment_names=track.segment_names,
        positions=track.positions[index], rotations=track.rotations[index],
        log_likelihood=per_frame(track.log_likelihood), iterations=per_frame(track.iterations),
        constraint_residual=per_frame(track.constraint_residual), seconds=per_frame(track.seconds),
        flags=bits.astype(int), converged=np.where(missing, False, per_frame(track.converged)),
        extras={"support": np.where(missing[:, None], 0, support[index])},
    )
    return full, images, flags


#: :func:`fit_finger_lengths`: the factors tried on the four fingers' phalanges, against the adult hand's.
FINGER_LENGTH_FACTORS = (0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)


def fit_finger_lengths(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                       dimensions: HandDimensions | None = None, factors=FINGER_LENGTH_FACTORS, box=None,
                       progress=None) -> tuple[float, dict[float, float]]:
    """How long this hand's fingers are against the model's: the factor on the four fingers' phalanges whose fits
    best cover the hand's pixels.

    The folder is tracked (:func:`track_depth_sequence`, its defaults) once per factor, with
    ``dimensions.with_digit_lengths`` of that factor on every finger, and each track scored by the median over its
    frames of the model's image against the hand's pixels (:func:`silhouette_agreement`'s IoU). A model whose
    fingers are too long hangs past the fingertips; one whose fingers are too short leaves them bare. The points'
    distance to the model cannot judge this (fingertips left bare cost it little), nor can one fit: the fit slides
    the hand along its fingers. An open hand with the fingers apart shows their lengths best. A grid search, since
    each score is a whole track; written here because it is this estimator's own calibration.

    On rendered open hands the score peaks one step (0.05) short of the true factor: take the answer as good to
    about 0.05, from frames in which the fingers are seen long (``docs/benchmarks.md``).

    Parameters
    ----------
    folder : path-like
        Depth PNGs (see :func:`list_depth_images`).
    intrinsics : Intrinsics or path-like
    dimensions : HandDimensions, optional
        The hand whose fingers are scaled (default the adult right hand; its side and size as tracked).
    factors : sequence of float
        Positive factors to try.
    box : (2, 3) float, metres, optional
        As for :func:`track_depth_sequence`.
    progress : callable, optional
        Called with each factor and its score as it is done.

    Returns
    -------
    best : float
        The factor of the highest score.
    scores : dict
        Factor -> median IoU.

    Raises
    ------
    DepthError
        As :func:`track_depth_sequence`; also for an empty or non-positive ``factors``.
    """
    from handkin.exceptions import DimensionError

    factors = [float(k) for k in factors]
    if not factors or not all(math.isfinite(k) and k > 0 for k in factors):
        raise DepthError(f"factors must be positive finite numbers, got {factors!r}")
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    dimensions = dimensions or HandDimensions.adult()
    pairs = load_depth_sequence(folder, intrinsics, box=box, fill_back=0.0, with_segmentation=True)
    scores = {}
    for k in factors:
        try:
            hand = HandModel.from_dimensions(dimensions.with_digit_lengths({f: k for f in FINGERS}))
        except DimensionError as exc:
            raise DepthError(str(exc)) from None
        track, _, _ = track_depth_sequence(folder, intrinsics, hand=hand, box=box)
        ious = [silhouette_agreement(hand, q, seg, intrinsics).iou
                for q, (_, seg) in zip(track.q, pairs, strict=True) if seg is not None]
        scores[k] = float(np.median(ious))
        log.info("fingers %.3g times as long: median IoU %.3f", k, scores[k])
        if progress is not None:
            progress(k, scores[k])
    return max(scores, key=scores.get), scores
