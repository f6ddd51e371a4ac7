"""Compiled kernel of the carver's cleanup: the largest 26-connected component of the kept voxels.

``scipy.ndimage.label`` over the kept voxels' box, then a comparison and ``flatnonzero`` over the whole workspace
grid, took about 6 ms of the 11 ms a 2.5 mm hull costs and held the interpreter lock throughout, so the rig
pipeline's carving thread stalled the tracking thread beside it. This kernel labels the kept voxels themselves
(a flood fill over their box, in raster order, so the components are numbered as ``ndimage.label`` numbers them)
and marks the largest one's without the lock. No library labels a sparse voxel set without the
lock; :func:`estimation.carving.largest_component` stays the reference (tested against it).

:func:`carve_all` is the whole carve of the ``"all"`` rule with that cleanup, in one compiled pass over tables
laid out for it (per camera its voxels in the order of its pixels, each with its pixels in the other cameras): the
NumPy form's gathers read the per-camera lookups at scattered voxels, one cache miss a read, and sorted the kept
voxels; here the voxels behind a run of pixels are one run of memory, and the kept ones are read back from the
labelled box in grid order. :meth:`estimation.carving.VoxelCarver.carve_grid` stays the reference (tested
against it, to the bit).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["carve_all", "largest_component_of"]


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


@njit(cache=True, nogil=True)
def carve_all(inside, offsets, tables, voxels, rows, shape, largest, origin, voxel_size):  # pragma: no cover
    """The voxels inside every camera's silhouette, in ascending grid order, optionally only their largest
    26-connected component: :meth:`estimation.carving.VoxelCarver.carve` for ``rule="all"`` in one pass.

    Parameters
    ----------
    inside : (P,) uint8, every camera's silhouette, flat, one after the other (non-zero: inside)
    offsets : (C + 1,) int64, where each camera's pixels start in ``inside`` (the last: P)
    tables : tuple of (M, C - 1) int32, per camera c its candidate voxels in the order of its pixels: each
        voxel's pixel in every other camera in rig order, as an index into ``inside`` (-1: the camera does not
        see it, which passes the rule)
    voxels : tuple of (M,) int64, per camera its candidates in the same order: their grid indices ``(i, j, k)``
        packed as ``i << 42 | j << 21 | k``
    rows : tuple of (H_c W_c + 2,) int64, per camera where each pixel's voxels start in its table (the last
        row: those it does not see)
    shape : (3,) int64, the grid
    largest : bool, keep only the largest component (the first in grid order on a tie)
    origin : (3,) float, metres, centre of voxel (0, 0, 0); voxel_size : float, metres

    Returns
    -------
    flat : (K,) int64, the kept voxels' flat grid indices, ascending
    points : (K, 3) float, their centres, metres (``origin + voxel_size * (i, j, k)``, as
        :meth:`~estimation.carving.VoxelCarver.voxel_centres`)

    The voxels behind the inside pixels of the smallest silhouette are read from its table, one run of rows
    after the other in memory, and tested in the other cameras; the kept ones are then marked on their box of
    the grid, labelled by a flood fill in grid order (as :func:`largest_component_of`) and read back in that
    order, so that no sort is needed.
    """
    n_cam = offsets.size - 1
    first = 0
    least = -1
    for c in range(n_cam):
        count = 0
        for p in range(offsets[c], offsets[c + 1]):
            count += inside[p] != 0
        if least < 0 or count < least:
            least, first = count, c
    start = offsets[first]
    hw0 = offsets[first + 1] - start
    rows0 = rows[first]
    table = tables[first]
    packed = voxels[first]
    total = rows0[hw0 + 1] - rows0[hw0]
    for p in range(hw0):
        if inside[start + p] != 0:
            total += rows0[p + 1] - rows0[p]
    kept = np.empty(total, np.int64)
    k = 0
    n_other = n_cam - 1
    for p in range(hw0 + 1):
        if p < hw0 and inside[start + p] == 0:
            continue
        for r in range(rows0[p], rows0[p + 1]):
            ok = True
            for col in range(n_other):
                pix = table[r, col]
                if pix >= 0 and inside[pix] == 0:
                    ok = False
                    break
            if ok:
                kept[k] = packed[r]
                k += 1
    if k == 0:
        return np.empty(0, np.int64), np.empty((0, 3), np.float64)
    bits = (1 << 21) - 1
    ny, nz = shape[1], shape[2]
    lo0, lo1, lo2 = shape[0], ny, nz
    hi0, hi1, hi2 = -1, -1, -1
    for q in range(k):
        v = kept[q]
        i, j, kk = v >> 42, (v >> 21) & bits, v & bits
        lo0, hi0 = min(lo0, i), max(hi0, i)
        lo1, hi1 = min(lo1, j), max(hi1, j)
        lo2, hi2 = min(lo2, kk), max(hi2, kk)
    # the kept voxels' box with a border of one empty cell, so that no neighbour needs a bounds test
    bx, by, bz = hi0 - lo0 + 3, hi1 - lo1 + 3, hi2 - lo2 + 3
    labels = np.zeros(bx * by * bz, np.int32)  # 0 empty, -1 kept and unlabelled, >0 component
    for q in range(k):
        v = kept[q]
        labels[(((v >> 42) - lo0 + 1) * by + (((v >> 21) & bits) - lo1 + 1)) * bz + ((v & bits) - lo2 + 1)] = -1
    best = 0
    size_best = k
    if largest:
        steps = np.empty(26, np.int64)
        s = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    if dx != 0 or dy != 0 or dz != 0:
                        steps[s] = (dx * by + dy) * bz + dz
                        s += 1
        stack = np.empty(k, np.int64)
        count = 0
        size_best = 0
        for start in range(labels.size):  # in grid order: components numbered as ndimage.label numbers them
            if labels[start] != -1:
                continue
            count += 1
            labels[start] = count
            stack[0] = start
            top = 1
            size = 0
            while top > 0:
                top -= 1
                p = stack[top]
                size += 1
                for s in range(26):
                    q = p + steps[s]
                    if labels[q] == -1:
                        labels[q] = count
                        stack[top] = q
                        top += 1
            if size > size_best:
                size_best, best = size, count
    flat = np.empty(size_best, np.int64)
    points = np.empty((size_best, 3), np.float64)
    q = 0
    for x in range(1, bx - 1):
        i = x - 1 + lo0
        for y in range(1, by - 1):
            j = y - 1 + lo1
            base = (x * by + y) * bz
            for z in range(1, bz - 1):
                label = labels[base + z]
                if label == 0 or (largest and label != best):
                    continue
                kk = z - 1 + lo2
                flat[q] = (i * ny + j) * nz + kk
                points[q, 0] = origin[0] + voxel_size * float(i)
                points[q, 1] = origin[1] + voxel_size * float(j)
                points[q, 2] = origin[2] + voxel_size * float(kk)
                q += 1
    return flat, points
