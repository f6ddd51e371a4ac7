"""Compiled loop (numba) of :class:`estimation.multiview.SilhouetteView`'s model-to-data term.

The estimator evaluates the term some 60 times a frame (every Levenberg-Marquardt trial), each time for about 90
points on the model's axes in every camera. Its NumPy form (OpenCV's ``projectPoints`` per camera, then bilinear
samples of the signed distance and its gradient, a Huber step) spends most of its time in the overhead of some
forty small array operations per camera: about 1 ms a call, 60 ms a frame. :func:`silhouette_residuals` does the
same per point in one pass: OpenCV's projection with its rational radial, tangential and thin-prism distortion
(the tilted-sensor terms are not handled; the caller uses the NumPy form for such cameras), the projection's
Jacobian (through the distortion by central differences of the normalised coordinates), the bilinear samples and
the Huber step. IEEE arithmetic, no fast-math; it releases the GIL.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["match_rays", "nearest_solids", "point_plane", "silhouette_residuals"]


@numba.njit(cache=True, nogil=True)
def _distort(x, y, d):  # pragma: no cover - compiled
    """Normalised (x, y) -> distorted normalised coordinates, OpenCV's model with coefficients d (14,)."""
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1.0 + d[0] * r2 + d[1] * r4 + d[4] * r6) / (1.0 + d[5] * r2 + d[6] * r4 + d[7] * r6)
    xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x) + d[8] * r2 + d[9] * r4
    yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y + d[10] * r2 + d[11] * r4
    return xd, yd


@numba.njit(cache=True, nogil=True)
def _sample(a, base, ww, i0, j0, w00, w01, w10, w11):  # pragma: no cover - compiled
    k = base + j0 * ww + i0
    return w00 * a[k] + w01 * a[k + 1] + w10 * a[k + ww] + w11 * a[k + ww + 1]


@numba.njit(cache=True, nogil=True)
def silhouette_residuals(points, radii, rot, trans, intr, dist, sdf, d_du, d_dv, base, window, inset, sigma,
                         robust, r, G):  # pragma: no cover - compiled
    """The model-to-data residuals of every point in every camera, and their gradients.

    Parameters
    ----------
    points : (n, 3) float, world metres; radii : (n,) float, metres
    rot : (C, 3, 3), trans : (C, 3), world -> camera
    intr : (C, 4) fx, fy, cx, cy; dist : (C, 14) OpenCV's coefficients, zeros where a camera has fewer
    sdf, d_du, d_dv : flat float32, every camera's window of the signed distance (pixels, positive outside) and
        its image gradient, one after the other
    base : (C,) int, where each camera's window starts in the flat arrays
    window : (C, 4) int, each window's first row, first column, height and width in the image
    inset, sigma, robust : float, as :class:`~estimation.multiview.SilhouetteView`
    r : (n, C) float, written; G : (n, C, 3) float, written (zeros where a point is inside)
    """
    n = points.shape[0]
    h = 1e-6
    for c in range(rot.shape[0]):
        fx, fy, cx, cy = intr[c, 0], intr[c, 1], intr[c, 2], intr[c, 3]
        f = 0.5 * (fx + fy)
        r0, c0, hw, ww = window[c, 0], window[c, 1], window[c, 2], window[c, 3]
        b = base[c]
        d = dist[c]
        for i in range(n):
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            X = rot[c, 0, 0] * px + rot[c, 0, 1] * py + rot[c, 0, 2] * pz + trans[c, 0]
            Y = rot[c, 1, 0] * px + rot[c, 1, 1] * py + rot[c, 1, 2] * pz + trans[c, 1]
            Z = rot[c, 2, 0] * px + rot[c, 2, 1] * py + rot[c, 2, 2] * pz + trans[c, 2]
            Z = max(Z, 1e-3)
            x, y = X / Z, Y / Z
            xd, yd = _distort(x, y, d)
            # d(xd, yd)/d(x, y) by central differences (the distortion is a smooth polynomial ratio)
            xa, ya = _distort(x + h, y, d)
            xb, yb = _distort(x - h, y, d)
            dxx, dyx = (xa - xb) / (2 * h), (ya - yb) / (2 * h)
            xa, ya = _distort(x, y + h, d)
            xb, yb = _distort(x, y - h, d)
            dxy, dyy = (xa - xb) / (2 * h), (ya - yb) / (2 * h)
            u = fx * xd + cx - c0
            v = fy * yd + cy - r0
            uc = min(max(u, 0.0), ww - 1.0)
            vc = min(max(v, 0.0), hw - 1.0)
            beyond = math.hypot(u - uc, v - vc)
            i0 = min(int(uc), ww - 2)
            j0 = min(int(vc), hw - 2)
            fu, fv = uc - i0, vc - j0
            w00, w01, w10, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
            mpp = Z / f
            d_px = _sample(sdf, b, ww, i0, j0, w00, w01, w10, w11) + beyond + inset * radii[i] / mpp
            if d_px <= 0.0:
                r[i, c] = 0.0
                G[i, c, 0] = 0.0
                G[i, c, 1] = 0.0
                G[i, c, 2] = 0.0
                continue
            if beyond > 0.0:
                gu, gv = (u - uc) / beyond, (v - vc) / beyond
            else:
                gu = _sample(d_du, b, ww, i0, j0, w00, w01, w10, w11)
                gv = _sample(d_dv, b, ww, i0, j0, w00, w01, w10, w11)
            # d pixel / d camera point: K * d(distorted)/d(normalised) * d(normalised)/d(X, Y, Z)
            dnx = (1.0 / Z, 0.0, -x / Z)
            dny = (0.0, 1.0 / Z, -y / Z)
            gx = gu * fx * dxx + gv * fy * dyx  # d d_px / d x (normalised)
            gy = gu * fx * dxy + gv * fy * dyy
            scale = mpp / sigma
            value = d_px * scale
            gain = scale
            if value > robust:
                new = math.sqrt(2.0 * robust * value - robust * robust)
                gain = scale * robust / new
                value = new
            r[i, c] = value
            for k in range(3):  # back to the world frame: d/dP = d/dX_cam R
                G[i, c, k] = gain * ((gx * dnx[0] + gy * dny[0]) * rot[c, 0, k] + (gx * dnx[1] + gy * dny[1])
                                     * rot[c, 1, k] + (gx * dnx[2] + gy * dny[2]) * rot[c, 2, k])


