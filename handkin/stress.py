"""Harder synthetic sequences for ``handpose bench --stress``: the same metrics on data the paper did not try.

Each variant of :data:`STRESS_VARIANTS` is made by :func:`make_stress_sequence`:

* ``fast``: every 4th frame of wave, so the hand moves 4 times as far between frames (``ceil(frames / 4)``
  frames: 50 of the 200);
* ``artefacts``: wave with 5% of the voxels dropped and 10% ghost voxels added just outside the surface
  (:func:`drop_and_ghost`), the errors of shape-from-silhouette;
* ``wrist``: wave with a stub of forearm joined to the palm (:func:`add_wrist_stub`), the paper's "wrist mass";
* ``fist-pinch``: the fingers close into a fist, then thumb and index pinch (:func:`fist_pinch_sequence`), so
  segments of different fingers touch and their voxels merge;
* ``pip-dip``: PIP and DIP of each finger move independently (:func:`pip_dip_sequence`), so that a PIP-DIP
  coupling prior earns nothing for free;
* ``larger``, ``smaller``: wave voxelized from a hand 10% larger or smaller than the model; the truth is that
  hand's component frames;
* ``turned-90``: wave with the palm turned 90 degrees about its normal; the tracker starts from automatic
  initialisation (``info["init"] == "auto"``), not from the truth.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pinocchio as pin

from .dimensions import FINGERS
from .io import VoxelImage
from .model import HandModel, Solid
from .rotations import euler_to_matrix
from .sequences import _PALM_POSITION, _PALM_RPY, SEQUENCES, make_sequence
from .synth import SyntheticDataError, UnknownSequenceError, check_frames, check_voxel_size, hand_scale, truth_track
from .voxelize import voxelize, voxelize_solids

__all__ = [
    "FAST_STRIDE",
    "SCALE_FACTORS",
    "STRESS_VARIANTS",
    "add_wrist_stub",
    "drop_and_ghost",
    "fist_pinch_sequence",
    "make_stress_sequence",
    "pip_dip_sequence",
    "turn_palm",
]

logger = logging.getLogger(__name__)

STRESS_VARIANTS: tuple[str, ...] = (
    "fast", "artefacts", "wrist", "fist-pinch", "pip-dip", "larger", "smaller", "turned-90",
)
#: The "fast" variant keeps every FAST_STRIDE-th frame.
FAST_STRIDE = 4
#: Size of the hand that makes the voxels of "larger" and "smaller", relative to the model.
SCALE_FACTORS = {"larger": 1.1, "smaller": 0.9}
_TURN_DEG = 90.0
_FACES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])
_THUMB = ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion", "thumb_ip_flexion")
_INDEX = ("index_mcp_flexion", "index_mcp_abduction", "index_pip_flexion", "index_dip_flexion")
_MARGIN = 0.02  # radians kept inside the joint limits by the solved poses
_AXIS_SAMPLES = np.linspace(-0.5, 0.5, 9)


# ------------------------------------------------------------------------------------------ pose helpers


def _reference_palm(hand: HandModel, joints: dict[str, float]) -> np.ndarray:
    """q with the palm where the paper's sequences hold it and the given joint angles (radians)."""
    return hand.configuration(position=_PALM_POSITION, rotation=euler_to_matrix(_PALM_RPY), joints=joints)


def _ramp(t: np.ndarray, start: float, end: float) -> np.ndarray:
    """0 before ``start``, 1 after ``end``, a raised-cosine rise in between."""
    u = np.clip((t - start) / (end - start), 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(math.pi * u))


def _segment_solids(hand: HandModel) -> dict[str, Solid]:
    """The one cylinder of each finger segment by segment name."""
    return {hand.segment_names[s.segment]: s for s in hand.solids if s.segment != 0}


