"""The reachable workspace of a digit's tip under the hand's joint limits, sampled.

:func:`reachable_workspace` draws the digit's joint angles uniformly within their limits (the other joints at
0, the palm link frame as the world), puts the fingertip there by :class:`handkin.kinematics.BatchKinematics`,
and measures the cloud of tips:

* **volume** by voxel occupancy: the number of cubes of side ``voxel_size`` that hold a tip, times the cube's
  volume. It is the volume of the reached set thickened by up to a voxel at its surface, less the cubes no
  sample fell in: the first term grows with ``voxel_size``, the second shrinks as the samples grow (figures in
  ``docs/benchmarks.md``, "Joint-limit experiments"). Compare limits at the same samples and cube size: the
  two biases are then nearly the same. The convex hull's volume (``hull_volume``, scipy's Qhull) is given beside
  it: an upper bound (the finger's workspace is a curved shell-like solid, far from convex).
* **sampling error**: the volume is measured on ``repeats`` independent draws (seeds ``seed``, ``seed + 1``,
  ...): ``volume`` is their mean and ``volume_std`` their standard deviation, the spread of one draw's estimate
  (the mean's is ``volume_std / sqrt(repeats)``);
  ``volume_half`` is the mean with half the samples, so ``volume - volume_half`` shows how far the estimate still
  moves with N (it grows toward the true occupancy from below).
* **extent**: the box of the tips, ``lower`` to ``upper``, metres in the palm link frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dimensions import FINGERS
from .exceptions import UnknownJointError
from .kinematics import BatchKinematics
from .model import HandModel

__all__ = ["DIGITS", "Workspace", "digit_joints", "reachable_workspace"]

#: The five digits, thumb first (the order of :meth:`HandModel.fingertips`).
DIGITS: tuple[str, ...] = ("thumb",) + FINGERS


def digit_joints(digit: str) -> tuple[str, ...]:
    """The URDF joints that move a digit's tip relative to the palm, proximal first."""
    if digit == "thumb":
        return ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion",
                "thumb_ip_flexion")
    if digit in FINGERS:
        return (f"{digit}_mcp_abduction", f"{digit}_mcp_flexion", f"{digit}_pip_flexion", f"{digit}_dip_flexion")
    raise UnknownJointError(digit, DIGITS)


@dataclass(frozen=True, eq=False)
class Workspace:
    """A digit's sampled fingertip workspace (see the module docstring for how each figure is measured).

    Attributes
    ----------
    digit : str
    points : (N, 3) float, metres
        The tips of the first draw, in the palm link frame.
    samples : int
        Configurations per draw.
    voxel_size : float, metres
    volume : float, m^3
        Voxel-occupancy volume, mean over the draws.
    volume_std : float, m^3
        Standard deviation of the draws' volumes (0 for one draw).
    volume_half : float, m^3
        Mean voxel-occupancy volume of the first half of each draw.
    volumes : (repeats,) float, m^3
    hull_volume : float, m^3
        Convex hull of the first draw's tips.
    lower, upper : (3,) float, metres
        The box of every draw's tips.
    """

    digit: str
    points: np.ndarray
    samples: int
    voxel_size: float
    volume: float
    volume_std: float
    volume_half: float
    volumes: np.ndarray
    hull_volume: float
    lower: np.ndarray
    upper: np.ndarray

    @property
    def extent(self) -> np.ndarray:
        """(3,) float, metres: the box's size along the palm frame's x, y, z."""
        return self.upper - self.lower


def _occupied_volume(points: np.ndarray, voxel_size: float) -> float:
    keys = np.floor(points / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    codes = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one integer per cube
    return float(len(np.unique(codes))) * voxel_size**3


def _same_kinematics(a, b) -> bool:
    """Whether hands ``a`` and ``b`` place their fingertips alike: the same joints at the same placements and the
    same fingertip points (their limits aside)."""
    return (a.model.names.tolist() == b.model.names.tolist()
            and all(np.allclose(x.homogeneous, y.homogeneous, rtol=0, atol=1e-12)
                    for x, y in zip(a.model.jointPlacements, b.model.jointPlacements, strict=True))
            and all(np.allclose(s, t, rtol=0, atol=1e-12)
                    for (_, s), (_, t) in zip(a.fingertip_links, b.fingertip_links, strict=True)))


def reachable_workspace(hand: HandModel, digit: str, *, samples: int = 100_000, voxel_size: float = 0.004,
                        repeats: int = 5, seed: int = 0, limits=None, degrees: bool = False,
                        kinematics: BatchKinematics | None = None) -> Workspace:
    """Sample the fingertip workspace of one digit under the hand's limits (or ``limits``).

    Parameters
    ----------
    hand : HandModel
    digit : {"thumb", "index", "middle", "ring", "little"}
    samples : int
        Configurations per draw (>= 4).
    voxel_size : float, metres
        Side of the occupancy cubes.
    repeats : int
        Independent draws (>= 1); their spread is the sampling error.
    seed : int
        Draw ``r`` uses ``np.random.default_rng(seed + r)``.
    limits : JointLimits or mapping, optional
        Limits to apply first (:meth:`HandModel.with_limits`, ``degrees`` as there).
    kinematics : BatchKinematics, optional
        Reuse one built for ``hand`` (also with other ``limits``: limits do not change the kinematics).

    Returns
    -------
    Workspace
    """
    joints = digit_joints(digit)
    if isinstance(samples, bool) or int(samples) != samples or samples < 4:
        raise ValueError(f"samples must be an integer >= 4, got {samples!r}")
    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    samples, repeats = int(samples), int(repeats)
    if limits is not None:
        hand = hand.with_limits(limits, degrees=degrees)
    if kinematics is not None and not _same_kinematics(kinematics.hand, hand):
        raise ValueError("kinematics must be a BatchKinematics of this hand (its joints and fingertips; the limits "
                         "may differ): leave it out to build one")
    fk = kinematics if kinematics is not None else BatchKinematics(hand)
    idx = np.array([hand.joint_index(j) for j in joints])
    k = np.array([hand.joint_names.index(j) for j in joints])
    lo, hi = hand.joint_lower[k], hand.joint_upper[k]
    tip = DIGITS.index(digit)
    volumes, halves, first, box_lo, box_hi = [], [], None, np.full(3, np.inf), np.full(3, -np.inf)
    for r in range(repeats):
        rng = np.random.default_rng(seed + r)
        qs = np.repeat(hand.neutral()[None], samples, axis=0)  # palm at the origin: tips in the palm link frame
        qs[:, idx] = rng.uniform(lo, hi, size=(samples, len(idx)))
        points = fk.fingertips(qs)[:, tip]
        volumes.append(_occupied_volume(points, voxel_size))
        halves.append(_occupied_volume(points[: samples // 2], voxel_size))
        box_lo, box_hi = np.minimum(box_lo, points.min(axis=0)), np.maximum(box_hi, points.max(axis=0))
        if first is None:
            first = points
    from scipy.spatial import ConvexHull  # imported here: scipy.spatial is only needed for this figure

    spread = np.ptp(first, axis=0)
    hull = ConvexHull(first).volume if np.all(spread > 1e-9) else 0.0
    volumes = np.array(volumes)
    return Workspace(digit, first, samples, float(voxel_size), float(volumes.mean()),
                     float(volumes.std(ddof=1)) if repeats > 1 else 0.0, float(np.mean(halves)), volumes,
                     float(hull), box_lo, box_hi)
