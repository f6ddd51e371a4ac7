"""Finding the hand's pose in a frame without a previous one: the depth estimator, candidate starts, the digit search.

:func:`depth_ecm` is the estimator of the depth path; :func:`initial_pose_from_depth` starts a sequence without
any ground truth (``--init auto``) and re-detects a lost hand; :func:`search_digits` re-fits each finger
straight and curled; :func:`palm_faces_camera` and :func:`palm_roll` read a pose's facing and in-image roll.
"""

from __future__ import annotations

import copy
import logging
import math
import warnings

import numpy as np

from handkin.dimensions import FINGERS
from handkin.io import VoxelImage
from handkin.model import HandModel

from .segmentation import HandSegmentation
from .view import DepthView

__all__ = [
    "DIGIT_CURLS",
    "DIP_COUPLING",
    "LM_ITER",
    "OUTLIER_WEIGHT",
    "POSE_TOL",
    "WRIST_WEIGHT",
    "depth_ecm",
    "initial_pose_from_depth",
    "palm_faces_camera",
    "palm_roll",
    "search_digits",
]

log = logging.getLogger(__name__)


#: Prior of the estimator's uniform outlier component on depth data (wrist left by the cut, flying pixels).
OUTLIER_WEIGHT = 0.05
#: Spread (radians) of the DIP = 2/3 PIP coupling prior on depth data (:class:`estimation.ecm.ECM`
#: ``dip_coupling``): one view shows the distal segments poorly and, without it, their DIPs stick at the -20 deg
#: limit. Of 0.3, 0.1 and 0.05 rad, 0.05 holds the most of the real open palm's fingers straight, and none of
#: them changes the bent fingers' PIPs.
DIP_COUPLING = 0.05
#: Prior of the estimator's wrist component on depth data (:class:`estimation.ecm.ECM` ``wrist_weight``; 0.5 on
#: voxel data): the wrist cut of :func:`segment_hand` leaves little forearm, and 0.5 helps some rendered rows and
#: hurts others.
WRIST_WEIGHT = 0.2
#: Levenberg-Marquardt iterations per M-step of the depth path's fits (:class:`estimation.ecm.ECM` ``lm_iter``;
#: its default is 3). Each iteration evaluates the view's terms and their Jacobian again, and the E-step that
#: follows moves the pose on anyway: on rendered depth video (wave and fold, every frame) one per M-step tracks
#: as well as three in about three quarters of the fit's time (``docs/benchmarks.md``).
LM_ITER = 1
#: The depth path's fits stop once an M-step moves no segment by more than this (metres; :class:`estimation.ecm.ECM`
#: ``pose_tol``, whose default is a 25th of the voxel, 0.16 mm at 4 mm). One view's noisy surface does not hold the
#: pose finer than that, and the previous frame's pose is a close start: on rendered depth video (wave and fold,
#: every frame) 0.6 mm tracks as well (5.85 / 6.52 deg against 5.82 / 6.54) with 4.0 ECM iterations a fit instead
#: of 5.4 (``docs/benchmarks.md``).
POSE_TOL = 0.0006


def palm_faces_camera(hand: HandModel, q) -> bool:
    """True when the palm of pose q (camera frame) faces the camera: the back of the hand (the palm link's +z)
    points away from the camera, along the ray to the palm."""
    o, R = hand.link_placements(q)["palm"]
    return bool(R[:, 2] @ o > 0.0)


def palm_roll(hand: HandModel, q) -> float:
    """In-image-plane angle of the palm's finger direction, degrees in (-180, 180]: the palm link's x axis
    projected on the camera's x-y plane, measured from +x (image right) toward +y (image down)."""
    _, R = hand.segment_frames(q)
    palm_link = R[0] @ hand.component_offsets[0][1].T
    x = palm_link[:, 0]
    return float(np.degrees(np.arctan2(x[1], x[0])))


