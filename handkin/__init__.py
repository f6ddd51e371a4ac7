"""handkin: the 27-DOF, 16-segment hand of Cheng & Trivedi as a URDF, over Pinocchio.

>>> import handkin
>>> hand = handkin.HandModel()          # loads handkin.URDF_PATH
>>> hand.nv, len(hand.segment_names)
(27, 16)
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .dimensions import FINGERS, HandDimensions
from .exceptions import (
    ConfigurationError,
    DimensionError,
    HandkinError,
    HandMismatchError,
    InvalidLimitsError,
    JointLimitError,
    UnknownJointError,
    URDFError,
    VoxelFileError,
    VoxelSizeError,
)
from .joints import JointSpec, JointType
from .limits import JointLimits
from .model import HandModel, Solid
from .urdf import SEGMENT_NAMES, build_description, read_urdf, write_urdf


def _urdf_path() -> Path:
    source_tree = Path(__file__).resolve().parent.parent / "urdf" / "hand.urdf"
    if source_tree.is_file():  # a source checkout or an editable install
        return source_tree
    try:  # an installed wheel: urdf/ is shipped as the package data handkin.urdf_data
        return Path(str(resources.files("handkin.urdf_data").joinpath("hand.urdf")))
    except ModuleNotFoundError:
        return source_tree


#: The default hand (right, adult size) shipped with the package: ``urdf/hand.urdf``.
URDF_PATH: Path = _urdf_path()

__all__ = [
    "FINGERS",
    "SEGMENT_NAMES",
    "URDF_PATH",
    "ConfigurationError",
    "DimensionError",
    "HandDimensions",
    "HandMismatchError",
    "HandModel",
    "HandkinError",
    "InvalidLimitsError",
    "JointLimitError",
    "JointLimits",
    "JointSpec",
    "JointType",
    "Solid",
    "URDFError",
    "UnknownJointError",
    "VoxelFileError",
    "VoxelSizeError",
    "build_description",
    "read_urdf",
    "write_urdf",
]
