"""Exceptions of :mod:`handkin`: one root, subclasses that carry the offending data."""

from __future__ import annotations

import math

__all__ = [
    "ConfigurationError",
    "DimensionError",
    "HandMismatchError",
    "HandkinError",
    "InvalidLimitsError",
    "JointLimitError",
    "SyntheticDataError",
    "UnknownJointError",
    "UnknownSequenceError",
    "URDFError",
    "VoxelFileError",
    "VoxelSizeError",
]


class HandkinError(Exception):
    """Root of every error raised by :mod:`handkin`."""


class ConfigurationError(HandkinError, ValueError):
    """A configuration vector q has the wrong shape, non-finite entries or a non-unit quaternion."""


class DimensionError(HandkinError, ValueError):
    """Hand dimensions that are not positive and finite (a scale <= 0, a negative radius...)."""


class HandMismatchError(HandkinError, ValueError):
    """A pose file made with another hand than the one asked for (another side or size, or not an adult hand)."""


class SyntheticDataError(HandkinError, ValueError):
    """A bad argument to a synthetic-data generator (sequences, voxelization, stress variants: frames, fractions,
    sizes, an image off its lattice)."""


class VoxelSizeError(SyntheticDataError):
    """A voxel size outside the range in which voxels can describe a hand.

    Attributes
    ----------
    value, lower, upper : float
        The size asked for and the range, metres.
    """

    def __init__(self, value: float, lower: float, upper: float, *, label: str = "voxel_size"):
        self.value, self.lower, self.upper = float(value), float(lower), float(upper)
        super().__init__(f"{label} must be between {self.lower * 1000:g} mm and {self.upper * 1000:g} mm "
                         f"({self.lower:g} to {self.upper:g} m) to describe a hand, got {self.value:g} m")


class _UnknownName:
    """Mixin of the errors for a name that does not exist.

    Attributes
    ----------
    name : str
        The name asked for.
    known : tuple of str
        The names that exist.
    """

    def __init__(self, kind: str, name: object, known: tuple[str, ...]):
        self.name = name
        self.known = tuple(known)
        super().__init__(f"unknown {kind} {name!r}; expected one of {', '.join(self.known)}")


class UnknownSequenceError(_UnknownName, SyntheticDataError):
    """A sequence or stress-variant name that does not exist (``kind`` says which)."""


class UnknownJointError(_UnknownName, HandkinError, KeyError):
    """A joint or segment name that the hand does not have."""

    def __init__(self, name: str, known: tuple[str, ...]):
        super().__init__("name", name, known)

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return self.args[0]


class JointLimitError(HandkinError, ValueError):
    """A joint value outside its limits.

    Attributes
    ----------
    joint : str
    value, lower, upper : float
        Radians for revolute joints.
    """

    def __init__(self, joint: str, value: float, lower: float, upper: float, *, hint: str = ""):
        self.joint, self.value, self.lower, self.upper = joint, float(value), float(lower), float(upper)
        deg = 180.0 / math.pi
        super().__init__(
            f"joint {joint!r} = {self.value:.6g} rad ({self.value * deg:.4g} deg) is outside its limits "
            f"[{self.lower:.6g}, {self.upper:.6g}] rad ([{self.lower * deg:.4g}, {self.upper * deg:.4g}] deg)"
            + (f"; {hint}" if hint else "")
        )


class InvalidLimitsError(HandkinError, ValueError):
    """Joint limits that cannot be set (:mod:`handkin.limits`): an unknown joint, lower above upper, a limit
    outside what the joint allows, or a limits file that is missing or malformed.

    Attributes
    ----------
    joint : str or None
        The joint at fault (None for a problem of the file as a whole).
    path : pathlib.Path or None
        The limits file, when the limits came from one.
    """

    def __init__(self, message: str, *, joint: str | None = None, path=None):
        self.joint, self.path = joint, path
        super().__init__(message)


class URDFError(HandkinError, ValueError):
    """A URDF file that is missing, is not XML, or lacks what the hand model needs."""


class VoxelFileError(HandkinError, ValueError):
    """A voxel image, sequence or pose file that is missing or malformed (names the file and the key)."""