def _penetration(hand: HandModel, solids: dict[str, Solid], mu: np.ndarray, R: np.ndarray, a: str, b: str) -> float:
    """How far (metres) the cylinders of finger segments a and b overlap (0 when apart), from sampled axes."""
    points = []
    for name in (a, b):
        s, i = solids[name], hand.segment_index(name)
        centre, axis = mu[i] + R[i] @ s.centre, R[i] @ s.axis
        points.append(centre + np.outer(_AXIS_SAMPLES * s.length, axis))
    gap = np.linalg.norm(points[0][:, None] - points[1][None], axis=-1).min()
    return max(0.0, solids[a].radius + solids[b].radius - gap)


def _solve_joints(hand: HandModel, q0: np.ndarray, names: tuple[str, ...], goal, apart) -> np.ndarray:
    """q0 with the joints ``names`` moved (within their limits) to reach ``goal(q, mu, R) -> residuals (metres)``
    while the segment pairs ``apart`` do not overlap; a small pull toward q0 makes the answer unique."""
    from scipy.optimize import least_squares  # imported here: scipy.optimize takes a second to import

    idx = np.array([hand.joint_index(n) for n in names])
    lo, hi = hand.lower[idx] + _MARGIN, hand.upper[idx] - _MARGIN
    x0 = np.clip(q0[idx], lo, hi)
    solids = _segment_solids(hand)

    def residuals(x):
        q = q0.copy()
        q[idx] = x
        mu, R = hand.segment_frames(q)
        overlap = [3.0 * _penetration(hand, solids, mu, R, a, b) for a, b in apart]
        return np.concatenate([goal(q, mu, R), overlap, 0.01 * (x - x0)])

    solution = least_squares(residuals, x0, bounds=(lo, hi))
    q = q0.copy()
    q[idx] = solution.x
    return q


