"""The calibration fit's inner loop compiled (numba): every surface point's signed distance to the hand's
primitives (15 capsules and the palm ellipsoid), its nearest primitive and the distance's gradient in that
primitive's values (:func:`estimation.calibration.fit.surface_distances` documents them). In NumPy it is a dozen
(points x capsules x 3) temporaries a call, most of a calibration's time; here one pass over the points.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["primitive_distances"]


@numba.njit(cache=True, nogil=True)
def primitive_distances(p, a, b, r, centre, axes, semi, gradient, d, k, grad):  # pragma: no cover - compiled
    """Write ``d`` (N,), ``k`` (N,) and, with ``gradient``, ``grad`` (N, 15) of the points ``p`` (N, 3) against
    capsules ``a``, ``b`` (C, 3), ``r`` (C,) and the ellipsoid ``centre`` (3,), ``axes`` (3, 3, columns),
    ``semi`` (3,)."""
    n, C = p.shape[0], a.shape[0]
    for i in range(n):
        best, kb, tb = np.inf, -1, 0.0
        vb0 = vb1 = vb2 = 0.0
        distb = 1.0
        for c in range(C):
            e0, e1, e2 = b[c, 0] - a[c, 0], b[c, 1] - a[c, 1], b[c, 2] - a[c, 2]
            q0, q1, q2 = p[i, 0] - a[c, 0], p[i, 1] - a[c, 1], p[i, 2] - a[c, 2]
            t = (q0 * e0 + q1 * e1 + q2 * e2) / (e0 * e0 + e1 * e1 + e2 * e2)
            t = min(max(t, 0.0), 1.0)
            v0, v1, v2 = q0 - t * e0, q1 - t * e1, q2 - t * e2
            dist = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            dc = dist - r[c]
            if dc < best:
                best, kb, tb, vb0, vb1, vb2, distb = dc, c, t, v0, v1, v2, dist
        rel0, rel1, rel2 = p[i, 0] - centre[0], p[i, 1] - centre[1], p[i, 2] - centre[2]
        u = np.empty(3)
        w = np.empty(3)
        for j in range(3):
            u[j] = rel0 * axes[0, j] + rel1 * axes[1, j] + rel2 * axes[2, j]
            w[j] = u[j] / semi[j] ** 2
        f = math.sqrt(max(u[0] * w[0] + u[1] * w[1] + u[2] * w[2], 1e-30))
        wn = math.sqrt(max(w[0] * w[0] + w[1] * w[1] + w[2] * w[2], 1e-30))
        de = (f - 1.0) * f / wn  # first order in the distance to f = 1: exact on it, its gradient of unit length
        if de < best:  # the first of equal distances is the nearest, as numpy.argmin takes it
            best, kb = de, C
        d[i] = best
        k[i] = kb
        if not gradient:
            continue
        for j in range(15):
            grad[i, j] = 0.0
        if kb < C:
            s = max(distb, 1e-12)
            nv0, nv1, nv2 = vb0 / s, vb1 / s, vb2 / s
            grad[i, 0], grad[i, 1], grad[i, 2] = -(1.0 - tb) * nv0, -(1.0 - tb) * nv1, -(1.0 - tb) * nv2
            grad[i, 3], grad[i, 4], grad[i, 5] = -tb * nv0, -tb * nv1, -tb * nv2
            grad[i, 6] = -1.0
            continue
        g = (f - 1.0) * f
        dd_du = np.empty(3)
        for j in range(3):
            df_du = w[j] / f
            df_ds = -(u[j] ** 2) / (semi[j] ** 3 * f)
            dwn_du = (u[j] / semi[j] ** 4) / wn
            dwn_ds = -2.0 * u[j] ** 2 / (semi[j] ** 5 * wn)
            dd_du[j] = (2 * f - 1) * df_du / wn - g * dwn_du / wn**2
            grad[i, 12 + j] = (2 * f - 1) * df_ds / wn - g * dwn_ds / wn**2
        rel = (rel0, rel1, rel2)
        for m in range(3):  # d / d centre = -axes @ dd_du
            grad[i, m] = -(axes[m, 0] * dd_du[0] + axes[m, 1] * dd_du[1] + axes[m, 2] * dd_du[2])
        for j in range(3):  # axes column j, entry m (column-major): u_j = sum_m axes[m, j] rel_m
            for m in range(3):
                grad[i, 3 + 3 * j + m] = rel[m] * dd_du[j]
