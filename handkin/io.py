"""File formats of the project: voxel images, sequence folders and pose files (docs/design.md, "Files").

Every command reads and writes through this module. Three formats:

* **Voxel image** (``.npz``): ``points`` (N, 3) float64 voxel centres in metres (world frame), ``voxel_size``
  () float64 metres, and optionally ``grid`` (X, Y, Z) bool with ``origin`` (3,) float64 metres, the centre of
  voxel ``grid[0, 0, 0]``.
* **Sequence folder**: ``voxels/000000.npz``, ``voxels/000001.npz``, ... (voxel images), ``truth.npz`` (a
  pose file) when ground truth exists, and ``meta.json``, written last, holding at least
  :data:`REQUIRED_META_KEYS`.
* **Pose file** (``truth.npz`` and tracking results): see :class:`PoseTrack`.

Writes are atomic: each file is written to a temporary file in the same folder and ``os.replace``\\ d into
place once complete, so an interrupted write leaves the old file (or nothing) behind, never half a file.
Reads never unpickle (``allow_pickle=False``). Malformed or missing files raise
:class:`~handkin.exceptions.VoxelFileError` with a message that names the file and the key.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import re
import secrets
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

import numpy as np

from handkin.exceptions import UnknownJointError, VoxelFileError

__all__ = [
    "PoseTrack",
    "REQUIRED_META_KEYS",
    "Sequence",
    "SequenceWriter",
    "VoxelImage",
    "atomic_write",
    "load_poses",
    "load_voxel_image",
    "open_sequence",
    "save_poses",
    "save_voxel_image",
    "write_sequence",
]

logger = logging.getLogger(__name__)

#: Keys every sequence ``meta.json`` holds: ``name`` (str), ``frames`` (int >= 1), ``voxel_size`` (float,
#: metres), ``hand_scale`` (float, 1 = default hand size) and ``source`` (how it was made: str or dict).
REQUIRED_META_KEYS: tuple[str, ...] = ("frames", "hand_scale", "name", "source", "voxel_size")

_VOXELS_DIR = "voxels"
_TRUTH_FILE = "truth.npz"
_META_FILE = "meta.json"
_FRAME_DIGITS = 6
_FRAME_RE = re.compile(r"^(\d{6})\.npz$")
_ROTATION_ATOL = 1e-6
_EXTRA_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_POSE_REQUIRED = ("q", "joint_names", "segment_names", "positions", "rotations")
_POSE_FLOAT_SERIES = ("log_likelihood", "constraint_residual", "seconds")
_POSE_INT_SERIES = ("iterations", "flags")
_POSE_BOOL_SERIES = ("converged",)
# np.savez takes these as its own arguments, so they cannot name an array.
_RESERVED = frozenset(
    _POSE_REQUIRED + _POSE_FLOAT_SERIES + _POSE_INT_SERIES + _POSE_BOOL_SERIES + ("file", "allow_pickle")
)


# ----------------------------------------------------------------------------------------------------------
# validation helpers: `label` says what is checked ("points" or "dir/x.npz: key 'points'"), `error` the class
# ----------------------------------------------------------------------------------------------------------


def _shape(value: np.ndarray) -> str:
    shape = value.shape
    return "(" + ", ".join(str(n) for n in shape) + (",)" if len(shape) == 1 else ")")


def _real_array(value: Any, label: str, expected: str, error: type[ValueError]) -> np.ndarray:
    """``value`` as a float64 array if it is real numbers (not bool, complex, str or objects)."""
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise error(f"{label} must be {expected}, got an object that is not an array ({exc})") from exc
    if array.dtype.kind not in "iuf":
        raise error(f"{label} must be {expected}, got dtype {array.dtype}")
    return array.astype(np.float64, copy=False)


def _check_finite(array: np.ndarray, label: str, error: type[ValueError]) -> None:
    bad = ~np.isfinite(array)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(f"{label} must be finite, got {array[index]} at index {index} ({int(bad.sum())} bad)")


def _float_array(
    value: Any, label: str, shape: tuple[int | None, ...], expected: str, error: type[ValueError]
) -> np.ndarray:
    """A finite float64 array whose shape matches ``shape`` (None = any length)."""
    array = _real_array(value, label, expected, error)
    if array.ndim != len(shape) or any(
        n is not None and n != m for n, m in zip(shape, array.shape, strict=True)
    ):
        raise error(f"{label} must be {expected}, got {_shape(array)}")
    _check_finite(array, label, error)
    return array


def _positive_scalar(value: Any, label: str, expected: str, error: type[ValueError]) -> float:
    array = _real_array(value, label, expected, error)
    if array.shape != ():
        raise error(f"{label} must be {expected}, got shape {_shape(array)}")
    number = float(array)
    if not (math.isfinite(number) and number > 0.0):
        raise error(f"{label} must be {expected}, got {number}")
    return number


def _series(value: Any, label: str, frames: int, kind: str, error: type[ValueError]) -> np.ndarray:
    """A per-frame array (T,): kind "f" finite float64, "i" int64, "b" bool."""
    names = {"f": "float", "i": "int", "b": "bool"}
    expected = f"(T,) = ({frames},) {names[kind]}"
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{label} must be {expected}, got an object that is not an array ({exc})") from exc
    allowed = {"f": "iuf", "i": "iu", "b": "b"}[kind]
    if array.dtype.kind not in allowed:
        raise error(f"{label} must be {expected}, got dtype {array.dtype}")
    if array.shape != (frames,):
        raise error(f"{label} must be {expected}, got {_shape(array)}")
    if kind == "f":
        array = array.astype(np.float64, copy=False)
        _check_finite(array, label, error)
    elif kind == "i":
        array = array.astype(np.int64, copy=False)
    return array


def _names(value: Any, label: str, count: int | None, error: type[ValueError]) -> tuple[str, ...]:
    expected = "a 1-D array of unique, non-empty str" + (f" of length {count}" if count is not None else "")
    array = np.asarray(value)
    if array.ndim == 1 and array.size == 0:
        raise error(f"{label} must be {expected}, got no names")
    if isinstance(value, (str, bytes)) or array.ndim != 1 or array.dtype.kind not in "US":
        got = f"dtype {array.dtype}" if array.ndim == 1 else _shape(array)
        raise error(f"{label} must be {expected}, got {got}")
    names = tuple(str(n) if array.dtype.kind == "U" else n.decode() for n in array)
    if count is not None and len(names) != count:
        raise error(f"{label} must be {expected}, got {len(names)} names")
    if len(set(names)) != len(names) or any(not n for n in names):
        dupes = sorted({n for n in names if names.count(n) > 1})
        raise error(f"{label} must be {expected}, got duplicates or empty names {dupes}")
    return names


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)
    array.flags.writeable = False
    return array


# ----------------------------------------------------------------------------------------------------------
# atomic writes and safe reads
# ----------------------------------------------------------------------------------------------------------


def atomic_write(path: str | os.PathLike[str], data: bytes | str | Callable[[IO[bytes]], None], *,
                 missing_folder: type[Exception] = FileNotFoundError) -> Path:
    """Write ``path`` through a temporary file in its folder, then ``os.replace`` it into place.

    The one atomic writer of the project (voxel, pose and sequence files, URDF, CSV, BVH, JSON, figures): a
    failure at any point leaves neither a half-written file nor the temporary one behind.

    Parameters
    ----------
    path : path-like; its folder must exist (else ``missing_folder`` is raised)
    data : bytes, str (written as UTF-8) or a callable that writes to the binary stream it is given
    """
    if isinstance(data, str):
        payload = data.encode("utf-8")
        data = lambda stream: stream.write(payload)  # noqa: E731
    elif isinstance(data, bytes):
        payload = data
        data = lambda stream: stream.write(payload)  # noqa: E731
    _atomic_write(Path(path), data, missing_folder=missing_folder)
    return Path(path)


def _atomic_write(path: Path, write: Callable[[IO[bytes]], None], *,
                  missing_folder: type[Exception] = VoxelFileError) -> None:
    """Write ``path`` through a temporary file in its folder, then ``os.replace`` it into place.

    An ``OSError`` (a folder that cannot be written, a destination that is a folder, a full disk) is raised again
    naming ``path``, never the temporary file.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise missing_folder(f"{path}: folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    try:
        while True:
            tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
            try:  # O_EXCL: never clobber; 0o666 so the umask applies as for any new file
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:  # pragma: no cover - 48 random bits collided
                continue
            break
    except OSError as exc:
        raise _naming(exc, path) from exc
    try:
        with os.fdopen(fd, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno is not None:
            raise _naming(exc, path) from exc
        raise
    logger.debug("wrote %s", path)


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` again with ``path`` as its file, so that no temporary name shows (``OSError`` picks the built-in
    subclass of the errno: ``PermissionError``, ``IsADirectoryError``...)."""
    if exc.errno is None:
        return exc
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    _atomic_write(path, lambda stream: np.savez(stream, **arrays))


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, read without pickle."""
    path = Path(path)
    if not path.is_file():
        raise VoxelFileError(f"{path}: missing file")
    if not zipfile.is_zipfile(path):
        raise VoxelFileError(f"{path}: not an .npz file (not a zip archive)")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):  # pragma: no cover - zip magic checked above
                raise VoxelFileError(f"{path}: not an .npz file")
            for key in data.files:
                try:
                    value = data[key]
                except ValueError as exc:  # object arrays need pickle; broken .npy headers
                    raise VoxelFileError(f"{path}: key {key!r} cannot be read ({exc})") from exc
                if not isinstance(value, np.ndarray):  # a zip member that is not .npy
                    raise VoxelFileError(f"{path}: key {key!r} is not a numpy array (not an .npz file?)")
                arrays[key] = value
    except VoxelFileError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise VoxelFileError(f"{path}: not a readable .npz file ({exc})") from exc
    return arrays


def _require(arrays: Mapping[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in arrays:
        have = ", ".join(sorted(arrays)) or "nothing"
        raise VoxelFileError(f"{path}: missing key {key!r} (the file has: {have})")
    return arrays[key]


# ----------------------------------------------------------------------------------------------------------
# voxel images
# ----------------------------------------------------------------------------------------------------------


def _points(value: Any, label: str, error: type[ValueError]) -> np.ndarray:
    points = _float_array(value, label, (None, 3), "(N, 3) float metres", error)
    if points.shape[0] == 0:
        raise error(f"{label} must be (N, 3) float metres with N >= 1, got an empty point set (0, 3)")
    return points


def _grid(value: Any, label: str, error: type[ValueError]) -> np.ndarray:
    grid = np.asarray(value)
    if grid.dtype != np.bool_ or grid.ndim != 3:
        raise error(f"{label} must be (X, Y, Z) bool, got {_shape(grid)} {grid.dtype}")
    return grid


@dataclass(frozen=True, eq=False)
class VoxelImage:
    """A voxel image: voxel centres in the world frame.

    The arrays are validated, copied and made read-only on construction.

    Parameters
    ----------
    points : (N, 3) float, metres
        Voxel centres, world frame; N >= 1, all finite.
    voxel_size : float, metres
        Edge length of a voxel; positive and finite.
    grid : (X, Y, Z) bool, optional
        Occupancy grid the points came from; given together with ``origin``.
    origin : (3,) float, metres, optional
        Centre of voxel ``grid[0, 0, 0]``.

    Raises
    ------
    ValueError
        If an argument has the wrong shape or type, or holds NaN/inf, an empty point set, or a voxel size
        that is not positive.
    """

    points: np.ndarray
    voxel_size: float
    grid: np.ndarray | None = None
    origin: np.ndarray | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "points", _frozen(_points(self.points, "points", ValueError)))
        set_(
            self,
            "voxel_size",
            _positive_scalar(self.voxel_size, "voxel_size", "positive finite metres", ValueError),
        )
        if (self.grid is None) != (self.origin is None):
            raise ValueError(
                "grid and origin must be given together, got only "
                + ("grid" if self.origin is None else "origin")
            )
        if self.grid is not None:
            set_(self, "grid", _frozen(_grid(self.grid, "grid", ValueError)))
            set_(
                self,
                "origin",
                _frozen(_float_array(self.origin, "origin", (3,), "(3,) float metres", ValueError)),
            )

    @property
    def n_points(self) -> int:
        """Number of voxels N."""
        return int(self.points.shape[0])

    def __len__(self) -> int:
        return self.n_points


def save_voxel_image(path: str | os.PathLike[str], image: VoxelImage) -> None:
    """Write a voxel image to an ``.npz`` file, atomically.

    Parameters
    ----------
    path : path-like
        Destination; its folder must exist. Written exactly as named (no suffix is added).
    image : VoxelImage
    """
    if not isinstance(image, VoxelImage):
        raise TypeError(f"image must be a VoxelImage, got {type(image).__name__}")
    arrays = {"points": image.points, "voxel_size": np.float64(image.voxel_size)}
    if image.grid is not None:
        arrays["grid"] = image.grid
        arrays["origin"] = image.origin
    _save_npz(Path(path), arrays)


def load_voxel_image(path: str | os.PathLike[str]) -> VoxelImage:
    """Read a voxel image ``.npz`` file.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    VoxelImage

    Raises
    ------
    VoxelFileError
        If the file is missing or not an ``.npz``, or a key is missing or malformed (the message names both).
    """
    path = Path(path)
    arrays = _read_npz(path)
    err = VoxelFileError

    def label(key: str) -> str:
        return f"{path}: key {key!r}"

    points = _points(_require(arrays, "points", path), label("points"), err)
    voxel_size = _positive_scalar(
        _require(arrays, "voxel_size", path), label("voxel_size"), "() positive finite float metres", err
    )
    grid = origin = None
    if ("grid" in arrays) != ("origin" in arrays):
        missing = "origin" if "grid" in arrays else "grid"
        raise VoxelFileError(f"{path}: missing key {missing!r} (grid and origin come together)")
    if "grid" in arrays:
        grid = _grid(arrays["grid"], label("grid"), err)
        origin = _float_array(arrays["origin"], label("origin"), (3,), "(3,) float metres", err)
    return VoxelImage(points, voxel_size, grid, origin)


# ----------------------------------------------------------------------------------------------------------
# pose files
# ----------------------------------------------------------------------------------------------------------


def _check_rotations(rotations: np.ndarray, label: str, error: type[ValueError]) -> None:
    gram = np.einsum("...ji,...jk->...ik", rotations, rotations)
    off = np.abs(gram - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(rotations)
    bad = (off > _ROTATION_ATOL) | (det <= 0.0)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(
            f"{label} must hold rotation matrices (R^T R = I within {_ROTATION_ATOL:g}, det = +1); "
            f"entry {index} has |R^T R - I| = {off[index]:.3g}, det = {det[index]:.6g}"
        )


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """A sequence of hand poses: ground truth, or a tracking result.

    Arrays are validated, copied and made read-only on construction; T >= 1 frames, S segments (16 for the
    hand of docs/design.md). Per-frame arrays must all have length T.

    Parameters
    ----------
    q : (T, nq) float
        Configurations in Pinocchio order (metres, radians, unit quaternion for the free-flyer).
    joint_names : sequence of str
        Names of the joints, unique.
    segment_names : (S,) sequence of str
        Segment (URDF link) names, unique, in the order of the second axis of ``positions``.
    positions : (T, S, 3) float, metres
        Component centroids, world frame.
    rotations : (T, S, 3, 3) float
        Component frames, world from component (rotation matrices).
    log_likelihood : (T,) float, optional
        Final log-likelihood per frame (tracking results).
    iterations : (T,) int, optional
        ECM iterations per frame.
    constraint_residual : (T,) float, optional
        Norm of the joint-constraint residual per frame.
    seconds : (T,) float, optional
        Wall-clock time per frame, seconds.
    flags : (T,) int, optional
        Per-frame status flags (meaning set by the tracker).
    converged : (T,) bool, optional
        Whether the estimate of each frame converged.
    extras : mapping of str to (T, ...) array, optional
        Further per-frame numeric or bool arrays, saved under their own key (an identifier that is not one of
        the names above). Stored as a read-only mapping.

    Raises
    ------
    ValueError
        If an array has the wrong shape, dtype or length, holds NaN/inf, or a rotation is not a rotation.
    """

    q: np.ndarray
    joint_names: tuple[str, ...]
    segment_names: tuple[str, ...]
    positions: np.ndarray
    rotations: np.ndarray
    log_likelihood: np.ndarray | None = None
    iterations: np.ndarray | None = None
    constraint_residual: np.ndarray | None = None
    seconds: np.ndarray | None = None
    flags: np.ndarray | None = None
    converged: np.ndarray | None = None
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate_pose_fields(self, lambda key: key, ValueError)

    @property
    def frames(self) -> int:
        """Number of frames T."""
        return int(self.q.shape[0])

    def __len__(self) -> int:
        return self.frames

    def segment_index(self, name: str) -> int:
        """Index of segment ``name`` along the segment axis of ``positions`` and ``rotations``."""
        try:
            return self.segment_names.index(name)
        except ValueError:
            raise UnknownJointError(name, self.segment_names) from None


def _validate_pose_fields(track: PoseTrack, label: Callable[[str], str], error: type[ValueError]) -> None:
    """Validate and normalise the fields of ``track`` in place (it is frozen: use object.__setattr__)."""
    set_ = object.__setattr__
    q = _real_array(track.q, label("q"), "(T, nq) float", error)
    if q.ndim != 2 or q.shape[0] == 0 or q.shape[1] == 0:
        raise error(f"{label('q')} must be (T, nq) float with T, nq >= 1, got {_shape(q)}")
    _check_finite(q, label("q"), error)
    frames = q.shape[0]
    set_(track, "q", _frozen(q))
    set_(track, "joint_names", _names(track.joint_names, label("joint_names"), None, error))
    segments = _names(track.segment_names, label("segment_names"), None, error)
    set_(track, "segment_names", segments)
    s = len(segments)
    positions = _float_array(
        track.positions,
        label("positions"),
        (frames, s, 3),
        f"(T, S, 3) = ({frames}, {s}, 3) float metres",
        error,
    )
    rotations = _float_array(
        track.rotations,
        label("rotations"),
        (frames, s, 3, 3),
        f"(T, S, 3, 3) = ({frames}, {s}, 3, 3) float",
        error,
    )
    _check_rotations(rotations, label("rotations"), error)
    set_(track, "positions", _frozen(positions))
    set_(track, "rotations", _frozen(rotations))
    kinds = dict.fromkeys(_POSE_FLOAT_SERIES, "f") | dict.fromkeys(_POSE_INT_SERIES, "i")
    kinds |= dict.fromkeys(_POSE_BOOL_SERIES, "b")
    for key, kind in kinds.items():
        value = getattr(track, key)
        if value is not None:
            set_(track, key, _frozen(_series(value, label(key), frames, kind, error)))
    if track.iterations is not None and (track.iterations < 0).any():
        raise error(f"{label('iterations')} must be >= 0, got {int(track.iterations.min())}")
    extras = {}
    for key, value in dict(track.extras).items():
        if not isinstance(key, str) or not _EXTRA_NAME_RE.match(key) or key in _RESERVED:
            raise error(
                f"extra per-frame array name {key!r} must be an identifier other than {sorted(_RESERVED)}"
            )
        array = np.asarray(value)
        if array.dtype.kind not in "biuf" or array.ndim == 0 or array.shape[0] != frames:
            raise error(
                f"{label(key)} must be a (T, ...) = ({frames}, ...) numeric or bool array, "
                f"got {_shape(array)} {array.dtype}"
            )
        if array.dtype.kind == "f":
            _check_finite(array, label(key), error)
        extras[key] = _frozen(array)
    set_(track, "extras", MappingProxyType(extras))


def save_poses(path: str | os.PathLike[str], track: PoseTrack) -> None:
    """Write a pose file (``truth.npz`` or a tracking result), atomically.

    Parameters
    ----------
    path : path-like
        Destination; its folder must exist. Written exactly as named.
    track : PoseTrack
        Optional fields that are None are not written; ``extras`` go under their own keys.
    """
    if not isinstance(track, PoseTrack):
        raise TypeError(f"track must be a PoseTrack, got {type(track).__name__}")
    arrays: dict[str, np.ndarray] = {
        "q": track.q,
        "joint_names": np.array(track.joint_names, dtype=str),
        "segment_names": np.array(track.segment_names, dtype=str),
        "positions": track.positions,
        "rotations": track.rotations,
    }
    for key in _POSE_FLOAT_SERIES + _POSE_INT_SERIES + _POSE_BOOL_SERIES:
        value = getattr(track, key)
        if value is not None:
            arrays[key] = value
    arrays.update(track.extras)
    _save_npz(Path(path), arrays)


def load_poses(path: str | os.PathLike[str]) -> PoseTrack:
    """Read a pose file.

    Keys other than the :class:`PoseTrack` fields are returned in ``extras`` (checked like them: per-frame,
    numeric or bool, finite).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    PoseTrack

    Raises
    ------
    VoxelFileError
        If the file is missing or not an ``.npz``, or a key is missing, malformed, non-finite, or of a length
        other than the number of frames T (the message names the file and the key).
    """
    path = Path(path)
    arrays = _read_npz(path)
    for key in _POSE_REQUIRED:
        _require(arrays, key, path)
    known = _POSE_REQUIRED + _POSE_FLOAT_SERIES + _POSE_INT_SERIES + _POSE_BOOL_SERIES
    values = {key: arrays[key] for key in known if key in arrays}
    extras = {key: value for key, value in arrays.items() if key not in known}
    track = object.__new__(PoseTrack)
    for name in PoseTrack.__dataclass_fields__:
        object.__setattr__(track, name, values.get(name))
    object.__setattr__(track, "extras", extras)
    _validate_pose_fields(track, lambda key: f"{path}: key {key!r}", VoxelFileError)
    return track


# ----------------------------------------------------------------------------------------------------------
# sequence folders
# ----------------------------------------------------------------------------------------------------------


def _frame_name(index: int) -> str:
    return f"{index:0{_FRAME_DIGITS}d}.npz"


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _check_meta(meta: Mapping[str, Any], label: str, error: type[ValueError], *, frames: bool) -> None:
    required = REQUIRED_META_KEYS if frames else tuple(k for k in REQUIRED_META_KEYS if k != "frames")
    for key in required:
        if key not in meta:
            raise error(f"{label}: missing key {key!r} (required: {', '.join(required)})")
    if not isinstance(meta["name"], str) or not meta["name"]:
        raise error(f"{label}: key 'name' must be a non-empty str, got {meta['name']!r}")
    for key in ("voxel_size", "hand_scale"):
        value = meta[key]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not (number and math.isfinite(value) and value > 0):
            raise error(f"{label}: key {key!r} must be a positive finite number, got {value!r}")
    if not isinstance(meta["source"], (str, dict)):
        raise error(f"{label}: key 'source' must be a str or dict saying how the sequence was made")
    if "frames" in meta:
        value = meta["frames"]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise error(f"{label}: key 'frames' must be an int >= 1, got {value!r}")


class Sequence:
    """A sequence folder opened for reading; frames are loaded lazily, one per access.

    Use :func:`open_sequence` to make one. ``len(seq)`` is the number of frames; ``seq[i]`` (negative ``i``
    counts from the end) and iteration give :class:`VoxelImage` objects read from disk each time.

    Attributes
    ----------
    path : pathlib.Path
        The folder.
    meta : dict
        The contents of ``meta.json`` (holds at least :data:`REQUIRED_META_KEYS`).
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        if not self.path.is_dir():
            raise VoxelFileError(f"{self.path}: missing sequence folder")
        meta_path = self.path / _META_FILE
        if not meta_path.is_file():
            raise VoxelFileError(f"{meta_path}: missing file (an unfinished or not a sequence folder)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise VoxelFileError(f"{meta_path}: not readable JSON ({exc})") from exc
        if not isinstance(meta, dict):
            raise VoxelFileError(f"{meta_path}: must hold a JSON object, got {type(meta).__name__}")
        _check_meta(meta, str(meta_path), VoxelFileError, frames=True)
        self.meta: dict[str, Any] = meta
        voxels = self.path / _VOXELS_DIR
        if not voxels.is_dir():
            raise VoxelFileError(f"{voxels}: missing folder of voxel images")
        found = sorted(int(m.group(1)) for p in voxels.iterdir() if (m := _FRAME_RE.match(p.name)))
        frames = meta["frames"]
        if found != list(range(frames)):
            missing = sorted(set(range(frames)) - set(found))[:5]
            extra = sorted(set(found) - set(range(frames)))[:5]
            raise VoxelFileError(
                f"{meta_path}: key 'frames' = {frames} does not match {voxels} "
                f"({len(found)} frame files; missing {[_frame_name(i) for i in missing]}, "
                f"unexpected {[_frame_name(i) for i in extra]})"
            )
        self._frames = frames
        self._truth: PoseTrack | None = None
        self._truth_loaded = False

    def __repr__(self) -> str:
        return f"Sequence({str(self.path)!r}, name={self.name!r}, frames={len(self)})"

    def __len__(self) -> int:
        return self._frames

    @property
    def name(self) -> str:
        """Sequence name from ``meta.json``."""
        return self.meta["name"]

    @property
    def voxel_size(self) -> float:
        """Voxel edge length from ``meta.json``, metres."""
        return float(self.meta["voxel_size"])

    def frame_path(self, index: int) -> Path:
        """Path of the voxel image of frame ``index`` (0 <= index < len)."""
        return self.path / _VOXELS_DIR / _frame_name(self._index(index))

    def _index(self, index: int) -> int:
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        i = int(index) + (self._frames if index < 0 else 0)
        if not 0 <= i < self._frames:
            raise IndexError(f"frame {index} out of range for a sequence of {self._frames} frames")
        return i

    def __getitem__(self, index: int) -> VoxelImage:
        path = self.frame_path(index)
        image = load_voxel_image(path)
        if not math.isclose(image.voxel_size, self.voxel_size, rel_tol=1e-9):
            raise VoxelFileError(
                f"{path}: key 'voxel_size' = {image.voxel_size:g} differs from meta.json voxel_size "
                f"{self.voxel_size:g}"
            )
        return image

    def __iter__(self) -> Iterator[VoxelImage]:
        for i in range(self._frames):
            yield self[i]

    @property
    def has_truth(self) -> bool:
        """Whether the folder holds ``truth.npz``."""
        return (self.path / _TRUTH_FILE).is_file()

    @property
    def truth(self) -> PoseTrack | None:
        """Ground-truth poses from ``truth.npz`` (read on first access), or None if there is none."""
        if not self._truth_loaded:
            path = self.path / _TRUTH_FILE
            truth = load_poses(path) if path.is_file() else None
            if truth is not None and truth.frames != self._frames:
                raise VoxelFileError(
                    f"{path}: key 'q' has {truth.frames} frames but meta.json has frames = {self._frames}"
                )
            self._truth, self._truth_loaded = truth, True
        return self._truth


def open_sequence(path: str | os.PathLike[str]) -> Sequence:
    """Open a sequence folder for reading.

    Checks ``meta.json`` and that ``voxels/`` holds exactly the frames ``000000.npz`` ... ``frames - 1``; the
    voxel images and ``truth.npz`` are read when accessed.

    Parameters
    ----------
    path : path-like
        The sequence folder.

    Returns
    -------
    Sequence

    Raises
    ------
    VoxelFileError
        If the folder, ``meta.json`` or ``voxels/`` is missing, ``meta.json`` lacks a required key, or the
        frame files do not match ``frames``.
    """
    return Sequence(path)


class SequenceWriter:
    """Write a sequence folder: frames, optional truth, then ``meta.json`` last (on :meth:`close`).

    A folder without ``meta.json`` is not a sequence for :func:`open_sequence`, so an interrupted write is
    never mistaken for a complete one. As a context manager, ``meta.json`` is written on a clean exit only.

    Parameters
    ----------
    path : path-like
        The folder; created (with parents) if missing.
    meta : mapping
        JSON-serialisable; must hold ``name``, ``voxel_size`` (metres), ``hand_scale`` and ``source``
        (:data:`REQUIRED_META_KEYS`); ``frames`` is filled in on close (if given, it must match then).
    overwrite : bool, default False
        Allow a folder that already holds a sequence: its ``meta.json``, ``truth.npz`` and frame files are
        removed first. Without it such a folder raises ``FileExistsError``.

    Raises
    ------
    VoxelFileError
        If ``meta`` lacks a required key or has a malformed value.
    FileExistsError
        If the folder already holds sequence files and ``overwrite`` is False.
    """

    def __init__(self, path: str | os.PathLike[str], meta: Mapping[str, Any], *, overwrite: bool = False):
        self.path = Path(path)
        self.meta = dict(meta)
        _check_meta(self.meta, "meta", VoxelFileError, frames=False)
        try:
            json.dumps(self.meta, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise VoxelFileError(f"meta: not JSON serialisable ({exc})") from exc
        voxels = self.path / _VOXELS_DIR
        old = [p for p in (self.path / _META_FILE, self.path / _TRUTH_FILE) if p.exists()]
        if voxels.is_dir():
            old += [p for p in voxels.iterdir() if _FRAME_RE.match(p.name)]
        if old and not overwrite:
            raise FileExistsError(
                f"{self.path}: already holds a sequence ({old[0].name}...); pass overwrite=True"
            )
        for p in sorted(old, key=lambda p: p.name != _META_FILE):  # meta.json first: folder stops being valid
            p.unlink()
        voxels.mkdir(parents=True, exist_ok=True)
        self._written: set[int] = set()
        self._truth_frames: int | None = None
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the sequence writer is closed")

    def write_frame(self, index: int, image: VoxelImage) -> Path:
        """Write frame ``index`` (``voxels/{index:06d}.npz``); returns its path.

        Raises
        ------
        ValueError
            If the index is negative or written twice, or the image's voxel size differs from ``meta``.
        """
        self._check_open()
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"frame index must be an int >= 0, got {index!r}")
        index = int(index)
        if index in self._written:
            raise ValueError(f"frame {index} written twice")
        if not isinstance(image, VoxelImage):
            raise TypeError(f"image must be a VoxelImage, got {type(image).__name__}")
        if not math.isclose(image.voxel_size, float(self.meta["voxel_size"]), rel_tol=1e-9):
            raise ValueError(
                f"frame {index}: voxel_size {image.voxel_size:g} differs from meta voxel_size "
                f"{self.meta['voxel_size']:g}"
            )
        path = self.path / _VOXELS_DIR / _frame_name(index)
        save_voxel_image(path, image)
        self._written.add(index)
        return path

    def write_truth(self, poses: PoseTrack) -> Path:
        """Write ``truth.npz``; its frame count is checked against the frames on close. Returns its path."""
        self._check_open()
        path = self.path / _TRUTH_FILE
        save_poses(path, poses)
        self._truth_frames = poses.frames
        return path

    def close(self) -> Path:
        """Check the frames are 0 ... n-1 (and match truth and ``meta['frames']``), write ``meta.json``.

        Returns
        -------
        pathlib.Path
            The path of ``meta.json``.

        Raises
        ------
        ValueError
            If no frame was written, frames are missing, or counts disagree.
        """
        self._check_open()
        frames = len(self._written)
        if frames == 0 or self._written != set(range(frames)):
            missing = sorted(set(range(max(self._written, default=-1) + 1)) - self._written)[:5]
            raise ValueError(f"{self.path}: frames must be 0 ... n-1 with n >= 1; missing {missing}")
        if self.meta.get("frames", frames) != frames:
            raise ValueError(
                f"{self.path}: meta says frames = {self.meta['frames']} but {frames} were written"
            )
        if self._truth_frames is not None and self._truth_frames != frames:
            raise ValueError(
                f"{self.path}: truth has {self._truth_frames} frames but {frames} voxel frames were written"
            )
        self.meta["frames"] = frames
        text = json.dumps(self.meta, indent=2, sort_keys=True, default=_json_default) + "\n"
        path = self.path / _META_FILE
        _atomic_write(path, lambda stream: stream.write(text.encode("utf-8")))
        self._closed = True
        logger.info("wrote sequence %s (%d frames)", self.path, frames)
        return path

    finalize = close

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None and not self._closed:
            self.close()


def write_sequence(
    path: str | os.PathLike[str],
    images: Iterator[VoxelImage] | list[VoxelImage],
    meta: Mapping[str, Any],
    *,
    truth: PoseTrack | None = None,
    overwrite: bool = False,
) -> Sequence:
    """Write a whole sequence folder and return it opened for reading.

    Parameters
    ----------
    path : path-like
    images : iterable of VoxelImage
        Frames 0, 1, ... in order.
    meta : mapping
        As for :class:`SequenceWriter`.
    truth : PoseTrack, optional
        Ground truth, one pose per image.
    overwrite : bool, default False

    Returns
    -------
    Sequence
    """
    with SequenceWriter(path, meta, overwrite=overwrite) as writer:
        for i, image in enumerate(images):
            writer.write_frame(i, image)
        if truth is not None:
            writer.write_truth(truth)
    return open_sequence(path)