def _fist_and_pinch(hand: HandModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open hand, fist and thumb-index pinch (q each) at the reference palm pose."""
    open_q = _reference_palm(hand, {})
    fist = {}
    for name, _, chain, _, _, rest, axes in hand.chains:
        if name.endswith("_mcp") and not name.startswith("thumb"):  # close the spread: fingers side by side
            finger = name[: -len("_mcp")]
            yaw = math.atan2(rest[1, 0], rest[0, 0])
            fist[chain[0]] = -0.9 * yaw * axes[0][1]
            fist[f"{finger}_mcp_flexion"] = math.radians(85.0)
            fist[f"{finger}_pip_flexion"] = math.radians(100.0)
            fist[f"{finger}_dip_flexion"] = math.radians(70.0)
    fist_q = _reference_palm(hand, fist)
    solids = _segment_solids(hand)
    middle_middle, thumb_distal = hand.segment_index("middle_middle"), hand.segment_index("thumb_distal")

    def thumb_on_fingers(q, mu, R):  # thumb's last segment across the back of the middle finger's middle one
        ventral = -pin.XYZQUATToSE3(q[:7]).rotation[:, 2]  # out of the palm side of the palm link frame
        target = mu[middle_middle] + ventral * (solids["middle_middle"].radius + solids["thumb_distal"].radius)
        return mu[thumb_distal] - target

    thumb = ("thumb_proximal", "thumb_distal")
    fingers = tuple(f"{f}_{s}" for f in ("index", "middle") for s in ("proximal", "middle", "distal"))
    fist_q = _solve_joints(hand, fist_q, _THUMB, thumb_on_fingers, [(a, b) for a in thumb for b in fingers])

    pinch_q = fist_q.copy()
    for n, deg in zip(_INDEX, (45.0, 0.0, 45.0, 20.0), strict=True):
        pinch_q[hand.joint_index(n)] = math.radians(deg)

    def tips_meet(q, mu, R):
        tips = hand.fingertips(q)
        return 3.0 * (tips[0] - tips[1])

    others = ("index_proximal", "index_middle", "middle_proximal", "middle_middle", "middle_distal")
    pinch_q = _solve_joints(hand, pinch_q, _THUMB + _INDEX, tips_meet, [(a, b) for a in thumb for b in others])
    return open_q, fist_q, pinch_q


def fist_pinch_sequence(hand: HandModel, frames: int = 200) -> np.ndarray:
    """Fingers close into a fist, then thumb and index pinch: thumb tip meets index tip (finger contact).

    The first 35% of the frames close the open hand (the reference pose) into a fist: MCP 85, PIP 100, DIP 70
    degrees, the spread closed so that the fingers lie side by side, the thumb across the back of the middle
    finger. After a hold, the thumb (50-75% of the frames) and then the index (60-85%) move into a pinch whose
    tips coincide (solved by least squares within the limits), the other fingers staying in the fist; the last
    15% hold the pinch. Segments of different digits are kept from overlapping in the fist and pinch poses
    (and, by this order, on the way between them) except the two tips of the pinch, whose cylinders (and
    voxels) merge. Joint angles move along straight lines between these poses, so every frame is within the
    limits.

    Parameters
    ----------
    hand : HandModel
    frames : int, >= 2

    Returns
    -------
    (frames, nq) float
        Configurations; the palm stays at the reference pose of :func:`handkin.sequences.make_sequence`.
    """
    frames = check_frames(frames)
    open_q, fist_q, pinch_q = _fist_and_pinch(hand)
    t = np.arange(frames) / (frames - 1)
    close = _ramp(t, 0.0, 0.35)[:, None]
    pinch = np.zeros((frames, hand.nq))  # the thumb lifts off the fingers first, then the index uncurls to it
    pinch[:, [hand.joint_index(n) for n in _THUMB]] = _ramp(t, 0.5, 0.75)[:, None]
    pinch[:, [hand.joint_index(n) for n in _INDEX]] = _ramp(t, 0.6, 0.85)[:, None]
    qs = open_q + close * (fist_q - open_q) + pinch * (pinch_q - fist_q)
    qs[:, :7] = open_q[:7]  # palm: exact, not interpolated
    return qs


def pip_dip_sequence(hand: HandModel, frames: int = 200) -> np.ndarray:
    """PIP and DIP of each finger (and the thumb's MCP and IP) bend independently.

    Each flexion follows a raised cosine ``lo + (hi - lo) (1 - cos(2 pi (f t + phase))) / 2`` over
    ``t = k / frames``: MCP 1 cycle over -9..60 degrees, PIP 2 cycles over -9..80 and DIP 3 cycles over -9..60,
    with a phase that differs per finger. Cosines of different whole frequencies are orthogonal over whole
    cycles, so the PIP and DIP angles of a finger are uncorrelated (exactly, for frames >= 7 other than 5). The
    fastest joint (DIP) moves at most ``3 pi 69 / frames`` degrees a frame (3.3 at 200 frames; wave: 2.2).

    Parameters
    ----------
    hand : HandModel
    frames : int, >= 2

    Returns
    -------
    (frames, nq) float
        Configurations within the limits; the palm at the reference pose, abduction at 0.
    """
    frames = check_frames(frames)
    t = np.arange(frames) / frames

    def bend(lo_deg, hi_deg, cycles, phase):
        lo, hi = math.radians(lo_deg), math.radians(hi_deg)
        return lo + (hi - lo) * 0.5 * (1.0 - np.cos(2 * math.pi * (cycles * t + phase)))

    profiles = {"thumb_mcp_flexion": bend(-9, 60, 2, 0.1), "thumb_ip_flexion": bend(-9, 60, 3, 0.3)}
    for d, f in enumerate(FINGERS):
        profiles[f"{f}_mcp_flexion"] = bend(-9, 60, 1, 0.05 * d)
        profiles[f"{f}_pip_flexion"] = bend(-9, 80, 2, 0.125 * d)
        profiles[f"{f}_dip_flexion"] = bend(-9, 60, 3, 0.4 + 0.1 * d)
    qs = np.repeat(_reference_palm(hand, {})[None], frames, axis=0)
    for name, values in profiles.items():
        qs[:, hand.joint_index(name)] = values
    return qs


def turn_palm(hand: HandModel, q, degrees: float = _TURN_DEG) -> np.ndarray:
    """q with the palm turned about its normal (the palm frame's z axis) through the palm's centroid.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    degrees : float
        Positive turns toward the radial (thumb) side of a right hand.

    Returns
    -------
    (nq,) float
        The same joint angles; the palm component's centroid stays where it was.
    """
    q = np.array(hand.validate(q))
    M = pin.XYZQUATToSE3(q[:7])
    c = hand.component_offsets[0][0]
    turn = euler_to_matrix(np.array([0.0, 0.0, math.radians(degrees)]))
    R = M.rotation @ turn
    q[:3] = M.translation + M.rotation @ c - R @ c
    q[3:7] = pin.Quaternion(R).coeffs()
    return q


# ------------------------------------------------------------------------------------------ voxel perturbations


def _lattice(image: VoxelImage) -> tuple[np.ndarray, np.ndarray]:
    """(offset (3,) metres, keys (N, 3) int64) with ``points = offset + keys * voxel_size``."""
    if not isinstance(image, VoxelImage):
        raise TypeError(f"image must be a VoxelImage, got {type(image).__name__}")
    h = image.voxel_size
    offset = image.points[0] - h * np.round(image.points[0] / h)
    if np.all(np.abs(offset) < 1e-9 * h):
        offset = np.zeros(3)
    keys = np.round((image.points - offset) / h)
    off = np.abs(image.points - (offset + keys * h)).max()
    if off > 1e-6 * h:
        raise SyntheticDataError(
            f"image points must lie on one lattice of voxel_size {h:g} m; a point is {off:.3g} m off it"
        )
    return offset, keys.astype(np.int64)


class _Codes:
    """Lattice indices as single int64 codes over a box (lexicographic order), for fast sets and sorting."""

    def __init__(self, *keys: np.ndarray):
        stacked = np.concatenate(keys)
        self.lo = stacked.min(axis=0) - 1
        self.span = stacked.max(axis=0) - self.lo + 2

    def encode(self, keys: np.ndarray) -> np.ndarray:
        k = keys - self.lo
        return (k[:, 0] * self.span[1] + k[:, 1]) * self.span[2] + k[:, 2]

    def decode(self, codes: np.ndarray) -> np.ndarray:
        rest, z = np.divmod(codes, self.span[2])
        x, y = np.divmod(rest, self.span[1])
        return np.stack([x, y, z], axis=1) + self.lo


def _image(offset: np.ndarray, keys: np.ndarray, voxel_size: float) -> VoxelImage:
    codes = _Codes(keys)
    keys = codes.decode(np.unique(codes.encode(keys)))  # sorted like voxelize's output: the order tells nothing
    return VoxelImage(points=offset + keys * voxel_size, voxel_size=voxel_size)


def _fraction(name: str, value: float, upper: float) -> float:
    value = float(value)
    if not (0.0 <= value < upper):
        raise SyntheticDataError(f"{name} must be a fraction in [0, {upper:g}), got {value!r}")
    return value


def drop_and_ghost(image: VoxelImage, rng: np.random.Generator, drop: float = 0.05,
                   ghost: float = 0.10) -> VoxelImage:
    """Shape-from-silhouette artefacts: drop voxels at random and add ghost voxels just outside the surface.

    Of the N voxels, ``round(drop N)`` chosen uniformly are removed. ``round(ghost N)`` ghosts are chosen
    uniformly among the empty face neighbours of the voxels (lattice sites next to the surface, outside the
    solid), so they lie on the image's lattice.

    Parameters
    ----------
    image : VoxelImage
        Voxel centres on one lattice (as :func:`handkin.voxelize.voxelize` makes them).
    rng : numpy.random.Generator
    drop : float in [0, 1)
    ghost : float >= 0
        Fractions of N.

    Returns
    -------
    VoxelImage
        Sorted by lattice index, without ``grid`` and ``origin``.

    Raises
    ------
    SyntheticDataError
        For a fraction out of range, points off a lattice, or fewer empty neighbours than ghosts asked for.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
    drop, ghost = _fraction("drop", drop, 1.0), _fraction("ghost", ghost, math.inf)
    offset, keys = _lattice(image)
    n = len(keys)
    n_drop, n_ghost = round(drop * n), round(ghost * n)
    codes = _Codes(keys)  # its box has a margin of one: it holds every face neighbour
    neighbours = np.unique(codes.encode((keys[:, None, :] + _FACES[None]).reshape(-1, 3)))
    empty = codes.decode(np.setdiff1d(neighbours, codes.encode(keys), assume_unique=True))
    if n_ghost > len(empty):
        raise SyntheticDataError(f"ghost = {ghost:g} asks for {n_ghost} ghost voxels but only {len(empty)} "
                                 "empty lattice sites touch the surface")
    kept = keys[np.sort(rng.choice(n, size=n - n_drop, replace=False))]
    ghosts = empty[np.sort(rng.choice(len(empty), size=n_ghost, replace=False))]
    return _image(offset, np.concatenate([kept, ghosts]), image.voxel_size)


def _carpal(hand: HandModel):
    """The palm's transverse (carpal) cylinder, in the palm link frame: the collision most along y."""
    solids = hand.description.link("palm").collisions
    return max(solids, key=lambda c: abs(c.origin.rotation[1, 2]))


def add_wrist_stub(image: VoxelImage, hand: HandModel, q, length: float = 0.05,
                   radius: float | None = None) -> VoxelImage:
    """Add a stub of forearm: a cylinder of voxels continuing the palm proximally from the wrist, joined to it.

    The cylinder's axis is the palm link frame's -x axis through the wrist centre (the palm link origin); it
    runs from the axis of the palm's carpal cylinder (inside the palm, so the two share voxel faces) to
    ``length`` beyond the wrist. It is no segment of the model: the estimator has to ignore it.

    Parameters
    ----------
    image : VoxelImage
        The hand's voxels, on one lattice.
    hand : HandModel
    q : (nq,) float
        The pose the image shows.
    length : float, metres
        How far the stub reaches proximally past the wrist centre.
    radius : float, metres, optional
        Default 1.6 times the palm's half thickness (17 mm for the default hand, a 35 mm thick wrist).

    Returns
    -------
    VoxelImage
        The union, on the image's lattice, sorted by lattice index, without ``grid`` and ``origin``.
    """
    carpal = _carpal(hand)
    radius = 1.6 * carpal.radius if radius is None else radius
    for label, value in (("length", length), ("radius", radius)):
        if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value > 0):
            raise SyntheticDataError(f"{label} must be a positive number of metres, got {value!r}")
    offset, keys = _lattice(image)
    M = pin.XYZQUATToSE3(hand.validate(q)[:7])
    start = float(carpal.origin.xyz[0])  # palm-frame x of the carpal axis
    centre = M.act(np.array([(start - length) / 2, 0.0, 0.0]))
    stub, _ = voxelize_solids([(centre - offset, M.rotation[:, 0], radius, start + length, -1)], image.voxel_size)
    return _image(offset, np.concatenate([keys, stub]), image.voxel_size)


# ------------------------------------------------------------------------------------------ the variants


def _side(hand: HandModel) -> str:
    """Right or left, from the side of the palm the thumb sits on."""
    cmc = next(j for j in hand.description.joints if j.name == "thumb_cmc_flexion")
    return "right" if cmc.origin.xyz[1] > 0 else "left"


def make_stress_sequence(variant: str, hand: HandModel | None = None, frames: int = 200,
                         voxel_size: float = 0.006, seed: int = 0, *,
                         base: str = "wave") -> tuple[np.ndarray, list[VoxelImage], dict]:
    """Poses, voxel images and ground truth of one stress variant.

    Parameters
    ----------
    variant : str
        One of :data:`STRESS_VARIANTS` (see the module docstring).
    hand : HandModel, optional
        The model the estimator uses (default :class:`HandModel`). The voxels and the truth come from it, except
        for "larger" and "smaller": there a hand built with ``HandDimensions.adult(scale=1.1 or 0.9 times the
        model's scale)`` makes both.
    frames : int, >= 2
        Poses of the underlying sequence; "fast" keeps every 4th, ``ceil(frames / 4)`` frames.
    voxel_size : float, metres
    seed : int
        ``np.random.default_rng(seed)`` draws the artefacts.
    base : {"fold", "fold-turn", "wave"}
        The paper's sequence the variants perturb; "fist-pinch" and "pip-dip" have motions of their own.

    Returns
    -------
    qs : (T, nq) float
        True configurations (Pinocchio order) of the hand that made the voxels.
    images : list of T VoxelImage
    info : dict
        ``variant``, ``base`` (the motion: the paper's sequence, or "fist-pinch" / "pip-dip"), ``init``
        ("first-truth", or "auto" for "turned-90": start the tracker from automatic initialisation), ``seed``,
        ``voxel_size``, ``frames`` (T), ``truth_hand_scale`` and ``model_hand_scale`` (1 = default hand),
        ``positions`` (T, 16, 3) metres and ``rotations`` (T, 16, 3, 3), the component frames of the hand that
        made the voxels; and per variant ``frame_stride`` and ``source_frames`` (fast), ``drop`` and ``ghost``
        (artefacts), ``wrist_length`` and ``wrist_radius`` metres (wrist), ``turn_deg`` (turned-90).

    Raises
    ------
    UnknownSequenceError
        For an unknown variant or base.
    SyntheticDataError
        For frames < 2 or a bad voxel size.
    """
    if variant not in STRESS_VARIANTS:
        raise UnknownSequenceError("stress variant", variant, STRESS_VARIANTS)
    if variant in ("fist-pinch", "pip-dip"):
        base = variant
    elif base not in SEQUENCES:
        raise UnknownSequenceError("sequence", base, SEQUENCES)
    frames = check_frames(frames)
    voxel_size = check_voxel_size(voxel_size)
    hand = hand if hand is not None else HandModel()
    model_scale = hand_scale(hand)
    info: dict = {"variant": variant, "base": base, "init": "first-truth", "seed": int(seed),
                  "voxel_size": voxel_size, "model_hand_scale": model_scale}
    truth_hand = hand
    if variant == "fist-pinch":
        qs = fist_pinch_sequence(hand, frames)
    elif variant == "pip-dip":
        qs = pip_dip_sequence(hand, frames)
    elif variant in SCALE_FACTORS:
        scale = model_scale * SCALE_FACTORS[variant]
        truth_hand = HandModel.adult(side=_side(hand), scale=scale)
        qs = make_sequence(base, truth_hand, frames)
    else:
        qs = make_sequence(base, hand, frames)
    if variant == "fast":
        source = np.arange(0, frames, FAST_STRIDE)
        qs = qs[source]
        info.update(frame_stride=FAST_STRIDE, source_frames=source)
    elif variant == "turned-90":
        qs = np.array([turn_palm(hand, q, _TURN_DEG) for q in qs])
        info.update(init="auto", turn_deg=_TURN_DEG)

    images = [voxelize(truth_hand, q, voxel_size) for q in qs]
    if variant == "artefacts":
        rng = np.random.default_rng(seed)
        drop, ghost = 0.05, 0.10
        images = [drop_and_ghost(image, rng, drop, ghost) for image in images]
        info.update(drop=drop, ghost=ghost)
    elif variant == "wrist":
        length, radius = 0.05, 1.6 * _carpal(hand).radius
        images = [add_wrist_stub(image, hand, q, length, radius) for image, q in zip(images, qs, strict=True)]
        info.update(wrist_length=length, wrist_radius=radius)

    truth = truth_track(truth_hand, qs)
    info.update(frames=len(qs), truth_hand_scale=hand_scale(truth_hand), positions=np.array(truth.positions),
                rotations=np.array(truth.rotations))
    logger.debug("stress variant %s: %d frames of %s", variant, len(qs), base)
    return qs, images, info
