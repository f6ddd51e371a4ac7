"""Compiled loops (numba) of the joint-space ECM fit (:class:`estimation.ecm.ECM`), where its NumPy form costs most.

The rig pipeline's tracking at 2.5 mm spends, per frame, about 10 E-steps over some 5,000 voxels and about 25
evaluations of the M-step's residuals; profiled, those were most of the fit's time:

* :func:`box_e_step`, for the E-step with the soft-solid membership densities
  (:func:`estimation.gmm.box_log_densities` then :func:`estimation.gmm.e_step`). The NumPy form writes and reads
  an (N, 3K) float32 array of axis coordinates, its squares, (N, groups) sums, (N, K) densities, their
  exponentials and the (N, K) weights, then the (K, 10) statistics by one product: some 1.5 ms an E-step at
  5,000 voxels, a third of the fit. The loop makes one pass per voxel with everything in registers, and skips the
  exponentials and the statistics of components whose weight is below ``exp(-69)`` (1e-30) of the voxel's
  largest, which most are: a soft box falls off as ``exp(-t^4)``. The weights themselves are not kept (the fit
  needs only the statistics).
* :func:`mixture_residuals`, for the mixture's residuals and Jacobian in
  :meth:`~estimation.ecm.ECM._residuals`: 16 segments times 12 residuals times 27 velocities, a few microseconds of
  arithmetic behind some twenty small NumPy operations (einsums, ``hat``, reshapes) costing about 0.2 ms a call.
* :func:`point_rows`, for the view terms' Jacobian rows: ``G_n (C, 3) @ (Jv_s - [offset_n]x Jw_s)`` per model
  point, which NumPy makes as three (n, 3, 27) temporaries and an einsum.

IEEE arithmetic, no fast-math; float64 throughout (the NumPy membership densities are float32). They release the
GIL (``nogil``), so that the rig pipeline's silhouette and carving stages run beside the tracking stage. The
NumPy forms stay the reference (``tests/test_fit_kernels.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["SKIP_LOG_WEIGHT", "box_e_step", "explained_count", "largest_motion", "mixture_residuals", "place_points",
           "point_rows", "rotate_rows"]

#: A component whose log-weight at a voxel is this far below the voxel's largest gets weight 0 there
#: (exp(-69) = 1e-30: below any count or moment the fit can tell from 0).
SKIP_LOG_WEIGHT = -69.0
_FLOOR = -700.0  # the NumPy E-step's floor of log-weights (below it exp is subnormal)


@numba.njit(cache=True, nogil=True)
def box_e_step(xyz, A, offset, axial, log_norm, log_w, half_beta, outlier_lo, has_outlier,
               stats):  # pragma: no cover - compiled
    """The E-step of soft solids: membership weights in log space and the weighted quadratic statistics.

    Parameters
    ----------
    xyz : (3, N) float64, the voxels' x, y and z rows, metres about a reference point (the voxels' centroid)
    A : (3K, 3) float64, rows ``R_s e_k / h_sk`` of every component s and axis k (``h`` the half-widths)
    offset : (3K,) float64, ``(mu_s - ref) . R_s e_k / h_sk``: the axis coordinates are ``t = A x - offset``
    axial : (K,) int64, the axis of a soft cylinder (the other two are its disc), -1 for a soft box
    log_norm : (K,) log-normalisers of the densities, log_w : (K,) log priors
    half_beta : float, beta / 2: a box's log-density is ``log_norm - sum_k (t_k^2)^(beta/2)``, a cylinder's
        ``log_norm - (t_a^2)^(beta/2) - (t_b^2 + t_c^2)^(beta/2)``
    outlier_lo : float, log prior + log density of a uniform outlier component, used when ``has_outlier``
    stats : (Ks, 10) float64, written: ``sum_n r_ns (1, x, y, z, x^2, y^2, z^2, xy, xz, yz)`` of the first Ks
        components (the rest take part in the weights only)

    Returns
    -------
    float : the log-likelihood ``sum_n log(sum_s alpha_s p_s(x_n) [+ outlier])``

    The densities are computed a block of voxels at a time, component by component, a loop over the voxels
    that the compiler vectorises; the weights and the statistics voxel by voxel.
    """
    N = xyz.shape[1]
    K = log_norm.shape[0]
    n_stats = stats.shape[0]
    B = 64
    lp = np.empty((K, B))
    top = np.empty(B)
    X, Y, Z = xyz[0], xyz[1], xyz[2]
    for s in range(n_stats):
        for j in range(10):
            stats[s, j] = 0.0
    total_ll = 0.0
    for start in range(0, N, B):
        nb = min(B, N - start)
        for j in range(nb):
            top[j] = -np.inf
        for k in range(K):
            # the axes in the order (alone, disc, disc) of a cylinder: axial[k] first
            ax = axial[k]
            i0 = 3 * k + (ax if ax > 0 else 0)
            i1 = 3 * k + (0 if ax > 0 else 1)
            i2 = 3 * k + (2 if ax != 2 else 1)
            a00, a01, a02, o0 = A[i0, 0], A[i0, 1], A[i0, 2], offset[i0]
            a10, a11, a12, o1 = A[i1, 0], A[i1, 1], A[i1, 2], offset[i1]
            a20, a21, a22, o2 = A[i2, 0], A[i2, 1], A[i2, 2], offset[i2]
            base = log_norm[k] + log_w[k]
            row = lp[k]
            if half_beta == 2.0 and ax >= 0:
                for j in range(nb):
                    x, y, z = X[start + j], Y[start + j], Z[start + j]
                    t0 = x * a00 + y * a01 + z * a02 - o0
                    t1 = x * a10 + y * a11 + z * a12 - o1
                    t2 = x * a20 + y * a21 + z * a22 - o2
                    s0 = t0 * t0
                    r = t1 * t1 + t2 * t2
                    v = base - (s0 * s0 + r * r)
                    row[j] = v
                    top[j] = max(top[j], v)
            elif half_beta == 2.0:
                for j in range(nb):
                    x, y, z = X[start + j], Y[start + j], Z[start + j]
                    t0 = x * a00 + y * a01 + z * a02 - o0
                    t1 = x * a10 + y * a11 + z * a12 - o1
                    t2 = x * a20 + y * a21 + z * a22 - o2
                    s0, s1, s2 = t0 * t0, t1 * t1, t2 * t2
                    v = base - (s0 * s0 + s1 * s1 + s2 * s2)
                    row[j] = v
                    top[j] = max(top[j], v)
            else:
                for j in range(nb):
                    x, y, z = X[start + j], Y[start + j], Z[start + j]
                    t0 = x * a00 + y * a01 + z * a02 - o0
                    t1 = x * a10 + y * a11 + z * a12 - o1
                    t2 = x * a20 + y * a21 + z * a22 - o2
                    s0, s1, s2 = t0 * t0, t1 * t1, t2 * t2
                    if ax >= 0:
                        v = base - (s0 ** half_beta + (s1 + s2) ** half_beta)
                    else:
                        v = base - (s0 ** half_beta + s1 ** half_beta + s2 ** half_beta)
                    row[j] = v
                    top[j] = max(top[j], v)
        for j in range(nb):
            # weights relative to the largest, the outlier's included, so that none overflows
            ref = top[j]
            if has_outlier and outlier_lo > ref:
                ref = outlier_lo
            total = 0.0
            for k in range(K):
                d = lp[k, j] - ref
                if d < SKIP_LOG_WEIGHT:
                    lp[k, j] = 0.0
                else:
                    e = math.exp(d)
                    lp[k, j] = e  # from here on: the unnormalised weight
                    total += e
            if has_outlier:
                total += math.exp(max(outlier_lo - ref, _FLOOR))
            total_ll += math.log(total) + ref
            inv = 1.0 / total
            x, y, z = X[start + j], Y[start + j], Z[start + j]
            xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
            for s in range(n_stats):
                w = lp[s, j]
                if w == 0.0:
                    continue
                w *= inv
                stats[s, 0] += w
                stats[s, 1] += w * x
                stats[s, 2] += w * y
                stats[s, 3] += w * z
                stats[s, 4] += w * xx
                stats[s, 5] += w * yy
                stats[s, 6] += w * zz
                stats[s, 7] += w * xy
                stats[s, 8] += w * xz
                stats[s, 9] += w * yz
    return total_ll


@numba.njit(cache=True, nogil=True)
def _cross(a0, a1, a2, b0, b1, b2):  # pragma: no cover - compiled
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True, nogil=True)
def mixture_residuals(mu, R, means, n, inv_sqrt_lam, C_half, Jv, Jw, with_jacobian, r, J):  # pragma: no cover
    """The mixture's residuals of the joint-space M-step, ``1/2 |r|^2 = sum_s 1/2 tr(Lambda_s^-1 R_s^T S_s R_s)``.

    Parameters
    ----------
    mu : (S, 3) the model's (scaled) centroids, R : (S, 3, 3) world from component frame
    means : (S, 3) the voxels' weighted means, n : (S,) square roots of the weighted counts
    inv_sqrt_lam : (S, 3) ``1 / (scale sqrt(Lambda))``, C_half : (S, 3, 3) square roots of the weighted scatters
    Jv, Jw : (S, 3, nv) d(centroid)/dv and the angular velocity rows of the frames' Jacobians
    with_jacobian : bool
    r : (12 S,) written: ``S * 3`` position rows ``n_s R_s^T (m_s - mu_s) / sqrt(lambda)``, then ``S * 9``
        orientation rows ``n_s C_s^1/2 u_sk`` (a, k order), ``u_sk = R_s e_k / sqrt(lambda_sk)``
    J : (12 S, nv) written when ``with_jacobian``: d r / dv in the same order
    """
    S = mu.shape[0]
    nv = Jv.shape[2]
    ori0 = 3 * S
    for s in range(S):
        ns = n[s]
        d0, d1, d2 = means[s, 0] - mu[s, 0], means[s, 1] - mu[s, 1], means[s, 2] - mu[s, 2]
        for i in range(3):
            g = ns * inv_sqrt_lam[s, i]
            r[3 * s + i] = g * (R[s, 0, i] * d0 + R[s, 1, i] * d1 + R[s, 2, i] * d2)
            if with_jacobian:
                # d(R^T d) = R^T (-Jv + [d]x Jw) dv
                for v in range(nv):
                    c0, c1, c2 = _cross(d0, d1, d2, Jw[s, 0, v], Jw[s, 1, v], Jw[s, 2, v])
                    J[3 * s + i, v] = g * (R[s, 0, i] * (c0 - Jv[s, 0, v]) + R[s, 1, i] * (c1 - Jv[s, 1, v])
                                           + R[s, 2, i] * (c2 - Jv[s, 2, v]))
        for k in range(3):
            u0 = R[s, 0, k] * inv_sqrt_lam[s, k]
            u1 = R[s, 1, k] * inv_sqrt_lam[s, k]
            u2 = R[s, 2, k] * inv_sqrt_lam[s, k]
            for a in range(3):
                row = ori0 + 9 * s + 3 * a + k
                r[row] = ns * (C_half[s, a, 0] * u0 + C_half[s, a, 1] * u1 + C_half[s, a, 2] * u2)
            if with_jacobian:
                # d(C^1/2 u_k) = -C^1/2 [u_k]x Jw dv
                for v in range(nv):
                    c0, c1, c2 = _cross(u0, u1, u2, Jw[s, 0, v], Jw[s, 1, v], Jw[s, 2, v])
                    for a in range(3):
                        J[ori0 + 9 * s + 3 * a + k, v] = -ns * (C_half[s, a, 0] * c0 + C_half[s, a, 1] * c1
                                                               + C_half[s, a, 2] * c2)


@numba.njit(cache=True, nogil=True)
def point_rows(G, seg, offset, Jv, Jw, out):  # pragma: no cover - compiled
    """Jacobian rows of residuals at model points fixed in their segments.

    Parameters
    ----------
    G : (n, C, 3) d(residual)/d(point), per metre
    seg : (n,) int64 segment of each point
    offset : (n, 3) the point minus its segment's (scaled) centroid, metres
    Jv, Jw : (S, 3, nv) d(centroid)/dv and angular velocity rows
    out : (n * C, nv) written: ``G[i, c] @ (Jv[seg_i] - [offset_i]x Jw[seg_i])`` (d(mu + Rc) = dmu + w x Rc)
    """
    n_points, C = G.shape[0], G.shape[1]
    nv = Jv.shape[2]
    for i in range(n_points):
        s = seg[i]
        o0, o1, o2 = offset[i, 0], offset[i, 1], offset[i, 2]
        for v in range(nv):
            w0, w1, w2 = Jw[s, 0, v], Jw[s, 1, v], Jw[s, 2, v]
            p0 = Jv[s, 0, v] + (w1 * o2 - w2 * o1)
            p1 = Jv[s, 1, v] + (w2 * o0 - w0 * o2)
            p2 = Jv[s, 2, v] + (w0 * o1 - w1 * o0)
            for c in range(C):
                out[i * C + c, v] = G[i, c, 0] * p0 + G[i, c, 1] * p1 + G[i, c, 2] * p2


@numba.njit(cache=True, nogil=True)
def place_points(mu, R, seg, local, scale, points, offset):  # pragma: no cover - compiled
    """Model points fixed in their segments: ``offset_i = scale R[seg_i] local_i``, ``points_i = mu[seg_i] +
    offset_i`` (written), for (n,) segments and (n, 3) component-frame points; where the view terms look at the
    model, some 40 times a frame (two einsums and a gather in NumPy, about 25 microseconds a call)."""
    for i in range(seg.shape[0]):
        s = seg[i]
        for a in range(3):
            o = scale * (R[s, a, 0] * local[i, 0] + R[s, a, 1] * local[i, 1] + R[s, a, 2] * local[i, 2])
            offset[i, a] = o
            points[i, a] = mu[s, a] + o


@numba.njit(cache=True, nogil=True)
def rotate_rows(R, seg, v, out):  # pragma: no cover - compiled
    """``out_i = R[seg_i] v_i`` (written): component-frame directions (n, 3) to the world."""
    for i in range(seg.shape[0]):
        s = seg[i]
        for a in range(3):
            out[i, a] = R[s, a, 0] * v[i, 0] + R[s, a, 1] * v[i, 1] + R[s, a, 2] * v[i, 2]


@numba.njit(cache=True, nogil=True)
def explained_count(points, centre, axis, half, radius, reach):  # pragma: no cover - compiled
    """How many points lie within ``reach`` of a solid: ``|t| <= half + reach`` along its axis from its centre and
    ``rho <= radius + reach`` from it (:func:`estimation.tracker.explained_fraction`, twice a frame; its NumPy
    form makes six (N, solids) arrays). A point stops at the first solid that holds it."""
    count = 0
    S = centre.shape[0]
    for n in range(points.shape[0]):
        for s in range(S):
            dx, dy, dz = points[n, 0] - centre[s, 0], points[n, 1] - centre[s, 1], points[n, 2] - centre[s, 2]
            t = dx * axis[s, 0] + dy * axis[s, 1] + dz * axis[s, 2]
            if abs(t) > half[s] + reach:
                continue
            rr = radius[s] + reach
            if dx * dx + dy * dy + dz * dz - t * t <= rr * rr:
                count += 1
                break
    return count


@numba.njit(cache=True, nogil=True, inline="always")
def _rel(R0, R1, s, i, k):  # pragma: no cover - compiled
    """Entry (i, k) of ``R0[s]^T R1[s]``."""
    return R0[s, 0, i] * R1[s, 0, k] + R0[s, 1, i] * R1[s, 1, k] + R0[s, 2, i] * R1[s, 2, k]


@numba.njit(cache=True, nogil=True)
def largest_motion(m0, R0, m1, R1, p0, s0, p1, s1, lever):  # pragma: no cover - compiled
    """The largest motion of a component between two poses, metres: its centroid's, scaled about the palm
    origins ``p0``, ``p1`` by ``s0``, ``s1`` (``p + s (m - p)``), or the arc its rotation moves a point ``lever``
    away, whichever is larger; the rotation angle as :func:`handkin.rotations.geodesic_angle` computes it. The
    ECM's settled-pose test, once an M-step (a dozen small NumPy operations, about 60 microseconds)."""
    top = 0.0
    for s in range(m0.shape[0]):
        d2 = 0.0
        for a in range(3):
            d = (p1[a] + s1 * (m1[s, a] - p1[a])) - (p0[a] + s0 * (m0[s, a] - p0[a]))
            d2 += d * d
        top = max(top, math.sqrt(d2))
        # D = R0^T R1: its trace and its antisymmetric part
        trace = _rel(R0, R1, s, 0, 0) + _rel(R0, R1, s, 1, 1) + _rel(R0, R1, s, 2, 2)
        cos = min(max(0.5 * (trace - 1.0), -1.0), 1.0)
        sin = 0.5 * math.sqrt((_rel(R0, R1, s, 2, 1) - _rel(R0, R1, s, 1, 2)) ** 2
                              + (_rel(R0, R1, s, 0, 2) - _rel(R0, R1, s, 2, 0)) ** 2
                              + (_rel(R0, R1, s, 1, 0) - _rel(R0, R1, s, 0, 1)) ** 2)
        top = max(top, lever * math.atan2(sin, cos))
    return top
