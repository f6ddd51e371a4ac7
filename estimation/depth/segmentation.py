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


def _find_palm(blob, z, f, footprint, palm_radius_range):
    """(row, col, radius m, finger area m^2, thin-parts mask, widest m, inscribed radius m) of the palm-like place
    of a blob: a place as wide as a palm with the most thin (finger-like) area within 12 cm; the nearest or widest
    place alone fails when an arm joins the hand to the body. ``widest`` is the largest inscribed radius within
    4 cm of it: about the palm's own for a hand, more for a wall or the body, whose palm-wide places are only a band
    along their edge. (A blob that fills the whole image has no edge at all: every radius is OpenCV's "infinite".)
    The last is the inscribed radius of every pixel (0 outside the blob). The arrays are the blob's window of the
    image (:data:`_MARGIN`) or the whole image; rows and columns are the window's."""
    import cv2

    px = f / float(np.median(z[blob]))  # pixels per metre at the blob's depth
    closed = _closed(blob)
    dist = cv2.distanceTransform(closed, cv2.DIST_L2, 5) * (z / f)
    dist[~blob] = 0.0
    r_open = max(1, int(round(0.015 * px)))
    thin = blob & ~_disc_filter(_disc_filter(closed, r_open, dilate=False), r_open, dilate=True).astype(bool)
    n_thin, thin_labels = cv2.connectedComponents(thin.astype(np.uint8), connectivity=8)
    thin_area = np.bincount(thin_labels.ravel(), weights=footprint.ravel(), minlength=n_thin)
    thin_area[0] = 0.0
    thin = (thin_area >= 3e-4)[thin_labels]  # fingers are >= 3 cm^2; ragged edges of the body are smaller
    lo_r, hi_r = palm_radius_range
    palm_like = (dist >= lo_r) & (dist <= hi_r)
    if not palm_like.any():
        palm_like = dist >= min(lo_r, float(dist.max()))
    # The thin parts' area within 12 cm (an OpenCV elliptic disc) of each palm-like pixel: a disc sum at those
    # pixels only, row by row from running sums (compiled: :mod:`._kernels` says why).
    from ._kernels import ring_sums

    cumulative = np.zeros((blob.shape[0], blob.shape[1] + 1))
    np.cumsum(np.where(thin, footprint, 0.0), axis=1, out=cumulative[:, 1:])
    rows, cols = np.nonzero(palm_like)
    lo, hi = _disc_runs(max(2, int(round(0.12 * px))))
    extra = 1e-6 * dist[rows, cols]
    # Only the pixels that may have the most are summed over the disc: rectangles inside the disc and around it
    # bound each pixel's sum from below and above (the area is never negative, :func:`_disc_bounds`); a pixel
    # whose bound from above is under the best bound from below cannot have the most. The rest are summed as
    # before: the same sums, the same first pixel of the most (the margin is far above the sums' rounding).
    lower, upper = _disc_bounds(cumulative, rows, cols, lo, hi)
    maybe = np.flatnonzero(upper + extra >= np.max(lower + extra) - 1e-12)
    score = ring_sums(cumulative, rows[maybe], cols[maybe], lo, hi) + extra[maybe]
    best = int(maybe[np.argmax(score)])  # the first in pixel order of the most; dist breaks ties toward the centre
    pv, pu, fingers = int(rows[best]), int(cols[best]), float(np.max(score))
    # the palm's place and the widest place about it: the pixels within 3 and 4 cm of that pixel, in a box of them
    reach = int(math.ceil(0.04 * px)) + 1
    box = (slice(max(pv - reach, 0), pv + reach + 1), slice(max(pu - reach, 0), pu + reach + 1))
    rows, cols = np.ogrid[box[0].start:min(box[0].stop, z.shape[0]), box[1].start:min(box[1].stop, z.shape[1])]
    near = (rows - pv) ** 2 + (cols - pu) ** 2
    local = np.where(palm_like[box] & (near < (0.03 * px) ** 2), dist[box], 0.0)
    widest = float(np.max(np.where(near < (0.04 * px) ** 2, dist[box], 0.0)))  # a palm is the widest place about it
    pv, pu = np.unravel_index(int(np.argmax(local)), local.shape)  # > 0 at that pixel: the first in pixel order
    pv, pu = pv + box[0].start, pu + box[1].start
    return int(pv), int(pu), float(dist[pv, pu]), fingers, thin, widest, dist


