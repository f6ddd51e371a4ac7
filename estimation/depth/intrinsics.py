"""Camera intrinsics of a depth camera: the pinhole model, its depth unit and optional OpenCV distortion.

:class:`Intrinsics` holds them; :func:`load_intrinsics` reads them from a JSON file or from the SR305 dataset's
``readme.txt``, :func:`save_intrinsics` writes the JSON form; :data:`SR305_INTRINSICS` is the camera of the real
recordings.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .exceptions import IntrinsicsError

__all__ = [
    "SR305_INTRINSICS",
    "Intrinsics",
    "load_intrinsics",
    "save_intrinsics",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera and its depth unit.

    Parameters
    ----------
    fx, fy : float, pixels
        Focal lengths.
    cx, cy : float, pixels
        Principal point (OpenCV convention: the centre of the top-left pixel is (0, 0)).
    width, height : int, pixels
        Image size; depth images of another size are refused.
    depth_scale : float, metres per depth unit
        E.g. 0.001 for millimetre PNGs, 0.000125 for the SR305's 1/8 mm.
    distortion : tuple of float, optional
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); None or all zero for none.

    Raises
    ------
    IntrinsicsError
        A value that is not a positive finite number (focal lengths, size, depth scale) or a distortion vector
        of a length OpenCV does not take.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_scale: float
    distortion: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("fx", "fy", "depth_scale"):
            value = _number(getattr(self, name), name)
            if value <= 0:
                raise IntrinsicsError(f"{name} must be a positive finite number, got {value!r}")
            set_(self, name, value)
        for name in ("cx", "cy"):
            set_(self, name, _number(getattr(self, name), name))
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise IntrinsicsError(f"{name} must be a positive int (pixels), got {value!r}")
            set_(self, name, int(value))
        if self.distortion is not None:
            try:
                dist = tuple(float(v) for v in self.distortion)
            except (TypeError, ValueError) as exc:
                raise IntrinsicsError(f"distortion must be a list of numbers, got {self.distortion!r}") from exc
            if len(dist) not in (4, 5, 8, 12, 14) or not all(math.isfinite(v) for v in dist):
                raise IntrinsicsError(
                    f"distortion must be 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {len(dist)}: {dist}")
            set_(self, "distortion", dist if any(dist) else None)

    @property
    def camera_matrix(self) -> np.ndarray:
        """(3, 3) float, the OpenCV camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """The JSON form read by :func:`load_intrinsics`."""
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
               "height": self.height, "depth_scale": self.depth_scale}
        if self.distortion is not None:
            out["distortion"] = list(self.distortion)
        return out


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise IntrinsicsError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise IntrinsicsError(f"{name} must be finite, got {value!r}")
    return value


_JSON_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")
_JSON_ALIASES = {"ppx": "cx", "ppy": "cy", "coeffs": "distortion"}  # librealsense's rs2_intrinsics names


#: The Intel RealSense SR305 intrinsics of the real recordings in ``../shared/data/sr305_hand_depth`` (their
#: ``readme.txt``, 1/8 mm depth units): the camera that ``bench/bench_depth.py`` and the tests render their
#: SR305-like frames with.
SR305_INTRINSICS = Intrinsics(fx=476.007, fy=476.007, cx=313.683, cy=242.755, width=640, height=480,
                              depth_scale=0.000125)


def save_intrinsics(path: str | os.PathLike, intrinsics: Intrinsics) -> None:
    """Write intrinsics as the JSON file :func:`load_intrinsics` reads."""
    from handkin.io import atomic_write

    atomic_write(path, json.dumps(intrinsics.to_dict(), indent=2) + "\n")


def load_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Read camera intrinsics from a JSON file or from the SR305 dataset's ``readme.txt``.

    The JSON format is one object::

        {"fx": 476.007, "fy": 476.007, "cx": 313.683, "cy": 242.755,
         "width": 640, "height": 480, "depth_scale": 0.000125,
         "distortion": [k1, k2, p1, p2, k3]}

    focal lengths and principal point in pixels, ``depth_scale`` in metres per depth unit, ``distortion``
    optional (OpenCV order). librealsense's names ``ppx``, ``ppy`` and ``coeffs`` are accepted for ``cx``,
    ``cy`` and ``distortion``.

    Any other file is read as the text format of the SR305 hand dataset's ``readme.txt``: lines
    ``principal point = (313.683, 242.755)``, ``focal length = 476.007`` (fx = fy), ``depth unit = 0.125 mm``
    (``mm``, ``m`` or ``um``) and the resolution written ``640x480`` (or with a multiplication sign).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Intrinsics

    Raises
    ------
    IntrinsicsError
        The file is missing or unreadable, not valid JSON (for ``.json``), lacks a key, or holds a value that
        is not a positive finite number; the message names the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"{path}: intrinsics file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"{path}: cannot read the intrinsics file ({exc})") from exc
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise IntrinsicsError(f"{path}: not valid JSON ({exc})") from exc
        if not isinstance(data, dict):
            raise IntrinsicsError(f"{path}: must hold a JSON object with keys {', '.join(_JSON_KEYS)}")
        data = {_JSON_ALIASES.get(k, k): v for k, v in data.items()}
        missing = [k for k in _JSON_KEYS if k not in data]
        if missing:
            raise IntrinsicsError(f"{path}: missing key(s) {', '.join(missing)} (required: {', '.join(_JSON_KEYS)}"
                                  "; optional: distortion)")
        fields = {k: data[k] for k in _JSON_KEYS}
        fields["distortion"] = data.get("distortion")
    else:
        fields = _parse_readme(text, path)
    try:
        return Intrinsics(**fields)
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{path}: {exc}") from None


_NUM = r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"
_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}


def _parse_readme(text: str, path: Path) -> dict:
    pp = re.search(rf"principal\s+point\s*[=:]\s*\(?\s*({_NUM})\s*,\s*({_NUM})", text, re.I)
    fl = re.search(rf"focal\s+length\s*[=:]\s*\(?\s*({_NUM})(?:\s*,\s*({_NUM}))?", text, re.I)
    du = re.search(rf"depth\s+unit\s*[=:]\s*({_NUM})\s*(mm|um|µm|m)\b", text, re.I)
    res = re.search(r"(\d{2,5})\s*[x×X*]\s*(\d{2,5})", text)
    missing = [name for name, m in (("principal point", pp), ("focal length", fl), ("depth unit", du),
                                    ("resolution (e.g. 640x480)", res)) if m is None]
    if missing:
        raise IntrinsicsError(f"{path}: not a JSON intrinsics file, and as a text file it lacks "
                              f"{', '.join(missing)} (see load_intrinsics for the formats)")
    fx = float(fl.group(1))
    fy = float(fl.group(2)) if fl.group(2) else fx
    return {"fx": fx, "fy": fy, "cx": float(pp.group(1)), "cy": float(pp.group(2)), "width": int(res.group(1)),
            "height": int(res.group(2)), "depth_scale": float(du.group(1)) * _UNITS[du.group(2).lower()],
            "distortion": None}