def depth_ecm(hand: HandModel, **options):
    """The estimator of the depth path: :class:`~estimation.ecm.ECM` with an outlier component
    (:data:`OUTLIER_WEIGHT`), the DIP coupling prior (:data:`DIP_COUPLING`), the depth path's wrist prior
    (:data:`WRIST_WEIGHT`), :data:`LM_ITER` Levenberg-Marquardt iterations per M-step, the stop at
    :data:`POSE_TOL` and the hand's size held (a single view's extent says little about it); ``options`` override
    these or set any other ``ECM`` option."""
    from ..ecm import ECM

    return ECM(hand, **{"outlier_weight": OUTLIER_WEIGHT, "estimate_scale": False, "dip_coupling": DIP_COUPLING,
                        "wrist_weight": WRIST_WEIGHT, "lm_iter": LM_ITER, "pose_tol": POSE_TOL,
                        **options})


def initial_pose_from_depth(hand: HandModel, image: VoxelImage, segmentation: HandSegmentation | None = None, *,
                            ecm=None, rolls: int = 12, starts=(), view: DepthView | None = None,
                            screen_iter: int = 5, keep: int | None = 3) -> np.ndarray:
    """A start pose for the first frame of a depth sequence, without ground truth (``--init auto``).

    The candidates are the reference pose (fingers straight and spread) with its palm normal along the viewing
    ray, both ways (the camera sees the palm or the back of the hand), turned about the ray in ``rolls`` steps,
    placed on the voxels' centroid. When the segmentation found the forearm, the rolls are five turns of
    -40..40 deg about the direction away from it (the fingers point away from the wrist); else, when it found
    finger-wide parts, about their direction (:attr:`HandSegmentation.finger_direction`); else all ``rolls``
    turns. Each is fitted by a short ECM; the one of highest score (log-likelihood minus the ``view``'s cost)
    is returned.

    The candidates are screened (successive halving): each runs ``screen_iter`` ECM iterations, and only the
    ``keep`` best by score are fitted to the end: on rendered frames that is as accurate as fitting every
    candidate to the end, in about 40% of the time.

    Parameters
    ----------
    hand : HandModel
    image : VoxelImage
        The first frame (camera frame).
    segmentation : HandSegmentation, optional
        Its segmentation (palm centre, forearm direction).
    ecm : ECM, optional
        The estimator for the candidates (default ``depth_ecm(hand, max_iter=25)``).
    rolls : int
        Number of in-plane turns tried per facing.
    starts : sequence of (nq,) float
        Further candidates (the tracker passes the previous frame's pose moved onto these voxels).
    view : DepthView, optional
        The frame's free space and silhouette: fitted with the voxels, and part of the score that ranks the
        candidates (log-likelihood minus the view's cost).
    screen_iter : int
        ECM iterations every candidate gets before the cut.
    keep : int or None
        How many candidates are fitted to the end; None fits every one to the end (no screening).

    Returns
    -------
    (nq,) float
    """
    from ..ecm import ConvergenceWarning

    if not (isinstance(screen_iter, int) and screen_iter >= 1):
        raise ValueError(f"screen_iter must be an int >= 1, got {screen_iter!r}")
    if keep is not None and not (isinstance(keep, int) and keep >= 1):
        raise ValueError(f"keep must be None or an int >= 1, got {keep!r}")
    points = image.points
    ecm = ecm or depth_ecm(hand, max_iter=25)
    centroid = points.mean(axis=0)
    ray = centroid / np.linalg.norm(centroid)  # from the camera to the hand
    mu0, _ = hand.segment_frames(hand.neutral())
    w = np.zeros(16)
    for s in hand.solids:
        w[s.segment] += np.pi * s.radius**2 * s.length
    model_centroid = (w / w.sum()) @ mu0  # the neutral hand's centroid in the palm frame
    e1 = np.cross(ray, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ray, e1)
    away = None
    if segmentation is not None:
        away = (-segmentation.forearm_direction if segmentation.forearm_direction is not None
                else segmentation.finger_direction)
    if away is not None:
        base = math.atan2(away @ e2, away @ e1)
        angles = base + np.radians([-40.0, -20.0, 0.0, 20.0, 40.0])
    else:
        angles = np.arange(rolls) * 2 * np.pi / rolls
    candidates = [hand.validate(q) for q in starts]
    for facing in (1.0, -1.0):  # palm normal (+z of the palm, the back of the hand) away from / toward the camera
        for angle in angles:
            x = math.cos(angle) * e1 + math.sin(angle) * e2
            z = facing * (ray - (ray @ x) * x)
            z /= np.linalg.norm(z)
            R = np.column_stack([x, np.cross(z, x), z])
            candidates.append(hand.configuration(position=centroid - R @ model_centroid, rotation=R))
    screen = copy.copy(ecm)  # the same estimator, stopped after screen_iter iterations
    screen.max_iter = screen_iter if keep else ecm.max_iter
    fits = []
    for q in candidates:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            fit = screen.fit(points, q, view=view)
        log.debug("init candidate roll %.0f deg: log-likelihood %.1f, view cost %.1f", palm_roll(hand, q),
                  fit.log_likelihood[-1] if len(fit.log_likelihood) else float("nan"), fit.view_cost)
        if not fit.failed:
            fits.append(fit)
    if keep:  # successive halving: only the best screened candidates are fitted to the end
        fits = sorted(fits, key=lambda f: f.score, reverse=True)[:keep]
        finished = []
        for fit in fits:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                finished.append(ecm.fit(points, fit.q, view=view))
        fits = finished
    fits = [f for f in fits if not f.failed]
    if not fits:
        raise RuntimeError("automatic initialisation failed for every orientation candidate")
    return max(fits, key=lambda f: f.score).q