#: :func:`_find_palm`'s bounds of a disc's sum: the disc cut into this many bands of rows, each bounded by the
#: rectangles of its narrowest and its widest row.
_DISC_BANDS = 16


def _disc_bounds(cumulative: np.ndarray, rows: np.ndarray, cols: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Per pixel, bounds from below and above of an image's sum over a disc of runs ``lo``, ``hi``
    (:func:`_disc_runs`) about it, within the image, for an image without negative values: the disc's rows in
    :data:`_DISC_BANDS` bands, each summed over the rectangles of its narrowest and its widest run (from a summed
    area table, compiled: :mod:`._kernels` says why). ``cumulative`` is the image's running sum along its rows (a
    0 column first), as :func:`._kernels.ring_sums` takes it."""
    from ._kernels import band_sums

    r = len(lo) // 2
    half = np.maximum(hi, -lo)  # OpenCV's disc is symmetric: each row runs -half..half
    edges = np.linspace(0, 2 * r + 1, min(_DISC_BANDS, 2 * r + 1) + 1).astype(np.int64)
    top, bottom = edges[:-1] - r, edges[1:] - 1 - r  # row offsets of each band, inclusive
    narrow = np.array([half[t + r:b + r + 1].min() for t, b in zip(top, bottom, strict=True)], dtype=np.int64)
    wide = np.array([half[t + r:b + r + 1].max() for t, b in zip(top, bottom, strict=True)], dtype=np.int64)
    table = np.zeros((cumulative.shape[0] + 1, cumulative.shape[1]))
    np.cumsum(cumulative, axis=0, out=table[1:])  # table[y, x]: the sum of image[:y, :x]
    return band_sums(table, rows, cols, top, bottom, narrow), band_sums(table, rows, cols, top, bottom, wide)


def _lengths(rows: np.ndarray) -> np.ndarray:
    """(N,) lengths of the rows of an (N, 3) array: ``np.linalg.norm(rows, axis=1)`` to the bit (both add the three
    squares in order), without its (N, 3) array of squares."""
    x, y, z = rows[:, 0], rows[:, 1], rows[:, 2]
    return np.sqrt(x * x + y * y + z * z)


def _disc_runs(radius: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's elliptic disc of a radius (``cv2.MORPH_ELLIPSE``, 2 radius + 1 pixels wide) as one run of columns
    per row: per row offset -radius..radius, the first and last column offsets (inclusive)."""
    import cv2

    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)).astype(bool)
    first, last = np.argmax(disc, axis=1), 2 * radius - np.argmax(disc[:, ::-1], axis=1)  # every row has a run
    return first - radius, last - radius


