"""The multi-camera system as one streaming pipeline: camera frames in, poses out.

A frame source is any iterable of :class:`MultiFrame` (one instant of every camera: a color and/or a thermal image
each, None for what a camera did not deliver): the rendered rig (:meth:`estimation.rig.SyntheticRig.frames`), a
recorded rig folder (:func:`estimation.rigfolder.rig_frames`), a live capture loop. :class:`RigPipeline` turns
each into an :class:`~estimation.tracker.Observation` in three stages,

1. **silhouettes**: per camera Horprasert color and thermal-window silhouettes, combined and cleaned
   (:class:`~estimation.rig.SilhouettePipeline`);
2. **carving**: shape-from-silhouette (:class:`~estimation.carving.VoxelCarver`) and the silhouettes' view terms
   (:class:`~estimation.multiview.SilhouetteView`);
3. **tracking**: the one tracking loop (:class:`~estimation.tracker.Tracker`) with :class:`RigHooks`,

and with ``threads=True`` runs each stage in a thread of its own, joined by bounded queues, so that one frame's
silhouettes are made while the previous one is carved and the one before tracked. The stages' heavy parts are
OpenCV calls and compiled loops that release the GIL, so they overlap on two cores (``bench/bench_pipeline.py``
measures it). A camera that misses a frame (its images None) does not constrain that frame's hull, gives no view
term, and the frame is flagged ``camera-missing`` (``extras["cameras"]`` of the track says which cameras saw
it); a frame no camera delivered, or whose hull is empty, is a frame without a hand (flagged ``no-hand``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from handkin.io import PoseTrack, VoxelImage
from handkin.model import HandModel

from ._threads import ahead
from .cameras import CameraRig
from .carving import EmptyHullError, VoxelCarver
from .ecm import ECM
from .multiview import SilhouetteView
from .tracker import Observation, TrackedFrame, Tracker, VoxelHooks

__all__ = [
    "LM_ITER",
    "MAX_FIT_VOXELS",
    "OUTLIER_WEIGHT",
    "VIEW_OPTIONS",
    "MultiFrame",
    "RigData",
    "RigHooks",
    "RigPipeline",
    "frames_of",
    "rig_ecm",
]

log = logging.getLogger(__name__)

#: Prior of the ECM's uniform outlier component for carved hulls: a visual hull from four views holds phantom
#: volume the hand does not (between curled fingers and under the palm), which the mixture would otherwise stretch
#: over. Measured on the demo's wave with the silhouette view and :data:`MAX_FIT_VOXELS`: 0.65 does better than 0.5,
#: 0.35 and 0.2, 0.8 no better (``docs/benchmarks.md``, "The multi-camera pipeline").
OUTLIER_WEIGHT = 0.65
#: Keywords of :class:`~estimation.multiview.SilhouetteView` in the rig's fits, measured on the demo's wave: sigma
#: 1 mm (at 3 mm the terms barely count against the voxels); inset 0.85 tracked best on three rig seeds (RMS
#: geodesic 2.96 / 3.05 / 3.11 deg against 3.10 / 3.21 / 3.31 at 0.8; at 0.9 one seed loses a frame, at 1.0 the
#: model, thicker than the rendered fingers, is pushed off them).
VIEW_OPTIONS = {"sigma": 0.001, "inset": 0.85, "ray_weight": 1.0, "rays_per_camera": 150}
#: The fit takes an even stride through the hull's voxels, at most this many of them (the carved hull itself is
#: kept whole). The E-step's cost grows with the voxels, and a hull of 20,000 voxels (2.5 mm) holds no more about the
#: pose than a quarter of them once the silhouettes' view terms hold the fine detail: on the demo's wave, every 4th
#: voxel tracks better than all of them (3.1 against 3.3 deg, the silhouettes weighing more), every 8th worse; 6000
#: takes every 4th of the demo's 20,600.
MAX_FIT_VOXELS = 6000


#: Levenberg-Marquardt iterations per M-step in the rig's fits: one (the ECM's default is 3). With the view's
#: terms, each costs a Jacobian of the view too; on the demo's wave one per M-step tracks as well (3.10 deg, 1.15
#: mm, none lost, against 3.10 / 1.13) with 26 evaluations of the residuals a frame instead of 64.
LM_ITER = 1


def rig_ecm(hand: HandModel, **options) -> ECM:
    """The joint-space ECM of carved hulls: :data:`OUTLIER_WEIGHT` and :data:`LM_ITER` unless ``options`` say
    otherwise."""
    options.setdefault("outlier_weight", OUTLIER_WEIGHT)
    options.setdefault("lm_iter", LM_ITER)
    return ECM(hand, **options)


@dataclass(frozen=True)
class MultiFrame:
    """One instant of a multi-camera rig.

    Attributes
    ----------
    color : tuple of (H, W, 3) uint8 or None, one per camera
    thermal : tuple of (H, W) float or None, one per camera
        The camera's values (degrees C unless the silhouettes convert them).
    index : int
        The frame's number in its sequence.
    name : str, optional
        Where it came from, for messages.
    """

    color: tuple
    thermal: tuple
    index: int = 0
    name: str | None = None

    def __post_init__(self):
        if len(self.color) != len(self.thermal):
            raise ValueError(f"a multi-camera frame needs one color and one thermal entry per camera (None for "
                             f"none), got {len(self.color)} and {len(self.thermal)}")
        object.__setattr__(self, "color", tuple(self.color))
        object.__setattr__(self, "thermal", tuple(self.thermal))

    @property
    def cameras(self) -> np.ndarray:
        """(n,) bool: which cameras delivered an image for this instant."""
        return np.array([c is not None or t is not None for c, t in zip(self.color, self.thermal, strict=True)])


@dataclass(frozen=True)
class RigData:
    """What a rig observation carries besides the voxels it is fitted to (:attr:`Observation.data`).

    Attributes
    ----------
    cameras : (n,) bool, which cameras saw the frame
    hull : VoxelImage or None, the whole carved hull (the observation's image may be a stride through it)
    """

    cameras: np.ndarray
    hull: VoxelImage | None = None


class RigHooks(VoxelHooks):
    """:class:`~estimation.tracker.VoxelHooks` for carved hulls, keeping per frame which cameras saw it
    (``extras["cameras"]``, (n,) bool)."""

    def __init__(self, n_cameras: int):
        self.n_cameras = int(n_cameras)

    def estimator(self, hand):
        return rig_ecm(hand)

    def extras(self, hand, q, obs):
        seen = obs.data.cameras if obs.data is not None else np.ones(self.n_cameras, bool)
        return {"cameras": np.asarray(seen, dtype=bool)}

    def no_extras(self, hand):
        return {"cameras": np.zeros(self.n_cameras, bool)}


@dataclass
class _Item:
    frame: MultiFrame
    timings: dict = field(default_factory=dict)
    masks: list | None = None



class RigPipeline:
    """Silhouettes, carving and tracking of a calibrated multi-camera rig, frame after frame.

    Parameters
    ----------
    cameras : CameraRig
        The calibrated cameras, in the order of the frames' entries.
    silhouettes : SilhouettePipeline
        Fitted to the cameras' background frames.
    bounds : (2, 3) float, metres
        The workspace box that is carved.
    voxel_size : float, metres
    view : bool
        Fit each frame with its silhouettes' view terms (:class:`~estimation.multiview.SilhouetteView`,
        :data:`VIEW_OPTIONS`); False fits the hull's voxels alone.
    view_options : dict, optional
        Keywords of :class:`~estimation.multiview.SilhouetteView` replacing :data:`VIEW_OPTIONS`' entries.
    carver : VoxelCarver, optional
        Built from ``cameras``, ``bounds`` and ``voxel_size`` (largest connected component kept) when not given.
    max_fit_voxels : int or None
        The fit's voxels: an even stride through the hull's, at most this many (:data:`MAX_FIT_VOXELS`); None: all.
    """

    def __init__(self, cameras: CameraRig, silhouettes, bounds, *, voxel_size: float = 0.0025, view: bool = True,
                 view_options: dict | None = None, carver: VoxelCarver | None = None,
                 max_fit_voxels: int | None = MAX_FIT_VOXELS):
        if max_fit_voxels is not None and int(max_fit_voxels) < 16:
            raise ValueError(f"max_fit_voxels must be at least 16 (or None), got {max_fit_voxels!r}")
        self.max_fit_voxels = None if max_fit_voxels is None else int(max_fit_voxels)
        self.cameras = cameras if isinstance(cameras, CameraRig) else CameraRig(tuple(cameras))
        if silhouettes.n_cameras != len(self.cameras):
            raise ValueError(f"the silhouettes are fitted for {silhouettes.n_cameras} cameras, the rig has "
                             f"{len(self.cameras)}")
        self.silhouettes = silhouettes
        self.carver = carver or VoxelCarver(self.cameras, bounds, voxel_size, cleanup="largest")
        self.view = bool(view)
        self.view_options = {**VIEW_OPTIONS, **(view_options or {})}
        self._full = [np.ones(cam.shape, dtype=bool) for cam in self.cameras]

    @property
    def n_cameras(self) -> int:
        return len(self.cameras)

    # ------------------------------------------------------------------ the stages
    def _check(self, frame: MultiFrame) -> None:
        if len(frame.color) != self.n_cameras:
            raise ValueError(f"frame {frame.name or frame.index} has {len(frame.color)} cameras' images, the rig "
                             f"{self.n_cameras}")

    def _silhouettes(self, item: _Item) -> _Item:
        self._check(item.frame)
        t0 = time.perf_counter()
        item.masks = self.silhouettes.masks(item.frame.color, item.frame.thermal)
        item.timings["silhouettes"] = time.perf_counter() - t0
        return item

    def _observation(self, item: _Item) -> Observation:
        frame, masks = item.frame, item.masks
        seen = np.array([m is not None for m in masks])
        flags = frozenset() if seen.all() else frozenset({"camera-missing"})
        name = frame.name if frame.name is not None else f"frame {frame.index}"
        if not seen.all():
            log.info("%s: cameras %s missed it; carved from the others", name,
                     [self.cameras[c].name or c for c in np.flatnonzero(~seen)])
        t0 = time.perf_counter()
        image = None
        if seen.any():
            try:
                image = self.carver.carve([m if m is not None else full for m, full in zip(masks, self._full,
                                                                                         strict=True)])
            except EmptyHullError as exc:
                log.warning("%s: no hand (%s)", name, exc)
        if image is not None and image.n_points < 16:
            log.warning("%s: %d voxels, too few for a hand", name, image.n_points)
            image = None
        t1 = time.perf_counter()
        item.timings["carving"] = t1 - t0
        view = None
        if image is not None and self.view:
            view = SilhouetteView(self.cameras, masks, **self.view_options)
        item.timings["view"] = time.perf_counter() - t1
        hull = image
        if image is not None and self.max_fit_voxels is not None and image.n_points > self.max_fit_voxels:
            stride = -(-image.n_points // self.max_fit_voxels)
            image = VoxelImage(points=image.points[::stride], voxel_size=image.voxel_size)
        return Observation(image, view=view, data=RigData(seen, hull), name=name, timings=dict(item.timings),
                           flags=flags)

    def observation(self, frame: MultiFrame) -> Observation:
        """One frame through the silhouette and carving stages, in this thread."""
        return self._observation(self._silhouettes(_Item(frame)))

    def observations(self, frames: Iterable[MultiFrame], *, threads: bool = True, queue_size: int = 2,
                     keep_masks: list | None = None) -> Iterator[Observation]:
        """The frames' observations in order; with ``threads``, reading the source, the silhouettes and the
        carving each run in a thread of their own, at most ``queue_size`` frames ahead of the next stage. An error
        in a stage is raised here. ``keep_masks``, a list, receives each frame's silhouettes."""
        if not threads:
            for frame in frames:
                item = self._silhouettes(_Item(frame))
                if keep_masks is not None:
                    keep_masks.append(item.masks)
                yield self._observation(item)
            return
        def silhouettes(frame: MultiFrame) -> _Item:
            item = self._silhouettes(_Item(frame))
            if keep_masks is not None:
                keep_masks.append(item.masks)
            return item

        read = ahead(frames, queue_size, name="rig-reader")
        masks = ahead(read, queue_size, name="rig-silhouettes", work=silhouettes)
        yield from ahead(masks, queue_size, name="rig-carving", work=self._observation)

    # ------------------------------------------------------------------ tracking
    def tracker(self, hand: HandModel, ecm: ECM | None = None, **options) -> Tracker:
        """The tracker of this rig's observations (:class:`RigHooks`, :func:`rig_ecm` unless ``ecm``)."""
        return Tracker(hand, ecm or rig_ecm(hand), hooks=RigHooks(self.n_cameras), **options)

    def stream(self, frames: Iterable[MultiFrame], q0, *, hand: HandModel | None = None, tracker: Tracker | None = None,
               threads: bool = True, queue_size: int = 2, progress: Callable[[int], None] | None = None,
               keep: list | None = None, keep_masks: list | None = None) -> Iterator[TrackedFrame]:
        """Track the frames as they come, yielding each :class:`~estimation.tracker.TrackedFrame` once it is
        final (:meth:`Tracker.stream`). ``q0``: the first frame's pose or "auto"; ``keep``, a list, receives
        each frame's :class:`~estimation.tracker.Observation`, ``keep_masks`` its silhouettes."""
        tracker = tracker or self.tracker(hand or HandModel())

        def kept(observations):
            for obs in observations:
                if keep is not None:
                    keep.append(obs)
                yield obs

        yield from tracker.stream(kept(self.observations(frames, threads=threads, queue_size=queue_size,
                                                         keep_masks=keep_masks)), q0, progress=progress)

    def track(self, frames: Iterable[MultiFrame], q0, *, hand: HandModel | None = None,
              tracker: Tracker | None = None, **options) -> PoseTrack:
        """:meth:`stream` gathered into a :class:`~handkin.io.PoseTrack` (``extras["cameras"]`` (T, n) bool)."""
        tracker = tracker or self.tracker(hand or HandModel())
        return tracker.pose_track(list(self.stream(frames, q0, tracker=tracker, **options)))


def frames_of(color: Sequence, thermal: Sequence) -> Iterator[MultiFrame]:
    """Frames from per-frame lists of per-camera images (``color[k][c]``, ``thermal[k][c]``)."""
    for k, (c, t) in enumerate(zip(color, thermal, strict=True)):
        yield MultiFrame(tuple(c), tuple(t), index=k)