#: Curl levels :func:`search_digits` tries per finger: MCP and PIP flexion, radians (the DIP follows at 2/3).
DIGIT_CURLS = (0.0, 0.8, 1.4)


def search_digits(hand: HandModel, image: VoxelImage, fit, ecm, *, view: DepthView | None = None,
                  curls=DIGIT_CURLS, fingers=FINGERS):
    """Escape the local optima of single fingers: re-fit with each finger in turn set straight or curled.

    A finger that moved far between two frames (a wave folds a digit by 60 deg in 20 raw frames) is often caught
    lying on a neighbour, at its abduction limit, where the voxels of its neighbour hold it and its own voxels,
    curled in front of the palm, are out of reach. The mixture's likelihood itself ranks such poses right (on the
    synthetic wave the true pose scores about 1,000 higher), so a local search over each finger's curl, MCP
    abduction reset to 0, finds them. Each alternative is a full ECM fit from the changed pose; the one of
    highest score (log-likelihood minus the view's cost) is kept, fingers taken one after another.

    Parameters
    ----------
    hand : HandModel
    image : VoxelImage
    fit : FitResult
        The frame's fit so far.
    ecm : ECM
    view : DepthView, optional
    curls : sequence of float, radians
        MCP and PIP flexion of each alternative; the DIP is set to 2/3 of it.
    fingers : sequence of str

    Returns
    -------
    FitResult
        ``fit`` or a better one.
    """
    best = fit
    for finger in fingers:
        base = best.q
        for curl in curls:
            q = base.copy()
            q[hand.joint_index(f"{finger}_mcp_abduction")] = 0.0
            q[hand.joint_index(f"{finger}_mcp_flexion")] = curl
            q[hand.joint_index(f"{finger}_pip_flexion")] = curl
            q[hand.joint_index(f"{finger}_dip_flexion")] = 2.0 * curl / 3.0
            q = hand.clip_to_limits(q)
            alt = ecm.fit(image, q, q_prior=q, view=view)
            if not alt.failed and alt.score > best.score:
                best = alt
    return best
