"""Compiled loops (numba) for the per-frame steps of the depth path whose whole-array NumPy or OpenCV form costs
most.

* :func:`ring_sums`, for :func:`~estimation.depth.segment_hand`'s palm search (:mod:`.parts`): the finger area within
  12 cm of each palm-wide pixel. The sum over a 24 cm disc is wanted only at those pixels (a few thousand), but
  OpenCV's ``filter2D`` computes it at every pixel of the blob's window through a DFT larger than the window (the
  disc is wider than the hand): about 6 of the 25 ms a frame took, 1.5 ms here.
* :func:`band_sums`, for the same search: bounds of each pixel's disc sum from 16 rectangles (a summed-area table,
  four reads each), so that only the few pixels that may hold the most are summed row by row (the disc is
  about 230 rows tall): about 0.4 ms and 0.2 for the survivors against the 1.7 of summing them all. As whole
  arrays the rectangles' 64 reads a pixel would cost more than the sums they save.
* :func:`nearest_solid`, for :func:`~estimation.depth.segment_support` and the other matches of seen points to
  the model's 20 cylinders: each of a hand's 15,000 points against each cylinder, where the whole-array form
  made (N, 20, 3) arrays of differences and reduced them with einsums: 20-40 ms, 3 here.
* :func:`support_counts`, for :func:`~estimation.depth.segment_support`, a diagnostic every tracked frame
  keeps: the solid each of the hand's 15,000 seen points lies nearest to and its distance to that solid's surface,
  counted per segment, in one pass, without the (N,) and (N, 3) arrays of the matched geometry that the general
  match (:func:`~estimation.depth.nearest_surface`) builds: about 3 ms against 9.
* :func:`surface_distances`, for the depth tracker's loss test (:func:`~estimation.depth.surface._surface_error`,
  every fit of every frame): the seen points' distances to the model's surface by the match of
  :func:`support_counts`, in one pass: the whole-array match (:func:`~estimation.depth.surface_distance`) builds a
  dozen (N,) and (N, 3) arrays for its 1,500 points, about 1 ms against 0.2 here, on the tracker's thread.
* :func:`view_terms`, for :meth:`~estimation.depth.DepthView.residuals`, called in every iteration of every fit
  (about ten a frame) on the model's hundred-odd axis points: the free-space and silhouette residuals, their
  gradients and the Huber step, point by point, after OpenCV's projection. As whole arrays they were two dozen
  NumPy calls on arrays of a hundred, 0.25 ms a call on the tracker's thread; here 0.02.
* :func:`far_side`, for :func:`~estimation.depth.segmentation.segment_hand`'s blobs: the pixels behind a depth
  jump, one pass over the whole image instead of eight whole-image array operations: 0.5 ms against 4.
* :func:`extruded_keys`, for :func:`~estimation.depth.depth_to_voxels`: the lattice key of every point of the
  back-side fill, written point by point instead of through (10^5, 3) arrays of repeated points, offsets and
  coordinates: 1.4 ms against 8. :func:`extruded_bounds` and :func:`extruded_grid` then put the same keys on the
  occupancy grid of the voxels without writing them down: the (3, 10^5) keys, their bounds and flat places as
  whole arrays cost 2.5 ms more, in the observations' thread, against about 1 for the two passes.

They release the interpreter's lock (``nogil``), so that one frame's segmentation and voxels, made in a thread of
their own (:func:`~estimation.depth.depth_observations`), run while the tracker fits the frame before.
All are the plain loops of what their callers document, in IEEE arithmetic (no fast-math, so no reordered sums
and no fused multiply-adds). They are imported by the functions that use them, not with the package: numba's
import and the first call's compilation (a few seconds, cached on disk after that) come with the first frame.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["band_sums", "extruded_bounds", "extruded_grid", "extruded_keys", "far_side", "nearest_solid", "ring_sums",
           "support_counts", "surface_distances", "view_terms"]


@numba.njit(cache=True, nogil=True)
def ring_sums(cumulative, rows, cols, lo, hi):  # pragma: no cover - compiled
    """Sums of an image over a disc (any shape of one run of columns per row) centred at given pixels.

    Parameters
    ----------
    cumulative : (H, W + 1) float
        The image's running sum along each row, a 0 column first: ``cumulative[y, x]`` is the sum of ``image[y, :x]``.
    rows, cols : (K,) int
        The pixels.
    lo, hi : (2 r + 1,) int
        Per row offset ``dy = i - r`` of the disc, its first and last column offsets (inclusive).

    Returns
    -------
    (K,) float
        Per pixel, the sum of the image's values over the disc about it (0 outside the image).
    """
    height, width = cumulative.shape[0], cumulative.shape[1] - 1
    r = len(lo) // 2
    out = np.zeros(len(rows))
    for k in range(len(rows)):
        total = 0.0
        for i in range(len(lo)):
            y = rows[k] + i - r
            if y < 0 or y >= height:
                continue
            a = max(cols[k] + lo[i], 0)
            b = min(cols[k] + hi[i] + 1, width)
            if a < b:
                total += cumulative[y, b] - cumulative[y, a]
        out[k] = total
    return out


@numba.njit(cache=True, nogil=True)
def band_sums(table, rows, cols, top, bottom, half):  # pragma: no cover - compiled
    """Sums of an image over rectangles about given pixels, within the image.

    Parameters
    ----------
    table : (H + 1, W + 1) float
        The image's summed-area table: ``table[y, x]`` is the sum of ``image[:y, :x]``.
    rows, cols : (K,) int
        The pixels.
    top, bottom, half : (B,) int
        Per rectangle, its first and last row offsets (inclusive) and its half-width in columns.

    Returns
    -------
    (K,) float
        Per pixel, the sum over its B rectangles (rows ``y + top .. y + bottom``, columns ``x - half .. x + half``).
    """
    height, width = table.shape[0] - 1, table.shape[1] - 1
    out = np.zeros(len(rows))
    for k in range(len(rows)):
        total = 0.0
        for j in range(len(top)):
            y0 = max(rows[k] + top[j], 0)
            y1 = min(rows[k] + bottom[j] + 1, height)
            x0 = max(cols[k] - half[j], 0)
            x1 = min(cols[k] + half[j] + 1, width)
            if y0 < y1 and x0 < x1:
                total += table[y1, x1] - table[y0, x1] - table[y1, x0] + table[y0, x0]
        out[k] = total
    return out


@numba.njit(cache=True, nogil=True)
def extruded_keys(surface, counts, spacing, voxel_size):  # pragma: no cover - compiled
    """Lattice keys of the surface points extruded along their rays: point p, sample i < counts[n], at
    ``p (1 + i spacing / z)``, key ``floor(x / voxel_size + 0.5)`` per coordinate, in the order point by point.

    Parameters
    ----------
    surface : (N, 3) float, metres
    counts : (N,) int
    spacing, voxel_size : float, metres

    Returns
    -------
    (3, sum(counts)) int64
    """
    keys = np.empty((3, counts.sum()), np.int64)
    k = 0
    for n in range(len(surface)):
        z = surface[n, 2]
        for i in range(counts[n]):
            along = 1.0 + (i * spacing) / z
            for c in range(3):
                keys[c, k] = np.int64(math.floor(surface[n, c] * along / voxel_size + 0.5))
            k += 1
    return keys


@numba.njit(cache=True, nogil=True)
def extruded_bounds(surface, counts, spacing, voxel_size):  # pragma: no cover - compiled
    """The least and the greatest lattice key, per coordinate, of :func:`extruded_keys` (which must be some).

    Returns
    -------
    lo, hi : (3,) int64
    """
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    for n in range(len(surface)):
        z = surface[n, 2]
        # a point's keys run monotonically along its samples (every step of their arithmetic rounds monotonically):
        # its first and last sample hold its least and greatest
        for i in (0, counts[n] - 1):
            along = 1.0 + (i * spacing) / z
            for c in range(3):
                key = np.int64(math.floor(surface[n, c] * along / voxel_size + 0.5))
                lo[c] = min(lo[c], key)
                hi[c] = max(hi[c], key)
    return lo, hi


@numba.njit(cache=True, nogil=True)
def extruded_grid(surface, counts, spacing, voxel_size, lo, span):  # pragma: no cover - compiled
    """The keys of :func:`extruded_keys` marked in an occupancy grid: flat, C order over ``span`` (3,) cells from
    ``lo`` (3,) (:func:`extruded_bounds`).

    Returns
    -------
    (prod(span),) bool
    """
    grid = np.zeros(span[0] * span[1] * span[2], np.bool_)
    for n in range(len(surface)):
        z = surface[n, 2]
        for i in range(counts[n]):
            along = 1.0 + (i * spacing) / z
            k0 = np.int64(math.floor(surface[n, 0] * along / voxel_size + 0.5)) - lo[0]
            k1 = np.int64(math.floor(surface[n, 1] * along / voxel_size + 0.5)) - lo[1]
            k2 = np.int64(math.floor(surface[n, 2] * along / voxel_size + 0.5)) - lo[2]
            grid[(k0 * span[1] + k1) * span[2] + k2] = True
    return grid


@numba.njit(cache=True, nogil=True, inline="always")
def _solid_key(d0, d1, d2, axis, radius, half, s):  # pragma: no cover - compiled
    """The key of :func:`nearest_solid` of the difference ``d`` from cylinder ``s``'s centre, with its ``dr`` and
    ``dt``."""
    t = d0 * axis[s, 0] + d1 * axis[s, 1] + d2 * axis[s, 2]
    r0 = d0 - t * axis[s, 0]
    r1 = d1 - t * axis[s, 1]
    r2 = d2 - t * axis[s, 2]
    dr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2) - radius[s]
    dt = abs(t) - half[s]
    if dr <= 0.0 and dt <= 0.0:
        return max(dr, dt), dr, dt
    return max(dr, 0.0) ** 2 + max(dt, 0.0) ** 2, dr, dt


@numba.njit(cache=True, nogil=True)
def nearest_solid(points, radius, half, centre, axis):  # pragma: no cover - compiled
    """Per point, the cylinder it is deepest in, or else the nearest one (the first of equals).

    Parameters
    ----------
    points : (N, 3) float, metres
    radius, half : (S,) float, metres
        The cylinders' radii and half lengths.
    centre, axis : (S, 3) float
        Their centres (metres) and unit axes.

    Returns
    -------
    (N,) int
        From each point's difference to each centre ``d``: ``t = d . axis``, the radial distance ``|d - t axis|``,
        ``dr`` and ``dt`` its excess over the radius and that of ``|t|`` over the half length; inside (both <= 0)
        the key is ``max(dr, dt)`` (the depth, negative), outside ``max(dr, 0)^2 + max(dt, 0)^2`` (the squared
        distance); the least key.
    """
    out = np.empty(len(points), np.intp)
    for n in range(len(points)):
        best = np.inf
        j = 0
        for s in range(len(radius)):
            key, _, _ = _solid_key(points[n, 0] - centre[s, 0], points[n, 1] - centre[s, 1],
                                   points[n, 2] - centre[s, 2], axis, radius, half, s)
            if key < best:
                best = key
                j = s
        out[n] = j
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _matched_solid(p0, p1, p2, j_prev, reach, radius, half, centre, axis):  # pragma: no cover - compiled
    """The solid :func:`nearest_solid` picks for the point ``p`` and the point's signed distance to its surface
    (``max(dr, dt)`` inside, ``hypot(max(dr, 0), max(dt, 0))`` outside). ``j_prev`` (the previous point's solid,
    mostly the same for the next pixel) is tried first, and a solid whose circumscribed sphere (``reach``) cannot
    beat the best so far is skipped; an earlier solid wins ties, as in :func:`nearest_solid`."""
    best = np.inf
    j = j_prev
    best_dr = 0.0
    best_dt = 0.0
    for k in range(-1, len(radius)):
        s = j_prev if k < 0 else k
        if k == j_prev:
            continue
        d0 = p0 - centre[s, 0]
        d1 = p1 - centre[s, 1]
        d2 = p2 - centre[s, 2]
        if k >= 0:  # a solid's key outside it is at least (|d| - reach)^2
            gap = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - reach[s]
            if gap > 0.0 and gap * gap > best * (1.0 + 1e-9) + 1e-30:
                continue
        key, dr, dt = _solid_key(d0, d1, d2, axis, radius, half, s)
        if key < best or (key == best and s < j):
            best = key
            j = s
            best_dr = dr
            best_dt = dt
    if best_dr <= 0.0 and best_dt <= 0.0:
        return j, max(best_dr, best_dt)
    return j, math.hypot(max(best_dr, 0.0), max(best_dt, 0.0))


@numba.njit(cache=True, nogil=True)
def support_counts(points, segment, radius, half, centre, axis, tolerance, n_segments):  # pragma: no cover
    """Per segment, how many points lie within ``tolerance`` of the surface of the solid they are matched to.

    Parameters
    ----------
    points : (N, 3) float, metres
    segment : (S,) int
        Each solid's segment.
    radius, half, centre, axis :
        As :func:`nearest_solid`, whose match each point takes.
    tolerance : float, metres
    n_segments : int

    Returns
    -------
    (n_segments,) int64
        The points whose signed distance to their solid's surface (``max(dr, dt)`` inside, ``hypot(max(dr, 0),
        max(dt, 0))`` outside) is below ``tolerance``, counted by their solid's segment.
    """
    counts = np.zeros(n_segments, np.int64)
    reach = np.sqrt(radius * radius + half * half)
    j = 0
    for n in range(len(points)):
        j, signed = _matched_solid(points[n, 0], points[n, 1], points[n, 2], j, reach, radius, half, centre, axis)
        if signed < tolerance:
            counts[segment[j]] += 1
    return counts


@numba.njit(cache=True, nogil=True)
def far_side(z, jump):  # pragma: no cover - compiled
    """(H, W) bool: the valid pixels (z > 0) more than ``jump`` behind a valid 4-neighbour, ``z - z_nb > jump``.

    Parameters
    ----------
    z : (H, W) float, metres
        0 where there is no data.
    jump : float, metres
    """
    height, width = z.shape
    far = np.zeros((height, width), np.bool_)
    for y in range(height):
        for x in range(width):
            here = z[y, x]
            if here <= 0.0:
                continue
            for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                v, u = y + dy, x + dx
                if 0 <= v < height and 0 <= u < width and z[v, u] > 0.0 and here - z[v, u] > jump:
                    far[y, x] = True
                    break
    return far


@numba.njit(cache=True, nogil=True)
def surface_distances(points, radius, half, centre, axis):  # pragma: no cover - compiled
    """Per point, the absolute distance to the surface of the solid it is matched to: the match and the signed
    distance of :func:`support_counts` (the solid :func:`nearest_solid` picks).

    Parameters
    ----------
    points : (N, 3) float, metres
    radius, half, centre, axis :
        As :func:`nearest_solid`.

    Returns
    -------
    (N,) float, metres
    """
    out = np.empty(len(points))
    reach = np.sqrt(radius * radius + half * half)
    j = 0
    for n in range(len(points)):
        j, signed = _matched_solid(points[n, 0], points[n, 1], points[n, 2], j, reach, radius, half, centre, axis)
        out[n] = abs(signed)
    return out


@numba.njit(cache=True, nogil=True)
def view_terms(points, radii, uv, duv, front, dt, dt_du, dt_dv, top, left, margin, sigma, f,
               robust):  # pragma: no cover - compiled
    """:meth:`~estimation.depth.DepthView.residuals` after the projection: per axis point, the free-space and the
    silhouette residual and their gradients, Huber beyond ``robust``.

    Parameters
    ----------
    points : (n, 3) float, metres
        The model's axis points, camera frame.
    radii : (n,) float, metres
    uv : (m, 2) float, duv : (m, 2, 3) float
        The pixels of the points in front of the camera (z > 1 mm), in order, and d pixel / d point there.
    front, dt, dt_du, dt_dv : (h, w) float
        The view's maps over its window: the hand's observed depth (inf elsewhere), the distance transform of the
        hand's pixels and its derivatives along u and v.
    top, left : int
        The window's first row and column in the image.
    margin, sigma, f, robust : float

    Returns
    -------
    r : (n, 2) float
    G : (n, 2, 3) float
    """
    n = len(points)
    r = np.zeros((n, 2))
    G = np.zeros((n, 2, 3))
    h, w = dt.shape
    k = 0
    for i in range(n):
        z = points[i, 2]
        if not z > 1e-3:
            continue
        u = uv[k, 0] - left
        v = uv[k, 1] - top
        iu = int(min(max(np.rint(u), 0.0), w - 1.0))
        iv = int(min(max(np.rint(v), 0.0), h - 1.0))
        outside = math.hypot(u - iu, v - iv) if (u < 0 or u > w - 1 or v < 0 or v > h - 1) else 0.0
        # free space: the segment's front, a radius toward the camera along the ray (same pixel)
        x, y = points[i, 0], points[i, 1]
        z_front = z * (1.0 - radii[i] / math.sqrt(x * x + y * y + z * z))
        violation = front[iv, iu] - margin - z_front
        if math.isfinite(violation) and violation > 0:
            r[i, 0] = violation / sigma
            G[i, 0, 2] = -1.0 / sigma
        # silhouette: metric distance to the nearest hand pixel
        metres_per_px = z / f
        d_px = dt[iv, iu] + outside
        if d_px > 0:
            r[i, 1] = d_px * metres_per_px / sigma
            gain = metres_per_px / sigma
            g0, g1 = dt_du[iv, iu], dt_dv[iv, iu]
            for c in range(3):
                G[i, 1, c] = gain * (g0 * duv[k, 0, c] + g1 * duv[k, 1, c])
        k += 1
    for i in range(n):  # Huber: r -> sign(r) sqrt(2 c |r| - c^2) beyond c, its gradient scaled by c / |r_new|
        for j in range(2):
            a = abs(r[i, j])
            if a > robust:
                new = math.sqrt(2.0 * robust * a - robust * robust)
                for c in range(3):
                    G[i, j, c] *= robust / new
                r[i, j] = new if r[i, j] > 0 else -new
    return r, G
