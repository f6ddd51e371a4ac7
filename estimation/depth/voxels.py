"""The hand of a depth image as a voxel image, its unseen back side filled in; a folder of depth images as voxel images.

:func:`depth_to_voxels` puts the hand's points (:func:`~estimation.depth.segment_hand`) on a voxel lattice
(:class:`handkin.io.VoxelImage`) so that the estimator of the paper runs on them unchanged;
:func:`load_depth_sequence` does so for every image of a folder.

**The missing back side.** The estimator models each segment as a *solid* (a Gaussian with the second moments
of a filled cylinder, fitted to voxels that fill the volume, as shape-from-silhouette gives). A single view sees
only the front half of each finger and the front face of the palm; fitted to that shell, every component is
pulled toward the camera by about a radius and the palm flattens onto the surface. ``depth_to_voxels`` therefore
extrudes every surface point away from the camera along its viewing ray, so that the voxel set approximates the
solid. By default (``fill="chord"``) each pixel is extruded by the chord of a round section through it: a part
of the hand ``2 r`` wide in the image, seen at ``d`` from its outline, is ``2 sqrt(d (2 r - d))`` thick there (a
finger's full diameter along its middle, less toward its outline), at most ``fill_back`` (default
:data:`DEFAULT_FILL_BACK`, the palm's thickness). ``d`` is the distance transform of the hand's pixels, cut at
depth steps so that a digit in front of the palm has its own outline, and ``r`` its local maximum. A constant
extrusion (``fill="constant"``) fills a finger's edges as deep as its middle, which drags the components away
from the camera and, behind a digit curled in front of the palm, invents volume between them: on rendered frames
it loses more frames than the chord. ``fill_back=0`` keeps the bare surface.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np

from handkin.io import VoxelImage
from handkin.voxelize import unique_keys

from .exceptions import DepthError, DepthFrameError
from .images import _checked_depth, _depth_metres, _lift, _metres, list_depth_images, read_depth_image
from .intrinsics import Intrinsics, load_intrinsics
from .parts import _disc_filter
from .segmentation import HandSegmentation, _bounds, _window, segment_hand

__all__ = [
    "DEFAULT_FILL_BACK",
    "DEFAULT_VOXEL_SIZE",
    "chord_thickness",
    "depth_to_voxels",
    "load_depth_sequence",
]

log = logging.getLogger(__name__)


#: Voxel edge used for depth input, metres.
DEFAULT_VOXEL_SIZE = 0.004
#: Largest thickness by which a visible surface point is extruded away from the camera, metres: about the palm's
#: thickness (see the module docstring).
DEFAULT_FILL_BACK = 0.022
#: Half-width, metres, of the window in which :func:`chord_thickness` takes the local half-width of the hand's
#: parts: 1.5 finger radii, so that a finger's pixels find the ridge along its middle.
_RIDGE_WINDOW = 0.0135
#: Depth step, metres, at which :func:`chord_thickness` separates parts (a digit in front of the palm).
_PART_STEP = 0.008
#: Largest occupancy grid (cells) :func:`_voxelise` allocates, as :func:`handkin.voxelize.unique_keys` does.
_MAX_GRID_CELLS = 1 << 26


def _voxelise(keys: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centres of the lattice voxels (edge ``voxel_size``, a voxel centred on the origin) of the keys (3, N) int64,
    ``floor(coordinate / voxel_size + 0.5)`` of the points, sorted as :func:`handkin.voxelize.unique_keys` sorts
    them.

    The keys are marked in an occupancy grid over their bounding box by flat index and read back in C order (the
    same sorted order ``unique_keys`` gives), from one contiguous row per coordinate: the minimum and maximum of
    an (N, 3) array over its rows, as ``unique_keys`` takes them, cost more than the rest together."""
    lo, hi = keys.min(axis=1), keys.max(axis=1)
    span = hi - lo + 1
    if float(np.prod(span.astype(float))) > _MAX_GRID_CELLS:
        return unique_keys(keys.T) * voxel_size
    flat = ((keys[0] - lo[0]) * span[1] + (keys[1] - lo[1])) * span[2] + (keys[2] - lo[2])
    grid = np.zeros(int(np.prod(span)), dtype=bool)
    grid[flat] = True
    return (np.column_stack(np.unravel_index(np.flatnonzero(grid), tuple(span))) + lo) * voxel_size


