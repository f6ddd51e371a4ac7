"""File formats (see DESIGN.md, "Files"). Placeholder: being written in full by the io work."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelImage"]


@dataclass(frozen=True, eq=False)
class VoxelImage:
    """A voxel image: voxel centres in the world frame.

    Parameters
    ----------
    points : (N, 3) float, metres
    voxel_size : float, metres
    grid : (X, Y, Z) bool, optional
    origin : (3,) float, metres, optional (centre of voxel grid[0, 0, 0])
    """

    points: np.ndarray
    voxel_size: float
    grid: np.ndarray | None = None
    origin: np.ndarray | None = None
