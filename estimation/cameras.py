"""Calibrated pinhole cameras with OpenCV's distortion model, and rigs of them.

A :class:`Camera` holds the intrinsics ``K`` (3, 3), OpenCV distortion coefficients ``dist`` (0, 4, 5, 8, 12
or 14 of them, in OpenCV's order ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]``), the
world-to-camera rotation ``R`` (3, 3) and translation ``t`` (3,) in metres (``x_cam = R @ x_world + t``), and
the image size. Pixel coordinates follow OpenCV: ``u`` to the right, ``v`` down, the centre of the top-left
pixel at ``(0, 0)``; the camera looks along its ``+z`` axis.

:meth:`Camera.project` reproduces :func:`cv2.projectPoints` (a vectorised NumPy re-implementation, tested
against it). :meth:`Camera.in_view` adds what :func:`cv2.projectPoints` does not check: a point counts as seen
when it is in front of the camera, lands inside the image *and* lies inside the range where the radial
distortion polynomial is monotonic. Strong barrel models (``k1`` about -0.37, as in the Utrecht calibration)
fold back beyond that radius, so points far outside the field of view would otherwise project into the image.

Files: OpenCV FileStorage (``.xml`` / ``.yml``) in the layout of the Utrecht ``config.xml`` files
(``CameraMatrix``, ``DistortionCoeffs``, ``Rotation`` as a Rodrigues 3x1 vector or a 3x3 matrix,
``Translation`` 3x1, optional ``image_width`` / ``image_height``), with a ``scale`` argument that converts the
file's length unit to metres (``scale=1e-3`` for files in millimetres); and JSON in metres.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "Camera",
    "CameraError",
    "CameraRig",
    "look_at",
    "ring_rig",
]

logger = logging.getLogger(__name__)

_DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
_WIDTH_KEYS = ("image_width", "imageWidth", "ImageWidth", "width", "Width")
_HEIGHT_KEYS = ("image_height", "imageHeight", "ImageHeight", "height", "Height")
# Largest undistorted radius (normalised image coordinates, tan of the off-axis angle) searched for the fold of
# the radial polynomial: tan(85 deg) is about 11.4, beyond any pinhole lens.
_FOLD_SEARCH_RADIUS = 11.4


class CameraError(ValueError):
    """A camera or rig that is malformed: wrong shapes, a non-rotation ``R``, a bad or missing file entry."""


def _as_matrix(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CameraError(f"{name} must be a float array of shape {shape}, got {value!r}") from exc
    if arr.shape != shape:
        raise CameraError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CameraError(f"{name} must be finite, got {arr}")
    arr.setflags(write=False)
    return arr


def _as_points(points, dim: int = 3, name: str = "points") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        unit = "metres" if dim == 3 else "pixels"
        raise CameraError(f"{name} must be (N, {dim}) float {unit}, got shape {arr.shape}")
    return arr


def _write_json(path, data: dict) -> None:
    from handkin.io import atomic_write

    atomic_write(path, json.dumps(data, indent=2))


def _read_json(path, what: str) -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CameraError(f"cannot read {what} JSON {path}: {exc}") from exc


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera with OpenCV's lens distortion.

    Parameters
    ----------
    K : (3, 3) float
        Intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels. Skew must be zero (OpenCV's
        :func:`cv2.projectPoints` ignores it).
    dist : (D,) float
        Distortion coefficients in OpenCV's order, D in {0, 4, 5, 8, 12, 14}.
    R : (3, 3) float
        Rotation world -> camera (orthonormal, det +1).
    t : (3,) float, metres
        Translation world -> camera: ``x_cam = R @ x_world + t``.
    width, height : int
        Image size, pixels.
    name : str
        A label (the folder name for rigs read from disk).
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = ""

    def __post_init__(self):
        K = _as_matrix(self.K, (3, 3), "K")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"K must have positive focal lengths fx, fy, got {K[0, 0]}, {K[1, 1]}")
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise CameraError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        dist = np.array(self.dist, dtype=np.float64).ravel()
        if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise CameraError(
                f"dist must hold {', '.join(map(str, _DIST_LENGTHS))} finite OpenCV coefficients, got {dist}"
            )
        dist.setflags(write=False)
        R = _as_matrix(self.R, (3, 3), "R")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CameraError(f"R must be a rotation matrix (orthonormal, det +1), got {R.tolist()}")
        t = _as_matrix(np.asarray(self.t, dtype=np.float64).ravel(), (3,), "t")
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 1 or self.height < 1:
            raise CameraError(f"width and height must be positive integers, got {self.width} x {self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "name", str(self.name))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_rvec(cls, K, dist, rvec, tvec, width: int, height: int, name: str = "") -> Camera:
        """Build a camera from an OpenCV Rodrigues vector ``rvec`` (3,) and ``tvec`` (3,), metres."""
        rvec = _as_matrix(np.asarray(rvec, dtype=np.float64).ravel(), (3,), "rvec")
        R, _ = cv2.Rodrigues(rvec)
        return cls(K=K, dist=dist, R=R, t=tvec, width=width, height=height, name=name)

    @classmethod
    def looking_at(
        cls,
        eye,
        target,
        *,
        width: int = 640,
        height: int = 480,
        fov_deg: float = 50.0,
        up=(0.0, 0.0, 1.0),
        dist=(),
        name: str = "",
    ) -> Camera:
        """A camera at ``eye`` (3,) metres looking at ``target`` (3,) with horizontal field of view ``fov_deg``.

        The image ``v`` axis points as close to ``-up`` as possible (``up`` is up in the image). The
        principal point is the image centre ``((width - 1) / 2, (height - 1) / 2)``, square pixels.
        """
        if not 0.0 < fov_deg < 180.0:
            raise CameraError(f"fov_deg must be in (0, 180) degrees, got {fov_deg}")
        R, t = look_at(eye, target, up)
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, dist=np.asarray(dist, dtype=np.float64), R=R, t=t, width=width, height=height, name=name)

    # ------------------------------------------------------------------ geometry
    @property
    def center(self) -> np.ndarray:
        """Optical centre in the world frame, (3,) metres."""
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        """Rotation as an OpenCV Rodrigues vector (3,), radians."""
        rvec, _ = cv2.Rodrigues(self.R)
        return rvec.ravel()

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height, width)`` as NumPy orders it."""
        return (self.height, self.width)

    def to_camera(self, points) -> np.ndarray:
        """World points (N, 3) metres -> camera-frame points (N, 3) metres."""
        return self._to_camera_planar(points).T

    def in_front(self, points) -> np.ndarray:
        """Whether each world point (N, 3) metres is in front of the camera (camera ``z > 0``), (N,) bool."""
        return self._to_camera_planar(points)[2] > 0.0

    def project(self, points) -> np.ndarray:
        """Project world points to pixels with :func:`cv2.projectPoints` semantics.

        Parameters
        ----------
        points : (N, 3) float, metres, world frame

        Returns
        -------
        (N, 2) float64, pixels ``(u, v)``. Points behind the camera are projected as OpenCV does (through
        the centre); use :meth:`in_front` or :meth:`in_view` to tell which projections mean something.
        """
        uv, _, _ = self._project(self._to_camera_planar(points))
        return uv

    def in_view(self, points, *, margin: float = 0.0) -> np.ndarray:
        """Whether each world point is seen: in front, inside the image and inside the distortion's valid range.

        Parameters
        ----------
        points : (N, 3) float, metres
        margin : float, pixels
            Grow (positive) or shrink (negative) the image rectangle ``[-0.5, width - 0.5)`` x
            ``[-0.5, height - 0.5)`` by this much.

        Returns
        -------
        (N,) bool
        """
        uv, r2, z = self._project(self._to_camera_planar(points))
        return self._seen(uv, r2, z, margin)

    def project_visible(self, points, *, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project` and :meth:`in_view` in one pass: ``(pixels (N, 2) float, seen (N,) bool)``."""
        uv, r2, z = self._project(self._to_camera_planar(points))
        return uv, self._seen(uv, r2, z, margin)

    def undistort_points(self, pixels) -> np.ndarray:
        """Pixels (N, 2) -> ideal normalised image coordinates ``(x / z, y / z)``, (N, 2).

        Starts from :func:`cv2.undistortPoints` and polishes with Newton steps on the forward model,
        restricted to the monotonic range of the radial polynomial. Pixels that have no pre-image there
        (image corners beyond what a strong barrel calibration covers) come back as NaN.
        """
        px = _as_points(pixels, 2, "pixels")
        if px.shape[0] == 0:
            return np.zeros((0, 2))
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        xd = (px[:, 0] - cx) / fx
        yd = (px[:, 1] - cy) / fy
        if not np.any(self.dist):
            return np.stack([xd, yd], axis=1)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        guess = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.dist, criteria=criteria).reshape(-1, 2)
        x, y = guess[:, 0].copy(), guess[:, 1].copy()
        r_fold = self.fold_radius
        bad = ~np.isfinite(x) | ~np.isfinite(y) | (x * x + y * y >= r_fold**2)
        x[bad], y[bad] = xd[bad], yd[bad]
        h = 1e-7
        for _ in range(30):
            ux, uy = self._distort(x, y)
            rx, ry = ux - xd, uy - yd
            if not np.any(np.abs(rx) * fx + np.abs(ry) * fy >= 1e-9):  # NaN rows count as done
                break
            ax, ay = self._distort(x + h, y)
            bx, by = self._distort(x, y + h)
            j11, j21, j12, j22 = (ax - ux) / h, (ay - uy) / h, (bx - ux) / h, (by - uy) / h
            det = j11 * j22 - j12 * j21
            with np.errstate(divide="ignore", invalid="ignore"):
                dx = (j22 * rx - j12 * ry) / det
                dy = (-j21 * rx + j11 * ry) / det
            x_new, y_new = x - dx, y - dy
            # keep to the monotonic branch: halve steps that leave it
            r_new = np.hypot(x_new, y_new)
            over = ~(r_new < r_fold)
            x_new[over] = 0.5 * (x[over] + np.clip(x_new[over], -r_fold, r_fold))
            y_new[over] = 0.5 * (y[over] + np.clip(y_new[over], -r_fold, r_fold))
            x, y = x_new, y_new
        ux, uy = self._distort(x, y)
        err = np.hypot((ux - xd) * fx, (uy - yd) * fy)
        ok = np.isfinite(err) & (err < 1e-4) & (np.hypot(x, y) < r_fold)
        out = np.stack([x, y], axis=1)
        out[~ok] = np.nan
        return out

    def pixel_to_ray(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels (N, 2) to world rays.

        Returns
        -------
        origins : (N, 3) float, metres
            The optical centre, repeated.
        directions : (N, 3) float
            Unit vectors in the world frame; NaN for pixels outside the calibrated range (see
            :meth:`undistort_points`).
        """
        xy = self.undistort_points(pixels)
        d_cam = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        directions = d_cam @ self.R
        origins = np.broadcast_to(self.center, directions.shape).copy()
        return origins, directions

    @cached_property
    def fold_radius(self) -> float:
        """Undistorted normalised radius where ``r * radial(r)`` stops increasing (inf if it never does).

        Only the radial part (``k1..k6``) is used; tangential and thin-prism terms are small near the fold.
        """
        k = np.zeros(14)
        k[: self.dist.size] = self.dist
        r = np.linspace(0.0, _FOLD_SEARCH_RADIUS, 200_001)
        r2 = r * r
        num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
        den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        with np.errstate(divide="ignore", invalid="ignore"):
            rd = r * num / den
        bad = ~np.isfinite(rd) | (den <= 0)
        dec = np.flatnonzero((np.diff(rd) <= 0) | bad[1:])
        if dec.size == 0:
            return math.inf
        return float(r[dec[0]])

    # ------------------------------------------------------------------ kernels
    @cached_property
    def _k(self) -> np.ndarray:
        k = np.zeros(14)
        k[: self.dist.size] = self.dist
        return k

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's distortion on ideal normalised coordinates -> distorted normalised coordinates."""
        k, n = self._k, self.dist.size
        if n == 0 or not np.any(k):
            return x, y
        r2 = x * x + y * y
        radial = k[4] * r2
        radial += k[1]
        radial *= r2
        radial += k[0]
        radial *= r2
        radial += 1.0
        if n >= 8 and np.any(k[5:8]):
            radial /= 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
        xd = x * radial
        yd = y * radial
        if k[2] != 0.0 or k[3] != 0.0:
            xy2 = 2.0 * x * y
            xd += k[2] * xy2 + k[3] * (r2 + 2.0 * x * x)
            yd += k[2] * (r2 + 2.0 * y * y) + k[3] * xy2
        if n >= 12 and np.any(k[8:12]):
            xd += r2 * (k[8] + r2 * k[9])
            yd += r2 * (k[10] + r2 * k[11])
        if k[12] != 0.0 or k[13] != 0.0:
            tilt = _tilt_matrix(k[12], k[13])
            v = tilt @ np.stack([xd, yd, np.ones_like(xd)])
            inv = np.where(v[2] != 0.0, 1.0 / np.where(v[2] != 0.0, v[2], 1.0), 1.0)
            xd, yd = v[0] * inv, v[1] * inv
        return xd, yd

    def _project(self, pc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame points (3, N), planar -> (pixels (N, 2), ideal radius^2 (N,), depth (N,))."""
        z = pc[2]
        nonzero = z != 0.0
        inv_z = np.divide(1.0, z, out=np.ones_like(z), where=nonzero)  # OpenCV: z == 0 -> 1
        x = pc[0] * inv_z
        y = pc[1] * inv_z
        xd, yd = self._distort(x, y)
        uv = np.empty((z.shape[0], 2))
        np.multiply(xd, self.K[0, 0], out=uv[:, 0])
        uv[:, 0] += self.K[0, 2]
        np.multiply(yd, self.K[1, 1], out=uv[:, 1])
        uv[:, 1] += self.K[1, 2]
        return uv, x * x + y * y, z

    def _to_camera_planar(self, points) -> np.ndarray:
        pts = _as_points(points)
        pc = self.R @ pts.T
        pc += self.t[:, None]
        return pc

    def _seen(self, uv: np.ndarray, r2: np.ndarray, z: np.ndarray, margin: float) -> np.ndarray:
        lo = -0.5 - margin
        seen = (z > 0.0) & (uv[:, 0] >= lo) & (uv[:, 1] >= lo)
        seen &= (uv[:, 0] < self.width - 0.5 + margin) & (uv[:, 1] < self.height - 0.5 + margin)
        if math.isfinite(self.fold_radius):
            seen &= r2 < self.fold_radius**2
        return seen

    # ------------------------------------------------------------------ equality
    def __eq__(self, other) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.width == other.width
            and self.height == other.height
            and self.name == other.name
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.dist, other.dist)
            and np.array_equal(self.R, other.R)
            and np.array_equal(self.t, other.t)
        )

    __hash__ = None  # mutable-looking arrays: not hashable

    def isclose(self, other: Camera, *, rtol: float = 1e-9, atol: float = 1e-12) -> bool:
        """Array-aware approximate equality (same size and name, parameters within tolerance)."""
        return (
            self.width == other.width
            and self.height == other.height
            and self.dist.shape == other.dist.shape
            and all(
                np.allclose(a, b, rtol=rtol, atol=atol)
                for a, b in ((self.K, other.K), (self.dist, other.dist), (self.R, other.R), (self.t, other.t))
            )
        )

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        """JSON-ready dictionary (metres, pixels)."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> Camera:
        """Inverse of :meth:`to_dict`; ``R`` may be given as a Rodrigues ``rvec`` instead."""
        if not isinstance(data, dict):
            raise CameraError(f"a camera must be a JSON object, got {type(data).__name__}")
        missing = [k for k in ("width", "height", "K", "t") if k not in data]
        if "R" not in data and "rvec" not in data:
            missing.append("R")
        if missing:
            raise CameraError(f"camera entry lacks {', '.join(missing)}; has {', '.join(sorted(data))}")
        if "R" in data:
            R = data["R"]
        else:
            R, _ = cv2.Rodrigues(np.asarray(data["rvec"], dtype=np.float64).reshape(3, 1))
        return cls(
            K=data["K"],
            dist=data.get("dist", []),
            R=R,
            t=data["t"],
            width=data["width"],
            height=data["height"],
            name=data.get("name", ""),
        )

    def save_json(self, path) -> None:
        """Write the camera as JSON (metres), atomically."""
        _write_json(path, self.to_dict())

    @classmethod
    def load_json(cls, path) -> Camera:
        """Read a camera written by :meth:`save_json`."""
        return cls.from_dict(_read_json(path, "camera"))

    def save_opencv(self, path, *, scale: float = 1.0) -> None:
        """Write an OpenCV FileStorage file (``.xml``, ``.yml``, ``.json``) in the ``config.xml`` layout, whole or
        not at all (a temporary file renamed into place).

        Parameters
        ----------
        path : path-like
        scale : float
            Metres per file length unit, as in :meth:`load_opencv`: the translation is written as
            ``t / scale`` (``scale=1e-3`` writes millimetres).
        """
        if not scale > 0:
            raise CameraError(f"scale must be positive metres per file unit, got {scale}")
        from handkin.io import atomic_write

        path = Path(path)
        # Composed in memory (the suffix tells OpenCV the format), then written whole and renamed into place.
        if path.suffix.lower() not in (".xml", ".yml", ".yaml", ".json"):
            raise CameraError(f"cannot write {path}: OpenCV FileStorage writes .xml, .yml, .yaml or .json")
        fs = cv2.FileStorage(f"config{path.suffix.lower()}", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
        fs.write("CameraMatrix", self.K)
        if self.dist.size:  # no distortion: no entry (OpenCV cannot store an empty matrix), read back as none
            fs.write("DistortionCoeffs", self.dist.reshape(1, -1))
        fs.write("Rotation", self.rvec.reshape(3, 1))
        fs.write("Translation", (self.t / scale).reshape(3, 1))
        fs.write("image_width", self.width)
        fs.write("image_height", self.height)
        atomic_write(path, fs.releaseAndGetString(), missing_folder=CameraError)

    @classmethod
    def load_opencv(
        cls,
        path,
        *,
        width: int | None = None,
        height: int | None = None,
        scale: float = 1.0,
        name: str | None = None,
    ) -> Camera:
        """Read an OpenCV FileStorage calibration (the Utrecht ``config.xml`` layout).

        Parameters
        ----------
        path : path-like
            File with ``CameraMatrix`` (3x3), ``DistortionCoeffs`` (1xD or Dx1), ``Rotation`` (Rodrigues 3x1
            or a 3x3 matrix), ``Translation`` (3x1).
        width, height : int, optional
            Image size, pixels. Required unless the file has ``image_width`` / ``image_height``; when both
            are present they must agree.
        scale : float
            Metres per file length unit: the translation is multiplied by it. The Utrecht files are in
            millimetres: pass ``scale=1e-3``.
        name : str, optional
            Camera label; defaults to the parent folder's name (``cam1`` for ``cam1/config.xml``).
        """
        path = Path(path)
        if not scale > 0:
            raise CameraError(f"scale must be positive metres per file unit, got {scale}")
        if not path.is_file():
            raise CameraError(f"calibration file {path} does not exist")
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise CameraError(f"{path} is not an OpenCV FileStorage file")
        try:

            def mat(key: str) -> np.ndarray:
                node = fs.getNode(key)
                if node.empty():
                    raise CameraError(f"{path} lacks {key!r}; has {', '.join(fs.root().keys())}")
                m = node.mat()
                if m is None:
                    raise CameraError(f"{path}: {key!r} is not an opencv-matrix")
                return np.asarray(m, dtype=np.float64)

            def integer(keys: tuple[str, ...]) -> int | None:
                for key in keys:
                    node = fs.getNode(key)
                    if not node.empty():
                        return int(node.real())
                return None

            K = mat("CameraMatrix")
            dist = mat("DistortionCoeffs").ravel() if not fs.getNode("DistortionCoeffs").empty() else np.zeros(0)
            rot = mat("Rotation")
            tvec = mat("Translation").ravel() * scale
            file_w, file_h = integer(_WIDTH_KEYS), integer(_HEIGHT_KEYS)
        finally:
            fs.release()
        if rot.size == 3:
            R, _ = cv2.Rodrigues(rot.reshape(3, 1))
        elif rot.shape == (3, 3):
            R = rot
        else:
            raise CameraError(f"{path}: Rotation must be a Rodrigues 3x1 vector or a 3x3 matrix, got {rot.shape}")
        w = _pick_size(width, file_w, "width", path)
        h = _pick_size(height, file_h, "height", path)
        return cls(K=K, dist=dist, R=R, t=tvec, width=w, height=h, name=path.parent.name if name is None else name)


def _pick_size(given: int | None, in_file: int | None, what: str, path: Path) -> int:
    if given is None and in_file is None:
        raise CameraError(f"{path} has no image_{what}: pass {what}= (pixels)")
    if given is not None and in_file is not None and int(given) != in_file:
        raise CameraError(f"{what}={given} disagrees with image_{what}={in_file} in {path}")
    return int(given if given is not None else in_file)


def _tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's ``computeTiltProjectionMatrix`` for the Scheimpflug coefficients (radians)."""
    cx, sx, cy, sy = math.cos(tau_x), math.sin(tau_x), math.cos(tau_y), math.sin(tau_y)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    rot_y = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0.0, -rot_xy[0, 2]], [0.0, rot_xy[2, 2], -rot_xy[1, 2]], [0.0, 0.0, 1.0]])
    return proj_z @ rot_xy


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera ``(R (3, 3), t (3,))`` of an OpenCV camera at ``eye`` looking at ``target``.

    Camera ``z`` points from ``eye`` to ``target``, ``x`` to the right and ``y`` down in the image, with
    ``up`` (world, (3,)) pointing up in the image.
    """
    eye = _as_matrix(np.asarray(eye, dtype=np.float64).ravel(), (3,), "eye")
    target = _as_matrix(np.asarray(target, dtype=np.float64).ravel(), (3,), "target")
    up = _as_matrix(np.asarray(up, dtype=np.float64).ravel(), (3,), "up")
    z = target - eye
    if np.linalg.norm(z) == 0:
        raise CameraError("eye and target must differ")
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise CameraError(f"up {up.tolist()} is parallel to the viewing direction {z.tolist()}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


@dataclass(frozen=True, eq=False)
class CameraRig:
    """An ordered set of calibrated cameras (the views of one synchronised capture).

    Parameters
    ----------
    cameras : sequence of Camera
    """

    cameras: tuple[Camera, ...] = field(default_factory=tuple)

    def __post_init__(self):
        cams = tuple(self.cameras)
        for i, cam in enumerate(cams):
            if not isinstance(cam, Camera):
                raise CameraError(f"cameras[{i}] must be a Camera, got {type(cam).__name__}")
        object.__setattr__(self, "cameras", cams)

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return CameraRig(self.cameras[i])
        return self.cameras[i]

    def __eq__(self, other) -> bool:
        if not isinstance(other, CameraRig):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other, strict=True))

    __hash__ = None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def to_dict(self) -> dict:
        return {"cameras": [c.to_dict() for c in self.cameras]}

    @classmethod
    def from_dict(cls, data: dict) -> CameraRig:
        if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
            raise CameraError("a rig must be a JSON object with a 'cameras' list")
        return cls(tuple(Camera.from_dict(c) for c in data["cameras"]))

    def save_json(self, path) -> None:
        """Write the rig as one JSON file (metres), atomically."""
        _write_json(path, self.to_dict())

    @classmethod
    def load_json(cls, path) -> CameraRig:
        """Read a rig written by :meth:`save_json`."""
        return cls.from_dict(_read_json(path, "rig"))

    def save_folder(self, folder, *, filename: str = "config.xml", scale: float = 1.0) -> None:
        """Write ``folder/<name>/config.xml`` per camera (names default to ``cam1``, ``cam2``, ...)."""
        folder = Path(folder)
        names = [c.name or f"cam{i + 1}" for i, c in enumerate(self.cameras)]
        if len(set(names)) != len(names):
            raise CameraError(f"camera names must be unique to save a folder, got {names}")
        for cam, name in zip(self.cameras, names, strict=True):
            (folder / name).mkdir(parents=True, exist_ok=True)
            cam.save_opencv(folder / name / filename, scale=scale)

    @classmethod
    def load_folder(
        cls,
        folder,
        *,
        pattern: str = "cam*/config.xml",
        width: int | None = None,
        height: int | None = None,
        scale: float = 1.0,
    ) -> CameraRig:
        """Read every calibration matching ``folder/pattern`` (sorted by path), e.g. the Utrecht ``cam*/``.

        ``width``, ``height`` and ``scale`` are passed to :meth:`Camera.load_opencv`.
        """
        folder = Path(folder)
        paths = sorted(folder.glob(pattern))
        if not paths:
            raise CameraError(f"no calibration matches {folder / pattern}")
        cams = tuple(Camera.load_opencv(p, width=width, height=height, scale=scale) for p in paths)
        logger.debug("loaded %d cameras from %s", len(cams), folder)
        return cls(cams)


def ring_rig(
    center,
    radius: float,
    n: int = 4,
    *,
    width: int = 640,
    height: int = 480,
    fov_deg: float = 50.0,
    elevation_deg: float = 30.0,
    azimuth0_deg: float = 45.0,
    up=(0.0, 0.0, 1.0),
    dist: Sequence[float] = (),
) -> CameraRig:
    """``n`` cameras evenly spaced around and above a workspace, all looking at its centre.

    The paper's capture (section 2, fig. 4) surrounds the hand with four calibrated cameras; this places
    them on a circle of ``radius`` metres about ``center``, raised by ``elevation_deg`` above the horizontal
    plane through it (measured at ``center``), the first at azimuth ``azimuth0_deg`` from the world ``x`` axis,
    and the others every ``360 / n`` degrees.

    Parameters
    ----------
    center : (3,) float, metres
    radius : float, metres
        Distance from each optical centre to ``center``.
    n : int
    width, height : int, pixels
    fov_deg : float, degrees, horizontal field of view
    elevation_deg : float, degrees, in (-90, 90)
    azimuth0_deg : float, degrees
    up : (3,) float
        World up: sets the horizontal plane and the image's up direction.
    dist : sequence of float
        OpenCV distortion coefficients given to every camera.

    Returns
    -------
    CameraRig with cameras named ``cam1`` ... ``camN``.
    """
    center = _as_matrix(np.asarray(center, dtype=np.float64).ravel(), (3,), "center")
    if not radius > 0:
        raise CameraError(f"radius must be positive metres, got {radius}")
    if int(n) != n or n < 1:
        raise CameraError(f"n must be a positive integer, got {n}")
    if not -90.0 < elevation_deg < 90.0:
        raise CameraError(f"elevation_deg must be in (-90, 90), got {elevation_deg}")
    up = _as_matrix(np.asarray(up, dtype=np.float64).ravel(), (3,), "up")
    up = up / np.linalg.norm(up)
    # a horizontal basis (e1, e2) orthogonal to up, e1 as close to world x as possible
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = math.radians(elevation_deg)
    cams = []
    for i in range(int(n)):
        az = math.radians(azimuth0_deg + 360.0 * i / n)
        direction = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up
        eye = center + radius * direction
        cams.append(
            Camera.looking_at(
                eye, center, width=width, height=height, fov_deg=fov_deg, up=up, dist=dist, name=f"cam{i + 1}"
            )
        )
    return CameraRig(tuple(cams))
