"""Shape-from-silhouette: carve a voxel grid from the silhouettes of calibrated cameras (paper, section 2).

:class:`VoxelCarver` fixes a voxel lattice over a workspace and, once per rig, the pixel that every voxel
centre falls on in every camera (a flat index ``v * width + u``; voxels a camera does not see point at a
sentinel entry past the end of the image), and the inverse, pixel -> voxels, as compressed rows. Carving a
set of silhouettes is then gathers over unsigned bytes: for ``rule="all"`` the voxels behind the inside pixels
of the smallest silhouette are read from its rows (or, when that is a large part of the grid, that silhouette
is read at every voxel) and each further camera is read only at the voxels still standing; for
``rule="k-of-n"`` every camera is read everywhere and the votes are counted. No Python loop over voxels.
:meth:`VoxelCarver.carve` does the ``"all"`` rule in one compiled pass (:func:`._carving_kernels.carve_all`) over
per-camera tables of the voxels in pixel order, each with its pixels in the other cameras and its packed grid
index: ``4 n + 4`` bytes per candidate voxel and camera more (about 110 MB for four cameras at 2.5 mm over a 30
cm workspace).

The lattice: voxel ``(i, j, k)`` has its centre at ``origin + voxel_size * (i, j, k)``; the grid holds
``ceil(extent / voxel_size)`` voxels per axis and is centred on the workspace box, so it covers the box.

:func:`reproject` draws a voxel image back into a camera (the exact union of the projected voxel cubes,
rasterised at pixel centres) for silhouette-consistency checks with :func:`mask_iou`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from estimation._carving_kernels import carve_all, largest_component_of
from estimation.cameras import Camera, CameraRig
from handkin.io import VoxelImage

__all__ = [
    "CarvingError",
    "EmptyHullError",
    "VoxelCarver",
    "component_sizes",
    "largest_component",
    "mask_iou",
    "reproject",
]

logger = logging.getLogger(__name__)

_RULES = ("all", "k-of-n")
_MAX_LUT_VOXELS = 200_000_000  # 4 bytes x cameras each: refuse grids that cannot fit in memory


class CarvingError(ValueError):
    """Bad carving input: a workspace, voxel size or rule that makes no sense, or masks of the wrong shape."""


class EmptyHullError(CarvingError):
    """No voxel survived carving (a voxel image holds at least one voxel). Carries ``empty_masks``, the
    indices of the cameras whose silhouettes were empty; :meth:`VoxelCarver.carve_grid` returns the empty
    grid instead of raising."""

    def __init__(self, message: str, empty_masks: tuple[int, ...] = ()):
        super().__init__(message)
        self.empty_masks = tuple(empty_masks)


def _structure(connectivity: int) -> np.ndarray:
    if connectivity not in (6, 18, 26):
        raise CarvingError(f"connectivity must be 6, 18 or 26, got {connectivity}")
    return ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[connectivity])


def component_sizes(grid: np.ndarray, *, connectivity: int = 26) -> np.ndarray:
    """Sizes of the connected components of a boolean voxel grid, largest first, (C,) int voxels."""
    grid = np.asarray(grid, dtype=bool)
    if grid.ndim != 3:
        raise CarvingError(f"grid must be a (X, Y, Z) bool array, got shape {grid.shape}")
    labels, n = ndimage.label(grid, structure=_structure(connectivity))
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    return np.sort(sizes)[::-1]


def largest_component(grid: np.ndarray, *, connectivity: int = 26) -> np.ndarray:
    """The largest connected component of a (X, Y, Z) bool grid, as a bool grid of the same shape."""
    grid = np.asarray(grid, dtype=bool)
    if grid.ndim != 3:
        raise CarvingError(f"grid must be a (X, Y, Z) bool array, got shape {grid.shape}")
    labels, n = ndimage.label(grid, structure=_structure(connectivity))
    if n <= 1:
        return grid.copy()
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


class VoxelCarver:
    """Carve voxel images from silhouettes seen by a calibrated rig.

    Parameters
    ----------
    rig : CameraRig or sequence of Camera
    bounds : (2, 3) float, metres
        Workspace box ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` in the world frame.
    voxel_size : float, metres
    rule : {"all", "k-of-n"}
        ``"all"``: keep a voxel inside the silhouette of every camera that sees it. ``"k-of-n"``: keep it when
        at least ``k`` of the cameras that see it have it inside their silhouette (tolerates silhouettes
        with holes).
    k : int, optional
        For ``"k-of-n"``; defaults to the number of cameras minus one.
    min_views : int, optional
        A voxel seen by fewer cameras is never kept (a voxel no camera sees would otherwise pass
        ``"all"``). Defaults to every camera of the rig; lower it for workspaces the views do not all cover.
    cleanup : {None, "largest"}
        ``"largest"`` keeps the largest 26-connected component of the carved grid.
    opening : int
        Iterations of 3-D binary opening (6-connected structuring element) applied before ``cleanup``;
        0 for none.

    Attributes
    ----------
    shape : (3,) tuple of int
        Voxels per axis ``(X, Y, Z)``.
    origin : (3,) float, metres
        Centre of voxel ``(0, 0, 0)``.
    n_candidates : int
        Voxels seen by at least ``min_views`` cameras (the only ones ever tested).
    """

    def __init__(
        self,
        rig: CameraRig | Sequence[Camera],
        bounds,
        voxel_size: float,
        *,
        rule: str = "all",
        k: int | None = None,
        min_views: int | None = None,
        cleanup: str | None = None,
        opening: int = 0,
    ):
        rig = rig if isinstance(rig, CameraRig) else CameraRig(tuple(rig))
        n = len(rig)
        if n == 0:
            raise CarvingError("the rig has no cameras")
        if n > 255:
            raise CarvingError(f"at most 255 cameras are supported, got {n}")
        try:
            b = np.array(bounds, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CarvingError(f"bounds must be (2, 3) float metres, got {bounds!r}") from exc
        if b.shape != (2, 3) or not np.all(np.isfinite(b)) or np.any(b[1] <= b[0]):
            raise CarvingError(f"bounds must be (2, 3) float metres [[min xyz], [max xyz]] with max > min, got {b}")
        if not (isinstance(voxel_size, (int, float, np.floating)) and math.isfinite(voxel_size) and voxel_size > 0):
            raise CarvingError(f"voxel_size must be a positive float in metres, got {voxel_size!r}")
        if rule not in _RULES:
            raise CarvingError(f"rule must be one of {_RULES}, got {rule!r}")
        if rule == "k-of-n":
            k = n - 1 if k is None else k
            if int(k) != k or not 1 <= k <= n:
                raise CarvingError(f"k must be an integer in [1, {n}] for rule 'k-of-n', got {k}")
            k = int(k)
        elif k is not None:
            raise CarvingError("k is only used with rule='k-of-n'")
        min_views = n if min_views is None else min_views
        if int(min_views) != min_views or not 1 <= min_views <= n:
            raise CarvingError(f"min_views must be an integer in [1, {n}], got {min_views}")
        if cleanup not in (None, "largest"):
            raise CarvingError(f"cleanup must be None or 'largest', got {cleanup!r}")
        if int(opening) != opening or opening < 0:
            raise CarvingError(f"opening must be a non-negative integer, got {opening}")

        self.rig = rig
        self.bounds = b
        self.voxel_size = float(voxel_size)
        self.rule = rule
        self.k = k
        self.min_views = int(min_views)
        self.cleanup = cleanup
        self.opening = int(opening)

        extent = b[1] - b[0]
        shape = np.maximum(1, np.ceil(extent / self.voxel_size - 1e-9)).astype(np.int64)
        total = int(np.prod(shape))
        if total * n > _MAX_LUT_VOXELS:
            raise CarvingError(
                f"{tuple(shape)} voxels x {n} cameras is too large a lookup; use a coarser voxel_size "
                f"than {self.voxel_size} m or a smaller workspace"
            )
        self.shape = tuple(int(s) for s in shape)
        self.origin = 0.5 * (b[0] + b[1]) - 0.5 * (shape - 1) * self.voxel_size
        self._build_lookup()

    # ------------------------------------------------------------------ set-up, once per rig
    def _build_lookup(self) -> None:
        n = len(self.rig)
        total = int(np.prod(self.shape))
        centres = self.voxel_centres(np.arange(total))
        lut = np.empty((n, total), dtype=np.int32)
        n_seen = np.zeros(total, dtype=np.uint8)
        for c, cam in enumerate(self.rig):
            uv, seen = cam.project_visible(centres)
            u = np.floor(uv[:, 0] + 0.5)
            v = np.floor(uv[:, 1] + 0.5)
            flat = np.full(total, cam.width * cam.height, dtype=np.int64)  # sentinel
            flat[seen] = v[seen].astype(np.int64) * cam.width + u[seen].astype(np.int64)
            lut[c] = flat
            n_seen += seen
        candidates = np.flatnonzero(n_seen >= self.min_views)
        self._candidates = candidates
        self._shape_array = np.array(self.shape, dtype=np.int64)
        self._lut = np.ascontiguousarray(lut[:, candidates])
        self._centres = centres[candidates]
        self._n_seen = n_seen.reshape(self.shape)
        self.n_candidates = int(candidates.size)
        # the inverse lookup, pixel -> voxels, as compressed rows: the candidates that camera c sees through
        # pixel p are _by_pixel[c][_row[c][p] : _row[c][p + 1]] (the last row holds those c does not see)
        by_pixel, rows = [], []
        for c, cam in enumerate(self.rig):
            by_pixel.append(np.argsort(self._lut[c], kind="stable").astype(np.int32))
            counts = np.bincount(self._lut[c], minlength=cam.width * cam.height + 1)
            rows.append(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
        self._by_pixel, self._row = tuple(by_pixel), tuple(rows)
        # the compiled carve's tables: per camera its candidates in the order of its pixels, each with its pixel in
        # the other cameras (as indices into all the cameras' pixels one after the other; -1 where a camera does
        # not see it), so that the voxels behind a run of pixels are one run of memory, and their packed grid
        # indices (i, j, k), which give the voxels' box and centres without a division
        sizes = [cam.width * cam.height for cam in self.rig]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        pixels = np.empty(self._lut.shape[::-1], dtype=np.int32)  # (M, n): a voxel's pixels side by side
        for c in range(n):
            pixels[:, c] = np.where(self._lut[c] < sizes[c], self._lut[c] + self._offsets[c], -1)
        self._compiled = max(self.shape) < 1 << 21  # the packing's 21 bits an index
        if self._compiled:
            i, j, k = np.unravel_index(candidates, self.shape)
            packed = (i.astype(np.int64) << 42) | (j.astype(np.int64) << 21) | k.astype(np.int64)
            tables, voxels = [], []
            for c in range(n):
                order = self._by_pixel[c]
                tables.append(np.take(pixels, order, axis=0)[:, [d for d in range(n) if d != c]])
                voxels.append(packed[order])
            self._tables, self._voxels = tuple(tables), tuple(voxels)
        logger.debug(
            "carver %s voxels of %.4g m, %d of %d seen by >= %d cameras",
            self.shape,
            self.voxel_size,
            self.n_candidates,
            total,
            self.min_views,
        )

    def voxel_centres(self, flat_index) -> np.ndarray:
        """Centres (N, 3) metres of the voxels with the given flat (C-order) indices into the grid."""
        i, j, k = np.unravel_index(np.asarray(flat_index), self.shape)
        return self.origin + self.voxel_size * np.stack([i, j, k], axis=-1).astype(np.float64)

    @property
    def views(self) -> np.ndarray:
        """How many cameras see each voxel centre, (X, Y, Z) uint8."""
        return self._n_seen

    # ------------------------------------------------------------------ carving
    def _buffers(self, masks) -> list[np.ndarray]:
        if isinstance(masks, np.ndarray) and masks.ndim == 3:
            masks = list(masks)
        if not isinstance(masks, (list, tuple)) or len(masks) != len(self.rig):
            got = len(masks) if isinstance(masks, (list, tuple)) else type(masks).__name__
            raise CarvingError(f"masks must be a sequence of {len(self.rig)} (H, W) silhouettes, got {got}")
        sentinel = 1 if self.rule == "all" else 0
        bufs = []
        for c, (mask, cam) in enumerate(zip(masks, self.rig, strict=True)):
            m = np.asarray(mask)
            if m.shape != cam.shape:
                raise CarvingError(
                    f"masks[{c}] must be ({cam.height}, {cam.width}) for camera {cam.name or c}, got {m.shape}"
                )
            buf = np.empty(cam.width * cam.height + 1, dtype=np.uint8)
            if m.dtype == np.bool_ or m.dtype == np.uint8:
                np.not_equal(m.reshape(-1), 0, out=buf[:-1].view(np.bool_))
            else:
                buf[:-1] = m.reshape(-1) != 0
            buf[-1] = sentinel
            bufs.append(buf)
        return bufs

    def _inside(self, masks) -> np.ndarray:
        """The masks one after the other, flat, as uint8 (non-zero: inside): the compiled carve's ``inside``.
        Checked as :meth:`_buffers` checks them. Without a copy when they are one C-ordered (n, H, W) bool or uint8
        array, or the planes of one in order (as :meth:`estimation.rig.SilhouettePipeline.masks` gives them)."""
        stack = masks if isinstance(masks, np.ndarray) else _planes_of(masks)
        if isinstance(masks, np.ndarray) and masks.ndim == 3:
            masks = list(masks)
        if not isinstance(masks, (list, tuple)) or len(masks) != len(self.rig):
            got = len(masks) if isinstance(masks, (list, tuple)) else type(masks).__name__
            raise CarvingError(f"masks must be a sequence of {len(self.rig)} (H, W) silhouettes, got {got}")
        for c, (mask, cam) in enumerate(zip(masks, self.rig, strict=True)):
            if np.shape(mask) != cam.shape:
                raise CarvingError(
                    f"masks[{c}] must be ({cam.height}, {cam.width}) for camera {cam.name or c}, got "
                    f"{np.shape(mask)}"
                )
        if (stack is not None and stack.ndim == 3 and stack.flags.c_contiguous
                and stack.dtype in (np.bool_, np.uint8) and stack.size == self._offsets[-1]):
            return stack.reshape(-1).view(np.uint8)
        out = np.empty(int(self._offsets[-1]), dtype=np.uint8)
        for c, mask in enumerate(masks):
            m = np.asarray(mask)
            part = out[self._offsets[c]:self._offsets[c + 1]]
            if m.dtype == np.bool_ or m.dtype == np.uint8:
                np.not_equal(m.reshape(-1), 0, out=part.view(np.bool_))
            else:
                part[:] = m.reshape(-1) != 0
        return out

    def carve_grid(self, masks) -> np.ndarray:
        """Carve and return only the (X, Y, Z) bool occupancy grid (no cleanup)."""
        grid = np.zeros(int(np.prod(self.shape)), dtype=bool)
        grid[self._candidates[self._keep(masks)]] = True
        return grid.reshape(self.shape)

    def _keep(self, masks) -> np.ndarray:
        """Positions (into the candidate list) of the voxels the rule keeps, ascending."""
        bufs = self._buffers(masks)
        if self.rule == "all":
            # start from the camera with the smallest silhouette: the voxels behind its inside pixels (and
            # those it does not see) are read from the pixel -> voxel rows; the other cameras then test only
            # those. When that is a large part of the grid, one dense gather over all candidates is cheaper.
            inside = [np.count_nonzero(b[:-1]) for b in bufs]
            first = int(np.argmin(inside))
            row, by_pixel = self._row[first], self._by_pixel[first]
            pixels = np.append(np.flatnonzero(bufs[first][:-1]), bufs[first].size - 1)
            starts = row[pixels]
            lengths = row[pixels + 1] - starts
            total = int(lengths.sum())
            if total < by_pixel.size // 4:
                offsets = np.repeat(starts - (np.cumsum(lengths) - lengths), lengths) + np.arange(total)
                keep = by_pixel[offsets]
                sparse = True
            else:
                keep = np.flatnonzero(np.take(bufs[first], self._lut[first]).view(np.bool_))
                sparse = False
            for c, (buf, lut) in enumerate(zip(bufs, self._lut, strict=True)):
                if c != first and keep.size:
                    keep = keep[np.take(buf, np.take(lut, keep)).view(np.bool_)]
            if sparse:
                keep.sort()
            return keep
        m = self._lut.shape[1]
        acc = np.empty(m, dtype=np.uint8)
        tmp = np.empty(m, dtype=np.uint8)
        np.take(bufs[0], self._lut[0], out=acc)
        for buf, lut in zip(bufs[1:], self._lut[1:], strict=True):
            np.take(buf, lut, out=tmp)
            np.add(acc, tmp, out=acc)
        return np.flatnonzero(acc >= self.k)

    def carve(self, masks) -> VoxelImage:
        """Carve one voxel image from one silhouette per camera.

        Parameters
        ----------
        masks : sequence of (H, W) bool or uint8, or (n_cameras, H, W) array
            Silhouettes in rig order, each the size of its camera; non-zero means inside.

        Returns
        -------
        VoxelImage
            ``points`` (N, 3) float64 voxel centres in metres (C order of the grid), ``voxel_size``,
            ``grid`` (X, Y, Z) bool and ``origin`` (3,) the centre of voxel ``(0, 0, 0)``.

        Raises
        ------
        EmptyHullError
            When no voxel survives (a voxel image cannot be empty); see :meth:`carve_grid`.
        """
        if self.rule == "all" and self.opening == 0 and self._compiled:
            # one compiled pass that releases the interpreter lock: the rule, the cleanup and the centres
            flat, points = carve_all(self._inside(masks), self._offsets, self._tables, self._voxels, self._row,
                                     self._shape_array, self.cleanup == "largest", self.origin, self.voxel_size)
            grid = np.zeros(int(np.prod(self.shape)), dtype=bool)
            grid[flat] = True
            grid = grid.reshape(self.shape)
        elif self.opening == 0:
            keep = self._keep(masks)
            if self.cleanup == "largest":  # labelled in a compiled pass that releases the interpreter lock
                keep = keep[largest_component_of(self._candidates[keep], self._shape_array)]
            grid = np.zeros(int(np.prod(self.shape)), dtype=bool)
            grid[self._candidates[keep]] = True
            points = np.take(self._centres, keep, axis=0)
            grid = grid.reshape(self.shape)
        else:
            keep = self._keep(masks)
            grid = np.zeros(int(np.prod(self.shape)), dtype=bool)
            flat = self._candidates[keep]
            grid[flat] = True
            grid = grid.reshape(self.shape)
            if flat.size:
                # the opening and the labelling on the kept voxels' box (one voxel wider, for the opening's
                # border): the same grid, without labelling the empty rest of the workspace
                ijk = np.unravel_index(flat, self.shape)
                lo = [max(int(a.min()) - 1, 0) for a in ijk]
                hi = [min(int(a.max()) + 2, n) for a, n in zip(ijk, self.shape, strict=True)]
                box = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
                sub = grid[box]
                if self.opening:
                    sub = ndimage.binary_opening(sub, iterations=self.opening)
                if self.cleanup == "largest":
                    sub = largest_component(sub)
                grid = np.zeros(self.shape, dtype=bool)
                grid[box] = sub
            points = self.voxel_centres(np.flatnonzero(grid))
        if points.shape[0] == 0:
            empty = tuple(i for i, m in enumerate(masks) if not np.any(m))
            raise EmptyHullError(
                f"no voxel of the {self.shape} grid is inside the silhouettes"
                + (f"; the masks of cameras {list(empty)} are empty" if empty else ""),
                empty,
            )
        return VoxelImage(points=points, voxel_size=self.voxel_size, grid=grid, origin=self.origin.copy())


def _planes_of(masks) -> np.ndarray | None:
    """The (n, H, W) array whose planes, in order, the masks are (the same memory), or None."""
    if not isinstance(masks, (list, tuple)) or not masks or not isinstance(masks[0], np.ndarray):
        return None
    base = masks[0].base
    if not (isinstance(base, np.ndarray) and base.ndim == 3 and base.shape[0] == len(masks)
            and base.flags.c_contiguous):
        return None
    address = base.__array_interface__["data"][0]
    for c, m in enumerate(masks):
        if not (isinstance(m, np.ndarray) and m.base is base and m.shape == base.shape[1:] and m.dtype == base.dtype
                and m.__array_interface__["data"][0] == address + c * base.strides[0]):
            return None
    return base


# ---------------------------------------------------------------------- re-projection
def _grid_of(voxel_image: VoxelImage) -> tuple[np.ndarray, np.ndarray, float]:
    vs = float(voxel_image.voxel_size)
    if not vs > 0:
        raise CarvingError(f"voxel_size must be positive metres, got {vs}")
    if voxel_image.grid is not None and voxel_image.origin is not None:
        return np.asarray(voxel_image.grid, dtype=bool), np.asarray(voxel_image.origin, dtype=np.float64), vs
    pts = np.asarray(voxel_image.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CarvingError(f"points must be (N, 3) float metres, got shape {pts.shape}")
    if pts.shape[0] == 0:
        return np.zeros((1, 1, 1), dtype=bool), np.zeros(3), vs
    origin = pts.min(axis=0)
    idx = np.rint((pts - origin) / vs).astype(np.int64)
    grid = np.zeros(tuple(idx.max(axis=0) + 1), dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid, origin, vs


def _exposed_faces(grid: np.ndarray, origin: np.ndarray, vs: float, eye: np.ndarray) -> np.ndarray:
    """Corners (F, 4, 3) metres, in cyclic order, of the voxel faces that border empty space and face ``eye``."""
    padded = np.pad(grid, 1)
    inner = (slice(1, -1),) * 3
    faces = []
    for axis in range(3):
        b, c = [a for a in range(3) if a != axis]
        for sign in (-1, 1):
            shifted = np.roll(padded, -sign, axis=axis)[inner]
            idx = np.argwhere(grid & ~shifted)
            if idx.size == 0:
                continue
            centre = origin + vs * idx
            face_c = centre.copy()
            face_c[:, axis] += 0.5 * sign * vs
            normal = np.zeros(3)
            normal[axis] = sign
            front = (eye - face_c) @ normal > 0
            face_c = face_c[front]
            corners = np.repeat(face_c[:, None, :], 4, axis=1)
            for q, (db, dc) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
                corners[:, q, b] += 0.5 * db * vs
                corners[:, q, c] += 0.5 * dc * vs
            faces.append(corners)
    if not faces:
        return np.zeros((0, 4, 3))
    return np.concatenate(faces)


def _rasterise_quads(quads: np.ndarray, height: int, width: int, chunk: int = 4_000_000) -> np.ndarray:
    """Pixels whose centres lie inside any of the convex quadrilaterals (F, 4, 2) pixels, (H, W) bool."""
    out = np.zeros(height * width, dtype=bool)
    if quads.shape[0] == 0:
        return out.reshape(height, width)
    x, y = quads[..., 0], quads[..., 1]
    area2 = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    x0 = np.clip(np.ceil(x.min(axis=1)), 0, width - 1).astype(np.int64)
    x1 = np.clip(np.floor(x.max(axis=1)), 0, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(y.min(axis=1)), 0, height - 1).astype(np.int64)
    y1 = np.clip(np.floor(y.max(axis=1)), 0, height - 1).astype(np.int64)
    ok = (np.abs(area2) > 1e-12) & (x.max(axis=1) >= 0) & (x.min(axis=1) <= width - 1)
    ok &= (y.max(axis=1) >= 0) & (y.min(axis=1) <= height - 1) & (x1 >= x0) & (y1 >= y0)
    sel = np.flatnonzero(ok)
    span = np.maximum(x1 - x0, y1 - y0)[sel] + 1
    sgn_all = np.sign(area2)
    for side in np.unique(span):  # quads of equal bounding-box side together, in bounded chunks
        group = sel[span == side]
        side = int(side)
        off = np.arange(side)
        step = max(1, chunk // (side * side))
        for start in range(0, group.size, step):
            f = group[start : start + step]
            px = x0[f, None, None] + off[None, None, :]
            py = y0[f, None, None] + off[None, :, None]
            inside = (px <= x1[f, None, None]) & (py <= y1[f, None, None])
            sgn = sgn_all[f, None, None]
            for q in range(4):
                ax, ay = x[f, q, None, None], y[f, q, None, None]
                bx, by = x[f, (q + 1) % 4, None, None], y[f, (q + 1) % 4, None, None]
                inside &= sgn * ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) >= 0
            flat = np.broadcast_to(py * width + px, inside.shape)[inside]
            out[flat] = True
    return out.reshape(height, width)


def reproject(voxel_image: VoxelImage, camera: Camera) -> np.ndarray:
    """Silhouette of a voxel image seen by a camera: pixels whose centres fall inside a projected voxel cube.

    Each voxel is a cube of side ``voxel_size`` about its centre; the function rasterises the projections of
    the cube faces that border empty space and face the camera (their union is the silhouette of the voxel
    set). Distortion is applied to the face corners, so edges are straight in the image: exact for voxels a
    few pixels wide.

    Parameters
    ----------
    voxel_image : VoxelImage
        Uses ``grid`` and ``origin`` when present, else rebuilds the grid from ``points``.
    camera : Camera

    Returns
    -------
    (H, W) bool
    """
    grid, origin, vs = _grid_of(voxel_image)
    quads3 = _exposed_faces(grid, origin, vs, camera.center)
    if quads3.shape[0] == 0:
        return np.zeros(camera.shape, dtype=bool)
    flat = quads3.reshape(-1, 3)
    pc = camera.to_camera(flat)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r2 = (pc[:, 0] ** 2 + pc[:, 1] ** 2) / (z * z)
    good = (z > 0) & (r2 < camera.fold_radius**2)
    good = good.reshape(-1, 4).all(axis=1)
    uv = camera.project(flat).reshape(-1, 4, 2)[good]
    return _rasterise_quads(uv, camera.height, camera.width)


def mask_iou(a, b) -> float:
    """Intersection over union of two (H, W) masks (non-zero = inside); 1.0 when both are empty."""
    a = np.asarray(a) != 0
    b = np.asarray(b) != 0
    if a.shape != b.shape:
        raise CarvingError(f"masks must have the same shape, got {a.shape} and {b.shape}")
    union = np.count_nonzero(a | b)
    if union == 0:
        return 1.0
    return float(np.count_nonzero(a & b) / union)
