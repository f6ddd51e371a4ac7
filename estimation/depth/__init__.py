"""Depth images as input: back-projection, hand segmentation, voxels, initialisation and tracking on real data.

A single depth camera (RealSense, Kinect, ...) gives the visible surface of the hand, not its volume. This package
turns such frames into the project's voxel images so the estimator of the paper runs on them unchanged, and adds
the camera's own terms to the fit and checks of a fit against the frame. **World frame = the camera frame**:
metres, x right, y down, z forward along the optical axis (OpenCV's convention); every pose estimated here is in
that frame. Every public name of the submodules is importable from here.

Submodules, in the order the data flows:

- :mod:`~estimation.depth.exceptions`: :class:`DepthError`, the root of the package's errors, and its subclasses.
- :mod:`~estimation.depth.intrinsics`: the camera's pinhole model and depth unit, read from JSON or the SR305 readme.
- :mod:`~estimation.depth.images`: depth PNGs, a folder's frames in order, back-projection to camera-frame points.
- :mod:`~estimation.depth.segmentation`: the hand's pixels (nearest blob or box, palm, wrist cut), its seen points.
- :mod:`~estimation.depth.parts`: a blob's palm and the forearm cut, and the image filters they use (private).
- :mod:`~estimation.depth.voxels`: the hand as a voxel image with its unseen back filled; a folder as voxel images.
- :mod:`~estimation.depth.view`: :class:`DepthView`, the camera's free space, silhouette and point terms in a fit.
- :mod:`~estimation.depth.frames`: depth images, from a folder or as they come, as the tracker's observations.
- :mod:`~estimation.depth.surface`: the points' distance to the model's solids, the points backing each segment.
- :mod:`~estimation.depth.silhouette`: the model's image against the hand's pixels (IoU).
- :mod:`~estimation.depth.bends`: how far each finger's seen surface bends at the PIP, against the model's.
- :mod:`~estimation.depth.detection`: the depth estimator, start poses without ground truth, the digit search.
- :mod:`~estimation.depth.tracking`: :class:`DepthHooks`, the depth camera's part in the one tracking loop
  (:class:`estimation.tracker.Tracker`); tracking a folder or a stream of depth images; the fingers' length.
- :mod:`~estimation.depth.realsense`: Intel RealSense cameras and ``.bag`` recordings as a source (optional).

Ground truth for all this comes from rendered frames (:func:`estimation.render.render_depth`,
``bench/bench_depth.py``), the real SR305 frames give plausibility checks (``examples/track_real_depth.py``); the
figures behind the defaults are in ``docs/benchmarks.md`` ("Depth on rendered hands", "Real depth").
"""

from .bends import model_surface_bends, surface_bends
from .detection import (
    DIGIT_CURLS,
    DIP_COUPLING,
    OUTLIER_WEIGHT,
    WRIST_WEIGHT,
    depth_ecm,
    initial_pose_from_depth,
    palm_faces_camera,
    palm_roll,
    search_digits,
)
from .exceptions import DepthError, DepthFrameError, IntrinsicsError
from .frames import depth_observation, depth_observations, folder_observations
from .images import backproject, list_depth_images, read_depth_image
from .intrinsics import SR305_INTRINSICS, Intrinsics, load_intrinsics, save_intrinsics
from .realsense import RealSenseSource, realsense_frames
from .segmentation import VIEW_POINTS, HandSegmentation, segment_hand, visible_points
from .silhouette import SilhouetteAgreement, model_silhouette, silhouette_agreement
from .surface import MIN_SUPPORT, SUPPORT_TOLERANCE, nearest_surface, segment_support, surface_distance, unseen_segments
from .tracking import (
    DEPTH_FLAG_BITS,
    FINGER_LENGTH_FACTORS,
    REDETECT_DISTANCE,
    SIZE_FRAMES,
    SURFACE_REFINE,
    DepthHooks,
    fit_finger_lengths,
    stream_depth,
    track_depth_sequence,
)
from .view import POINT_WEIGHT, DepthView
from .voxels import DEFAULT_FILL_BACK, DEFAULT_VOXEL_SIZE, chord_thickness, depth_to_voxels, load_depth_sequence

__all__ = [
    "DEFAULT_FILL_BACK",
    "DEFAULT_VOXEL_SIZE",
    "DEPTH_FLAG_BITS",
    "DIGIT_CURLS",
    "DIP_COUPLING",
    "FINGER_LENGTH_FACTORS",
    "MIN_SUPPORT",
    "OUTLIER_WEIGHT",
    "POINT_WEIGHT",
    "REDETECT_DISTANCE",
    "SIZE_FRAMES",
    "SR305_INTRINSICS",
    "SUPPORT_TOLERANCE",
    "SURFACE_REFINE",
    "VIEW_POINTS",
    "WRIST_WEIGHT",
    "DepthError",
    "DepthFrameError",
    "DepthHooks",
    "DepthView",
    "HandSegmentation",
    "Intrinsics",
    "IntrinsicsError",
    "RealSenseSource",
    "SilhouetteAgreement",
    "backproject",
    "chord_thickness",
    "depth_ecm",
    "depth_observation",
    "depth_observations",
    "depth_to_voxels",
    "fit_finger_lengths",
    "folder_observations",
    "initial_pose_from_depth",
    "list_depth_images",
    "load_depth_sequence",
    "load_intrinsics",
    "model_silhouette",
    "model_surface_bends",
    "nearest_surface",
    "palm_faces_camera",
    "palm_roll",
    "read_depth_image",
    "realsense_frames",
    "save_intrinsics",
    "search_digits",
    "segment_hand",
    "segment_support",
    "silhouette_agreement",
    "stream_depth",
    "surface_bends",
    "surface_distance",
    "track_depth_sequence",
    "unseen_segments",
    "visible_points",
]