@numba.njit(cache=True, nogil=True, inline="always")
def _ray_solid(ox, oy, oz, dx, dy, dz, ends, axes, radius, s):  # pragma: no cover - compiled
    """The gap between a ray and solid s, and the nearest points of its axis segment and of the ray."""
    ex, ey, ez = axes[s, 0], axes[s, 1], axes[s, 2]
    wx, wy, wz = ends[s, 0] - ox, ends[s, 1] - oy, ends[s, 2] - oz
    ed = ex * dx + ey * dy + ez * dz
    ee = ex * ex + ey * ey + ez * ez
    we = wx * ex + wy * ey + wz * ez
    wd = wx * dx + wy * dy + wz * dz
    den = ee - ed * ed
    t = -(we - wd * ed) / den if den > 1e-12 else 0.5
    t = min(max(t, 0.0), 1.0)
    xx, xy, xz = ends[s, 0] + t * ex, ends[s, 1] + t * ey, ends[s, 2] + t * ez
    along = (xx - ox) * dx + (xy - oy) * dy + (xz - oz) * dz
    px, py, pz = ox + along * dx, oy + along * dy, oz + along * dz
    g = math.sqrt((px - xx) ** 2 + (py - xy) ** 2 + (pz - xz) ** 2) - radius[s]
    return g, xx, xy, xz, px, py, pz


