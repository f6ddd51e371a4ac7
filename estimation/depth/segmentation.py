"""The hand's pixels in a depth image: the nearest blob (or what lies in a box), its palm, the forearm cut off.

:func:`segment_hand` keeps the hand: the nearest blob (connected components of the depth image, split at depth
discontinuities), or a box in metres the user gives; then the palm is found as the widest part of the blob
(maximum of the distance transform) and the forearm, when visible, is cut off at the wrist. The result is a
:class:`HandSegmentation`, which keeps the frame's depth; :func:`visible_points` are its seen surface points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .exceptions import DepthError, DepthFrameError
from .images import _depth_metres, _lift
from .intrinsics import Intrinsics
from .parts import _component_at, _cut_forearm, _find_palm, _lengths

__all__ = [
    "VIEW_POINTS",
    "HandSegmentation",
    "segment_hand",
    "visible_points",
]


#: How many of the hand's visible points :meth:`DepthView.from_segmentation` keeps for its data-to-model
#: term (:func:`visible_points`).
VIEW_POINTS = 1500


@dataclass(frozen=True)
class HandSegmentation:
    """The hand's pixels in a depth image.

    Attributes
    ----------
    mask : (H, W) bool
        The hand (forearm cut off).
    blob : (H, W) bool
        The blob the hand was taken from (with the forearm, before the wrist cut).
    palm_centre : (3,) float, metres
        Camera-frame point at the centre of the palm (the widest part of the blob).
    palm_radius : float, metres
        Radius of the largest disc inside the blob around ``palm_centre`` (about half the palm's width).
    forearm_direction : (3,) float or None
        Unit vector from the palm centre toward the forearm, when the forearm is visible.
    depth : (H, W) float or None, metres
        The frame's depth (0 = no data), for :class:`DepthView`.
    finger_direction : (3,) float or None
        Unit vector from the palm centre toward the digits (the mean direction of the hand's finger-wide parts),
        when any are seen.
    """

    mask: np.ndarray
    blob: np.ndarray
    palm_centre: np.ndarray
    palm_radius: float
    forearm_direction: np.ndarray | None
    depth: np.ndarray | None = None
    finger_direction: np.ndarray | None = None


def _far_side_of_jumps(z: np.ndarray, jump: float) -> np.ndarray:
    """Pixels more than ``jump`` metres behind a valid 4-neighbour (the far side of a depth edge); a compiled pass
    over the image (:mod:`._kernels` says why)."""
    from ._kernels import far_side

    return far_side(np.ascontiguousarray(z, dtype=np.float64), float(jump))


#: Pixels around a blob's bounding box in which :func:`segment_hand` works instead of the whole image: the
#: closing's 5x5 square (2 pixels) and the 5x5 mask of the distance transform (2 more) then meet the same zeros
#: around the blob as in the whole image, so the results are the whole image's.
_MARGIN = 5
#: The windows' columns start and end at multiples of this: OpenCV's vectorised distance transform rounds a pixel
#: by its lane (column modulo the vector width); so aligned, each pixel's distance is the whole image's to the bit.
_ALIGN = 16


def _window(top: int, left: int, bottom: int, right: int, shape) -> tuple[slice, slice]:
    """Rows ``top..bottom`` and columns ``left..right`` (inclusive) widened by :data:`_MARGIN`, within the image,
    the columns to multiples of :data:`_ALIGN` (or the image's last)."""
    left = max(left - _MARGIN, 0) // _ALIGN * _ALIGN
    right = min(-(-(right + 1 + _MARGIN) // _ALIGN) * _ALIGN, shape[1])
    return slice(max(top - _MARGIN, 0), min(bottom + 1 + _MARGIN, shape[0])), slice(left, right)


def _bounds(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(top, left, bottom, right), inclusive, of a non-empty mask's pixels."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1]), int(cols[-1])


def segment_hand(depth: np.ndarray, intrinsics: Intrinsics, *, box=None, jump: float = 0.03,
                 min_area: float = 0.004, palm_band: tuple[float, float] = (0.12, 0.09), reach: float = 0.17,
                 palm_radius_range: tuple[float, float] = (0.025, 0.06), min_finger_area: float = 0.001,
                 cut_forearm: bool = True, near: HandSegmentation | None = None) -> HandSegmentation:
    """Find the hand in a depth image: the nearest blob (or what lies in a box), the forearm cut at the wrist.

    1. Candidate pixels: the valid ones, or with ``box`` those whose 3D point lies in the box.
    2. Blobs: 4-connected components of the candidates after removing the far side of every depth jump
       larger than ``jump`` (so a hand in front of the body is its own blob); blobs whose metric area (the sum
       of the pixels' footprints, (z/f)^2 each) is below ``min_area`` are noise. So is a blob with a place more
       than 2 cm wider (in inscribed radius) than ``palm_radius_range`` allows within 4 cm of its palm-wide place
       (:func:`_find_palm`): a wall or the body, whose palm-wide places are a band along its edge. The blob whose
       nearest percentile is closest to the camera is the hand (without a box).
    3. Palm: the maximum of the distance transform of the blob's pixels not far behind its nearest part
       (the palm is the widest part of hand and forearm); the hand is then the blob's pixels within
       ``palm_band`` = (in front, behind) metres of the palm's depth and within ``reach`` metres of its centre,
       connected to it, together with the valid pixels in that band less than 3 cm behind the palm (digits
       curled toward the camera, which their own depth jump cuts off from the blob).
    4. Wrist cut (``cut_forearm``): parts wider than a finger outside 1.4 palm radii from the palm centre are
       the forearm; everything beyond one palm radius from the centre in the forearm's direction is removed.

    Each blob's palm search, and the hand's extraction and wrist cut, work on the bounding box of what they look
    at (:data:`_MARGIN`), which gives the same pixels. With ``near`` (the previous frame's segmentation, video),
    the blobs are first looked for in a window around its hand and blob (:data:`SEARCH_MARGIN` metres at its
    palm's depth) instead of the whole image: the hand found there, whole (neither its blob nor its pixels reach
    within :data:`_MARGIN` of the window's inner sides), is the whole image's to the pixel, when no blob outside
    the window would have been preferred to it. Something new elsewhere in the image is not taken for the hand
    while the hand stays in its window. Otherwise (no hand there, or one cut by the window's side) the whole
    image is searched.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units.
    intrinsics : Intrinsics
    box : (2, 3) float, metres, optional
        Camera-frame corners (min, max) of a box that holds the hand.
    jump : float, metres
    min_area : float, m^2
    palm_band : (float, float), metres
    reach : float, metres
    cut_forearm : bool
    near : HandSegmentation, optional
        The previous frame's, to look around first.

    Returns
    -------
    HandSegmentation

    Raises
    ------
    DepthFrameError
        ``reason`` "no-valid-pixels" (an empty depth image), "outside-box" (no valid point in ``box``) or
        "no-hand" (no blob of a hand's size).
    DepthError
        The image does not match the intrinsics, or ``box`` is malformed.
    """
    z = _depth_metres(depth, intrinsics)
    if box is not None:
        box = np.asarray(box, dtype=float)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
            raise DepthError(f"box must be (2, 3) float metres, rows (min, max) with min < max, got {box.tolist()}")
    options = dict(box=box, jump=jump, min_area=min_area, palm_band=palm_band, reach=reach,
                   palm_radius_range=palm_radius_range, min_finger_area=min_finger_area, cut_forearm=cut_forearm)
    if near is not None:
        region = _search_window(near, intrinsics, z.shape)
        if region is not None:
            try:
                found = _segment(z, intrinsics, region, **options)
            except DepthFrameError:
                found = None
            if found is not None:
                return found
    return _segment(z, intrinsics, (slice(0, z.shape[0]), slice(0, z.shape[1])), **options)


#: :func:`segment_hand` ``near``: how far around the previous frame's hand (metres at its palm's depth) the hand is
#: looked for first: more than a hand moves between video frames (1 m/s at 30 frames/s is 3.3 cm).
SEARCH_MARGIN = 0.04


def _search_window(near: HandSegmentation, intrinsics: Intrinsics, shape) -> tuple[slice, slice] | None:
    """The window of the image around a previous segmentation's hand and blob, :data:`SEARCH_MARGIN` at its palm's
    depth, the columns at multiples of :data:`_ALIGN` (as :func:`_window`'s, so the windows inside it are the whole
    image's); None when it is the whole image, or ``near`` holds no hand of this image's size."""
    seen = np.asarray(near.mask, dtype=bool)
    if seen.shape != tuple(shape) or not seen.any() or not near.palm_centre[2] > 0:
        return None
    top, left, bottom, right = _bounds(seen | np.asarray(near.blob, dtype=bool))
    pad = int(math.ceil(SEARCH_MARGIN * 0.5 * (intrinsics.fx + intrinsics.fy) / float(near.palm_centre[2])))
    rows = slice(max(top - pad, 0), min(bottom + 1 + pad, shape[0]))
    cols = slice(max(left - pad, 0) // _ALIGN * _ALIGN, min(-(-(right + 1 + pad) // _ALIGN) * _ALIGN, shape[1]))
    if rows.stop - rows.start == shape[0] and cols.stop - cols.start == shape[1]:
        return None
    return rows, cols


def _cut_by(region: tuple[slice, slice], shape, top: int, left: int, bottom: int, right: int) -> bool:
    """Whether pixels (top..bottom, left..right of the region, inclusive) come within :data:`_MARGIN` of one of the
    region's sides inside the image (there the region's pixels are not the whole image's)."""
    rows, cols = region
    h, w = rows.stop - rows.start, cols.stop - cols.start
    return ((rows.start > 0 and top < _MARGIN) or (rows.stop < shape[0] and bottom > h - 1 - _MARGIN)
            or (cols.start > 0 and left < _MARGIN) or (cols.stop < shape[1] and right > w - 1 - _MARGIN))


def _segment(z: np.ndarray, intrinsics: Intrinsics, region: tuple[slice, slice], *, box, jump, min_area, palm_band,
             reach, palm_radius_range, min_finger_area, cut_forearm) -> HandSegmentation | None:
    """:func:`segment_hand` of the metric depth ``z`` over a region of it (the whole image or a window of
    :func:`_search_window`); None when the hand found in a window is cut by its side."""
    import cv2

    r0, c0 = region[0].start, region[1].start
    zr = z[region]
    valid = zr > 0
    if not valid.any():
        raise DepthFrameError("the depth image has no valid pixels (all zero)", reason="no-valid-pixels")
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    candidates = valid
    if box is not None:
        vv, uu = np.nonzero(valid)
        points = _lift(uu + c0, vv + r0, zr[vv, uu], intrinsics)
        inside = np.all((points >= box[0]) & (points <= box[1]), axis=1)
        candidates = valid.copy()
        candidates[vv[~inside], uu[~inside]] = False
        if not candidates.any():
            lo, hi = points.min(axis=0), points.max(axis=0)
            raise DepthFrameError(
                f"no valid point lies in the box {np.round(box, 3).tolist()} m (the depth data spans "
                f"{np.round(lo, 3).tolist()} to {np.round(hi, 3).tolist()} m): the hand is outside the box",
                reason="outside-box")
    grid = (candidates & ~_far_side_of_jumps(zr, jump)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=4)
    # A blob's metric area is the sum of its pixels' footprints; one whose pixel count times the largest footprint
    # in the region is under min_area cannot reach it, and the others' areas are summed in their own windows (each
    # window's bincount adds the blob's footprints in the whole image's order, so the sums are the same).
    most = (float(zr.max()) / f) ** 2
    blobs = []  # (has fingers, nearest depth, label, (window, palm, cut))
    widest = []  # of the hand-sized blobs without a palm
    for i in np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] * most >= min_area) + 1:
        left, top, width, height = (int(stats[i, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                               cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
        win = _window(top, left, top + height - 1, left + width - 1, zr.shape)
        own = labels[win] == i
        footprint = (zr[win] / f) ** 2
        if np.bincount(own.ravel(), weights=footprint.ravel(), minlength=2)[1] < min_area:
            continue
        zs = zr[win][own]
        nearest = float(np.partition(zs, min(len(zs) - 1, 100))[min(len(zs) - 1, 100)])
        palm = _find_palm(own, zr[win], f, footprint, palm_radius_range)
        # A blob the window cuts stays a candidate, however wide it looks here: if it is preferred, the whole
        # image is searched (None below).
        cut = _cut_by(region, z.shape, top, left, top + height - 1, left + width - 1)
        if not cut and palm[5] > palm_radius_range[1] + _WIDER_THAN_A_PALM:
            widest.append(palm[5])  # its palm-wide places are a band along the edge of something wider
            continue
        blobs.append((palm[3] < min_finger_area, nearest, i, (win, own, palm, cut)))
    where = " in the box" if box is not None else ""
    if not blobs and widest:
        raise DepthFrameError(
            f"no blob{where} has a palm: next to each one's palm-wide place (at most "
            f"{palm_radius_range[1] * 100:g} cm in radius) lies a place over "
            f"{(palm_radius_range[1] + _WIDER_THAN_A_PALM) * 100:g} cm in radius (the least "
            f"{min(widest) * 100:.3g} cm): a wall or the body, not a hand", reason="no-hand")
    if not blobs:
        areas = np.bincount(labels.ravel(), weights=((zr / f) ** 2).ravel(), minlength=n)
        raise DepthFrameError(
            f"no blob of a hand's size (>= {min_area * 1e4:.0f} cm^2; the largest is "
            f"{areas[1:].max(initial=0) * 1e4:.1f} cm^2)" + where, reason="no-hand")
    # The nearest blob with fingers (thin parts around a palm-sized place); the nearest one if none has.
    _, _, best, (bwin, own, (pv, pu, palm_radius, _, thin, _, blob_dist), cut) = min(blobs, key=lambda b: b[:3])
    if cut:  # the window holds part of it: the whole image has the rest
        return None
    pv, pu = pv + bwin[0].start, pu + bwin[1].start
    blob = np.zeros(zr.shape, dtype=bool)
    blob[bwin] = own
    window = (slice(max(pv - 4, 0), pv + 5), slice(max(pu - 4, 0), pu + 5))
    palm_z = float(np.median(zr[window][blob[window]]))
    centre = _lift(np.array([pu + c0]), np.array([pv + r0]), zr[pv:pv + 1, pu], intrinsics)[0] * (palm_z / zr[pv, pu])
    # Digits curled toward the camera are cut off from the blob by their own depth jump; the valid pixels in front
    # of the palm (or barely behind it, like the palm's far-side ring around such a digit) join them back.
    joinable = ((zr > palm_z - palm_band[0]) & (zr < palm_z + palm_band[1])
                & (blob | (candidates & (zr < palm_z + 0.03))))
    # From here on, all in the window around the blob and the pixels that may join it.
    top, left, bottom, right = _bounds(blob)
    if joinable.any():
        jt, jl, jb, jr = _bounds(joinable)
        top, left, bottom, right = min(top, jt), min(left, jl), max(bottom, jb), max(right, jr)
    win = _window(top, left, bottom, right, zr.shape)
    w0, x0 = win[0].start, win[1].start  # the window's place in the region
    zw, joinable, blob_w = zr[win], joinable[win], blob[win]
    # The camera-frame points of the blob's and the joinable pixels, 0 elsewhere. Here and below, the pixels
    # looked at are indexed by their flat place in the window (np.flatnonzero, the order of np.nonzero), through
    # flat views of the arrays: a third of the time of indexing them by row and column.
    xyz = np.zeros(zw.shape + (3,))
    idx = np.flatnonzero(blob_w | joinable)
    vv, uu = np.divmod(idx, zw.shape[1])
    points = _lift(uu + x0 + c0, vv + w0 + r0, zw.reshape(-1)[idx], intrinsics)
    xyz.reshape(-1, 3)[idx] = points
    band = np.zeros_like(joinable)
    band.reshape(-1)[idx] = _lengths(points - centre) < reach
    band &= joinable
    hand = _component_at(band, pv - w0, pu - x0)
    ht, hl, hb, hr = _bounds(hand)
    if _cut_by(region, z.shape, ht + w0, hl + x0, hb + w0, hr + x0):
        return None  # the hand's pixels may go on beyond the window
    sub = (slice(bwin[0].start - w0, bwin[0].stop - w0), slice(bwin[1].start - x0, bwin[1].stop - x0))
    thin_w = np.zeros_like(blob_w)
    thin_w[sub] = thin

    forearm = None
    if cut_forearm:
        dist_w = np.zeros(zw.shape, dtype=blob_dist.dtype)
        dist_w[sub] = blob_dist
        edges = (win[0].start + r0 == 0, win[0].stop + r0 == z.shape[0], win[1].start + c0 == 0,
                 win[1].stop + c0 == z.shape[1])
        hand, forearm = _cut_forearm(hand, xyz, zw, f, centre, palm_radius, dist_w, edges, reach)
    footprint = (zw / f) ** 2
    if np.sum(footprint[hand]) < 0.5 * min_area:
        raise DepthFrameError(f"the hand blob is too small after the wrist cut ({np.sum(footprint[hand]) * 1e4:.1f}"
                              " cm^2)", reason="no-hand")
    # Where the digits point: the mean direction, from the palm centre, of the hand's thin (finger-wide) pixels
    # beyond the palm, each digit counted by its area. The thumb pulls it by about 15 deg toward its side.
    fingers = None
    digits = np.flatnonzero(hand & thin_w)
    offset = np.take(xyz.reshape(-1, 3), digits, axis=0) - centre
    area = footprint.reshape(-1)[digits]
    if np.sum(area) >= min_finger_area and len(offset):
        unit = offset / np.maximum(_lengths(offset), 1e-9)[:, None]
        mean = (area[:, None] * unit).sum(axis=0)
        if np.linalg.norm(mean) > 1e-9:
            fingers = mean / np.linalg.norm(mean)
    if forearm is None and fingers is not None and cut_forearm:
        # No forearm wide enough to see (it leaves the view or recedes along the ray): cut what lies beyond the
        # wrist, opposite the digits, 1.25 palm radii from the palm centre (the thumb's base is within one).
        idx = np.flatnonzero(hand)
        far = np.zeros(hand.shape, dtype=bool)
        far.reshape(-1)[idx] = (np.take(xyz.reshape(-1, 3), idx, axis=0) - centre) @ -fingers > 1.25 * palm_radius
        hand = _component_at(hand & ~far, pv - w0, pu - x0)
    mask = np.zeros(z.shape, dtype=bool)
    mask[r0 + win[0].start:r0 + win[0].stop, c0 + win[1].start:c0 + win[1].stop] = hand
    blob_full = np.zeros(z.shape, dtype=bool)
    blob_full[r0 + bwin[0].start:r0 + bwin[0].stop, c0 + bwin[1].start:c0 + bwin[1].stop] = own
    return HandSegmentation(mask, blob_full, centre, palm_radius, forearm, z, fingers)


#: :func:`segment_hand`: a blob with a place this much wider than the largest palm (metres of inscribed radius)
#: within 4 cm of its palm-wide place is a wall or the body: a palm is the widest place about it. (From the
#: corner of a wall's palm-wide band, 4 cm inward reaches 2.8 cm wider.)
_WIDER_THAN_A_PALM = 0.02


def visible_points(segmentation: HandSegmentation, intrinsics: Intrinsics,
                   max_points: int | None = None) -> np.ndarray:
    """The hand's seen surface points (its pixels with depth, without the forearm), camera frame, metres: all of
    them, or at most ``max_points`` evenly taken in pixel order (:class:`DepthView`'s data-to-model term keeps
    :data:`VIEW_POINTS`). What :func:`surface_bends` and :func:`surface_distance` take for a segmented frame."""
    # All the points are lifted once per segmentation and intrinsics and kept with it (read-only): a tracked frame
    # takes them for its loss test, its diagnostics and its refinement, and the frames' observations, made in a
    # thread of their own, make them there (:func:`~estimation.depth.depth_observation`). Every ``step``-th of
    # them are those of every ``step``-th pixel: each point is its own pixel's.
    kept = segmentation.__dict__.get("_seen_points")
    if kept is not None and (kept[0] is intrinsics or kept[0] == intrinsics):
        points = kept[1]
    else:
        z = _segmentation_depth(segmentation)
        mask = np.asarray(segmentation.mask, dtype=bool)
        if not mask.any():
            return np.zeros((0, 3))
        window = _window(*_bounds(mask), mask.shape)  # the same pixels in the same order, found in the hand's window
        v, u = np.nonzero(mask[window] & (z[window] > 0))
        points = _lift(u + window[1].start, v + window[0].start, z[v + window[0].start, u + window[1].start],
                       intrinsics)
        points.flags.writeable = False
        object.__setattr__(segmentation, "_seen_points", (intrinsics, points))  # frozen: not one of its fields
    if max_points is not None:
        step = max(1, -(-len(points) // max(int(max_points), 1)))
        return points[::step]
    return points


def _segmentation_depth(segmentation: HandSegmentation) -> np.ndarray:
    """The frame's depth (metres) that :func:`segment_hand` keeps with its segmentation."""
    if segmentation.depth is None:
        raise DepthError("the segmentation holds no depth image (made by an older segment_hand?)")
    return segmentation.depth
