"""Calibrating the hand model to a user's own hand from a short sequence.

:mod:`~estimation.calibration.parameters` says what is estimated (segment lengths, palm width and carpal length,
radii) with its prior; :mod:`~estimation.calibration.surface` is the hand's surface as CasADi functions of those and
the pose; :mod:`~estimation.calibration.fit` fits them jointly with the frames' poses;
:mod:`~estimation.calibration.sequence` calibrates voxel or depth frames (tracked first);
:mod:`~estimation.calibration.hands` makes test hands that are not the model.
"""

from .fit import UNCONSTRAINED_RATIO, CalibrationResult, ParameterEstimate, fit_calibration, surface_points
from .hands import calibration_poses, depth_frames, random_hand, rendered_voxels, test_poses
from .parameters import PARAMETER_NAMES, Parameters, dimensions_from, palm_length, parameter_vector
from .sequence import calibrate_depth, calibrate_voxels
from .surface import HandSurfaceModel

__all__ = [
    "PARAMETER_NAMES",
    "UNCONSTRAINED_RATIO",
    "CalibrationResult",
    "HandSurfaceModel",
    "ParameterEstimate",
    "Parameters",
    "calibrate_depth",
    "calibrate_voxels",
    "calibration_poses",
    "depth_frames",
    "dimensions_from",
    "fit_calibration",
    "palm_length",
    "parameter_vector",
    "random_hand",
    "rendered_voxels",
    "surface_points",
    "test_poses",
]
