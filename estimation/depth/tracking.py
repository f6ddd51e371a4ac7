"""Tracking depth images, and fitting the hand's finger lengths to them.

A depth camera's frames go through the one tracking loop, :class:`estimation.tracker.Tracker`, with the hooks of
this source, :class:`DepthHooks`: a lost hand is found again by :func:`~estimation.depth.initial_pose_from_depth`
(fresh candidates against the previous pose), a fit is scored by how far the seen surface lies from the model,
a found hand is refined by :func:`~estimation.depth.search_digits` (each finger re-fitted straight and curled) and,
palm toward the camera, one last fit holding the seen surface on the model's, and each frame keeps the pixels
that back each segment (:func:`~estimation.depth.segment_support`). :func:`track_depth_sequence` tracks a
folder, :func:`stream_depth` any iterable of depth images (a live camera), yielding each pose as it is fitted.
:func:`fit_finger_lengths` scores tracks made with longer and shorter fingers by the model's image against the
hand's pixels.

The hand's overall size: a track of the default adult hand (``hand`` not given, ``size="auto"``) estimates it as it
goes, as voxel tracks do. Its first :data:`SIZE_FRAMES` frames with a hand are tracked at the adult's size, then the
one scale of all lengths and radii is fitted jointly with those frames' poses to their seen points
(:func:`estimation.calibration.fit.fit_size`: the seen surface's signed distance to the rendered hand's capsules,
which tells the size where the voxels' extent does not), and every frame is tracked with the hand at that size.
A hand given (one's own, or the adult at a ``--scale``) is held at its size unless ``size="estimate"``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
import os
from collections.abc import Iterable, Iterator

import numpy as np

from handkin.dimensions import FINGERS, HandDimensions
from handkin.io import PoseTrack
from handkin.model import HandModel

from ..tracker import FLAG_BITS, FrameHooks, Observation, TrackedFrame, Tracker, moved_onto
from .detection import depth_ecm, initial_pose_from_depth, palm_faces_camera, search_digits
from .exceptions import DepthError
from .frames import depth_observations, folder_observations
from .intrinsics import Intrinsics, load_intrinsics
from .segmentation import VIEW_POINTS, visible_points
from .silhouette import silhouette_agreement
from .surface import _surface_error, segment_support
from .view import POINT_WEIGHT
from .voxels import DEFAULT_FILL_BACK, DEFAULT_VOXEL_SIZE

__all__ = [
    "DEPTH_FLAG_BITS",
    "FINGER_LENGTH_FACTORS",
    "REDETECT_DISTANCE",
    "SIZE_FRAMES",
    "SURFACE_REFINE",
    "DepthHooks",
    "fit_finger_lengths",
    "stream_depth",
    "track_depth_sequence",
]

log = logging.getLogger(__name__)


#: The flag a frame without a usable hand gets (one of :data:`estimation.tracker.FLAG_BITS`, kept here by name).
DEPTH_FLAG_BITS = {"no-hand": FLAG_BITS["no-hand"]}
#: :class:`DepthHooks`: a fit whose visible points lie further than this from the model's surface on average
#: (metres) has lost the hand (with ``redetect="on-failure"``, it is re-detected). Good fits measure 1.4-3.6 mm
#: (rendered frames and the SR305 set).
REDETECT_DISTANCE = 0.004
#: :class:`DepthHooks` ``surface_refine``: the weight of :class:`~estimation.depth.DepthView`'s data-to-model
#: term in one last fit of each found frame whose palm faces the camera (the side whose shape the model's
#: cylinders follow; the rendered hand's domed back and the curled fingers hidden behind it are where the term
#: hurts).
SURFACE_REFINE = 1.0
#: How many frames with a hand a depth track estimates the hand's size from (``size="estimate"``).
SIZE_FRAMES = 6
#: The seen points per frame the size is fitted to.
_SIZE_POINTS = 1000


class DepthHooks(FrameHooks):
    """What tracking depth images needs (:class:`estimation.tracker.FrameHooks`).

    Parameters
    ----------
    intrinsics : Intrinsics
    digit_search : bool
        Refine each found hand by re-fitting every finger straight and curled (:func:`search_digits`).
    surface_refine : float
        Weight of the seen-surface term in one last fit of a found hand whose palm faces the camera; 0: none.
    redetect_distance : float, metres
        The loss test: the seen points' mean distance from the model's surface.
    """

    #: Frames of a depth folder may be far apart (the SR305 set: the hand moves up to 9 cm a frame).
    redetect = "always"
    #: Re-detection starts far from the previous pose by design.
    quiet_flags = frozenset({"far-from-initial"})

    def __init__(self, intrinsics: Intrinsics, *, digit_search: bool = True, surface_refine: float = SURFACE_REFINE,
                 redetect_distance: float = REDETECT_DISTANCE):
        if not (math.isfinite(surface_refine) and surface_refine >= 0):
            raise ValueError(f"surface_refine must be finite and >= 0, got {surface_refine!r}")
        if not (math.isfinite(redetect_distance) and redetect_distance > 0):
            raise ValueError(f"redetect_distance must be positive finite metres, got {redetect_distance!r}")
        self.intrinsics = intrinsics
        self.digit_search = bool(digit_search)
        self.surface_refine = float(surface_refine)
        self.redetect_distance = float(redetect_distance)

    def estimator(self, hand):
        return depth_ecm(hand)

    def detect(self, hand, ecm, obs, previous, scale):
        starts = []
        if previous is not None:  # the previous pose, and moved onto these voxels, compete with fresh candidates
            starts = [previous, moved_onto(hand, previous, obs.image.points, scale)]
        return initial_pose_from_depth(hand, obs.image, obs.data, starts=starts, view=obs.view)

    def score(self, hand, q, scale, obs):
        return -_surface_error(hand, q, obs.data, self.intrinsics)

    def lost(self, score):
        return -score > self.redetect_distance

    def refine(self, hand, ecm, obs, fit):
        if self.digit_search:
            fit = search_digits(hand, obs.image, fit, ecm, view=obs.view)
        view = obs.view
        if view is not None and self.surface_refine > 0 and not fit.failed and palm_faces_camera(hand, fit.q):
            points = view.points if view.points is not None else visible_points(obs.data, self.intrinsics,
                                                                                VIEW_POINTS)
            refined = ecm.fit(obs.image, fit.q, q_prior=fit.q, view=view.with_points(points, self.surface_refine))
            if not refined.failed:
                fit = refined
        return fit

    def extras(self, hand, q, obs):
        return {"support": segment_support(hand, q, visible_points(obs.data, self.intrinsics))}

    def no_extras(self, hand):
        return {"support": np.zeros(len(hand.segment_names), int)}


def _tracker(hand, *, intrinsics, ecm, redetect, digit_search, surface_refine, redetect_distance) -> Tracker:
    if redetect not in ("always", "on-failure"):
        raise ValueError(f"redetect must be 'always' or 'on-failure', got {redetect!r}")
    hooks = DepthHooks(intrinsics, digit_search=digit_search, surface_refine=surface_refine,
                       redetect_distance=redetect_distance)
    return Tracker(hand, ecm, hooks=hooks, redetect=redetect)


def _check_start(q0) -> None:
    if isinstance(q0, str) and q0 != "auto":
        raise ValueError(f"q0 must be 'auto' or a pose (nq,), got {q0!r}")


def _size_mode(size: str, hand, dimensions, ecm=None):
    """The hand to track with before its size is known, its dimensions, and whether to estimate the size. An
    ``ecm`` given is of one hand, so "auto" then keeps the size and "estimate" is an error."""
    if size not in ("auto", "estimate", "fixed"):
        raise ValueError(f"size must be 'auto', 'estimate' or 'fixed', got {size!r}")
    if size == "estimate" and ecm is not None:
        raise ValueError("size='estimate' tracks with an ECM of the sized hand: leave out ecm, or give size='fixed'")
    estimate = size == "estimate" or (size == "auto" and hand is None and ecm is None)
    if hand is None:
        dimensions = dimensions or HandDimensions.adult()
        hand = HandModel.from_dimensions(dimensions) if dimensions != HandDimensions.adult() else HandModel()
    if estimate and dimensions is None:
        raise ValueError("size='estimate' with a hand of one's own needs its dimensions (HandDimensions)")
    return hand, dimensions, estimate


def _estimated_size(first: list[Observation], intrinsics: Intrinsics, hand: HandModel, dims: HandDimensions,
                    tracker: Tracker, q0) -> float:
    """The hand's size against ``dims`` from a few frames: tracked with ``hand``, then the one scale fitted jointly
    with their poses to their seen points (module docstring)."""
    from ..calibration.fit import fit_size
    from ..calibration.sequence import DEPTH_NOISE

    with_hand = [obs for obs in first if obs.image is not None and obs.data is not None]
    if not with_hand:
        return 1.0
    track = tracker.track(with_hand, q0)
    points = [visible_points(obs.data, intrinsics, _SIZE_POINTS) for obs in with_hand]
    scale, _ = fit_size(points, track.q, dims, noise=DEPTH_NOISE)
    log.info("the hand's size: %.4f times the model's (fitted to %d frames' seen points)", scale, len(with_hand))
    return scale


def _sized_stream(observations: Iterable[Observation], intrinsics: Intrinsics, hand: HandModel, dims, estimate: bool,
                  q0, make_tracker, progress) -> Iterator[TrackedFrame]:
    """Track observations, estimating the hand's size from the first :data:`SIZE_FRAMES` with a hand first if
    ``estimate``; each frame's ``scale`` is the size against ``hand``'s."""
    if not estimate:
        yield from make_tracker(hand).stream(observations, q0, progress=progress)
        return
    observations = iter(observations)
    first: list[Observation] = []
    for obs in observations:
        first.append(obs)
        if sum(1 for o in first if o.image is not None) >= SIZE_FRAMES:
            break
    scale = _estimated_size(first, intrinsics, hand, dims, make_tracker(hand), q0)
    sized = hand.scaled(scale)
    for frame in make_tracker(sized).stream(itertools.chain(first, observations), q0, progress=progress):
        yield dataclasses.replace(frame, scale=scale)


def stream_depth(depth_images: Iterable[np.ndarray], intrinsics: Intrinsics | str | os.PathLike, *,
                 hand: HandModel | None = None, q0="auto", ecm=None, redetect: str = "on-failure",
                 digit_search: bool = True, surface_refine: float = SURFACE_REFINE,
                 redetect_distance: float = REDETECT_DISTANCE, names=None, progress=None, size: str = "auto",
                 dimensions: HandDimensions | None = None, **options) -> Iterator[TrackedFrame]:
    """Track depth images as they come, a live camera's one at a time, yielding each frame's pose as soon as it is
    fitted (:meth:`estimation.tracker.Tracker.stream`): the loop :func:`track_depth_sequence` runs on a folder.

    Parameters
    ----------
    depth_images : iterable of (H, W) array
        In the camera's depth units.
    intrinsics : Intrinsics or path-like
    redetect : {"on-failure", "always"}
        Video's default, "on-failure"; see :func:`track_depth_sequence`.
    names : iterable of str, optional
        Labels of the frames in messages.
    size, dimensions :
        As :func:`track_depth_sequence`; an estimated size holds back the first :data:`SIZE_FRAMES` frames with a
        hand until it is known. Each frame's ``scale`` is the size against ``hand``'s.
    options :
        ``voxel_size``, ``box``, ``fill_back``, ``fill``, ``free_space``, ``point_weight`` of
        :func:`~estimation.depth.depth_observation`.
    Other parameters as :func:`track_depth_sequence`.
    """
    _check_start(q0)
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    hand, dimensions, estimate = _size_mode(size, hand, dimensions, ecm)
    make_tracker = functools.partial(_tracker, intrinsics=intrinsics, ecm=ecm, redetect=redetect,
                                     digit_search=digit_search, surface_refine=surface_refine,
                                     redetect_distance=redetect_distance)

    yield from _sized_stream(depth_observations(depth_images, intrinsics, names=names, **options), intrinsics,
                             hand, dimensions, estimate, q0, make_tracker, progress)


def track_depth_sequence(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                         voxel_size: float = DEFAULT_VOXEL_SIZE, box=None, hand: HandModel | None = None,
                         fill_back: float = DEFAULT_FILL_BACK, fill: str = "chord", q0="auto", ecm=None, progress=None,
                         free_space: bool = True, digit_search: bool = True, redetect: str = "always",
                         redetect_distance: float = REDETECT_DISTANCE, point_weight: float = POINT_WEIGHT,
                         surface_refine: float = SURFACE_REFINE, observations: list[Observation] | None = None,
                         size: str = "auto", dimensions: HandDimensions | None = None
                         ) -> tuple[PoseTrack, list, list[set[str]]]:
    """Track the hand over a folder of depth images (files in numeric order).

    Parameters
    ----------
    folder : path-like
        Depth PNGs (see :func:`~estimation.depth.list_depth_images`).
    intrinsics : Intrinsics or path-like
        Or a file for :func:`~estimation.depth.load_intrinsics`.
    voxel_size : float, metres
    box : (2, 3) float, metres, optional
        Camera-frame box holding the hand; default the nearest blob.
    hand : HandModel, optional
        Default the default right hand (of ``dimensions``).
    fill_back : float, metres
        Back-side extrusion, see :func:`~estimation.depth.depth_to_voxels`.
    fill : {"chord", "constant"}
        How thick the extrusion is behind each pixel.
    q0 : "auto" or (nq,) float
        First frame's start: "auto" = :func:`initial_pose_from_depth`.
    ecm : ECM, optional
        Per-frame estimator (default :func:`depth_ecm`).
    progress : callable, optional
        Called with the index of each frame once it is fitted.
    free_space : bool
        Fit each frame with its :class:`~estimation.depth.DepthView` (free space in front of the surface,
        silhouette; the default); False fits the voxels alone.
    digit_search : bool
        After each found hand's fit, try every finger straight and curled (:func:`search_digits`).
    redetect : {"always", "on-failure"}
        "always" (default): every frame after the first starts from the best of fresh candidates and the previous
        pose, which frames far apart need (the SR305 set is 20 raw frames apart). "on-failure", for video: a frame
        is fitted from the previous pose and re-detected only when that fit fails or is lost (its visible points
        on average further than ``redetect_distance`` from the model's surface), the better of the two kept.
    redetect_distance : float, metres
        The loss test.
    point_weight : float
        Weight of the view's data-to-model term in every fit; 0 leaves the view its free space and silhouette.
    surface_refine : float
        Weight of that term in one last fit of each found hand whose palm faces the camera; 0 = none.
    observations : list of Observation, optional
        The folder's frames already read (:func:`~estimation.depth.folder_observations`): tracked instead of
        reading the folder again (``voxel_size``, ``box``, ``fill_back``, ``fill``, ``free_space`` and
        ``point_weight`` were theirs).
    size : {"auto", "estimate", "fixed"}
        The hand's overall size (module docstring): ``"estimate"`` fits it to the first :data:`SIZE_FRAMES` frames
        with a hand, ``"fixed"`` keeps ``hand``'s; ``"auto"``, the default, estimates it when neither ``hand``
        nor ``ecm`` is given (the adult hand is not the user's) and keeps a given hand's (an ``ecm`` is of one
        hand, so "estimate" with an ``ecm`` is an error).
    dimensions : HandDimensions, optional
        The hand's dimensions, which the size scales (default the adult right hand's; needed to estimate the size
        of a given ``hand``).

    Returns
    -------
    track : PoseTrack
        One pose per depth image, camera frame. A frame without a usable hand keeps the previous pose (the
        next one at the start) and has ``flags`` bits ``kept-previous`` (16) and ``no-hand`` (32).
        ``extras["support"]`` (T, 16) int: per frame and segment, how many of the hand's pixels back the fit there
        (:func:`segment_support`; 0 in frames without a hand); ``extras["explained"]`` (T,). With the size
        estimated, ``extras["scale"]`` (T,) holds it (the track's one size against ``hand``'s, as a voxel track's)
        and the poses and centroids are those of ``hand.scaled(scale)``.
    images : list of VoxelImage or None
        The voxel images (None for unusable frames).
    flags : list of set of str
        Per frame, the names of its flag bits (empty when all went well).

    Raises
    ------
    DepthError
        No usable frame at all, a missing folder, a bad image; IntrinsicsError for a bad intrinsics file.
    """
    _check_start(q0)
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    hand, dimensions, estimate = _size_mode(size, hand, dimensions, ecm)
    make_tracker = functools.partial(_tracker, intrinsics=intrinsics, ecm=ecm, redetect=redetect,
                                     digit_search=digit_search, surface_refine=surface_refine,
                                     redetect_distance=redetect_distance)

    if observations is None:
        observations = folder_observations(folder, intrinsics, voxel_size=voxel_size, box=box, fill_back=fill_back,
                                           fill=fill, free_space=free_space, point_weight=point_weight)
    seen: list[Observation] = []

    def remember(frames):
        for obs in frames:
            seen.append(obs)
            yield obs

    try:
        frames = list(_sized_stream(remember(observations), intrinsics, hand, dimensions, estimate, q0,
                                    make_tracker, progress))
        if not frames:
            raise ValueError("no frames to track")
        track = make_tracker(hand).pose_track(frames)
        if estimate:
            track = dataclasses.replace(track, extras={**track.extras, "scale": np.array([f.scale for f in frames])})
    except ValueError as exc:
        if "usable hand" not in str(exc):
            raise
        raise DepthError(f"{folder}: no frame holds a usable hand ({len(seen)} depth images)") from None
    flags = [{name for name, bit in FLAG_BITS.items() if b & bit} for b in track.flags]
    return track, [obs.image for obs in seen], flags


#: :func:`fit_finger_lengths`: the factors tried on the four fingers' phalanges, against the adult hand's.
FINGER_LENGTH_FACTORS = (0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)


def fit_finger_lengths(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                       dimensions: HandDimensions | None = None, factors=FINGER_LENGTH_FACTORS, box=None,
                       progress=None) -> tuple[float, dict[float, float]]:
    """How long this hand's fingers are against the model's: the factor on the four fingers' phalanges whose fits
    best cover the hand's pixels.

    The folder is read once and tracked (:func:`track_depth_sequence`, its defaults) once per factor, with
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
        Depth PNGs (see :func:`~estimation.depth.list_depth_images`).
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
    observations = list(folder_observations(folder, intrinsics, box=box))
    scores = {}
    for k in factors:
        try:
            hand = HandModel.from_dimensions(dimensions.with_digit_lengths({f: k for f in FINGERS}))
        except DimensionError as exc:
            raise DepthError(str(exc)) from None
        track, _, _ = track_depth_sequence(folder, intrinsics, hand=hand, observations=observations)
        ious = [silhouette_agreement(hand, q, obs.data, intrinsics).iou
                for q, obs in zip(track.q, observations, strict=True) if obs.data is not None]
        scores[k] = float(np.median(ious))
        log.info("fingers %.3g times as long: median IoU %.3f", k, scores[k])
        if progress is not None:
            progress(k, scores[k])
    return max(scores, key=scores.get), scores