@numba.njit(cache=True, nogil=True)
def nearest_solids(origins, directions, ends, axes, radius, best, on_axis, on_ray, gap):  # pragma: no cover
    """For every ray, the solid (capsule about a segment) whose surface passes nearest, and where.

    Parameters
    ----------
    origins, directions : (M, 3) float, the rays (unit directions)
    ends : (S, 3) float, each solid's first axis end; axes : (S, 3), from the first end to the second
    radius : (S,) float
    best : (M,) int, read and written: on entry the solid to try first (the ray's nearest at the last match, any
        solid index otherwise), on return the nearest solid
    on_axis, on_ray : (M, 3) float, written: the nearest points of its axis segment and of the ray
    gap : (M,) float, written: the ray's distance from the solid's surface (negative: it passes through it)

    A solid whose bounding sphere (about its centre, half its length plus its radius) is farther from the ray than
    the nearest gap found so far is skipped: the gap to it can only be larger. Trying the last match first makes
    that the common case, since the model moves little between matches.
    """
    S = ends.shape[0]
    centre = np.empty((S, 3))
    reach = np.empty(S)
    for s in range(S):
        for k in range(3):
            centre[s, k] = ends[s, k] + 0.5 * axes[s, k]
        reach[s] = 0.5 * math.sqrt(axes[s, 0] ** 2 + axes[s, 1] ** 2 + axes[s, 2] ** 2) + radius[s]
    for m in range(origins.shape[0]):
        ox, oy, oz = origins[m, 0], origins[m, 1], origins[m, 2]
        dx, dy, dz = directions[m, 0], directions[m, 1], directions[m, 2]
        first = best[m] if 0 <= best[m] < S else 0
        top, xx, xy, xz, px, py, pz = _ray_solid(ox, oy, oz, dx, dy, dz, ends, axes, radius, first)
        b = first
        for s in range(S):
            if s == first:
                continue
            # the distance of the solid's centre from the ray's line, against the best gap plus its reach
            wx, wy, wz = centre[s, 0] - ox, centre[s, 1] - oy, centre[s, 2] - oz
            wd = wx * dx + wy * dy + wz * dz
            bound = top + reach[s]
            if bound <= 0.0 or wx * wx + wy * wy + wz * wz - wd * wd >= bound * bound:
                continue
            g, x0, x1, x2, p0, p1, p2 = _ray_solid(ox, oy, oz, dx, dy, dz, ends, axes, radius, s)
            if g < top:
                top, b = g, s
                xx, xy, xz, px, py, pz = x0, x1, x2, p0, p1, p2
        best[m] = b
        on_axis[m, 0], on_axis[m, 1], on_axis[m, 2] = xx, xy, xz
        on_ray[m, 0], on_ray[m, 1], on_ray[m, 2] = px, py, pz
        gap[m] = top


@numba.njit(cache=True, nogil=True)
def match_rays(best, on_axis, on_ray, gap, radius, solid_segment, rotations, means, scale, seg, local, normal,
               points):  # pragma: no cover - compiled
    """The matches of the rays that miss the model, after :func:`nearest_solids` (in NumPy some fifteen small
    array operations, about 0.1 ms a match and ten matches a frame).

    Parameters
    ----------
    best, on_axis, on_ray, gap : what :func:`nearest_solids` wrote
    radius : (S,) the solids' (scaled) radii; solid_segment : (S,) int, each solid's segment
    rotations : (16, 3, 3), means : (16, 3), the component frames (scaled means); scale : float
    seg : (M,) int, local, normal, points : (M, 3), written for the first K rays that miss (gap > 0): the
        segment, the matched surface point and its normal in the component frame (unscaled), and the ray's point

    Returns
    -------
    int : K
    """
    k = 0
    for m in range(best.shape[0]):
        if not gap[m] > 0.0:
            continue  # a ray through the model is explained: it costs nothing
        b = best[m]
        nx, ny, nz = on_ray[m, 0] - on_axis[m, 0], on_ray[m, 1] - on_axis[m, 1], on_ray[m, 2] - on_axis[m, 2]
        norm = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        cx = on_axis[m, 0] + radius[b] * nx
        cy = on_axis[m, 1] + radius[b] * ny
        cz = on_axis[m, 2] + radius[b] * nz
        s = solid_segment[b]
        seg[k] = s
        wx, wy, wz = cx - means[s, 0], cy - means[s, 1], cz - means[s, 2]
        for i in range(3):  # R^T (component frame)
            local[k, i] = (rotations[s, 0, i] * wx + rotations[s, 1, i] * wy + rotations[s, 2, i] * wz) / scale
            normal[k, i] = rotations[s, 0, i] * nx + rotations[s, 1, i] * ny + rotations[s, 2, i] * nz
            points[k, i] = on_ray[m, i]
        k += 1
    return k


@numba.njit(cache=True, nogil=True)
def point_plane(points, closest, normal, gain, robust, r, G):  # pragma: no cover - compiled
    """The data-to-model residuals ``gain normal . (point - closest)`` (M,) and their gradients ``-gain normal``
    (M, 3) with respect to ``closest`` (written), Huber beyond ``robust`` as :func:`estimation.multiview._huber`:
    the data-to-model term of both the silhouette and the depth views."""
    for i in range(points.shape[0]):
        v = gain * (normal[i, 0] * (points[i, 0] - closest[i, 0]) + normal[i, 1] * (points[i, 1] - closest[i, 1])
                    + normal[i, 2] * (points[i, 2] - closest[i, 2]))
        g = -gain
        if abs(v) > robust:
            new = math.sqrt(2.0 * robust * abs(v) - robust * robust)
            g *= robust / new
            v = new if v > 0 else -new
        r[i] = v
        for a in range(3):
            G[i, a] = g * normal[i, a]
