"""Errors of :mod:`estimation.retarget`: one root, :class:`RetargetError` (a ``ValueError``, so the command line
reports it in one line with exit code 2)."""

from __future__ import annotations

__all__ = [
    "MappingError",
    "MissingExtraError",
    "RetargetError",
    "RobotModelError",
    "UnknownRobotError",
]


class RetargetError(ValueError):
    """Root of the errors of retargeting: a robot, mapping or input that cannot be used."""


class UnknownRobotError(RetargetError):
    """A robot that is neither a built-in name nor the path of a URDF or MJCF file.

    Attributes
    ----------
    name : str
        What was asked for.
    known : tuple of str
        The built-in robot names.
    """

    def __init__(self, name: object, known: tuple[str, ...]):
        self.name, self.known = name, tuple(known)
        super().__init__(f"unknown robot {name!r}: expected one of {', '.join(self.known)} or the path of a URDF "
                         "(.urdf) or MJCF (.xml) file")


class MissingExtraError(RetargetError, ModuleNotFoundError):
    """An optional package that a built-in robot needs is not installed; the message names the extra."""


class RobotModelError(RetargetError):
    """A robot description that Pinocchio or MuJoCo cannot read, or that has a joint retargeting cannot handle."""


class MappingError(RetargetError):
    """A mapping file that is missing or malformed, or that names a link or joint the robot does not have.

    Attributes
    ----------
    name : str or None
        The link or joint name at fault, when there is one.
    """

    def __init__(self, message: str, *, name: str | None = None):
        self.name = name
        super().__init__(message)
