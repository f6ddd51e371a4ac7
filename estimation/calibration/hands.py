"""Test hands that are not the model: seeded random proportions, a calibration sequence and test sequences.

:func:`random_hand` draws a hand about the adult one: each phalanx and metacarpal within +-:data:`LENGTH_SPREAD`,
the palm's width and its carpal part (wrist to the metacarpals' bases) within +-:data:`PALM_SPREAD`, each digit
radius within +-:data:`RADIUS_SPREAD` (uniform), and an overall size within :data:`SIZE_RANGE`, so that neither
the adult hand nor one scale of it is the hand. :func:`calibration_poses` poses it through what a user is asked
to do to calibrate: the hand open, spread, then each digit bent in turn, the palm turning a little between
frames. :func:`test_poses` gives the paper's three sequences (:func:`handkin.sequences.make_sequence`) and the
fist-pinch stress motion (:func:`handkin.stress.fist_pinch_sequence`).
"""

from __future__ import annotations

import math

import numpy as np

from handkin.dimensions import FINGERS, HandDimensions
from handkin.model import HandModel
from handkin.rotations import euler_to_matrix

from .parameters import PARAMETER_NAMES, dimensions_from, parameter_vector

__all__ = [
    "CALIBRATION_FRAMES",
    "LENGTH_SPREAD",
    "PALM_SPREAD",
    "RADIUS_SPREAD",
    "SIZE_RANGE",
    "TEST_SEQUENCES",
    "calibration_poses",
    "depth_frames",
    "random_hand",
    "rendered_voxels",
    "test_poses",
]

LENGTH_SPREAD = 0.15
PALM_SPREAD = 0.10
RADIUS_SPREAD = 0.10
SIZE_RANGE = (0.9, 1.1)
#: The test sequences: the paper's three and the fist-pinch stress motion.
TEST_SEQUENCES = ("fold", "fold-turn", "wave", "fist-pinch")
#: Frames of :func:`calibration_poses`.
CALIBRATION_FRAMES = 20


def random_hand(seed: int, *, side: str = "right") -> HandDimensions:
    """A hand of random proportions (module docstring), reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    adult = HandDimensions.adult(side=side)
    theta = parameter_vector(adult)
    spread = np.array([RADIUS_SPREAD if n.startswith("radius:") else PALM_SPREAD if n in ("palm_width",
                       "carpal_length") else LENGTH_SPREAD for n in PARAMETER_NAMES])
    theta = theta * rng.uniform(1.0 - spread, 1.0 + spread)
    return dimensions_from(adult, theta).scaled(float(rng.uniform(*SIZE_RANGE)))


def calibration_poses(hand: HandModel, *, frames: int = CALIBRATION_FRAMES) -> np.ndarray:
    """The calibration sequence of ``hand``: open (fingers together, then the rest pose), spread, then the thumb and
    each finger bent in turn (MCP, PIP and DIP together, two depths each), the palm turning by a few degrees
    between frames (palm frame at the origin, as :func:`handkin.sequences.make_sequence`).

    Parameters
    ----------
    hand : HandModel
    frames : int
        At least 8; the digits' bends are spread over what the open and spread frames leave.

    Returns
    -------
    (frames, nq) float, within the joint limits.
    """
    if int(frames) != frames or frames < 8:
        raise ValueError(f"frames must be an integer >= 8, got {frames!r}")
    frames = int(frames)
    deg = math.radians
    together = {f"{f}_mcp_abduction": deg(a) for f, a in zip(FINGERS, (-8.0, 0.0, 8.0, 14.0), strict=True)}
    spread = {f"{f}_mcp_abduction": deg(a) for f, a in zip(FINGERS, (12.0, 0.0, -10.0, -15.0), strict=True)}
    poses: list[dict] = [together, {}, spread, {**spread, "thumb_cmc_abduction": deg(40.0)}]
    bends = []
    for digit in ("thumb",) + FINGERS:
        for depth in (0.45, 0.8):
            if digit == "thumb":
                bends.append({"thumb_cmc_flexion": deg(35.0) * depth, "thumb_mcp_flexion": deg(50.0) * depth,
                              "thumb_ip_flexion": deg(70.0) * depth})
            else:
                bends.append({f"{digit}_mcp_flexion": deg(70.0) * depth, f"{digit}_pip_flexion": deg(90.0) * depth,
                              f"{digit}_dip_flexion": deg(60.0) * depth})
    extra = frames - len(poses)
    chosen = [bends[int(i)] for i in np.round(np.linspace(0, len(bends) - 1, extra))] if extra < len(bends) else (
        bends + [{}] * (extra - len(bends)))
    poses += chosen
    out = np.empty((frames, hand.nq))
    for k, joints in enumerate(poses[:frames]):
        wobble = 2 * math.pi * k / frames
        R = euler_to_matrix(np.radians([8.0 + 12.0 * math.sin(wobble), -6.0 + 10.0 * math.cos(wobble), 12.0]))
        out[k] = hand.configuration(rotation=R, joints=joints, clip=True)
    return out


def test_poses(hand: HandModel, name: str, frames: int) -> np.ndarray:
    """One of :data:`TEST_SEQUENCES` for ``hand``, (frames, nq)."""
    from handkin.sequences import make_sequence
    from handkin.stress import fist_pinch_sequence

    if name == "fist-pinch":
        return fist_pinch_sequence(hand, frames)
    if name not in TEST_SEQUENCES:
        raise ValueError(f"unknown test sequence {name!r}; expected one of {', '.join(TEST_SEQUENCES)}")
    return make_sequence(name, hand, frames)


def rendered_voxels(hand: HandModel, qs, voxel_size: float, *, surface=None) -> list:
    """Voxel images of the rendered solid (:class:`estimation.render.HandSurface`) at each pose: voxel centres on
    the world lattice ``voxel_size * k`` inside the solid.

    Parameters
    ----------
    hand : HandModel
    qs : (T, nq) float
    voxel_size : float, metres
    surface : HandSurface, optional
        Default ``HandSurface(hand)``.

    Returns
    -------
    list of VoxelImage
    """
    from handkin.io import VoxelImage
    from handkin.voxelize import check_hand_voxel_size

    from ..render import HandSurface

    v = check_hand_voxel_size(voxel_size)
    surf = surface or HandSurface(hand)
    out = []
    for q in np.atleast_2d(qs):
        outline = surf.placed(hand, q)["outline"].reshape(-1, 3)
        lo = (np.floor(outline.min(axis=0) / v) - 1) * v
        shape = np.ceil((outline.max(axis=0) - lo) / v).astype(int) + 2
        grid = surf.volume_grid(hand, q, lo, shape, v)
        out.append(VoxelImage(lo + v * np.argwhere(grid), v))
    return out


def depth_frames(hand: HandModel, qs, intrinsics, *, noise: float = 0.001, seed: int = 0, distance: float = 0.45):
    """Single-view depth images of the rendered hand at the poses, palm toward a camera ``distance`` metres away
    (:func:`estimation.rig.place_before_camera`), and the poses in the camera frame.

    Returns
    -------
    images : list of (H, W) uint16
    poses : (T, nq) float
    """
    from ..render import HandSurface, render_depth
    from ..rig import place_before_camera

    placed = place_before_camera(hand, qs, distance=distance)
    rng = np.random.default_rng(seed)
    surf = HandSurface(hand)
    return [render_depth(hand, q, intrinsics, surface=surf, noise=noise, rng=rng) for q in placed], placed