def chord_thickness(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, *,
                    max_thickness: float = DEFAULT_FILL_BACK) -> np.ndarray:
    """Per pixel, how thick the hand is behind it if its parts have round sections (the module's chord fill).

    A pixel ``d`` metres inside the outline of a part whose largest inscribed half-width nearby is ``r`` gets
    ``2 sqrt(d (2 r - d))``, capped at ``max_thickness``: the chord of a circle of radius r at distance d from
    its edge. ``d`` is the distance transform of ``mask`` (plus half a pixel, the pixel's centre), with the
    pixels at depth steps over 8 mm removed first so that a digit seen in front of the palm is a part of its
    own; ``r`` is its maximum within 13.5 mm (1.5 finger radii); pixels become metres at their depth. The
    distance transform is OpenCV's; the chord rule is written here.

    Parameters
    ----------
    depth : (H, W)
        Raw depth units, as for :func:`backproject`.
    mask : (H, W) bool
        The hand's pixels.
    intrinsics : Intrinsics
    max_thickness : float, metres

    Returns
    -------
    (H, W) float, metres
        0 outside ``mask`` and where there is no depth.
    """
    z = _depth_metres(depth, intrinsics)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != z.shape:
        raise DepthError(f"mask {mask.shape} and depth {z.shape} differ in size")
    return _chord_thickness(z, mask & (z > 0), intrinsics, max_thickness)


def _chord_thickness(z: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, max_thickness: float) -> np.ndarray:
    """:func:`chord_thickness` of metric depth ``z`` (checked) and the hand's pixels that have depth."""
    out = np.zeros(z.shape)
    if mask.any():
        window = _window(*_bounds(mask), z.shape)
        out[window] = _chord(z[window], mask[window], intrinsics, max_thickness)
    return out


def _chord(z: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, max_thickness: float) -> np.ndarray:
    """The chord fill's thickness of the pixels of ``mask`` (0 elsewhere), in a window of the image around it.

    The window (:func:`~estimation.depth.segmentation._window`: a margin of pixels off the mask, the columns
    aligned) gives the whole image's distances and dilation at the mask's pixels, to the bit, for a fraction of
    the cost."""
    import cv2

    step = np.zeros_like(mask)
    for dy, dx in ((0, 1), (1, 0)):
        h, w = z.shape[0] - dy, z.shape[1] - dx
        jump = np.abs(z[:h, :w] - z[dy:, dx:]) > _PART_STEP
        step[:h, :w] |= jump
        step[dy:, dx:] |= jump
    inside = cv2.distanceTransform((mask & ~step).astype(np.uint8), cv2.DIST_L2, 5) + 0.5
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    zs = z[mask]
    w = max(1, int(np.ceil(_RIDGE_WINDOW * f / (np.median(zs) if zs.size else 1.0))))
    ridge = _disc_filter(inside, w, dilate=True)  # cv2.dilate by the elliptic disc, faster
    d, r = inside * z / f, ridge * z / f
    thickness = 2.0 * np.sqrt(np.clip(d * (2.0 * r - d), 0.0, None))
    return np.where(mask, np.minimum(thickness, max_thickness), 0.0)


