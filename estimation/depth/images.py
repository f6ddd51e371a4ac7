"""Depth images: reading 16-bit PNGs, the frames of a folder in order, and back-projection of pixels to 3D points.

:func:`read_depth_image` reads a 16-bit depth PNG and :func:`list_depth_images` the PNGs of a folder in numeric
order; :func:`backproject` lifts pixels to 3D points with an :class:`~estimation.depth.Intrinsics`. **World
frame = the camera frame**: metres, x right, y down, z forward along the optical axis (OpenCV's convention);
every pose estimated from depth is in that frame.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .exceptions import DepthError
from .intrinsics import Intrinsics

__all__ = [
    "backproject",
    "list_depth_images",
    "read_depth_image",
]


_DEPTH_SUFFIXES = (".png",)


def read_depth_image(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel 16-bit depth PNG (``cv2.IMREAD_UNCHANGED``), raw units (0 = no data).

    Returns
    -------
    (H, W) uint16

    Raises
    ------
    DepthError
        The file is missing or not a readable single-channel 16-bit image.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DepthError(f"{path}: depth image not found")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DepthError(f"{path}: not a readable image")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise DepthError(f"{path}: a depth image must be single-channel 16-bit, got shape {depth.shape} "
                         f"dtype {depth.dtype}")
    return depth


def _depth_metres(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(H, W) float depth in metres, 0 where there is no data; checked against the intrinsics."""
    return _metres(_checked_depth(depth, intrinsics), intrinsics)


def _checked_depth(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """The raw depth image as an array, checked against the intrinsics (its size) and for a number dtype."""
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype.kind not in "uif":
        raise DepthError(f"depth must be an (H, W) image of numbers, got shape {depth.shape} dtype {depth.dtype}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise DepthError(f"depth image is {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
                         f"{intrinsics.width}x{intrinsics.height} (wrong intrinsics file?)")
    return depth


def _metres(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Raw depth units (any part of a checked image) as float metres, 0 where there is no data."""
    if depth.dtype.kind == "u" and intrinsics.depth_scale > 0:  # a sensor's image: every value finite, >= 0
        return np.multiply(depth, intrinsics.depth_scale, dtype=np.float64)
    z = depth.astype(np.float64) * intrinsics.depth_scale
    z[~np.isfinite(z) | (z <= 0)] = 0.0
    return z


def _rays(u: np.ndarray, v: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (x/z, y/z) of pixels (u, v), undistorted with OpenCV when needed."""
    if intrinsics.distortion is None:
        return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy
    import cv2

    pixels = np.stack([u, v], axis=-1).astype(np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)  # the default 5 iterations are coarse
    norm = cv2.undistortPoints(pixels, intrinsics.camera_matrix, np.array(intrinsics.distortion),
                               criteria=criteria).reshape(-1, 2)
    return norm[:, 0], norm[:, 1]


def backproject(depth: np.ndarray, intrinsics: Intrinsics, *, mask: np.ndarray | None = None) -> np.ndarray:
    """3D points of the valid pixels of a depth image, in the camera frame.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units (``intrinsics.depth_scale`` metres each); 0 = no data.
    intrinsics : Intrinsics
    mask : (H, W) bool, optional
        Only these pixels (and only where the depth is valid).

    Returns
    -------
    (N, 3) float, metres
        Camera frame: x right, y down, z forward; rows in row-major pixel order. N may be 0.

    Raises
    ------
    DepthError
        The image size differs from the intrinsics'.
    """
    z = _depth_metres(depth, intrinsics)
    valid = z > 0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != z.shape:
            raise DepthError(f"mask must be {z.shape} bool like the depth image, got {mask.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    return _lift(u, v, z[v, u], intrinsics)


def _lift(u: np.ndarray, v: np.ndarray, z: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    x, y = _rays(u.astype(np.float64), v.astype(np.float64), intrinsics)
    return np.column_stack([x * z, y * z, z])


def list_depth_images(folder: str | os.PathLike) -> list[Path]:
    """The depth PNGs of a folder, sorted by the number in their names (``30.png`` before ``110.png``).

    Raises
    ------
    DepthError
        The folder is missing or holds no ``.png``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DepthError(f"{folder}: depth image folder not found")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _DEPTH_SUFFIXES]
    if not files:
        raise DepthError(f"{folder}: no depth images (*.png) in the folder")

    def key(p: Path):
        numbers = re.findall(r"\d+", p.stem)
        return (0, int(numbers[-1]), p.name) if numbers else (1, 0, p.name)

    return sorted(files, key=key)