def _disc_filter(image: np.ndarray, radius: int, *, dilate: bool) -> np.ndarray:
    """Dilation (or erosion) of an image by OpenCV's elliptic disc of a radius, the same as ``cv2.dilate``
    (``cv2.erode``) with ``cv2.MORPH_ELLIPSE`` to the bit: the disc is one run of columns per row, so the result is
    the maximum (minimum) over its rows of the row-shifted image filtered by that row's run, a rectangle OpenCV
    filters fast; at a radius of 15 pixels (a finger's at half a metre) 1.2 ms against 2 on a hand's window.
    Pixels beyond the image are ignored, as OpenCV's default border does."""
    import cv2

    op, combine = (cv2.dilate, np.maximum) if dilate else (cv2.erode, np.minimum)
    if radius < 8:  # a small disc: OpenCV's own filter is the faster
        return op(image, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    _, last = _disc_runs(radius)  # the disc is symmetric: row offsets dy and -dy have the run -last..last
    runs = {h: op(image, np.ones((1, 2 * h + 1), np.uint8)) for h in set(last.tolist())}
    out = runs[int(last[radius])].copy()  # the middle row
    for dy in range(1, min(radius, image.shape[0] - 1) + 1):
        run = runs[int(last[radius + dy])]
        combine(out[:-dy], run[dy:], out=out[:-dy])  # the row dy below each pixel
        combine(out[dy:], run[:-dy], out=out[dy:])  # and the one dy above
    return out


def _component_at(mask: np.ndarray, row: int, col: int) -> np.ndarray:
    """The 4-connected component of ``mask`` holding pixel (row, col); ``mask`` itself when that pixel is off."""
    import cv2

    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    return labels == labels[row, col] if labels[row, col] > 0 else mask


def _closed(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))


def _cut_forearm(hand, xyz, z, f, centre, palm_radius, blob_dist, edges, reach: float,
                 finger_halfwidth: float = 0.014):
    """Remove the forearm: the part wider than a finger beyond 1.4 palm radii, cut one radius from the centre.

    Four fingers held together (or curled side by side) are as wide as a forearm; what tells them apart is
    length. The wide part is the forearm only if, in the whole blob, it runs on beyond ``reach`` from the palm
    centre (toward the elbow, the body) or out of the image; the digits end within it. The arrays are a window
    of the image around the blob (:data:`_MARGIN`); ``blob_dist`` is the blob's inscribed radius per pixel, metres
    (0 outside it, :func:`_find_palm`), and ``edges`` says which of the window's sides (top, bottom, left, right)
    are the image's."""
    import cv2

    dist = cv2.distanceTransform(_closed(hand), cv2.DIST_L2, 5) * (z / f)
    # the offsets from the palm centre and their lengths only where they are looked at, the hand's and the blob's
    # wide pixels (over the whole window they cost more than the rest of the cut)
    wide = blob_dist > finger_halfwidth
    idx = np.flatnonzero(hand | wide)  # flat places, as in segment_hand
    rel = np.take(xyz.reshape(-1, 3), idx, axis=0) - centre
    r = np.zeros(hand.shape)
    r.reshape(-1)[idx] = _lengths(rel)
    thick = hand & (dist > finger_halfwidth) & (r > 1.4 * palm_radius)
    if not thick.any():
        return hand, None
    offset = np.zeros(xyz.shape)
    offset.reshape(-1, 3)[idx] = rel
    n, labels, stats, _ = cv2.connectedComponentsWithStats(thick.astype(np.uint8), connectivity=8)
    i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    arm = labels == i
    if np.sum((z[arm] / f) ** 2) < 5e-4:  # under 5 cm^2: a thick thumb or noise, not a forearm
        return hand, None
    _, wide_labels = cv2.connectedComponents(wide.astype(np.uint8), connectivity=8)
    part = np.isin(wide_labels, np.unique(wide_labels[arm & wide]))
    part &= wide_labels > 0
    border = any(edge and side.any() for edge, side in zip(edges, (part[0], part[-1], part[:, 0], part[:, -1]),
                                                           strict=True))
    if not border and r[part].max(initial=0.0) < reach:
        return hand, None  # the digits side by side, not an arm
    direction = offset[arm].mean(axis=0)
    direction /= np.linalg.norm(direction)
    return hand & ~_beyond(hand, offset, direction, palm_radius), direction


def _beyond(hand: np.ndarray, offset: np.ndarray, direction: np.ndarray, distance: float) -> np.ndarray:
    """The hand's pixels whose offset (H, W, 3) reaches further than ``distance`` along ``direction``, found at the
    hand's pixels only."""
    idx = np.flatnonzero(hand)
    out = np.zeros(hand.shape, dtype=bool)
    out.reshape(-1)[idx] = offset.reshape(-1, 3)[idx] @ direction >= distance
    return out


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