def depth_to_voxels(depth: np.ndarray, intrinsics: Intrinsics, voxel_size: float = DEFAULT_VOXEL_SIZE, *,
                    box=None, fill_back: float = DEFAULT_FILL_BACK, segmentation: HandSegmentation | None = None,
                    fill: str = "chord") -> VoxelImage:
    """The hand of a depth image as a voxel image: its visible surface, extruded behind (module docstring).

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units.
    intrinsics : Intrinsics
    voxel_size : float, metres
        Edge of the lattice's cubes; the lattice has a voxel centred on the camera centre.
    box : (2, 3) float, metres, optional
        Camera-frame box that holds the hand (see :func:`segment_hand`); default the nearest blob.
    fill_back : float, metres
        Each hand pixel's point is extruded away from the camera along its ray from its depth z to z + its
        thickness (sampled at half a voxel), approximating the unseen back half of fingers and palm (see the
        module docstring): at most ``fill_back`` (``fill="chord"``) or exactly ``fill_back`` (``"constant"``).
        0 keeps the visible surface only.
    segmentation : HandSegmentation, optional
        Use this instead of calling :func:`segment_hand`.
    fill : {"chord", "constant"}
        The thickness behind each pixel: :func:`chord_thickness` (default) or ``fill_back`` everywhere.

    Returns
    -------
    VoxelImage
        Voxel centres in the camera frame (metres), ``voxel_size``.

    Raises
    ------
    DepthFrameError
        No valid pixel, no hand, or the hand outside the box.
    DepthError
        The image does not match the intrinsics, or a parameter is out of range.
    """
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise DepthError(f"voxel_size must be positive finite metres, got {voxel_size!r}")
    if not (math.isfinite(fill_back) and fill_back >= 0):
        raise DepthError(f"fill_back must be >= 0 metres, got {fill_back!r}")
    if fill not in ("chord", "constant"):
        raise DepthError(f"fill must be 'chord' or 'constant', got {fill!r}")
    seg = segmentation if segmentation is not None else segment_hand(depth, intrinsics, box=box)
    depth = _checked_depth(depth, intrinsics)
    mask = np.asarray(seg.mask, dtype=bool)
    if mask.shape != depth.shape:
        raise DepthError(f"the segmentation's mask {mask.shape} and depth {depth.shape} differ in size")
    if not mask.any():
        raise DepthFrameError("no hand pixel", reason="no-hand")
    window = _window(*_bounds(mask), depth.shape)  # all the hand's pixels, with the chord fill's margin
    z = _metres(depth[window], intrinsics)  # once: the surface and its thickness
    mask = mask[window] & (z > 0)
    v, u = np.nonzero(mask)
    if len(v) == 0:
        raise DepthFrameError("no hand pixel", reason="no-hand")
    surface = _lift(u + window[1].start, v + window[0].start, z[v, u], intrinsics)  # backproject's, in its order
    if fill_back == 0:
        thickness = np.zeros(len(surface))
    elif fill == "chord":
        thickness = _chord(z, mask, intrinsics, fill_back)[v, u]
    else:
        thickness = np.full(len(surface), fill_back)
    # Each point extruded along its ray, p (z + s) / z, at s = 0, spacing, ... <= its thickness, and the voxels
    # its samples fall in (compiled: :mod:`._kernels` says why).
    from ._kernels import extruded_bounds, extruded_grid, extruded_keys

    spacing = 0.5 * voxel_size
    counts = np.floor(thickness / spacing + 1e-9).astype(np.int64) + 1
    surface = np.ascontiguousarray(surface)
    lo, hi = extruded_bounds(surface, counts, spacing, voxel_size)
    span = hi - lo + 1
    if float(np.prod(span.astype(float))) > _MAX_GRID_CELLS:
        return VoxelImage(_voxelise(extruded_keys(surface, counts, spacing, voxel_size), voxel_size), voxel_size)
    # the grid's cells in C order: the keys sorted as handkin.voxelize.unique_keys sorts them (:func:`_voxelise`)
    grid = extruded_grid(surface, counts, spacing, voxel_size, lo, span)
    centres = (np.column_stack(np.unravel_index(np.flatnonzero(grid), tuple(span))) + lo) * voxel_size
    return VoxelImage(centres, voxel_size)


def load_depth_sequence(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike,
                        voxel_size: float = DEFAULT_VOXEL_SIZE, *, box=None, fill_back: float = DEFAULT_FILL_BACK,
                        fill: str = "chord", with_segmentation: bool = False) -> list:
    """Voxel images of a folder of depth images, one per file in numeric order; ``None`` for unusable frames.

    A frame that raises :class:`DepthFrameError` (no valid pixel, no hand, hand outside the box) is logged as a
    warning and returned as ``None`` (the tracker keeps the previous pose there and flags it).

    Parameters
    ----------
    folder : path-like
    intrinsics : Intrinsics or path-like
        Or a file for :func:`load_intrinsics`.
    voxel_size, box, fill_back, fill :
        As for :func:`depth_to_voxels`.
    with_segmentation : bool
        Return ``(image, segmentation)`` pairs (``(None, None)`` for unusable frames).

    Returns
    -------
    list of VoxelImage or None

    Raises
    ------
    DepthError
        Folder missing or without depth images, an unreadable image, or intrinsics that do not match.
    IntrinsicsError
        A bad intrinsics file.
    """
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    out = []
    for path in list_depth_images(folder):
        depth = read_depth_image(path)
        try:
            seg = segment_hand(depth, intrinsics, box=box)
            image = depth_to_voxels(depth, intrinsics, voxel_size, fill_back=fill_back, segmentation=seg, fill=fill)
        except DepthFrameError as exc:
            log.warning("%s: frame skipped (%s): %s", path, exc.reason, exc)
            image = seg = None
        except DepthError as exc:  # not the frame's content but the file against the intrinsics: say which file
            raise DepthError(f"{path}: {exc}") from None
        else:
            log.debug("%s: %d voxels", path, image.n_points)
        out.append((image, seg) if with_segmentation else image)
    return out
