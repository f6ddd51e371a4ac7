"""The parts of a depth blob: its palm's place, the forearm cut at the wrist, and the image filters they use.

:func:`~estimation.depth.segment_hand` finds a blob's palm with :func:`_find_palm` (the palm-wide place with the
most finger-wide area about it) and cuts the forearm off the hand with :func:`_cut_forearm`; the filters here
(OpenCV's closing, dilation and erosion by its elliptic disc as runs of rows, the disc's sums bounded by
rectangles) serve them and the other depth stages (the chord fill's ridge, the view's and the silhouette's
closed hand). All work on a window of the image (:data:`~estimation.depth.segmentation._MARGIN`) or the whole
image.
"""

from __future__ import annotations

import math

import numpy as np


def _find_palm(blob, z, f, footprint, palm_radius_range):
    """(row, col, radius m, finger area m^2, thin-parts mask, widest m, inscribed radius m) of the palm-like place
    of a blob: a place as wide as a palm with the most thin (finger-like) area within 12 cm; the nearest or widest
    place alone fails when an arm joins the hand to the body. ``widest`` is the largest inscribed radius within
    4 cm of it: about the palm's own for a hand, more for a wall or the body, whose palm-wide places are only a band
    along their edge. (A blob that fills the whole image has no edge at all: every radius is OpenCV's "infinite".)
    The last is the inscribed radius of every pixel (0 outside the blob). The arrays are the blob's window of the
    image (:data:`~estimation.depth.segmentation._MARGIN`) or the whole image; rows and columns are the window's."""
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
    of the image around the blob (:data:`~estimation.depth.segmentation._MARGIN`); ``blob_dist`` is the blob's
    inscribed radius per pixel, metres (0 outside it, :func:`_find_palm`), and ``edges`` says which of the
    window's sides (top, bottom, left, right) are the image's."""
    import cv2

    dist = cv2.distanceTransform(_closed(hand), cv2.DIST_L2, 5) * (z / f)
    # the offsets from the palm centre and their lengths only where they are looked at, the hand's and the blob's
    # wide pixels (over the whole window they cost more than the rest of the cut)
    wide = blob_dist > finger_halfwidth
    idx = np.flatnonzero(hand | wide)  # flat places (np.flatnonzero: the order of np.nonzero)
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
