"""Silhouettes from color (Horprasert background model) and thermal (temperature window) cameras."""

from estimation.silhouettes.color import HorprasertModel, Label, SilhouetteError, clean_mask
from estimation.silhouettes.thermal import (
    FlirFormatError,
    FlirImage,
    PlanckCalibration,
    ThermalSilhouette,
    border_mask,
    estimate_gain,
    read_flir_jpeg,
)

__all__ = [
    "FlirFormatError",
    "FlirImage",
    "HorprasertModel",
    "Label",
    "PlanckCalibration",
    "SilhouetteError",
    "ThermalSilhouette",
    "border_mask",
    "clean_mask",
    "estimate_gain",
    "read_flir_jpeg",
]
