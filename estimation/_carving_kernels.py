"""Compiled kernel of the carver's cleanup: the largest 26-connected component of the kept voxels.

``scipy.ndimage.label`` over the kept voxels' box, then a comparison and ``flatnonzero`` over the whole workspace
grid, took about 6 ms of the 11 ms a 2.5 mm hull costs and held the interpreter lock throughout, so the rig
pipeline's carving thread stalled the tracking thread beside it. This kernel labels the kept voxels themselves
(a flood fill over their box, in raster order, so the components are numbered as ``ndimage.label`` numbers them)
and marks the largest one's without the lock. No library labels a sparse voxel set without the
lock; :func:`estimation.carving.largest_component` stays the reference (tested against it).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["largest_component_of"]


@njit(cache=True, nogil=True)
def largest_component_of(flat: np.ndarray, shape: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """The voxels ``flat`` that lie in their largest 26-connected component.

    Parameters
    ----------
    flat : (N,) int64, ascending flat indices into a grid of ``shape``
    shape : (3,) int64

    Returns
    -------
    (N,) bool, which of ``flat`` are in the largest component (the first one in raster order on a tie)
    """
    n = flat.size
    if n == 0:
        return np.zeros(0, np.bool_)
    ny, nz = shape[1], shape[2]
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = shape[a]
        hi[a] = -1
    ii = np.empty(n, np.int64)
    jj = np.empty(n, np.int64)
    kk = np.empty(n, np.int64)
    for v in range(n):
        f = flat[v]
        i = f // (ny * nz)
        j = (f // nz) % ny
        k = f % nz
        ii[v], jj[v], kk[v] = i, j, k
        lo[0], hi[0] = min(lo[0], i), max(hi[0], i)
        lo[1], hi[1] = min(lo[1], j), max(hi[1], j)
        lo[2], hi[2] = min(lo[2], k), max(hi[2], k)
    bx, by, bz = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1
    labels = np.zeros(bx * by * bz, np.int32)  # 0 empty, -1 kept and unlabelled, >0 component
    local = np.empty(n, np.int64)
    for v in range(n):
        p = ((ii[v] - lo[0]) * by + (jj[v] - lo[1])) * bz + (kk[v] - lo[2])
        local[v] = p
        labels[p] = -1
    stack = np.empty(n, np.int64)
    sizes = np.zeros(n + 1, np.int64)
    count = 0
    for v in range(n):
        if labels[local[v]] != -1:
            continue
        count += 1
        labels[local[v]] = count
        top = 0
        stack[top] = local[v]
        top += 1
        size = 0
        while top > 0:
            top -= 1
            p = stack[top]
            size += 1
            x = p // (by * bz)
            y = (p // bz) % by
            z = p % bz
            for dx in range(-1, 2):
                xx = x + dx
                if xx < 0 or xx >= bx:
                    continue
                for dy in range(-1, 2):
                    yy = y + dy
                    if yy < 0 or yy >= by:
                        continue
                    for dz in range(-1, 2):
                        zz = z + dz
                        if zz < 0 or zz >= bz:
                            continue
                        q = (xx * by + yy) * bz + zz
                        if labels[q] == -1:
                            labels[q] = count
                            stack[top] = q
                            top += 1
        sizes[count] = size
    best = 1
    for c in range(2, count + 1):
        if sizes[c] > sizes[best]:
            best = c
    keep = np.empty(n, np.bool_)
    for v in range(n):
        keep[v] = labels[local[v]] == best
    return keep
