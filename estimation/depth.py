"""Depth images as input: back-projection, hand segmentation, voxels, initialisation and tracking on real data.

A single depth camera (RealSense, Kinect, ...) gives the visible surface of the hand, not its volume. This module
turns such frames into the project's voxel images so the estimator of the paper runs on them unchanged:

1. :func:`read_depth_image` reads a 16-bit depth PNG; :class:`Intrinsics` (:func:`load_intrinsics`) holds the
   pinhole model, the depth unit and optional OpenCV distortion.
2. :func:`backproject` lifts pixels to 3D points. **World frame = the camera frame**: metres, x right, y down,
   z forward along the optical axis (OpenCV's convention); every pose estimated here is in that frame.
3. :func:`segment_hand` keeps the hand: the nearest blob (connected components of the depth image, split at
   depth discontinuities), or a box in metres the user gives; then the palm is found as the widest part of the
   blob (maximum of the distance transform) and the forearm, when visible, is cut off at the wrist.
4. :func:`depth_to_voxels` puts the hand's points on a voxel lattice (:class:`handkin.io.VoxelImage`).

**The missing back side.** The estimator models each segment as a *solid* (a Gaussian with the second moments
of a filled cylinder, fitted to voxels that fill the volume, as shape-from-silhouette gives). A single view sees
only the front half of each finger and the front face of the palm; fitted to that shell, every component is
pulled toward the camera by about a radius and the palm flattens onto the surface. ``depth_to_voxels`` therefore
extrudes every surface point away from the camera along its viewing ray, so that the voxel set approximates the
solid. By default (``fill="chord"``) each pixel is extruded by the chord of a round section through it: a part
of the hand ``2 r`` wide in the image, seen at ``d`` from its outline, is ``2 sqrt(d (2 r - d))`` thick there (a
finger's full diameter along its middle, less toward its outline), at most ``fill_back`` (default
:data:`DEFAULT_FILL_BACK`, the palm's thickness). ``d`` is the distance transform of the hand's pixels, cut at
depth steps so that a digit in front of the palm has its own outline, and ``r`` its local maximum. A constant
extrusion (``fill="constant"``) fills a finger's edges as deep as its middle, which drags the components away
from the camera and, behind a digit curled in front of the palm, invents volume between them: on rendered frames
it loses more frames than the chord. ``fill_back=0`` keeps the bare surface.

5. :func:`initial_pose_from_depth` starts a sequence without any ground truth (``--init auto``), and
   :func:`track_depth_sequence` tracks a folder of depth images: per frame a re-detection (fresh candidates
   against the previous pose), the fit, and :func:`search_digits`, which re-fits each finger straight and curled.
6. :func:`surface_distance` measures how well a pose explains the real points: the distance of each point to
   the model's solids (cylinders), metres.
7. :class:`DepthView` adds the camera's free space and silhouette to the fit (``free_space=True``, the default).
8. :func:`silhouette_agreement` checks a pose the other way round: the model's image (:func:`model_silhouette`)
   against the hand's pixels, as an IoU and the pixels each has that the other lacks.
9. :func:`surface_bends` checks a fit's flexion without its word for it: how far each finger's seen surface bends
   at the PIP, to compare with the model's own (:func:`model_surface_bends`).

Ground truth for all this comes from rendered frames (:func:`estimation.rig.render_depth`,
``bench/bench_depth.py``), the real SR305 frames give plausibility checks (``examples/track_real_depth.py``); the
figures behind this module's defaults are in ``docs/benchmarks.md`` ("Depth on rendered hands", "Real depth").

Frames that cannot be used (no valid pixel, no hand, hand outside the user's box) raise
:class:`DepthFrameError`; :func:`load_depth_sequence` and :func:`track_depth_sequence` catch it per frame,
log a warning and flag the frame (``None`` image, the previous pose kept) instead of stopping the sequence. A
bad intrinsics file or a folder without depth images raises :class:`DepthError` (a ``ValueError``).
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import re
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handkin.dimensions import FINGERS, HandDimensions
from handkin.io import PoseTrack, VoxelImage
from handkin.model import HandModel
from handkin.rotations import orthonormal_complement
from handkin.voxelize import unique_keys

__all__ = [
    "DEFAULT_FILL_BACK",
    "DEFAULT_VOXEL_SIZE",
    "DEPTH_FLAG_BITS",
    "SR305_INTRINSICS",
    "DepthError",
    "DepthFrameError",
    "DepthView",
    "HandSegmentation",
    "Intrinsics",
    "IntrinsicsError",
    "SilhouetteAgreement",
    "backproject",
    "chord_thickness",
    "depth_ecm",
    "depth_to_voxels",
    "fit_finger_lengths",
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
    "save_intrinsics",
    "search_digits",
    "segment_hand",
    "segment_support",
    "silhouette_agreement",
    "surface_bends",
    "surface_distance",
    "track_depth_sequence",
    "unseen_segments",
    "visible_points",
]

log = logging.getLogger(__name__)

#: Voxel edge used for depth input, metres.
DEFAULT_VOXEL_SIZE = 0.004
#: Largest thickness by which a visible surface point is extruded away from the camera, metres: about the palm's
#: thickness (see the module docstring).
DEFAULT_FILL_BACK = 0.022
#: Half-width, metres, of the window in which :func:`chord_thickness` takes the local half-width of the hand's
#: parts: 1.5 finger radii, so that a finger's pixels find the ridge along its middle.
_RIDGE_WINDOW = 0.0135
#: Depth step, metres, at which :func:`chord_thickness` separates parts (a digit in front of the palm).
_PART_STEP = 0.008
#: Flag bits this module adds to a tracking result's ``flags`` (beside :data:`estimation.tracker.FLAG_BITS`).
DEPTH_FLAG_BITS = {"no-hand": 32}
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
#: :func:`track_depth_sequence` ``redetect="on-failure"``: a fit from the previous pose whose visible points lie
#: further than this from the model's surface on average (metres) is re-detected. Good fits measure 1.4-3.6 mm
#: (rendered frames and the SR305 set).
REDETECT_DISTANCE = 0.004
#: Weight of :class:`DepthView`'s data-to-model term (each visible point on the model's surface), against its
#: free-space and silhouette terms at the same sigma, in every fit of a frame. Off by default: it helps a palm
#: facing the camera and hurts a back facing it (where curled fingers are hidden), and a frame takes 1.6-1.9 times
#: as long; :data:`SURFACE_REFINE` takes most of the gain.
POINT_WEIGHT = 0.0
#: :func:`track_depth_sequence` ``surface_refine``: the term's weight in one last fit of each frame whose palm
#: faces the camera (the side whose shape the model's cylinders follow; the rendered hand's domed back and the
#: curled fingers hidden behind it are where the term hurts).
SURFACE_REFINE = 1.0
#: How many of the hand's visible points :meth:`DepthView.from_segmentation` keeps for that term.
VIEW_POINTS = 1500

_DEPTH_SUFFIXES = (".png",)


class DepthError(ValueError):
    """Depth input that cannot be used: a bad intrinsics file, an unreadable image, an empty folder."""


class IntrinsicsError(DepthError):
    """An intrinsics file that is missing, malformed or holds impossible values."""


class DepthFrameError(DepthError):
    """One frame without a usable hand: no valid depth pixel, no blob large enough, or the hand outside the box.

    Sequence functions catch it per frame and flag the frame instead of stopping.

    Attributes
    ----------
    reason : str
        "no-valid-pixels", "no-hand" or "outside-box".
    path : str or None
        The frame's file, when known.
    """

    def __init__(self, message: str, *, reason: str, path: str | os.PathLike | None = None):
        self.reason = reason
        self.path = None if path is None else str(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


# ----------------------------------------------------------------------------------------------------------
# intrinsics
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera and its depth unit.

    Parameters
    ----------
    fx, fy : float, pixels
        Focal lengths.
    cx, cy : float, pixels
        Principal point (OpenCV convention: the centre of the top-left pixel is (0, 0)).
    width, height : int, pixels
        Image size; depth images of another size are refused.
    depth_scale : float, metres per depth unit
        E.g. 0.001 for millimetre PNGs, 0.000125 for the SR305's 1/8 mm.
    distortion : tuple of float, optional
        OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); None or all zero for none.

    Raises
    ------
    IntrinsicsError
        A value that is not a positive finite number (focal lengths, size, depth scale) or a distortion vector
        of a length OpenCV does not take.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_scale: float
    distortion: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("fx", "fy", "depth_scale"):
            value = _number(getattr(self, name), name)
            if value <= 0:
                raise IntrinsicsError(f"{name} must be a positive finite number, got {value!r}")
            set_(self, name, value)
        for name in ("cx", "cy"):
            set_(self, name, _number(getattr(self, name), name))
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise IntrinsicsError(f"{name} must be a positive int (pixels), got {value!r}")
            set_(self, name, int(value))
        if self.distortion is not None:
            try:
                dist = tuple(float(v) for v in self.distortion)
            except (TypeError, ValueError) as exc:
                raise IntrinsicsError(f"distortion must be a list of numbers, got {self.distortion!r}") from exc
            if len(dist) not in (4, 5, 8, 12, 14) or not all(math.isfinite(v) for v in dist):
                raise IntrinsicsError(
                    f"distortion must be 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {len(dist)}: {dist}")
            set_(self, "distortion", dist if any(dist) else None)

    @property
    def camera_matrix(self) -> np.ndarray:
        """(3, 3) float, the OpenCV camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """The JSON form read by :func:`load_intrinsics`."""
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
               "height": self.height, "depth_scale": self.depth_scale}
        if self.distortion is not None:
            out["distortion"] = list(self.distortion)
        return out


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise IntrinsicsError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise IntrinsicsError(f"{name} must be finite, got {value!r}")
    return value


