"""Joint limits as data: per URDF joint name, with the published ranges as the default and their sources.

A :class:`JointLimits` maps each of the hand's 21 revolute joints (URDF names, see :mod:`handkin.urdf`) to its
``(lower, upper)`` range in radians. :meth:`JointLimits.published` is the table the shipped URDF is built from
(:data:`PUBLISHED_LIMITS_DEG`, each joint's source in :attr:`JointLimits.sources`); :meth:`JointLimits.updated`
changes some joints, :meth:`JointLimits.load` reads a small JSON or TOML file of ``joint = [lower, upper]`` in
degrees. :func:`handkin.urdf.build_description` and :meth:`handkin.HandModel.with_limits` put them in a URDF.

What a limit may be follows from how the model reads joint angles back from segment rotations
(:func:`handkin.rotations.chain_angles`): a single revolute joint's angle is an ``atan2``, so its range must lie
strictly inside (-180, 180) degrees (beyond, two angles give the same rotation); the middle angle of a
multi-axis chain (the thumb CMC's abduction, each finger MCP's abduction) is an ``asin``, inside (-90, 90)
degrees (at 90 the chain is in gimbal lock). ``lower`` must be below ``upper`` by :data:`MIN_RANGE` at least:
MuJoCo's URDF reader ignores equal limits and leaves such a joint free, so a stiff joint is given a small range.

>>> limits = JointLimits.published().updated({"index_pip_flexion": (0.0, 40.0)}, degrees=True)
>>> [round(v, 1) for v in limits.degrees()["index_pip_flexion"]]
[0.0, 40.0]
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from .dimensions import FINGERS
from .exceptions import InvalidLimitsError

__all__ = ["JOINT_NAMES", "MIN_RANGE", "PUBLISHED_LIMITS_DEG", "SOURCES", "JointLimits", "allowed_range"]

#: The 21 revolute joints of the hand, URDF names, in the order of the URDF file.
JOINT_NAMES: tuple[str, ...] = (
    "thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion", "thumb_ip_flexion",
) + tuple(f"{f}_{j}" for f in FINGERS for j in ("mcp_abduction", "mcp_flexion", "pip_flexion", "dip_flexion"))

#: The publications the default limits come from, by key.
SOURCES: dict[str, str] = {
    "lin2000": "Lin, Wu and Huang (2000), Modeling the constraints of human hand motion, IEEE Workshop on Human "
               "Motion, pp. 121-126 (flexion ranges, MCP abduction)",
    "aaos1965": "American Academy of Orthopaedic Surgeons (1965), Joint motion: method of measuring and recording "
                "(hyperextension; the thumb's MCP and IP)",
    "cobos2008": "Cobos, Ferre, Sanchez Uran, Ortego and Pena (2008), Efficient human hand kinematics for "
                 "manipulation tasks, IROS, table 1 (thumb CMC)",
    "chang2008": "Chang and Pollard (2008), Method for determining kinematic parameters of the in vivo thumb "
                 "carpometacarpal joint, IEEE Transactions on Biomedical Engineering 55(7), 1897-1906 (the thumb "
                 "CMC's active ranges in 24 subjects: flexion-extension 76 deg, abduction-adduction 43, "
                 "pronation-supination 23)",
}

# (lower, upper) degrees and source keys; the finger rows apply to each of the four fingers. The thumb CMC's
# abduction and rotation ranges are about as wide as Chang and Pollard's active ranges (43 and 23 deg): the
# abduction keeps Cobos's adducted end, at which a flat open hand's thumb lies (the SR305 open palm's fits, free to
# -30 deg, settle at -15 to -25 and cover the hand's pixels no better), and reaches 45 deg from it; the rotation
# about the bone, which round segments do not show, is centred on the rest pose.
_THUMB = {
    "thumb_cmc_flexion": ((-20.0, 50.0), ("cobos2008",)),
    "thumb_cmc_abduction": ((-20.0, 25.0), ("cobos2008", "chang2008")),
    "thumb_cmc_rotation": ((-12.0, 12.0), ("chang2008",)),
    "thumb_mcp_flexion": ((-20.0, 65.0), ("aaos1965",)),
    "thumb_ip_flexion": ((-20.0, 85.0), ("aaos1965",)),
}
_FINGER = {
    "mcp_abduction": ((-20.0, 20.0), ("lin2000",)),
    "mcp_flexion": ((-30.0, 90.0), ("lin2000", "aaos1965")),
    "pip_flexion": ((-10.0, 110.0), ("lin2000", "aaos1965")),
    "dip_flexion": ((-20.0, 90.0), ("lin2000", "aaos1965")),
}
_TABLE = {**_THUMB, **{f"{f}_{j}": row for f in FINGERS for j, row in _FINGER.items()}}

#: The published limits, (lower, upper) degrees by URDF joint name: flexion from Lin et al. (2000),
#: hyperextension from the AAOS (1965), the thumb CMC from Cobos et al. (2008) with the abduction's and rotation's
#: ranges of Chang and Pollard (2008); see :data:`SOURCES`.
PUBLISHED_LIMITS_DEG: dict[str, tuple[float, float]] = {n: _TABLE[n][0] for n in JOINT_NAMES}

#: Radians: the narrowest range a joint may have. A URDF file keeps limits to 1e-9 rad, so that two limits this
#: far apart stay apart when written; MuJoCo's URDF reader ignores equal limits (the joint becomes free).
MIN_RANGE = 2e-9

# The middle angle of a multi-axis chain (an asin in chain_angles): the thumb CMC (flexion, abduction, rotation)
# and each finger MCP (abduction then flexion, padded in front with a third axis) have it on their abduction.
_CHAIN_MIDDLE = frozenset({"thumb_cmc_abduction"} | {f"{f}_mcp_abduction" for f in FINGERS})


def allowed_range(joint: str) -> tuple[float, float]:
    """The open interval (radians) a limit of ``joint`` must lie in: (-pi/2, pi/2) for the middle angle of a
    multi-axis chain, (-pi, pi) for the others (see the module docstring).

    Raises
    ------
    InvalidLimitsError
        For a name that is not one of :data:`JOINT_NAMES`.
    """
    if joint not in PUBLISHED_LIMITS_DEG:
        raise InvalidLimitsError(f"unknown joint {joint!r}; the hand's joints are {', '.join(JOINT_NAMES)}",
                                 joint=joint)
    bound = math.pi / 2 if joint in _CHAIN_MIDDLE else math.pi
    return -bound, bound


def _checked(joint: str, lower, upper, where: str = "") -> tuple[float, float]:
    """(lower, upper) radians as floats, or :class:`InvalidLimitsError` naming the joint."""
    prefix = f"{where}: " if where else ""
    if joint not in PUBLISHED_LIMITS_DEG:
        raise InvalidLimitsError(f"{prefix}unknown joint {joint!r}; the hand's joints are {', '.join(JOINT_NAMES)}",
                                 joint=joint)
    allowed = allowed_range(joint)
    try:
        lo, hi = float(lower), float(upper)
    except (TypeError, ValueError):
        raise InvalidLimitsError(f"{prefix}joint {joint!r}: limits must be two numbers, got {lower!r} and "
                                 f"{upper!r}", joint=joint) from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InvalidLimitsError(f"{prefix}joint {joint!r}: limits must be finite, got {lo!r} and {hi!r}",
                                 joint=joint)
    deg = math.degrees
    if lo > hi:
        raise InvalidLimitsError(f"{prefix}joint {joint!r}: lower limit {deg(lo):g} deg is above the upper limit "
                                 f"{deg(hi):g} deg", joint=joint)
    if hi - lo < MIN_RANGE:
        same = f"both {deg(lo):g} deg" if lo == hi else f"{hi - lo:.2g} rad apart"
        raise InvalidLimitsError(f"{prefix}joint {joint!r}: lower and upper limit are {same}; give a range of at "
                                 f"least {MIN_RANGE:g} rad (a URDF keeps 1e-9 rad, and MuJoCo's URDF reader "
                                 "ignores equal limits and leaves the joint free)", joint=joint)
    a, b = allowed
    if not (a < lo and hi < b):
        kind = "the middle angle of a multi-axis chain" if joint in _CHAIN_MIDDLE else "a revolute joint"
        raise InvalidLimitsError(f"{prefix}joint {joint!r}: limits [{deg(lo):g}, {deg(hi):g}] deg leave "
                                 f"({deg(a):g}, {deg(b):g}) deg, the range of {kind} in this model", joint=joint)
    return lo, hi


def _pair(joint: str, value, where: str) -> tuple[object, object]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise InvalidLimitsError(f"{where}: joint {joint!r}: expected [lower, upper], got {value!r}", joint=joint)
    return value[0], value[1]


@dataclass(frozen=True, eq=False)
class JointLimits(Mapping):
    """Per-joint ``(lower, upper)`` limits, radians, for all 21 joints; a read-only mapping by URDF joint name.

    Parameters
    ----------
    radians : mapping of str to (float, float)
        Every one of :data:`JOINT_NAMES` -> (lower, upper), radians.
    sources : mapping of str to str, optional
        Joint -> where its limits come from (default ``"given"`` for each).

    Raises
    ------
    InvalidLimitsError
        A joint missing or unknown, lower not below upper, or a limit outside :func:`allowed_range`.
    """

    radians: Mapping[str, tuple[float, float]]
    sources: Mapping[str, str] | None = None

    def __post_init__(self) -> None:
        given = dict(self.radians)
        missing = [n for n in JOINT_NAMES if n not in given]
        if missing:
            raise InvalidLimitsError(f"limits lack the joints {', '.join(missing)}", joint=missing[0])
        checked = {n: _checked(n, *_pair(n, given[n], "limits")) for n in given}
        object.__setattr__(self, "radians", {n: checked[n] for n in JOINT_NAMES})
        sources = dict(self.sources or {})
        object.__setattr__(self, "sources", {n: str(sources.get(n, "given")) for n in JOINT_NAMES})

    # ------------------------------------------------------------------ construction

    @classmethod
    def published(cls) -> JointLimits:
        """The default limits (:data:`PUBLISHED_LIMITS_DEG`), each joint's source the citations of
        :data:`SOURCES` joined by "; "."""
        return cls({n: (math.radians(lo), math.radians(hi)) for n, (lo, hi) in PUBLISHED_LIMITS_DEG.items()},
                   {n: "; ".join(SOURCES[k] for k in _TABLE[n][1]) for n in JOINT_NAMES})

    @classmethod
    def of(cls, description) -> JointLimits:
        """The limits of a :class:`handkin.urdf.HandDescription`; a joint whose range is the published one (to
        1e-8 rad: a URDF file keeps 1e-9) keeps its source, the others are ``"URDF"``."""
        joints = {j.name: (j.lower, j.upper) for j in description.joints}
        published = cls.published()
        sources = {n: published.sources[n] if n in joints and all(
            abs(a - b) <= 1e-8 for a, b in zip(joints[n], published[n], strict=True)) else "URDF" for n in joints}
        return cls(joints, sources)

    def updated(self, changes: Mapping, *, degrees: bool = False, source: str = "given") -> JointLimits:
        """A copy with some joints' limits replaced.

        Parameters
        ----------
        changes : mapping of str to (float, float)
            Joint name -> (lower, upper); a :class:`JointLimits` replaces every joint.
        degrees : bool
            The values are degrees (default radians).
        source : str
            Recorded as the changed joints' source.

        Raises
        ------
        InvalidLimitsError
            An unknown joint, lower above upper, or a limit outside :func:`allowed_range`; the message names it.
        """
        if isinstance(changes, JointLimits):
            return changes
        if not isinstance(changes, Mapping):
            raise InvalidLimitsError(f"limits must be a mapping of joint name -> (lower, upper), got "
                                     f"{type(changes).__name__}")
        radians = dict(self.radians)
        sources = dict(self.sources)
        for name, value in changes.items():
            lo, hi = _pair(name, value, "limits")
            allowed_range(name)  # an unknown joint, named, before its values are read
            if degrees:
                lo, hi = _degrees_to_radians(name, lo, hi)
            radians[name] = _checked(name, lo, hi)
            sources[name] = source
        return JointLimits(radians, sources)

    @classmethod
    def load(cls, path: str | os.PathLike, *, base: JointLimits | None = None) -> JointLimits:
        """Limits from a JSON or TOML file of ``joint = [lower, upper]`` in degrees, over ``base`` (default
        :meth:`published`) for the joints it does not name.

        JSON: ``{"index_pip_flexion": [0, 40]}``; TOML (a ``.toml`` suffix): ``index_pip_flexion = [0, 40]``.

        Raises
        ------
        InvalidLimitsError
            The file is missing or cannot be parsed, is not a table of joints, or one of its joints is unknown or
            has bad limits; the message names the file and the joint.
        """
        path = Path(path)
        if not path.is_file():
            raise InvalidLimitsError(f"{path}: no such limits file", path=path)
        text = path.read_bytes()
        try:
            if path.suffix.lower() == ".toml":
                import tomllib

                data = tomllib.loads(text.decode("utf-8"))
            else:
                data = json.loads(text.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError
            kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
            raise InvalidLimitsError(f"{path}: not valid {kind} ({exc}); expected joint = [lower, upper] in "
                                     "degrees", path=path) from None
        if not isinstance(data, dict) or not data:
            raise InvalidLimitsError(f"{path}: expected a table of joint = [lower, upper] in degrees, got "
                                     f"{type(data).__name__ if data else 'nothing'}", path=path)
        base = base if base is not None else cls.published()
        changes = {}
        for name, value in data.items():
            lo, hi = _pair(name, value, str(path))
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)):
                raise InvalidLimitsError(f"{path}: joint {name!r}: limits must be two numbers of degrees, got "
                                         f"{value!r}", joint=name, path=path)
            try:
                changes[name] = _checked(name, *_degrees_to_radians(name, lo, hi), where=str(path))
            except InvalidLimitsError as exc:
                raise InvalidLimitsError(str(exc), joint=name, path=path) from None
        return base.updated(changes, source=str(path))

    # ------------------------------------------------------------------ views

    def degrees(self) -> dict[str, tuple[float, float]]:
        """(lower, upper) in degrees by joint name."""
        return {n: (math.degrees(lo), math.degrees(hi)) for n, (lo, hi) in self.radians.items()}

    def __getitem__(self, joint: str) -> tuple[float, float]:
        try:
            return self.radians[joint]
        except KeyError:
            raise InvalidLimitsError(f"unknown joint {joint!r}; the hand's joints are {', '.join(JOINT_NAMES)}",
                                     joint=joint) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self.radians)

    def __len__(self) -> int:
        return len(self.radians)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, JointLimits):
            return NotImplemented
        return all(abs(a - b) <= 1e-9 for n in JOINT_NAMES
                   for a, b in zip(self.radians[n], other.radians[n], strict=True))

    __hash__ = None  # a mutable-looking mapping compared by value

    def __repr__(self) -> str:
        changed = {n: tuple(round(v, 3) for v in d) for n, d in self.degrees().items()
                   if any(abs(a - b) > 1e-6 for a, b in zip(d, PUBLISHED_LIMITS_DEG[n], strict=True))}
        return f"JointLimits(published{', changed (deg): ' + repr(changed) if changed else ''})"


def _degrees_to_radians(joint: str, lo, hi) -> tuple[float, float]:
    try:
        return math.radians(float(lo)), math.radians(float(hi))
    except (TypeError, ValueError):
        raise InvalidLimitsError(f"joint {joint!r}: limits must be two numbers of degrees, got {lo!r} and {hi!r}",
                                 joint=joint) from None
