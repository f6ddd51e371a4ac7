"""Depth images as the tracker's observations, one at a time: from a folder, a live camera or any iterable.

Each depth image is segmented (:func:`~estimation.depth.segment_hand`), turned into voxels with their back side
filled (:func:`~estimation.depth.depth_to_voxels`) and given its camera's model-to-data terms
(:class:`~estimation.depth.DepthView`): an :class:`estimation.tracker.Observation` whose ``data`` is the frame's
:class:`~estimation.depth.HandSegmentation`. A frame without a usable hand becomes an observation without an
image, which the tracker flags ``no-hand``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable, Iterator

import numpy as np

from handkin.io import VoxelImage

from .._threads import ahead as run_ahead
from ..tracker import Observation
from .exceptions import DepthError, DepthFrameError
from .images import list_depth_images, read_depth_image
from .intrinsics import Intrinsics, load_intrinsics
from .segmentation import HandSegmentation, segment_hand, visible_points
from .view import POINT_WEIGHT, DepthView
from .voxels import DEFAULT_FILL_BACK, DEFAULT_VOXEL_SIZE, depth_to_voxels

__all__ = ["AHEAD", "MAX_FIT_VOXELS", "depth_observation", "depth_observations", "folder_observations"]

log = logging.getLogger(__name__)

#: The observation's voxels, the fit's, are an even stride through the frame's, at most this many of them. The
#: E-step's cost grows with the voxels, and a hand at half a metre fills about 7,000 voxels of 4 mm, more than the
#: pose needs once the view's free-space and silhouette terms hold the outline: on rendered depth video (wave and
#: fold, every frame) every second voxel tracks as well as all of them, every third a little worse
#: (``docs/benchmarks.md``).
MAX_FIT_VOXELS = 4000
#: :func:`depth_observations`: how many frames its thread may make ahead of the tracker (0: no thread).
AHEAD = 2


def depth_observation(depth: np.ndarray, intrinsics: Intrinsics, *, voxel_size: float = DEFAULT_VOXEL_SIZE,
                      box=None, fill_back: float = DEFAULT_FILL_BACK, fill: str = "chord", free_space: bool = True,
                      point_weight: float = POINT_WEIGHT, max_fit_voxels: int | None = MAX_FIT_VOXELS,
                      name: str | None = None, near: HandSegmentation | None = None) -> Observation:
    """One depth image as an observation.

    Parameters
    ----------
    depth : (H, W) array
        In the camera's depth units (``intrinsics.depth_scale`` metres each); 0 = no reading.
    intrinsics : Intrinsics
    voxel_size, box, fill_back, fill :
        As for :func:`~estimation.depth.depth_to_voxels` and :func:`~estimation.depth.segment_hand`.
    free_space : bool
        Give the observation its :class:`~estimation.depth.DepthView` (free space, silhouette); False fits the
        voxels alone.
    point_weight : float
        The view's data-to-model term in every fit (0: off).
    max_fit_voxels : int or None
        The observation's voxels (the fit's): an even stride through the frame's, at most this many
        (:data:`MAX_FIT_VOXELS`); None: all of them.
    name : str, optional
        The frame's file, for messages.
    near : HandSegmentation, optional
        The previous frame's segmentation: the hand is looked for around it first (:func:`segment_hand`).

    Raises
    ------
    DepthError
        The image does not match the intrinsics (named by ``name``). A frame without a usable hand does not
        raise: its observation has no image.
    """
    if max_fit_voxels is not None and not int(max_fit_voxels) >= 16:
        raise ValueError(f"max_fit_voxels must be at least 16 (or None), got {max_fit_voxels!r}")
    t0 = time.perf_counter()
    timings = {}
    try:
        seg = segment_hand(depth, intrinsics, box=box, near=near)
        t1 = time.perf_counter()
        timings["segmentation"] = t1 - t0
        image = depth_to_voxels(depth, intrinsics, voxel_size, fill_back=fill_back, segmentation=seg, fill=fill)
        if max_fit_voxels is not None and image.n_points > max_fit_voxels:
            stride = -(-image.n_points // int(max_fit_voxels))
            image = VoxelImage(points=image.points[::stride], voxel_size=image.voxel_size)
        timings["voxels"] = time.perf_counter() - t1
    except DepthFrameError as exc:
        log.warning("%s: frame skipped (%s): %s", name or "depth frame", exc.reason, exc)
        return Observation(None, name=name, timings={"segmentation": time.perf_counter() - t0})
    except DepthError as exc:  # not the frame's content but the image against the intrinsics: say which one
        raise DepthError(f"{name}: {exc}" if name else str(exc)) from None
    t2 = time.perf_counter()
    view = DepthView.from_segmentation(seg, intrinsics, point_weight=point_weight) if free_space else None
    visible_points(seg, intrinsics)  # made here, kept with the segmentation for the tracker's loss test
    timings["view"] = time.perf_counter() - t2
    log.debug("%s: %d voxels", name or "depth frame", image.n_points)
    return Observation(image, view=view, data=seg, name=name, timings=timings)


def depth_observations(depth_images: Iterable[np.ndarray], intrinsics: Intrinsics | str | os.PathLike, *,
                       names: Iterable[str] | None = None, ahead: int = AHEAD, near_previous: bool = True,
                       **options) -> Iterator[Observation]:
    """Observations of depth images as they come (a live camera's, one at a time): :func:`depth_observation` of
    each, with ``options``. ``names`` labels them in messages.

    With ``near_previous`` (video), each frame's hand is looked for first in a window around the previous frame's
    (:func:`segment_hand` ``near``): the whole image's pixels when the hand is found whole there, at a fraction of
    the cost; the first frame, and the one after a frame without a hand, are searched whole.

    With ``ahead`` > 0, the images are made into observations in a thread of their own, at most ``ahead`` frames
    ahead of the consumer: one frame's segmentation and voxels (OpenCV and the compiled kernels, which release the
    interpreter's lock) run while the tracker fits the one before; and the images are taken from
    ``depth_images`` (a file's decoding, a camera's wait) in another, as many ahead of that. An error there is
    raised here, at the frame it came with. 0: all in the caller's thread."""
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    if isinstance(ahead, bool) or not isinstance(ahead, int) or ahead < 0:
        raise ValueError(f"ahead must be a whole number of frames >= 0, got {ahead!r}")
    names = iter(names) if names is not None else None

    def made(images, own: bool):
        previous = None  # the last frame's segmentation (None: none, or no hand in it)
        try:
            for depth in images:
                obs = depth_observation(depth, intrinsics, name=next(names, None) if names else None,
                                        near=previous if near_previous else None, **options)
                previous = obs.data
                yield obs
        finally:
            if own:  # the images' thread, stopped by the one thread that takes from it
                images.close()

    if ahead == 0:
        yield from made(depth_images, False)
        return
    yield from run_ahead(made(run_ahead(depth_images, ahead, name="depth-images"), True), ahead,
                         name="depth-observations")


def folder_observations(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                        indices: Iterable[int] | None = None, **options) -> Iterator[Observation]:
    """Observations of a folder of depth images (:func:`~estimation.depth.list_depth_images`, numeric order),
    each file read when it is reached; with ``indices``, only the images at those places of that order (the
    others are not read).

    Raises
    ------
    DepthError
        The folder is missing or holds no depth image (at once), an image is unreadable or does not match the
        intrinsics (when it is reached).
    """
    paths = list_depth_images(folder)
    if indices is not None:
        paths = [paths[k] for k in indices]
    return depth_observations((read_depth_image(p) for p in paths), intrinsics, names=(str(p) for p in paths),
                              **options)
