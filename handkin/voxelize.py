"""Synthetic voxel hands: the URDF's collision cylinders placed by a pose and filled with voxels (paper, sec. 5).

Voxel centres lie on a fixed world lattice, ``centre = voxel_size * k`` for integer ``k`` (the grid does not move
with the hand), and a voxel is filled when its centre is inside (or on) a solid. Our hand has 20 cylinders as in
the paper: 15 finger segments, 4 palm rays and, as the 20th, a transverse carpal cylinder across the heel of the
palm (see :mod:`handkin.urdf`). Written by hand because it is a few lines of NumPy: per cylinder, the lattice
points of its bounding box are tested at once (vectorised), and the union is taken on integer lattice keys.
"""

from __future__ import annotations

import numpy as np

from .exceptions import SyntheticDataError, VoxelSizeError
from .io import VoxelImage
from .model import HandModel

__all__ = [
    "HAND_VOXEL_SIZES",
    "check_hand_voxel_size",
    "cylinder_voxels",
    "unique_keys",
    "voxelize",
    "voxelize_solids",
]


def _check_voxel_size(voxel_size: float) -> float:
    voxel_size = float(voxel_size)
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise SyntheticDataError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    return voxel_size


#: The voxel sizes (metres, smallest and largest) at which a voxel image can describe a hand. At 1 mm the default
#: hand is already 241,000 voxels (8 times more at each halving, about 2 million at 0.5 mm, past what a fit per
#: frame or memory allow); its finger segments are 13 to 22 mm across, so at 2 cm a finger is one voxel across
#: or less and the voxels no longer show its pose.
HAND_VOXEL_SIZES = (0.001, 0.02)


def check_hand_voxel_size(voxel_size: float, *, label: str = "voxel_size") -> float:
    """``voxel_size`` as a float, checked to lie in :data:`HAND_VOXEL_SIZES` (the range a hand can be voxelized at).

    Raises
    ------
    SyntheticDataError
        If it is not a positive finite number.
    VoxelSizeError
        If it lies outside :data:`HAND_VOXEL_SIZES`; the message gives the range.
    """
    try:
        value = float(voxel_size)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(voxel_size, (bool, np.bool_)) or not np.isfinite(value) or value <= 0:
        raise SyntheticDataError(f"{label} must be a positive number of metres, got {voxel_size!r}")
    lower, upper = HAND_VOXEL_SIZES
    if not lower <= value <= upper:
        raise VoxelSizeError(value, lower, upper, label=label)
    return value


#: Largest occupancy grid (cells) :func:`unique_keys` allocates; a wider spread of keys is sorted instead.
_MAX_GRID_CELLS = 1 << 26


def unique_keys(keys: np.ndarray) -> np.ndarray:
    """The distinct rows of (N, 3) integer lattice indices, sorted lexicographically: ``np.unique(keys, axis=0)``.

    Written here because NumPy's row-wise unique sorts the rows through a structured view, which dominated the
    depth path's voxelisation (about 0.1 s for the 10^5 extruded points of a frame). The keys are marked in a
    boolean grid over their bounding box instead and read back in C order, which is the same sorted order, about
    ten times faster; keys spread over more than 2^26 cells fall back to NumPy.
    """
    keys = np.asarray(keys)
    if keys.ndim != 2 or keys.shape[1] != 3 or not np.issubdtype(keys.dtype, np.integer):
        raise ValueError(f"keys must be (N, 3) integers, got {keys.dtype} {keys.shape}")
    if len(keys) == 0:
        return keys.astype(np.int64).reshape(0, 3)
    keys = keys.astype(np.int64, copy=False)
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    if float(np.prod(span.astype(float))) > _MAX_GRID_CELLS:
        return np.unique(keys, axis=0)
    grid = np.zeros(tuple(span), dtype=bool)
    k = keys - lo
    grid[k[:, 0], k[:, 1], k[:, 2]] = True
    return np.argwhere(grid) + lo


def cylinder_voxels(centre: np.ndarray, axis: np.ndarray, radius: float, length: float,
                    voxel_size: float) -> np.ndarray:
    """Integer lattice indices (M, 3) of the voxel centres inside one solid cylinder.

    Parameters
    ----------
    centre : (3,) float, metres
    axis : (3,) float, unit
    radius, length : float, metres
    voxel_size : float, metres
    """
    voxel_size = _check_voxel_size(voxel_size)
    centre = np.asarray(centre, float)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = np.abs(axis) * length / 2 + radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    lo = np.ceil((centre - half) / voxel_size - 1e-9).astype(np.int64)
    hi = np.floor((centre + half) / voxel_size + 1e-9).astype(np.int64)
    if np.any(hi < lo):
        return np.empty((0, 3), np.int64)
    axes = [np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)]
    k = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d = k * voxel_size - centre
    t = d @ axis
    radial2 = np.einsum("ij,ij->i", d, d) - t * t
    tol = 1e-12 * max(1.0, radius * radius)
    inside = (np.abs(t) <= length / 2 + 1e-12) & (radial2 <= radius * radius + tol)
    return k[inside]


def voxelize_solids(solids, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxelize world-placed cylinders given as (centre (3,), axis (3,), radius, length, label).

    Returns
    -------
    keys : (N, 3) int64 lattice indices (sorted, unique)
    labels : (N,) int, the label of the first solid containing each voxel
    """
    voxel_size = _check_voxel_size(voxel_size)
    keys, labels = [], []
    for centre, axis, radius, length, label in solids:
        k = cylinder_voxels(centre, axis, radius, length, voxel_size)
        keys.append(k)
        labels.append(np.full(len(k), label, dtype=np.int64))
    if not keys:
        return np.empty((0, 3), np.int64), np.empty(0, np.int64)
    keys = np.concatenate(keys)
    labels = np.concatenate(labels)
    unique, first = np.unique(keys, axis=0, return_index=True)
    return unique, labels[first]


def voxelize(hand: HandModel, q, voxel_size: float = 0.006, *, return_labels: bool = False):
    """The voxel image of the hand's 20 solid cylinders at pose q.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    voxel_size : float, metres (the paper: 6 mm), within :data:`HAND_VOXEL_SIZES`
    return_labels : bool
        Also return the segment index (0-15) of each voxel.

    Returns
    -------
    VoxelImage, and (N,) int labels when ``return_labels``.

    Raises
    ------
    VoxelSizeError
        For a voxel size outside :data:`HAND_VOXEL_SIZES`.
    """
    voxel_size = check_hand_voxel_size(voxel_size)
    mu, R = hand.segment_frames(q)
    solids = [
        (mu[s.segment] + R[s.segment] @ s.centre, R[s.segment] @ s.axis, s.radius, s.length, s.segment)
        for s in hand.solids
    ]
    keys, labels = voxelize_solids(solids, voxel_size)
    if len(keys) == 0:
        raise SyntheticDataError(f"no voxel centre falls inside the hand at voxel size {voxel_size} m")
    image = VoxelImage(points=keys * float(voxel_size), voxel_size=float(voxel_size))
    return (image, labels) if return_labels else image
