"""Which part of a robot hand is which part of the human hand: the mapping file.

A mapping is a small JSON file beside a robot's URDF or MJCF::

    {
      "palm": "robot0:palm",
      "palm_axes": {"fingers": [0, 0, 1], "thumb": [1, 0, 0]},
      "fingertips": {"thumb": "robot0:S_thtip", "index": "robot0:S_fftip", "middle": "robot0:S_mftip",
                     "ring": "robot0:S_rftip", "little": "robot0:S_lftip"},
      "missing": [],
      "fixed": {"robot0:WRJ1": 0.0, "robot0:WRJ0": 0.0},
      "coupled": {"robot0:FFJ0": {"joint": "robot0:FFJ1", "ratio": 1.1418}},
      "root": "robot0:hand mount",
      "scale": null
    }

- ``palm``: the robot link (a body of an MJCF, a link of a URDF) whose frame is the palm; the key vectors are
  compared in it.
- ``palm_axes``: in that frame, the direction along the straight fingers (from the wrist to the knuckles) and the
  direction toward the thumb's side of the palm; the third axis (out of the back of the hand) is their cross
  product. This turns the human palm frame (x along the fingers, y toward the thumb, z out of the back of the
  hand, :mod:`handkin.urdf`) into the robot's.
- ``fingertips``: per human digit (thumb, index, middle, ring, little), the robot link or MJCF site at its tip;
  ``tip_offsets`` optionally moves a tip by a point (metres) in that link's frame.
- ``missing``: the human digits the robot has none of (an Allegro hand: ``["little"]``). Every digit must be in
  ``fingertips`` or here.
- ``fixed``: robot joints held at a value (radians or metres), e.g. the wrist, which the palm-relative key
  vectors cannot see.
- ``coupled``: robot joints that follow another one, ``q[joint] = ratio * q[driver]`` (underactuated fingers, the
  Shadow hand's distal joints J0 that a tendon ties to J1).
- ``root`` (MJCF only): the body whose subtree is the robot, when the file holds a scene (default: the top body of
  the scene that holds ``palm``).
- ``scale``: robot size over human size for the key vectors (default: measured, :class:`~.retargeter.Retargeter`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from .exceptions import MappingError

__all__ = ["DIGITS", "HandMapping", "load_mapping"]

#: The human digits, in the order of :meth:`handkin.HandModel.fingertips`.
DIGITS = ("thumb", "index", "middle", "ring", "little")
_KEYS = {"palm", "palm_axes", "fingertips", "tip_offsets", "missing", "fixed", "coupled", "root", "scale"}


def _vector(value, label: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise MappingError(f"{label} must be 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise MappingError(f"{label} must be 3 finite numbers, got {value!r}")
    return v


@dataclass(frozen=True)
class HandMapping:
    """The correspondence of a robot hand to the human hand (see the module's docstring for each field).

    Attributes
    ----------
    palm : str
    fingertips : mapping of digit -> robot link or site name
    palm_rotation : (3, 3) float
        Robot palm frame from human palm frame: ``v_robot = palm_rotation @ v_human``.
    tip_offsets : mapping of digit -> (3,) float, metres
    fixed : mapping of joint name -> float
    coupled : mapping of joint name -> (driver joint name, ratio)
    root : str or None
    scale : float or None
    """

    palm: str
    fingertips: Mapping[str, str]
    palm_rotation: np.ndarray
    tip_offsets: Mapping[str, np.ndarray] = field(default_factory=dict)
    fixed: Mapping[str, float] = field(default_factory=dict)
    coupled: Mapping[str, tuple[str, float]] = field(default_factory=dict)
    root: str | None = None
    scale: float | None = None

    def __post_init__(self):
        set_ = object.__setattr__
        if not isinstance(self.palm, str) or not self.palm:
            raise MappingError(f"palm must be the name of the robot's palm link, got {self.palm!r}")
        tips = dict(self.fingertips)
        unknown = sorted(set(tips) - set(DIGITS))
        if unknown:
            raise MappingError(f"fingertips: unknown digit {unknown[0]!r}; expected some of {', '.join(DIGITS)}",
                               name=unknown[0])
        if "thumb" not in tips or len(tips) < 2:
            raise MappingError("fingertips must map the thumb and at least one finger (the key vectors run from the "
                               "palm and from the thumb tip to each fingertip)")
        for digit, name in tips.items():
            if not isinstance(name, str) or not name:
                raise MappingError(f"fingertips: {digit} must be a robot link or site name, got {name!r}")
        set_(self, "fingertips", MappingProxyType({d: tips[d] for d in DIGITS if d in tips}))
        R = np.asarray(self.palm_rotation, dtype=float)
        if R.shape != (3, 3) or np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or abs(np.linalg.det(R) - 1) > 1e-9:
            raise MappingError("palm_rotation must be a (3, 3) rotation matrix")
        R = R.copy()
        R.setflags(write=False)
        set_(self, "palm_rotation", R)
        offsets = {}
        for digit, value in dict(self.tip_offsets).items():
            if digit not in tips:
                raise MappingError(f"tip_offsets: {digit!r} is not one of the mapped fingertips", name=digit)
            offsets[digit] = _vector(value, f"tip_offsets: {digit}")
        set_(self, "tip_offsets", MappingProxyType(offsets))
        fixed = {}
        for joint, value in dict(self.fixed).items():
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MappingError(f"fixed: {joint} must be a finite number, got {value!r}", name=joint)
            fixed[str(joint)] = float(value)
        set_(self, "fixed", MappingProxyType(fixed))
        coupled = {}
        for joint, (driver, ratio) in dict(self.coupled).items():
            if not isinstance(ratio, (int, float)) or not math.isfinite(ratio):
                raise MappingError(f"coupled: {joint} needs a finite ratio, got {ratio!r}", name=joint)
            if driver in self.coupled or driver in fixed or joint in fixed:
                raise MappingError(f"coupled: {joint} follows {driver}, which must be a free joint", name=driver)
            coupled[str(joint)] = (str(driver), float(ratio))
        set_(self, "coupled", MappingProxyType(coupled))
        if self.scale is not None and (not isinstance(self.scale, (int, float)) or not self.scale > 0
                                       or not math.isfinite(self.scale)):
            raise MappingError(f"scale must be a positive number or null, got {self.scale!r}")

    @property
    def digits(self) -> tuple[str, ...]:
        """The human digits the robot has, in :data:`DIGITS` order."""
        return tuple(self.fingertips)

    @classmethod
    def from_dict(cls, data: Mapping, *, source: str = "mapping") -> HandMapping:
        """A mapping from the parsed JSON of a mapping file (see the module's docstring).

        Raises
        ------
        MappingError
            For an unknown key, a missing ``palm``, ``palm_axes`` or ``fingertips``, a digit neither mapped nor
            ``missing``, axes that are not two independent directions, or a malformed entry.
        """
        if not isinstance(data, Mapping):
            raise MappingError(f"{source}: a mapping file holds one JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - _KEYS)
        if unknown:
            raise MappingError(f"{source}: unknown key {unknown[0]!r}; expected {', '.join(sorted(_KEYS))}")
        for key in ("palm", "palm_axes", "fingertips"):
            if key not in data:
                raise MappingError(f"{source}: key {key!r} is missing")
        tips = data["fingertips"]
        if not isinstance(tips, Mapping):
            raise MappingError(f"{source}: fingertips must map digit names to robot links")
        missing = list(data.get("missing", []))
        for digit in DIGITS:
            if (digit in tips) == (digit in missing):
                raise MappingError(f"{source}: digit {digit!r} must be either in fingertips or in missing (once)",
                                   name=digit)
        axes = data["palm_axes"]
        if not isinstance(axes, Mapping) or set(axes) != {"fingers", "thumb"}:
            raise MappingError(f"{source}: palm_axes must give 'fingers' and 'thumb', directions in the palm frame")
        x = _vector(axes["fingers"], f"{source}: palm_axes.fingers")
        y = _vector(axes["thumb"], f"{source}: palm_axes.thumb")
        if np.linalg.norm(x) < 1e-9:
            raise MappingError(f"{source}: palm_axes.fingers must not be zero")
        x = x / np.linalg.norm(x)
        y = y - x * (x @ y)
        if np.linalg.norm(y) < 1e-6:
            raise MappingError(f"{source}: palm_axes.thumb must not be along palm_axes.fingers")
        y = y / np.linalg.norm(y)
        coupled = {}
        for joint, entry in dict(data.get("coupled", {})).items():
            if not isinstance(entry, Mapping) or set(entry) != {"joint", "ratio"}:
                raise MappingError(f"{source}: coupled.{joint} must be {{\"joint\": DRIVER, \"ratio\": R}}", name=joint)
            coupled[joint] = (entry["joint"], entry["ratio"])
        return cls(palm=data["palm"], fingertips=dict(tips), palm_rotation=np.column_stack([x, y, np.cross(x, y)]),
                   tip_offsets=dict(data.get("tip_offsets", {})), fixed=dict(data.get("fixed", {})),
                   coupled=coupled, root=data.get("root"), scale=data.get("scale"))


def load_mapping(path: str | os.PathLike) -> HandMapping:
    """Read a mapping file (JSON, see the module's docstring).

    Raises
    ------
    MappingError
        If the file is missing, is not JSON, or is not a valid mapping (the message names the file).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MappingError(f"{path}: no such mapping file") from None
    except OSError as exc:
        raise MappingError(f"{path}: cannot read the mapping file ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MappingError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    return HandMapping.from_dict(data, source=str(path))
