"""The model's image against the hand's pixels: a check of a pose from the model's side.

:func:`model_silhouette` draws the model's solids at a pose in the camera's image; :func:`silhouette_agreement`
compares that image with the hand's pixels (:class:`SilhouetteAgreement`: the IoU and the pixels each has that
the other lacks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handkin.model import HandModel
from handkin.rotations import orthonormal_complement

from .intrinsics import Intrinsics
from .parts import _closed
from .segmentation import HandSegmentation

__all__ = [
    "SilhouetteAgreement",
    "model_silhouette",
    "silhouette_agreement",
]


def model_silhouette(hand: HandModel, q, intrinsics: Intrinsics) -> np.ndarray:
    """The image of the hand model's solids at pose q (camera frame) in a camera of these intrinsics.

    A cylinder's image under a pinhole camera is the convex hull of the images of its two end discs, so each of
    the model's 20 cylinders (:attr:`HandModel.solids`) is drawn as the convex hull of 48 points on each end
    circle (:func:`cv2.projectPoints`, with the camera's distortion; :func:`cv2.fillConvexPoly`). A cylinder
    reaching behind the camera (z < 1 cm) is left out.

    Returns
    -------
    (H, W) bool
    """
    import cv2

    mu, R = hand.segment_frames(q)
    angles = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    circle = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    out = np.zeros((intrinsics.height, intrinsics.width), np.uint8)
    K = intrinsics.camera_matrix
    dist = np.zeros(5) if intrinsics.distortion is None else np.array(intrinsics.distortion)
    for solid in hand.solids:
        Rs = R[solid.segment]
        centre = mu[solid.segment] + Rs @ solid.centre
        axis = Rs @ solid.axis
        rim = solid.radius * circle @ orthonormal_complement(axis).T
        ends = np.concatenate([centre + sign * 0.5 * solid.length * axis + rim for sign in (-1.0, 1.0)])
        if ends[:, 2].min() < 0.01:
            continue
        uv, _ = cv2.projectPoints(ends, np.zeros(3), np.zeros(3), K, dist)
        hull = cv2.convexHull(np.round(uv.reshape(-1, 2)).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)


@dataclass(frozen=True)
class SilhouetteAgreement:
    """How the model's image (:func:`model_silhouette`) and the hand's pixels agree in one frame.

    Attributes
    ----------
    iou : float
        Intersection over union of the two, over the pixels that count (those of the blob that the wrist cut took
        off, forearm or hand, do not).
    overlap, model_only, data_only : (H, W) bool
        Pixels of both; pixels of the model that the camera did not see as hand (a finger longer or thicker than
        the real one, a segment off); pixels of the hand that the model leaves out.
    """

    iou: float
    overlap: np.ndarray
    model_only: np.ndarray
    data_only: np.ndarray


def silhouette_agreement(hand: HandModel, q, segmentation: HandSegmentation,
                         intrinsics: Intrinsics) -> SilhouetteAgreement:
    """The model at pose q against the hand's pixels of a frame (:func:`segment_hand`): the model-to-data check
    that the points' distance to the model (:func:`surface_distance`, data to model only) lacks. The hand's
    pixels are closed over 5 pixels (sensor holes inside the hand are hand, as in :class:`DepthView`)."""
    model = model_silhouette(hand, q, intrinsics)
    data = _closed(segmentation.mask).astype(bool)
    counted = ~(segmentation.blob & ~data)
    model_only, data_only = model & ~data & counted, data & ~model
    union = np.count_nonzero((model | data) & counted)
    iou = np.count_nonzero(model & data) / union if union else 0.0
    return SilhouetteAgreement(float(iou), model & data, model_only, data_only)