_JSON_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")
_JSON_ALIASES = {"ppx": "cx", "ppy": "cy", "coeffs": "distortion"}  # librealsense's rs2_intrinsics names


#: The Intel RealSense SR305 intrinsics of the real recordings in ``../shared/data/sr305_hand_depth`` (their
#: ``readme.txt``, 1/8 mm depth units): the camera that ``bench/bench_depth.py`` and the tests render their
#: SR305-like frames with.
SR305_INTRINSICS = Intrinsics(fx=476.007, fy=476.007, cx=313.683, cy=242.755, width=640, height=480,
                              depth_scale=0.000125)


def save_intrinsics(path: str | os.PathLike, intrinsics: Intrinsics) -> None:
    """Write intrinsics as the JSON file :func:`load_intrinsics` reads."""
    from handkin.io import atomic_write

    atomic_write(path, json.dumps(intrinsics.to_dict(), indent=2) + "\n")


def load_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """Read camera intrinsics from a JSON file or from the SR305 dataset's ``readme.txt``.

    The JSON format is one object::

        {"fx": 476.007, "fy": 476.007, "cx": 313.683, "cy": 242.755,
         "width": 640, "height": 480, "depth_scale": 0.000125,
         "distortion": [k1, k2, p1, p2, k3]}

    focal lengths and principal point in pixels, ``depth_scale`` in metres per depth unit, ``distortion``
    optional (OpenCV order). librealsense's names ``ppx``, ``ppy`` and ``coeffs`` are accepted for ``cx``,
    ``cy`` and ``distortion``.

    Any other file is read as the text format of the SR305 hand dataset's ``readme.txt``: lines
    ``principal point = (313.683, 242.755)``, ``focal length = 476.007`` (fx = fy), ``depth unit = 0.125 mm``
    (``mm``, ``m`` or ``um``) and the resolution written ``640x480`` (or with a multiplication sign).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Intrinsics

    Raises
    ------
    IntrinsicsError
        The file is missing or unreadable, not valid JSON (for ``.json``), lacks a key, or holds a value that
        is not a positive finite number; the message names the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"{path}: intrinsics file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise IntrinsicsError(f"{path}: cannot read the intrinsics file ({exc})") from exc
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise IntrinsicsError(f"{path}: not valid JSON ({exc})") from exc
        if not isinstance(data, dict):
            raise IntrinsicsError(f"{path}: must hold a JSON object with keys {', '.join(_JSON_KEYS)}")
        data = {_JSON_ALIASES.get(k, k): v for k, v in data.items()}
        missing = [k for k in _JSON_KEYS if k not in data]
        if missing:
            raise IntrinsicsError(f"{path}: missing key(s) {', '.join(missing)} (required: {', '.join(_JSON_KEYS)}"
                                  "; optional: distortion)")
        fields = {k: data[k] for k in _JSON_KEYS}
        fields["distortion"] = data.get("distortion")
    else:
        fields = _parse_readme(text, path)
    try:
        return Intrinsics(**fields)
    except IntrinsicsError as exc:
        raise IntrinsicsError(f"{path}: {exc}") from None


_NUM = r"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"
_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}


def _parse_readme(text: str, path: Path) -> dict:
    pp = re.search(rf"principal\s+point\s*[=:]\s*\(?\s*({_NUM})\s*,\s*({_NUM})", text, re.I)
    fl = re.search(rf"focal\s+length\s*[=:]\s*\(?\s*({_NUM})(?:\s*,\s*({_NUM}))?", text, re.I)
    du = re.search(rf"depth\s+unit\s*[=:]\s*({_NUM})\s*(mm|um|µm|m)\b", text, re.I)
    res = re.search(r"(\d{2,5})\s*[x×X*]\s*(\d{2,5})", text)
    missing = [name for name, m in (("principal point", pp), ("focal length", fl), ("depth unit", du),
                                    ("resolution (e.g. 640x480)", res)) if m is None]
    if missing:
        raise IntrinsicsError(f"{path}: not a JSON intrinsics file, and as a text file it lacks "
                              f"{', '.join(missing)} (see load_intrinsics for the formats)")
    fx = float(fl.group(1))
    fy = float(fl.group(2)) if fl.group(2) else fx
    return {"fx": fx, "fy": fy, "cx": float(pp.group(1)), "cy": float(pp.group(2)), "width": int(res.group(1)),
            "height": int(res.group(2)), "depth_scale": float(du.group(1)) * _UNITS[du.group(2).lower()],
            "distortion": None}


# ----------------------------------------------------------------------------------------------------------
# depth images and back-projection
# ----------------------------------------------------------------------------------------------------------


def read_depth_image(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel 16-bit depth PNG (``cv2.IMREAD_UNCHANGED``), raw units (0 = no data).

    Returns
    -------
    (H, W) uint16

    Raises
    ------
    DepthError
        The file is missing or not a readable single-channel 16-bit image.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DepthError(f"{path}: depth image not found")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise DepthError(f"{path}: not a readable image")
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise DepthError(f"{path}: a depth image must be single-channel 16-bit, got shape {depth.shape} "
                         f"dtype {depth.dtype}")
    return depth


def _depth_metres(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(H, W) float depth in metres, 0 where there is no data; checked against the intrinsics."""
    if not isinstance(intrinsics, Intrinsics):
        raise TypeError(f"intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype.kind not in "uif":
        raise DepthError(f"depth must be an (H, W) image of numbers, got shape {depth.shape} dtype {depth.dtype}")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise DepthError(f"depth image is {depth.shape[1]}x{depth.shape[0]} but the intrinsics are for "
                         f"{intrinsics.width}x{intrinsics.height} (wrong intrinsics file?)")
    z = depth.astype(np.float64) * intrinsics.depth_scale
    z[~np.isfinite(z) | (z <= 0)] = 0.0
    return z


def _rays(u: np.ndarray, v: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates (x/z, y/z) of pixels (u, v), undistorted with OpenCV when needed."""
    if intrinsics.distortion is None:
        return (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy
    import cv2

    pixels = np.stack([u, v], axis=-1).astype(np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)  # the default 5 iterations are coarse
    norm = cv2.undistortPoints(pixels, intrinsics.camera_matrix, np.array(intrinsics.distortion),
                               criteria=criteria).reshape(-1, 2)
    return norm[:, 0], norm[:, 1]


def backproject(depth: np.ndarray, intrinsics: Intrinsics, *, mask: np.ndarray | None = None) -> np.ndarray:
    """3D points of the valid pixels of a depth image, in the camera frame.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units (``intrinsics.depth_scale`` metres each); 0 = no data.
    intrinsics : Intrinsics
    mask : (H, W) bool, optional
        Only these pixels (and only where the depth is valid).

    Returns
    -------
    (N, 3) float, metres
        Camera frame: x right, y down, z forward; rows in row-major pixel order. N may be 0.

    Raises
    ------
    DepthError
        The image size differs from the intrinsics'.
    """
    z = _depth_metres(depth, intrinsics)
    valid = z > 0
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != z.shape:
            raise DepthError(f"mask must be {z.shape} bool like the depth image, got {mask.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    return _lift(u, v, z[v, u], intrinsics)


def _lift(u: np.ndarray, v: np.ndarray, z: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    x, y = _rays(u.astype(np.float64), v.astype(np.float64), intrinsics)
    return np.column_stack([x * z, y * z, z])


# ----------------------------------------------------------------------------------------------------------
# segmentation
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandSegmentation:
    """The hand's pixels in a depth image.

    Attributes
    ----------
    mask : (H, W) bool
        The hand (forearm cut off).
    blob : (H, W) bool
        The blob the hand was taken from (with the forearm, before the wrist cut).
    palm_centre : (3,) float, metres
        Camera-frame point at the centre of the palm (the widest part of the blob).
    palm_radius : float, metres
        Radius of the largest disc inside the blob around ``palm_centre`` (about half the palm's width).
    forearm_direction : (3,) float or None
        Unit vector from the palm centre toward the forearm, when the forearm is visible.
    depth : (H, W) float or None, metres
        The frame's depth (0 = no data), for :class:`DepthView`.
    finger_direction : (3,) float or None
        Unit vector from the palm centre toward the digits (the mean direction of the hand's finger-wide parts),
        when any are seen.
    """

    mask: np.ndarray
    blob: np.ndarray
    palm_centre: np.ndarray
    palm_radius: float
    forearm_direction: np.ndarray | None
    depth: np.ndarray | None = None
    finger_direction: np.ndarray | None = None


def _far_side_of_jumps(z: np.ndarray, jump: float) -> np.ndarray:
    """Pixels more than ``jump`` metres behind a valid 4-neighbour (the far side of a depth edge)."""
    valid = z > 0
    far = np.zeros_like(valid)
    h, w = z.shape
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        src = (slice(max(dy, 0), h + min(dy, 0)), slice(max(dx, 0), w + min(dx, 0)))
        dst = (slice(max(-dy, 0), h + min(-dy, 0)), slice(max(-dx, 0), w + min(-dx, 0)))
        nb = np.zeros_like(z)
        nb[dst] = z[src]
        far |= valid & (nb > 0) & (z - nb > jump)
    return far


def segment_hand(depth: np.ndarray, intrinsics: Intrinsics, *, box=None, jump: float = 0.03,
                 min_area: float = 0.004, palm_band: tuple[float, float] = (0.12, 0.09), reach: float = 0.17,
                 palm_radius_range: tuple[float, float] = (0.025, 0.06), min_finger_area: float = 0.001,
                 cut_forearm: bool = True) -> HandSegmentation:
    """Find the hand in a depth image: the nearest blob (or what lies in a box), the forearm cut at the wrist.

    1. Candidate pixels: the valid ones, or with ``box`` those whose 3D point lies in the box.
    2. Blobs: 4-connected components of the candidates after removing the far side of every depth jump
       larger than ``jump`` (so a hand in front of the body is its own blob); blobs whose metric area (the sum
       of the pixels' footprints, (z/f)^2 each) is below ``min_area`` are noise. So is a blob with a place more
       than 2 cm wider (in inscribed radius) than ``palm_radius_range`` allows within 4 cm of its palm-wide place
       (:func:`_find_palm`): a wall or the body, whose palm-wide places are a band along its edge. The blob whose
       nearest percentile is closest to the camera is the hand (without a box).
    3. Palm: the maximum of the distance transform of the blob's pixels not far behind its nearest part
       (the palm is the widest part of hand and forearm); the hand is then the blob's pixels within
       ``palm_band`` = (in front, behind) metres of the palm's depth and within ``reach`` metres of its centre,
       connected to it, together with the valid pixels in that band less than 3 cm behind the palm (digits
       curled toward the camera, which their own depth jump cuts off from the blob).
    4. Wrist cut (``cut_forearm``): parts wider than a finger outside 1.4 palm radii from the palm centre are
       the forearm; everything beyond one palm radius from the centre in the forearm's direction is removed.

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units.
    intrinsics : Intrinsics
    box : (2, 3) float, metres, optional
        Camera-frame corners (min, max) of a box that holds the hand.
    jump : float, metres
    min_area : float, m^2
    palm_band : (float, float), metres
    reach : float, metres
    cut_forearm : bool

    Returns
    -------
    HandSegmentation

    Raises
    ------
    DepthFrameError
        ``reason`` "no-valid-pixels" (an empty depth image), "outside-box" (no valid point in ``box``) or
        "no-hand" (no blob of a hand's size).
    DepthError
        The image does not match the intrinsics, or ``box`` is malformed.
    """
    import cv2

    z = _depth_metres(depth, intrinsics)
    valid = z > 0
    if not valid.any():
        raise DepthFrameError("the depth image has no valid pixels (all zero)", reason="no-valid-pixels")
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    vv, uu = np.nonzero(valid)
    points = _lift(uu, vv, z[vv, uu], intrinsics)
    xyz = np.zeros(z.shape + (3,))
    xyz[vv, uu] = points
    candidates = valid.copy()
    if box is not None:
        box = np.asarray(box, dtype=float)
        if box.shape != (2, 3) or not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
            raise DepthError(f"box must be (2, 3) float metres, rows (min, max) with min < max, got {box.tolist()}")
        inside = np.all((points >= box[0]) & (points <= box[1]), axis=1)
        candidates[vv[~inside], uu[~inside]] = False
        if not candidates.any():
            lo, hi = points.min(axis=0), points.max(axis=0)
            raise DepthFrameError(
                f"no valid point lies in the box {np.round(box, 3).tolist()} m (the depth data spans "
                f"{np.round(lo, 3).tolist()} to {np.round(hi, 3).tolist()} m): the hand is outside the box",
                reason="outside-box")
    grid = (candidates & ~_far_side_of_jumps(z, jump)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grid, connectivity=4)
    footprint = (z / f) ** 2
    areas = np.bincount(labels.ravel(), weights=footprint.ravel(), minlength=n)
    blobs = []  # (has fingers, nearest depth, label, palm)
    widest = []  # of the hand-sized blobs without a palm
    for i in range(1, n):
        if areas[i] < min_area:
            continue
        zs = np.sort(z[labels == i])
        palm = _find_palm(labels == i, z, f, footprint, palm_radius_range)
        if palm[5] > palm_radius_range[1] + _WIDER_THAN_A_PALM:
            widest.append(palm[5])  # its palm-wide places are a band along the edge of something wider
            continue
        blobs.append((palm[3] < min_finger_area, float(zs[min(len(zs) - 1, 100)]), i, palm[:5]))
    where = " in the box" if box is not None else ""
    if not blobs and widest:
        raise DepthFrameError(
            f"no blob{where} has a palm: next to each one's palm-wide place (at most "
            f"{palm_radius_range[1] * 100:g} cm in radius) lies a place over "
            f"{(palm_radius_range[1] + _WIDER_THAN_A_PALM) * 100:g} cm in radius (the least "
            f"{min(widest) * 100:.3g} cm): a wall or the body, not a hand", reason="no-hand")
    if not blobs:
        raise DepthFrameError(
            f"no blob of a hand's size (>= {min_area * 1e4:.0f} cm^2; the largest is "
            f"{areas[1:].max(initial=0) * 1e4:.1f} cm^2)" + where, reason="no-hand")
    # The nearest blob with fingers (thin parts around a palm-sized place); the nearest one if none has.
    _, _, best, (pv, pu, palm_radius, _, thin) = min(blobs, key=lambda b: b[:3])
    blob = labels == best
    window = (slice(max(pv - 4, 0), pv + 5), slice(max(pu - 4, 0), pu + 5))
    palm_z = float(np.median(z[window][blob[window]]))
    centre = xyz[pv, pu] * (palm_z / z[pv, pu])
    band = (z > palm_z - palm_band[0]) & (z < palm_z + palm_band[1]) & (np.linalg.norm(xyz - centre, axis=-1) < reach)
    # Digits curled toward the camera are cut off from the blob by their own depth jump; the valid pixels in front
    # of the palm (or barely behind it, like the palm's far-side ring around such a digit) join them back.
    hand = _component_at(band & (blob | (candidates & (z < palm_z + 0.03))), pv, pu)

    forearm = None
    if cut_forearm:
        hand, forearm = _cut_forearm(hand, xyz, z, f, centre, palm_radius, blob, reach)
    if np.sum(footprint[hand]) < 0.5 * min_area:
        raise DepthFrameError(f"the hand blob is too small after the wrist cut ({np.sum(footprint[hand]) * 1e4:.1f}"
                              " cm^2)", reason="no-hand")
    # Where the digits point: the mean direction, from the palm centre, of the hand's thin (finger-wide) pixels
    # beyond the palm, each digit counted by its area. The thumb pulls it by about 15 deg toward its side.
    fingers = None
    digits = hand & thin
    offset = xyz[digits] - centre
    if np.sum(footprint[digits]) >= min_finger_area and len(offset):
        unit = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-9)
        mean = (footprint[digits][:, None] * unit).sum(axis=0)
        if np.linalg.norm(mean) > 1e-9:
            fingers = mean / np.linalg.norm(mean)
    if forearm is None and fingers is not None and cut_forearm:
        # No forearm wide enough to see (it leaves the view or recedes along the ray): cut what lies beyond the
        # wrist, opposite the digits, 1.25 palm radii from the palm centre (the thumb's base is within one).
        hand = _component_at(hand & ~((xyz - centre) @ -fingers > 1.25 * palm_radius), pv, pu)
    return HandSegmentation(hand, blob, centre, palm_radius, forearm, z, fingers)


#: :func:`segment_hand`: a blob with a place this much wider than the largest palm (metres of inscribed radius)
#: within 4 cm of its palm-wide place is a wall or the body: a palm is the widest place about it. (From the
#: corner of a wall's palm-wide band, 4 cm inward reaches 2.8 cm wider.)
_WIDER_THAN_A_PALM = 0.02


def _find_palm(blob, z, f, footprint, palm_radius_range):
    """(row, col, radius m, finger area m^2, thin-parts mask, widest m) of the palm-like place of a blob: a place
    as wide as a palm with the most thin (finger-like) area within 12 cm; the nearest or widest place alone fails
    when an arm joins the hand to the body. ``widest`` is the largest inscribed radius within 4 cm of it: about the
    palm's own for a hand, more for a wall or the body, whose palm-wide places are only a band along their edge.
    (A blob that fills the whole image has no edge at all: every radius is OpenCV's "infinite".)"""
    import cv2

    px = f / float(np.median(z[blob]))  # pixels per metre at the blob's depth
    dist = cv2.distanceTransform(_closed(blob), cv2.DIST_L2, 5) * (z / f)
    dist[~blob] = 0.0
    r_open = max(1, int(round(0.015 * px)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_open + 1, 2 * r_open + 1))
    thin = blob & ~cv2.morphologyEx(_closed(blob), cv2.MORPH_OPEN, disc).astype(bool)
    n_thin, thin_labels = cv2.connectedComponents(thin.astype(np.uint8), connectivity=8)
    thin_area = np.bincount(thin_labels.ravel(), weights=footprint.ravel(), minlength=n_thin)
    thin_area[0] = 0.0
    thin = (thin_area >= 3e-4)[thin_labels]  # fingers are >= 3 cm^2; ragged edges of the body are smaller
    r_ring = max(2, int(round(0.12 * px)))
    ring = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_ring + 1, 2 * r_ring + 1)).astype(np.float32)
    score = cv2.filter2D(np.where(thin, footprint, 0.0).astype(np.float32), -1, ring,
                         borderType=cv2.BORDER_CONSTANT)
    lo_r, hi_r = palm_radius_range
    palm_like = (dist >= lo_r) & (dist <= hi_r)
    if not palm_like.any():
        palm_like = dist >= min(lo_r, float(dist.max()))
    score = np.where(palm_like, score + 1e-6 * dist, -1.0)  # dist breaks ties toward the centre
    pv, pu = np.unravel_index(int(np.argmax(score)), score.shape)
    fingers = float(score[pv, pu])
    rows, cols = np.ogrid[:z.shape[0], :z.shape[1]]
    near = (rows - pv) ** 2 + (cols - pu) ** 2
    local = np.where(palm_like & (near < (0.03 * px) ** 2), dist, 0.0)
    widest = float(np.max(np.where(near < (0.04 * px) ** 2, dist, 0.0)))  # a palm is the widest place about it
    pv, pu = np.unravel_index(int(np.argmax(local)), local.shape)
    return int(pv), int(pu), float(dist[pv, pu]), fingers, thin, widest


def _component_at(mask: np.ndarray, row: int, col: int) -> np.ndarray:
    """The 4-connected component of ``mask`` holding pixel (row, col); ``mask`` itself when that pixel is off."""
    import cv2

    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    return labels == labels[row, col] if labels[row, col] > 0 else mask


def _closed(mask: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))


def _cut_forearm(hand, xyz, z, f, centre, palm_radius, blob, reach: float, finger_halfwidth: float = 0.014):
    """Remove the forearm: the part wider than a finger beyond 1.4 palm radii, cut one radius from the centre.

    Four fingers held together (or curled side by side) are as wide as a forearm; what tells them apart is
    length. The wide part is the forearm only if, in the whole ``blob``, it runs on beyond ``reach`` from the palm
    centre (toward the elbow, the body) or out of the image; the digits end within it."""
    import cv2

    dist = cv2.distanceTransform(_closed(hand), cv2.DIST_L2, 5) * (z / f)
    offset = xyz - centre
    r = np.linalg.norm(offset, axis=-1)
    thick = hand & (dist > finger_halfwidth) & (r > 1.4 * palm_radius)
    if not thick.any():
        return hand, None
    n, labels, stats, _ = cv2.connectedComponentsWithStats(thick.astype(np.uint8), connectivity=8)
    i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    arm = labels == i
    if np.sum((z[arm] / f) ** 2) < 5e-4:  # under 5 cm^2: a thick thumb or noise, not a forearm
        return hand, None
    wide = blob & (cv2.distanceTransform(_closed(blob), cv2.DIST_L2, 5) * (z / f) > finger_halfwidth)
    _, wide_labels = cv2.connectedComponents(wide.astype(np.uint8), connectivity=8)
    part = np.isin(wide_labels, np.unique(wide_labels[arm & wide]))
    part &= wide_labels > 0
    border = part[0].any() or part[-1].any() or part[:, 0].any() or part[:, -1].any()
    if not border and r[part].max(initial=0.0) < reach:
        return hand, None  # the digits side by side, not an arm
    direction = offset[arm].mean(axis=0)
    direction /= np.linalg.norm(direction)
    return hand & (offset @ direction < palm_radius), direction


# ----------------------------------------------------------------------------------------------------------
# the camera's view: free space and silhouette
# ----------------------------------------------------------------------------------------------------------


class DepthView:
    """What one depth camera says about where the hand is *not*: the model-to-data terms of a depth fit.

    The voxels (:func:`depth_to_voxels`) tell the estimator where the hand is; the mixture is blind to the empty
    space around them. One view leaves that space open in front of the surface: a finger bent toward the camera,
    or lying beside the hand's pixels, explains nearly the same voxels as the straight finger it is, and stray
    points in front of the surface pull it there. The camera has seen through that space, so a model there
    contradicts the data. This class turns that into penalties on points along the model's axes,
    the two model-to-data terms of articulated ICP on depth data (Tagliasacchi et al. 2015, "Robust
    articulated-ICP for real-time hand tracking", SGP; their 2D silhouette term and a free-space form of their
    depth term):

    * **free space**: a segment whose front (its axis point moved a radius toward the camera) lies more than
      ``margin`` in front of the observed depth at its pixel costs ``(violation / sigma)^2 / 2``;
    * **silhouette**: an axis point that projects outside the hand's pixels costs ``(d / sigma)^2 / 2`` for its
      metric distance ``d`` to the nearest hand pixel (distance transform x depth / focal length);
    * **surface points** (data-to-model, with ``points``): each visible point of the hand costs
      ``point_weight (d / sigma)^2 / 2`` for its distance ``d`` to the model's surface along the normal at its
      nearest surface point (:meth:`point_residuals`, point-to-plane ICP), on the surfaces that face the camera
      (:meth:`correspondences`). The voxels stand in for this term, but their back side is a guess (the chord
      fill); this one holds the model to what the camera saw. The estimator matches the points to the model in
      its E-step and holds the matches through the M-step. Off by default (:data:`POINT_WEIGHT`, its figures).

    A segment *behind* the observed surface is occluded, not wrong, and costs nothing. Both costs turn from
    quadratic to linear beyond ``robust`` sigmas (Huber), so that one segment far off, at a start pose or over a
    wrong depth reading, does not outweigh the rest of the fit. The hand's pixels (:meth:`from_segmentation`)
    are the hand with the forearm near it: the blob's pixels within ``band`` of the hand's depths, without the
    body behind; they are closed over 5 pixels so that sensor holes inside the hand do not count as free space.
    Projection and its Jacobian are OpenCV's (:func:`cv2.projectPoints`, with the camera's distortion); the
    penalties themselves are written here, no library provides them.

    :class:`estimation.ecm.ECM` adds these residuals to its joint-space M-step (``fit(..., view=...)``) and
    reports their cost as ``FitResult.view_cost``; :func:`initial_pose_from_depth` ranks its candidates by
    log-likelihood minus that cost. :func:`track_depth_sequence` uses it by default (``free_space``): on rendered
    frames it helps most where the back of the hand faces the camera.

    Parameters
    ----------
    depth : (H, W) float, metres
        The frame's depth, 0 = no data.
    mask : (H, W) bool
        The hand's pixels (with the forearm).
    intrinsics : Intrinsics
    sigma : float, metres
        Spread of both penalties.
    margin : float, metres
        Free-space tolerance (sensor noise, the model's round sections against a real finger's flatter ones).
    robust : float
        Huber threshold in sigmas.
    points : (N, 3) float, metres, optional
        The hand's visible surface points (camera frame) for the data-to-model term, see :meth:`point_residuals`;
        :meth:`from_segmentation` gives those of the hand's pixels, without the forearm.
    point_weight : float
        That term's weight, relative to the others at the same ``sigma``; 0 turns it off.
    """

    def __init__(self, depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, *, sigma: float = 0.003,
                 margin: float = 0.004, robust: float = 3.0, points: np.ndarray | None = None,
                 point_weight: float = POINT_WEIGHT):
        import cv2

        depth = np.asarray(depth, dtype=float)
        mask = np.asarray(mask, dtype=bool)
        if depth.shape != (intrinsics.height, intrinsics.width) or mask.shape != depth.shape:
            raise DepthError(f"depth {depth.shape} and mask {mask.shape} must both be the intrinsics' "
                             f"{(intrinsics.height, intrinsics.width)}")
        if not (sigma > 0 and margin >= 0 and robust > 0):
            raise ValueError(f"sigma and robust must be > 0 and margin >= 0, got {sigma!r}, {robust!r}, {margin!r}")
        self.intrinsics, self.sigma, self.margin, self.robust = intrinsics, float(sigma), float(margin), float(robust)
        self._set_points(points, point_weight)
        hand = _closed(mask).astype(bool)
        self._front = np.where(hand & (depth > 0), depth, np.inf)  # observed depth of the hand's pixels
        self._dt = cv2.distanceTransform((~hand).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
        self._dt_du = cv2.Sobel(self._dt, cv2.CV_64F, 1, 0, ksize=3) / 8.0
        self._dt_dv = cv2.Sobel(self._dt, cv2.CV_64F, 0, 1, ksize=3) / 8.0
        self._K = intrinsics.camera_matrix
        self._dist = np.zeros(5) if intrinsics.distortion is None else np.array(intrinsics.distortion)
        self._f = 0.5 * (intrinsics.fx + intrinsics.fy)

    @classmethod
    def from_segmentation(cls, segmentation: HandSegmentation, intrinsics: Intrinsics, *, band: float = 0.05,
                          max_points: int = VIEW_POINTS, **kwargs) -> DepthView:
        """The view of a segmented frame (:func:`segment_hand` keeps the frame's depth for this): the hand's
        pixels and those of its blob within ``band`` metres of the hand's depth range (the forearm near the
        wrist, not the body the arm leads to); for the data-to-model term, at most ``max_points`` of the hand's
        own surface points (the forearm's left out: the model has none), evenly taken in pixel order."""
        z = _segmentation_depth(segmentation)
        near, far = np.percentile(z[segmentation.mask], [1, 99]) if segmentation.mask.any() else (0.0, 0.0)
        mask = segmentation.mask | (segmentation.blob & (z > near - band) & (z < far + band))
        if "points" not in kwargs and kwargs.get("point_weight", POINT_WEIGHT) > 0:
            kwargs["points"] = visible_points(segmentation, intrinsics, max_points)
        return cls(z, mask, intrinsics, **kwargs)

    def _set_points(self, points, point_weight: float) -> None:
        if not (math.isfinite(point_weight) and point_weight >= 0):
            raise ValueError(f"point_weight must be finite and >= 0, got {point_weight!r}")
        self.point_weight = float(point_weight)
        self.points = None  # None: no data-to-model term
        if points is not None:
            points = np.asarray(points, dtype=float)
            if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
                raise DepthError(f"the view's points must be finite (N, 3) metres, got shape {points.shape}")
            if self.point_weight > 0 and len(points):
                self.points = points

    def with_points(self, points: np.ndarray | None, point_weight: float) -> DepthView:
        """A copy of this view with its data-to-model term set to these points and weight; the free space and
        silhouette (the distance transform) are shared, not computed again."""
        view = copy.copy(self)
        view._set_points(points, point_weight)
        return view

    def residuals(self, points: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The penalties' residuals at axis points of the model and their gradients.

        Parameters
        ----------
        points : (n, 3) float, metres
            Points on the model's axes, camera frame.
        radii : (n,) float, metres
            The radius of the solid each point is on.

        Returns
        -------
        r : (n, 2) float
            Per point, the free-space and the silhouette residual (0 where there is no violation); the cost is
            ``r.ravel() @ r.ravel() / 2``.
        G : (n, 2, 3) float
            d r / d point, per metre.
        """
        import cv2

        points = np.asarray(points, dtype=float)
        n = len(points)
        r, G = np.zeros((n, 2)), np.zeros((n, 2, 3))
        ahead = points[:, 2] > 1e-3
        if not ahead.any():
            return r, G
        P = points[ahead]
        uv, jac = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self._K, self._dist)
        uv = uv.reshape(-1, 2)
        duv_dP = jac[:, 3:6].reshape(-1, 2, 3)  # d pixel / d tvec = d pixel / d point (rvec = 0)
        h, w = self._dt.shape
        iu = np.clip(np.rint(uv[:, 0]), 0, w - 1).astype(int)
        iv = np.clip(np.rint(uv[:, 1]), 0, h - 1).astype(int)
        outside = np.hypot(uv[:, 0] - iu, uv[:, 1] - iv) * ((uv[:, 0] < 0) | (uv[:, 0] > w - 1) |
                                                            (uv[:, 1] < 0) | (uv[:, 1] > h - 1))
        idx = np.flatnonzero(ahead)
        # free space: the segment's front, a radius toward the camera along the ray (same pixel)
        z_front = P[:, 2] * (1.0 - radii[ahead] / np.linalg.norm(P, axis=1))
        violation = self._front[iv, iu] - self.margin - z_front
        hit = np.isfinite(violation) & (violation > 0)
        r[idx[hit], 0] = violation[hit] / self.sigma
        G[idx[hit], 0, 2] = -1.0 / self.sigma
        # silhouette: metric distance to the nearest hand pixel
        metres_per_px = P[:, 2] / self._f
        d_px = self._dt[iv, iu] + outside
        off = d_px > 0
        r[idx[off], 1] = d_px[off] * metres_per_px[off] / self.sigma
        grad = np.stack([self._dt_du[iv, iu], self._dt_dv[iv, iu]], axis=1)  # d distance / d pixel
        G[idx[off], 1] = (metres_per_px[off, None] / self.sigma) * np.einsum("na,nab->nb", grad[off], duv_dP[off])
        return _huber(r, G, self.robust)

    def correspondences(self, hand: HandModel, means: np.ndarray, rotations: np.ndarray,
                        scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Match each of the view's :attr:`points` to the model's surface (:func:`nearest_surface`) at the given
        component frames: (segment (N,), the matched point and the surface normal there in that segment's
        component frame, unscaled, (N, 3) each); None without points. The estimator calls this in its E-step
        and holds the matches through the M-step, as ICP does.

        The camera sees only surfaces that face it. A point whose nearest surface faces away (a point deep inside
        the model, matched to its back) gets a zero normal, so no residual: pulling the model's back onto it
        would move the model toward the camera, the wrong way. The free-space term pushes the model back instead."""
        if self.points is None:
            return None
        seg, closest, normal, _ = nearest_surface(hand, means, rotations, self.points, scale=scale)
        away = np.einsum("ni,ni->n", normal, closest) > 0  # the surface faces away from the camera (at the origin)
        normal = np.where(away[:, None], 0.0, normal)
        R = rotations[seg]
        local = np.einsum("nji,nj->ni", R, closest - means[seg]) / scale
        return seg, local, np.einsum("nji,nj->ni", R, normal)

    def point_residuals(self, closest: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The data-to-model term: each visible point should lie on the model's surface.

        The term of articulated ICP on depth data that the voxels stand in for (Tagliasacchi et al. 2015,
        point-to-plane form): per point, its distance along the surface normal to its matched surface point,
        ``sqrt(point_weight) * normal . (point - closest) / sigma``, Huber beyond ``robust``. Points in front of
        the model and inside it cost alike; a stray point (a neighbour's pixels, a depth edge) costs linearly.

        Parameters
        ----------
        closest, normal : (N, 3) float
            The matched surface points and normals, camera frame, in the order of :attr:`points`.

        Returns
        -------
        r : (N,) float
        G : (N, 3) float
            d r / d closest, per metre (the normal held fixed, Gauss-Newton).
        """
        gain = math.sqrt(self.point_weight) / self.sigma
        r = gain * np.einsum("ni,ni->n", normal, self.points - closest)
        return _huber(r, -gain * normal, self.robust)


def _huber(r: np.ndarray, G: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber residuals in place: r -> sign(r) sqrt(2 c |r| - c^2) beyond c (cost linear in |r|), and the gradient
    rows ``G[...]`` (last axis 3) of those residuals scaled by c / |r_new|."""
    big = np.abs(r) > c
    r_big = np.sign(r[big]) * np.sqrt(2.0 * c * np.abs(r[big]) - c * c)
    G[big] *= (c / np.abs(r_big))[:, None]
    r[big] = r_big
    return r, G


# ----------------------------------------------------------------------------------------------------------
# voxels
# ----------------------------------------------------------------------------------------------------------


def _voxelise(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centres of the lattice voxels (edge ``voxel_size``, a voxel centred on the origin) the points fall in."""
    keys = unique_keys(np.floor(points / voxel_size + 0.5).astype(np.int64))
    return keys * voxel_size


def chord_thickness(depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, *,
                    max_thickness: float = DEFAULT_FILL_BACK) -> np.ndarray:
    """Per pixel, how thick the hand is behind it if its parts have round sections (the module's chord fill).

    A pixel ``d`` metres inside the outline of a part whose largest inscribed half-width nearby is ``r`` gets
    ``2 sqrt(d (2 r - d))``, capped at ``max_thickness``: the chord of a circle of radius r at distance d from
    its edge. ``d`` is the distance transform of ``mask`` (plus half a pixel, the pixel's centre), with the
    pixels at depth steps over 8 mm removed first so that a digit seen in front of the palm is a part of its
    own; ``r`` is its maximum within 13.5 mm (1.5 finger radii); pixels become metres at their depth. The
    distance transform is OpenCV's; the chord rule is written here.

    Parameters
    ----------
    depth : (H, W)
        Raw depth units, as for :func:`backproject`.
    mask : (H, W) bool
        The hand's pixels.
    intrinsics : Intrinsics
    max_thickness : float, metres

    Returns
    -------
    (H, W) float, metres
        0 outside ``mask`` and where there is no depth.
    """
    z = _depth_metres(depth, intrinsics)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != z.shape:
        raise DepthError(f"mask {mask.shape} and depth {z.shape} differ in size")
    return _chord_thickness(z, mask & (z > 0), intrinsics, max_thickness)


def _chord_thickness(z: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, max_thickness: float) -> np.ndarray:
    """:func:`chord_thickness` of metric depth ``z`` (checked) and the hand's pixels that have depth."""
    import cv2

    step = np.zeros_like(mask)
    for dy, dx in ((0, 1), (1, 0)):
        h, w = z.shape[0] - dy, z.shape[1] - dx
        jump = np.abs(z[:h, :w] - z[dy:, dx:]) > _PART_STEP
        step[:h, :w] |= jump
        step[dy:, dx:] |= jump
    inside = cv2.distanceTransform((mask & ~step).astype(np.uint8), cv2.DIST_L2, 5) + 0.5
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    zs = z[mask]
    w = max(1, int(np.ceil(_RIDGE_WINDOW * f / (np.median(zs) if zs.size else 1.0))))
    ridge = cv2.dilate(inside, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * w + 1, 2 * w + 1)))
    d, r = inside * z / f, ridge * z / f
    thickness = 2.0 * np.sqrt(np.clip(d * (2.0 * r - d), 0.0, None))
    return np.where(mask, np.minimum(thickness, max_thickness), 0.0)


def depth_to_voxels(depth: np.ndarray, intrinsics: Intrinsics, voxel_size: float = DEFAULT_VOXEL_SIZE, *,
                    box=None, fill_back: float = DEFAULT_FILL_BACK, segmentation: HandSegmentation | None = None,
                    fill: str = "chord") -> VoxelImage:
    """The hand of a depth image as a voxel image: its visible surface, extruded behind (module docstring).

    Parameters
    ----------
    depth : (H, W) uint16 or float
        Raw depth units.
    intrinsics : Intrinsics
    voxel_size : float, metres
        Edge of the lattice's cubes; the lattice has a voxel centred on the camera centre.
    box : (2, 3) float, metres, optional
        Camera-frame box that holds the hand (see :func:`segment_hand`); default the nearest blob.
    fill_back : float, metres
        Each hand pixel's point is extruded away from the camera along its ray from its depth z to z + its
        thickness (sampled at half a voxel), approximating the unseen back half of fingers and palm (see the
        module docstring): at most ``fill_back`` (``fill="chord"``) or exactly ``fill_back`` (``"constant"``).
        0 keeps the visible surface only.
    segmentation : HandSegmentation, optional
        Use this instead of calling :func:`segment_hand`.
    fill : {"chord", "constant"}
        The thickness behind each pixel: :func:`chord_thickness` (default) or ``fill_back`` everywhere.

    Returns
    -------
    VoxelImage
        Voxel centres in the camera frame (metres), ``voxel_size``.

    Raises
    ------
    DepthFrameError
        No valid pixel, no hand, or the hand outside the box.
    DepthError
        The image does not match the intrinsics, or a parameter is out of range.
    """
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise DepthError(f"voxel_size must be positive finite metres, got {voxel_size!r}")
    if not (math.isfinite(fill_back) and fill_back >= 0):
        raise DepthError(f"fill_back must be >= 0 metres, got {fill_back!r}")
    if fill not in ("chord", "constant"):
        raise DepthError(f"fill must be 'chord' or 'constant', got {fill!r}")
    seg = segmentation if segmentation is not None else segment_hand(depth, intrinsics, box=box)
    z = _depth_metres(depth, intrinsics)  # once: the surface and its thickness
    mask = np.asarray(seg.mask, dtype=bool)
    if mask.shape != z.shape:
        raise DepthError(f"the segmentation's mask {mask.shape} and depth {z.shape} differ in size")
    mask = mask & (z > 0)
    v, u = np.nonzero(mask)
    surface = _lift(u, v, z[v, u], intrinsics)  # backproject's points, in its order
    if len(surface) == 0:
        raise DepthFrameError("no hand pixel", reason="no-hand")
    if fill_back > 0:
        if fill == "chord":
            thickness = _chord_thickness(z, mask, intrinsics, fill_back)[v, u]
        else:
            thickness = np.full(len(surface), fill_back)
        spacing = 0.5 * voxel_size
        counts = np.floor(thickness / spacing + 1e-9).astype(int) + 1  # samples at 0, spacing, ... <= thickness
        which = np.repeat(np.arange(len(surface)), counts)
        first = np.repeat(np.cumsum(counts) - counts, counts)
        behind = (np.arange(len(which)) - first) * spacing
        surface = surface[which] * (1.0 + behind / surface[which, 2])[:, None]  # along the ray: p (z + s) / z
    return VoxelImage(_voxelise(surface, voxel_size), voxel_size)


def list_depth_images(folder: str | os.PathLike) -> list[Path]:
    """The depth PNGs of a folder, sorted by the number in their names (``30.png`` before ``110.png``).

    Raises
    ------
    DepthError
        The folder is missing or holds no ``.png``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DepthError(f"{folder}: depth image folder not found")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _DEPTH_SUFFIXES]
    if not files:
        raise DepthError(f"{folder}: no depth images (*.png) in the folder")

    def key(p: Path):
        numbers = re.findall(r"\d+", p.stem)
        return (0, int(numbers[-1]), p.name) if numbers else (1, 0, p.name)

    return sorted(files, key=key)


def load_depth_sequence(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike,
                        voxel_size: float = DEFAULT_VOXEL_SIZE, *, box=None, fill_back: float = DEFAULT_FILL_BACK,
                        fill: str = "chord", with_segmentation: bool = False) -> list:
    """Voxel images of a folder of depth images, one per file in numeric order; ``None`` for unusable frames.

    A frame that raises :class:`DepthFrameError` (no valid pixel, no hand, hand outside the box) is logged as a
    warning and returned as ``None`` (the tracker keeps the previous pose there and flags it).

    Parameters
    ----------
    folder : path-like
    intrinsics : Intrinsics or path-like
        Or a file for :func:`load_intrinsics`.
    voxel_size, box, fill_back, fill :
        As for :func:`depth_to_voxels`.
    with_segmentation : bool
        Return ``(image, segmentation)`` pairs (``(None, None)`` for unusable frames).

    Returns
    -------
    list of VoxelImage or None

    Raises
    ------
    DepthError
        Folder missing or without depth images, an unreadable image, or intrinsics that do not match.
    IntrinsicsError
        A bad intrinsics file.
    """
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    out = []
    for path in list_depth_images(folder):
        depth = read_depth_image(path)
        try:
            seg = segment_hand(depth, intrinsics, box=box)
            image = depth_to_voxels(depth, intrinsics, voxel_size, fill_back=fill_back, segmentation=seg, fill=fill)
        except DepthFrameError as exc:
            log.warning("%s: frame skipped (%s): %s", path, exc.reason, exc)
            image = seg = None
        except DepthError as exc:  # not the frame's content but the file against the intrinsics: say which file
            raise DepthError(f"{path}: {exc}") from None
        else:
            log.debug("%s: %d voxels", path, image.n_points)
        out.append((image, seg) if with_segmentation else image)
    return out


# ----------------------------------------------------------------------------------------------------------
# model-to-data distance, roll
# ----------------------------------------------------------------------------------------------------------


def nearest_surface(hand: HandModel, means: np.ndarray, rotations: np.ndarray, points, *,
                    scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The nearest point of the hand model's surface to each point: which solid, where, its normal, how far.

    The solids are the model's 20 cylinders (:attr:`HandModel.solids`, flat caps) placed by the component frames
    ``means`` / ``rotations`` (:meth:`HandModel.segment_frames`), sized by ``scale`` about each component's centre
    as :class:`~estimation.ecm.ECM` does. A point outside every cylinder is matched to the nearest one (the exact
    distance to their union); a point inside is matched to the cylinder it is deepest in and gets its depth below
    that one's surface, negative (exact when a single cylinder holds it). Written here: it is the cylinders'
    closed-form geometry, which no library used by the project offers.

    Parameters
    ----------
    hand : HandModel
    means : (16, 3) float, rotations : (16, 3, 3) float
        Component frames, camera frame.
    points : (N, 3) float, metres
    scale : float

    Returns
    -------
    segment : (N,) int
        The segment of the matched solid.
    closest : (N, 3) float
        The nearest surface point.
    normal : (N, 3) float
        The surface's outward unit normal there.
    signed : (N,) float, metres
        Distance to the surface, negative inside.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    solids = hand.solids
    seg = np.array([s.segment for s in solids])
    radius = scale * np.array([s.radius for s in solids])
    half = 0.5 * scale * np.array([s.length for s in solids])
    centre = means[seg] + scale * np.einsum("sij,sj->si", rotations[seg], np.array([s.centre for s in solids]))
    axis = np.einsum("sij,sj->si", rotations[seg], np.array([s.axis for s in solids]))
    d = points[:, None, :] - centre[None]  # (N, solids, 3)
    t = np.einsum("nsi,si->ns", d, axis)
    radial = d - t[..., None] * axis[None]
    rho = np.linalg.norm(radial, axis=2)
    dr, dt = rho - radius, np.abs(t) - half
    inside = (dr <= 0) & (dt <= 0)
    signed = np.where(inside, np.maximum(dr, dt), np.hypot(np.maximum(dr, 0.0), np.maximum(dt, 0.0)))
    j = np.argmin(np.where(inside, signed - 1.0, signed), axis=1)  # inside any solid: the one it is deepest in
    n = np.arange(len(points))
    t, radial, rho, dr, dt, inside, signed = (a[n, j] for a in (t, radial, rho, dr, dt, inside, signed))
    centre, axis, radius, half = centre[j], axis[j], radius[j], half[j]
    u = radial / np.maximum(rho, 1e-12)[:, None]  # radial unit vector
    on_side = inside & (dr >= dt)  # inside, nearer the round side than a cap
    on_cap = inside & ~on_side
    closest = centre + np.clip(t, -half, half)[:, None] * axis + np.minimum(rho, radius)[:, None] * u
    closest = np.where(on_side[:, None], centre + t[:, None] * axis + radius[:, None] * u, closest)
    cap = np.sign(t)[:, None] * axis
    closest = np.where(on_cap[:, None], centre + half[:, None] * cap + radial, closest)
    away = points - closest
    normal = away / np.maximum(np.linalg.norm(away, axis=1), 1e-12)[:, None]
    normal = np.where(on_side[:, None], u, np.where(on_cap[:, None], cap, normal))
    return seg[j], closest, normal, signed


def surface_distance(hand: HandModel, q, points) -> np.ndarray:
    """Distance from each point to the surface of the hand model's solids at pose q.

    The solids are the model's 20 cylinders (:attr:`HandModel.solids`, flat caps) placed by
    :meth:`HandModel.segment_frames`. A point outside every cylinder gets its distance to the nearest one (the
    exact distance to their union); a point inside gets its depth below the surface of the cylinder it is
    deepest in (exact when a single cylinder holds it). See :func:`nearest_surface`.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres

    Returns
    -------
    (N,) float, metres
    """
    mu, R = hand.segment_frames(q)
    return np.abs(nearest_surface(hand, mu, R, points)[3])


#: :func:`segment_support`: a visible point within this of the model's surface (metres) supports the segment it
#: lies nearest to.
SUPPORT_TOLERANCE = 0.006
#: :func:`track_depth_sequence` reports a segment as unseen in a frame when fewer of the hand's pixels than this
#: support it: its pose there is the priors' and its neighbours', not the data's.
MIN_SUPPORT = 20


def segment_support(hand: HandModel, q, points, *, tolerance: float = SUPPORT_TOLERANCE) -> np.ndarray:
    """How many of the seen points back each segment of a fit: the points nearest to the segment's solids
    (:func:`nearest_surface`) and within ``tolerance`` of their surface.

    A single view sees one side of the hand; a digit curled behind the palm, the thumb's tip past the real one's
    (the SR305 subject's shorter thumb) or a finger hidden by another has next to no support, and its fitted pose
    says what the priors and its neighbours put there, not what the data show. :func:`track_depth_sequence`
    stores these counts with each frame (``extras["support"]``) and ``handpose track`` names the segments below
    :data:`MIN_SUPPORT`.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres
        The seen surface, camera frame (:func:`visible_points`, one point a pixel).
    tolerance : float, metres

    Returns
    -------
    (16,) int
        Per segment, in ``hand.segment_names`` order.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be positive finite metres, got {tolerance!r}")
    mu, R = hand.segment_frames(hand.validate(q))
    segment, _, _, signed = nearest_surface(hand, mu, R, points)
    return np.bincount(segment[signed < tolerance], minlength=len(hand.segment_names)).astype(int)


def unseen_segments(hand: HandModel, support) -> list[list[str]]:
    """Per frame of a depth track's ``extras["support"]`` (T, 16), the names of the segments fewer than
    :data:`MIN_SUPPORT` pixels back; none in a frame without a hand (all counts 0: nothing was fitted there)."""
    return [[] if not row.any() else [n for n, c in zip(hand.segment_names, row, strict=True) if c < MIN_SUPPORT]
            for row in np.asarray(support)]


#: :func:`surface_bends`: a point within this of a finger's solids is that finger's (metres), and the ends left out
#: of the two lines: the fingertip's rounded end and the first points, where the palm's pad meets the finger.
_BEND_TOLERANCE, _BEND_TIP, _BEND_BASE = 0.006, 0.004, 0.003
#: :func:`surface_bends`: fewest points per line.
_BEND_MIN_POINTS = 20


def _robust_line(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of y on x by least squares, refitted twice without the points beyond 2.5 robust sigmas (at least 1 mm
    off): a depth edge's flying pixels should not tilt it."""
    keep = np.ones(len(x), dtype=bool)
    slope = 0.0
    for _ in range(3):
        A = np.column_stack([x[keep], np.ones(int(keep.sum()))])
        (slope, offset), *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        r = y - (slope * x + offset)
        keep = np.abs(r) < max(2.5 * 1.4826 * np.median(np.abs(r[keep])), 1e-3)
    return float(slope)


def surface_bends(hand: HandModel, q, points, *, fingers=FINGERS) -> dict[str, float]:
    """How far each finger's seen surface bends at its PIP joint, degrees: a check of a fit's flexion that does not
    take the fitted flexion's word for it.

    The pose ``q`` only says which points are a finger's (within 6 mm of its three solids) and where its PIP lies
    along it. In the plane of the finger's line (proximal to distal component centre) and its flexion direction
    (perpendicular to the line and the PIP's axis), a line is fitted to the points along the proximal phalanx and
    one to those past the PIP (:func:`_robust_line`, trimmed least squares), leaving out the points before the MCP
    (the palm's) and the last 4 mm (the rounded tip). The bend is the angle from the first line to the second,
    positive toward flexion: the surface of a straight finger reads about 0 whichever side the camera sees, and the
    fitted pose's own flexion does not enter. (Leaving out the first 40% of the proximal phalanx as well, where the
    web between the fingers and the palm's pad are, hardly moves the result: the pad does not bias the measure.)

    The same measure on the model's own image at the fitted pose (:func:`model_surface_bends`) says whether the fit
    bends a finger as much as its surface bends. On rendered hands it reads about 1.2 times the PIP (DIP = 2/3 PIP),
    whichever side faces the camera, good to about 6 deg a finger-frame, and saturates past about 45 deg
    (``docs/benchmarks.md``); a real finger's pads and creases add to the spread.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres
        The seen surface, camera frame (:func:`backproject` of the hand's pixels).
    fingers : sequence of str

    Returns
    -------
    dict
        Finger -> bend, degrees; NaN where fewer than 20 of the finger's points lie on either side of the PIP.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    q = hand.validate(q)
    mu, R = hand.segment_frames(q)
    segment, _, _, signed = nearest_surface(hand, mu, R, points)
    out = {}
    for finger in fingers:
        ids = [hand.segment_index(f"{finger}_{part}") for part in ("proximal", "middle", "distal")]
        mine = points[np.isin(segment, ids) & (signed < _BEND_TOLERANCE)]
        line = mu[ids[2]] - mu[ids[0]]
        line /= np.linalg.norm(line)
        spec = next(j for j in hand.joint_specs if j.child == f"{finger}_middle")  # the PIP, in the proximal's frame
        pip = mu[ids[0]] + R[ids[0]] @ spec.a_ij
        # flexion direction: where the middle segment's centre goes as the PIP flexes, off the finger's line
        flex = np.cross(R[ids[0]] @ spec.q_ij, mu[ids[1]] - pip)
        flex -= (flex @ line) * line
        flex /= np.linalg.norm(flex)
        x, y = (mine - pip) @ line, (mine - pip) @ flex
        mcp = next(j for j in hand.joint_specs if j.child == f"{finger}_proximal")
        proximal = np.linalg.norm(pip - (mu[ids[0]] + R[ids[0]] @ mcp.a_ji))  # MCP to PIP: the palm's points before
        before = (x > max(x.min(initial=0.0) + _BEND_BASE, -proximal)) & (x < 0.0)
        after = (x > _BEND_BASE) & (x < x.max(initial=0.0) - _BEND_TIP)
        if before.sum() < _BEND_MIN_POINTS or after.sum() < _BEND_MIN_POINTS:
            out[finger] = float("nan")
            continue
        out[finger] = math.degrees(math.atan(_robust_line(x[after], y[after])) -
                                   math.atan(_robust_line(x[before], y[before])))
    return out


def model_surface_bends(hand: HandModel, q, intrinsics: Intrinsics, *, fingers=FINGERS) -> dict[str, float]:
    """:func:`surface_bends` of the model's own image at pose q: the hand rendered by this camera
    (:func:`estimation.rig.render_depth`, noise-free) and back-projected, for comparison with the real points'.
    A pose that puts part of the hand behind the camera has no image: every finger's bend is NaN."""
    from .rig import render_depth

    try:
        depth = render_depth(hand, q, intrinsics)
    except ValueError as exc:  # the hand not wholly in front of the camera
        log.warning("no model image to measure bends on: %s", exc)
        return {f: float("nan") for f in fingers}
    return surface_bends(hand, q, backproject(depth, intrinsics), fingers=fingers)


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


def _surface_error(hand: HandModel, q, segmentation: HandSegmentation, intrinsics: Intrinsics,
                   max_points: int = VIEW_POINTS) -> float:
    """Mean :func:`surface_distance` of the visible hand points (:func:`visible_points`), metres."""
    return float(surface_distance(hand, q, visible_points(segmentation, intrinsics, max_points)).mean())


def visible_points(segmentation: HandSegmentation, intrinsics: Intrinsics,
                   max_points: int | None = None) -> np.ndarray:
    """The hand's seen surface points (its pixels with depth, without the forearm), camera frame, metres: all of
    them, or at most ``max_points`` evenly taken in pixel order (:class:`DepthView`'s data-to-model term keeps
    :data:`VIEW_POINTS`). What :func:`surface_bends` and :func:`surface_distance` take for a segmented frame."""
    z = _segmentation_depth(segmentation)
    v, u = np.nonzero(segmentation.mask & (z > 0))
    if max_points is not None:
        step = max(1, -(-len(u) // max(int(max_points), 1)))
        u, v = u[::step], v[::step]
    return _lift(u, v, z[v, u], intrinsics)


def _segmentation_depth(segmentation: HandSegmentation) -> np.ndarray:
    """The frame's depth (metres) that :func:`segment_hand` keeps with its segmentation."""
    if segmentation.depth is None:
        raise DepthError("the segmentation holds no depth image (made by an older segment_hand?)")
    return segmentation.depth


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


# ----------------------------------------------------------------------------------------------------------
# initialisation and tracking
# ----------------------------------------------------------------------------------------------------------


def depth_ecm(hand: HandModel, **options):
    """The estimator of the depth path: :class:`~estimation.ecm.ECM` with an outlier component
    (:data:`OUTLIER_WEIGHT`), the DIP coupling prior (:data:`DIP_COUPLING`), the depth path's wrist prior
    (:data:`WRIST_WEIGHT`) and the hand's size held (a single view's extent says little about it); ``options``
    override these or set any other ``ECM`` option."""
    from .ecm import ECM

    return ECM(hand, **{"outlier_weight": OUTLIER_WEIGHT, "estimate_scale": False, "dip_coupling": DIP_COUPLING,
                        "wrist_weight": WRIST_WEIGHT, **options})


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
    from .ecm import ConvergenceWarning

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


def track_depth_sequence(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                         voxel_size: float = DEFAULT_VOXEL_SIZE, box=None, hand: HandModel | None = None,
                         fill_back: float = DEFAULT_FILL_BACK, fill: str = "chord", q0="auto", ecm=None, progress=None,
                         free_space: bool = True, digit_search: bool = True, redetect: str = "always",
                         redetect_distance: float = REDETECT_DISTANCE,
                         point_weight: float = POINT_WEIGHT,
                         surface_refine: float = SURFACE_REFINE) -> tuple[PoseTrack, list, list[set[str]]]:
    """Track the hand over a folder of depth images (files in numeric order).

    Parameters
    ----------
    folder : path-like
        Depth PNGs (see :func:`list_depth_images`).
    intrinsics : Intrinsics or path-like
        Or a file for :func:`load_intrinsics`.
    voxel_size : float, metres
    box : (2, 3) float, metres, optional
        Camera-frame box holding the hand; default the nearest blob.
    hand : HandModel, optional
        Default the default right hand.
    fill_back : float, metres
        Back-side extrusion, see :func:`depth_to_voxels`.
    fill : {"chord", "constant"}
        How thick the extrusion is behind each pixel, see :func:`depth_to_voxels`.
    q0 : "auto" or (nq,) float
        First frame's start: "auto" = :func:`initial_pose_from_depth`.
    ecm : ECM, optional
        Per-frame estimator (default :func:`depth_ecm`).
    progress : callable, optional
        Called with the index of each tracked (usable) frame.
    free_space : bool
        Fit each frame with its :class:`DepthView` (free space in front of the surface, silhouette; the default,
        see its figures); False fits the voxels alone.
    digit_search : bool
        After each frame's fit, try every finger straight and curled (:func:`search_digits`).
    redetect : {"always", "on-failure"}
        "always" (default): every frame after the first starts from the best of fresh candidates
        (:func:`initial_pose_from_depth`) and the previous pose, which frames far apart need (the SR305 set is
        20 raw frames apart, the hand moving up to 9 cm a frame). "on-failure", for video: a frame is fitted from
        the previous pose alone and kept if the fit is good (its visible points on average within
        ``redetect_distance`` of the model's surface); only the others are re-detected and digit-searched. On
        consecutive frames it is about eight times faster and nearly as accurate ("always" gives every
        palm-facing frame the last fit against the surface points, ``surface_refine``, "on-failure" only the
        frames it re-detects); on frames far apart, such as the SR305 set's, the roll lags.
    redetect_distance : float, metres
        The "on-failure" test.
    point_weight : float
        Weight of the view's data-to-model term (:meth:`DepthView.point_residuals`) in every fit; 0 leaves the
        view its free space and silhouette only.
    surface_refine : float
        Weight of that term in one last fit of each re-detected frame whose palm faces the camera
        (:func:`palm_faces_camera`), from the frame's pose; 0 = no such fit. See :data:`SURFACE_REFINE`. (With
        ``redetect="on-failure"``, the frames kept from the previous pose are not refined: that path stays fast.)

    Returns
    -------
    track : PoseTrack
        One pose per depth image, camera frame. A frame without a usable hand keeps the previous pose (the
        next one at the start) and has ``flags`` bits ``kept-previous`` (16) and ``no-hand`` (32,
        :data:`DEPTH_FLAG_BITS`). ``extras["support"]`` (T, 16) int: per frame and segment, how many of the
        hand's pixels back the fit there (:func:`segment_support`; 0 in frames without a hand).
    images : list of VoxelImage or None
        The voxel images (None for unusable frames).
    flags : list of set of str
        Per frame, the names of its flag bits (empty when all went well).

    Raises
    ------
    DepthError
        No usable frame at all, a missing folder, a bad image; IntrinsicsError for a bad intrinsics file.
    """
    from .tracker import FLAG_BITS

    hand = hand or HandModel()
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    pairs = load_depth_sequence(folder, intrinsics, voxel_size, box=box, fill_back=fill_back, fill=fill,
                                with_segmentation=True)
    images = [image for image, _ in pairs]
    good = [k for k, image in enumerate(images) if image is not None]
    if not good:
        raise DepthError(f"{folder}: no frame holds a usable hand ({len(images)} depth images)")
    if isinstance(q0, str) and q0 != "auto":
        raise ValueError(f"q0 must be 'auto' or a pose (nq,), got {q0!r}")
    if redetect not in ("always", "on-failure"):
        raise ValueError(f"redetect must be 'always' or 'on-failure', got {redetect!r}")
    if not (math.isfinite(surface_refine) and surface_refine >= 0):
        raise ValueError(f"surface_refine must be finite and >= 0, got {surface_refine!r}")
    if not (math.isfinite(redetect_distance) and redetect_distance > 0):
        raise ValueError(f"redetect_distance must be positive finite metres, got {redetect_distance!r}")
    from .ecm import ConvergenceWarning

    ecm = ecm or depth_ecm(hand)
    qs, ll, iters, resid, secs, bits, conv = [], [], [], [], [], [], []
    for n, k in enumerate(good):
        t0 = time.perf_counter()
        image, seg = pairs[k]
        view = DepthView.from_segmentation(seg, intrinsics, point_weight=point_weight) if free_space else None
        fit = None
        if qs and redetect == "on-failure":  # video: the fit from the previous pose, kept unless it fails
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(image, qs[-1], q_prior=qs[-1], view=view)
            distance = _surface_error(hand, fit.q, seg, intrinsics)
            if fit.failed or distance > redetect_distance:
                log.info("frame %d: the fit from the previous pose is %.1f mm off the surface; re-detecting", k,
                         1e3 * distance)
                fit = None
        if fit is None:
            if n == 0 and not isinstance(q0, str):
                start = hand.validate(q0)
            else:
                # Re-detection: the previous pose, and moved onto these voxels, compete with fresh candidates; the
                # frames of a real capture can be far apart (the SR305 set moves the hand up to 9 cm a frame).
                starts = []
                if qs:
                    moved = qs[-1].copy()
                    mu, _ = hand.segment_frames(moved)
                    moved[:3] += image.points.mean(axis=0) - mu.mean(axis=0)
                    starts = [qs[-1], moved]
                start = initial_pose_from_depth(hand, image, seg, starts=starts, view=view)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                fit = ecm.fit(image, start, q_prior=start, view=view)
                if digit_search and not fit.failed:
                    fit = search_digits(hand, image, fit, ecm, view=view)
                if view is not None and surface_refine > 0 and not fit.failed and palm_faces_camera(hand, fit.q):
                    points = view.points if view.points is not None else visible_points(seg, intrinsics, VIEW_POINTS)
                    fine = view.with_points(points, surface_refine)
                    refined = ecm.fit(image, fit.q, q_prior=fit.q, view=fine)
                    if not refined.failed:
                        fit = refined
        f = set(fit.flags) - {"far-from-initial"}
        q = fit.q
        if fit.failed:
            f.add("kept-previous")
            q = qs[-1] if qs else start
            log.warning("frame %d: fit failed (%s); keeping the previous pose", k, ", ".join(sorted(fit.flags)))
        qs.append(q)
        ll.append(fit.log_likelihood[-1] if len(fit.log_likelihood) else 0.0)
        iters.append(fit.n_iter)
        resid.append(fit.constraint_residual)
        bits.append(sum(FLAG_BITS[name] for name in f if name in FLAG_BITS))
        conv.append(fit.converged)
        secs.append(time.perf_counter() - t0)
        if progress is not None:
            progress(n)
    frames = [hand.segment_frames(q) for q in qs]
    support = np.array([segment_support(hand, q, visible_points(pairs[k][1], intrinsics)) for q, k in zip(qs, good,
                                                                                                        strict=True)])
    track = PoseTrack(
        q=np.array(qs), joint_names=np.array(hand.joint_names), segment_names=np.array(hand.segment_names),
        positions=np.array([p for p, _ in frames]), rotations=np.array([r for _, r in frames]),
        log_likelihood=np.nan_to_num(np.array(ll, float)), iterations=np.array(iters, int),
        constraint_residual=np.array(resid, float), seconds=np.array(secs), flags=np.array(bits, int),
        converged=np.array(conv, bool))
    index = np.searchsorted(good, np.arange(len(images)), side="right") - 1  # the previous usable frame
    index = np.maximum(index, 0)
    missing = np.array([image is None for image in images])
    bits = track.flags[index] if track.flags is not None else np.zeros(len(images), int)
    bits = np.where(missing, FLAG_BITS["kept-previous"] | DEPTH_FLAG_BITS["no-hand"], bits)
    names = {**FLAG_BITS, **DEPTH_FLAG_BITS}
    flags = [{name for name, bit in names.items() if b & bit} for b in bits]

    def per_frame(values):
        return None if values is None else np.asarray(values)[index]

    full = PoseTrack(
        q=track.q[index], joint_names=track.joint_names, segment_names=track.segment_names,
        positions=track.positions[index], rotations=track.rotations[index],
        log_likelihood=per_frame(track.log_likelihood), iterations=per_frame(track.iterations),
        constraint_residual=per_frame(track.constraint_residual), seconds=per_frame(track.seconds),
        flags=bits.astype(int), converged=np.where(missing, False, per_frame(track.converged)),
        extras={"support": np.where(missing[:, None], 0, support[index])},
    )
    return full, images, flags


#: :func:`fit_finger_lengths`: the factors tried on the four fingers' phalanges, against the adult hand's.
FINGER_LENGTH_FACTORS = (0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15)


def fit_finger_lengths(folder: str | os.PathLike, intrinsics: Intrinsics | str | os.PathLike, *,
                       dimensions: HandDimensions | None = None, factors=FINGER_LENGTH_FACTORS, box=None,
                       progress=None) -> tuple[float, dict[float, float]]:
    """How long this hand's fingers are against the model's: the factor on the four fingers' phalanges whose fits
    best cover the hand's pixels.

    The folder is tracked (:func:`track_depth_sequence`, its defaults) once per factor, with
    ``dimensions.with_digit_lengths`` of that factor on every finger, and each track scored by the median over its
    frames of the model's image against the hand's pixels (:func:`silhouette_agreement`'s IoU). A model whose
    fingers are too long hangs past the fingertips; one whose fingers are too short leaves them bare. The points'
    distance to the model cannot judge this (fingertips left bare cost it little), nor can one fit: the fit slides
    the hand along its fingers. An open hand with the fingers apart shows their lengths best. A grid search, since
    each score is a whole track; written here because it is this estimator's own calibration.

    On rendered open hands the score peaks one step (0.05) short of the true factor: take the answer as good to
    about 0.05, from frames in which the fingers are seen long (``docs/benchmarks.md``).

    Parameters
    ----------
    folder : path-like
        Depth PNGs (see :func:`list_depth_images`).
    intrinsics : Intrinsics or path-like
    dimensions : HandDimensions, optional
        The hand whose fingers are scaled (default the adult right hand; its side and size as tracked).
    factors : sequence of float
        Positive factors to try.
    box : (2, 3) float, metres, optional
        As for :func:`track_depth_sequence`.
    progress : callable, optional
        Called with each factor and its score as it is done.

    Returns
    -------
    best : float
        The factor of the highest score.
    scores : dict
        Factor -> median IoU.

    Raises
    ------
    DepthError
        As :func:`track_depth_sequence`; also for an empty or non-positive ``factors``.
    """
    from handkin.exceptions import DimensionError

    factors = [float(k) for k in factors]
    if not factors or not all(math.isfinite(k) and k > 0 for k in factors):
        raise DepthError(f"factors must be positive finite numbers, got {factors!r}")
    if not isinstance(intrinsics, Intrinsics):
        intrinsics = load_intrinsics(intrinsics)
    dimensions = dimensions or HandDimensions.adult()
    pairs = load_depth_sequence(folder, intrinsics, box=box, fill_back=0.0, with_segmentation=True)
    scores = {}
    for k in factors:
        try:
            hand = HandModel.from_dimensions(dimensions.with_digit_lengths({f: k for f in FINGERS}))
        except DimensionError as exc:
            raise DepthError(str(exc)) from None
        track, _, _ = track_depth_sequence(folder, intrinsics, hand=hand, box=box)
        ious = [silhouette_agreement(hand, q, seg, intrinsics).iou
                for q, (_, seg) in zip(track.q, pairs, strict=True) if seg is not None]
        scores[k] = float(np.median(ious))
        log.info("fingers %.3g times as long: median IoU %.3f", k, scores[k])
        if progress is not None:
            progress(k, scores[k])
    return max(scores, key=scores.get), scores
