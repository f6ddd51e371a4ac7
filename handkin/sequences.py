"""The paper's synthetic pose sequences (section 5) and harder variants for stress tests.

"In each sequence, finger joints underwent bending from -9 to 60 degrees. The first sequence bends the fingers
all at once. The second sequence adds rotation to the entire hand over the same range. Finally, the third
sequence delays the start of the bending of the fingers for each finger, producing a wave pattern."

Here every flexion joint of the fingers (MCP, PIP, DIP) and of the thumb (MCP, IP) follows a smooth bend
``-9 -> 60 -> -9`` degrees (a raised cosine); fold-turn also turns the whole hand about its long (x) axis over the
same range; wave gives each finger (thumb, index, middle, ring, little) a bend of half the sequence that starts
later than the one before. The abduction joints stay at the spread rest pose (q = 0).
"""

from __future__ import annotations

import math

import numpy as np

from .dimensions import FINGERS
from .exceptions import SyntheticDataError, UnknownSequenceError
from .model import HandModel
from .rotations import euler_to_matrix

__all__ = ["BEND_RANGE_DEG", "SEQUENCES", "flexion_joints", "make_sequence"]

#: The bend range of the paper, degrees.
BEND_RANGE_DEG = (-9.0, 60.0)
SEQUENCES = ("fold", "fold-turn", "wave")
_DIGITS = ("thumb",) + FINGERS

#: Where the hand sits: palm link origin (metres) and a fixed, slightly oblique orientation, so that no segment
#: axis lies along the voxel lattice.
_PALM_POSITION = np.array([0.0, 0.0, 0.0])
_PALM_RPY = np.radians([8.0, -6.0, 12.0])


def flexion_joints(digit: str) -> tuple[str, ...]:
    """The flexion joints that bend in the sequences, for one digit."""
    if digit == "thumb":
        return ("thumb_mcp_flexion", "thumb_ip_flexion")
    return (f"{digit}_mcp_flexion", f"{digit}_pip_flexion", f"{digit}_dip_flexion")


def _bend(phase: np.ndarray) -> np.ndarray:
    """Raised-cosine bend in radians: -9 deg at phase 0 and 1, 60 deg at 0.5; -9 outside [0, 1]."""
    lo, hi = np.radians(BEND_RANGE_DEG)
    p = np.clip(phase, 0.0, 1.0)
    return lo + (hi - lo) * 0.5 * (1.0 - np.cos(2 * math.pi * p))


def make_sequence(name: str, hand: HandModel, frames: int = 200) -> np.ndarray:
    """Poses of one of the paper's sequences.

    Parameters
    ----------
    name : {"fold", "fold-turn", "wave"}
    hand : HandModel
    frames : int, >= 2

    Returns
    -------
    (frames, nq) float, within the URDF limits.
    """
    if name not in SEQUENCES:
        raise UnknownSequenceError("sequence", name, SEQUENCES)
    if int(frames) != frames or frames < 2:
        raise SyntheticDataError(f"frames must be an integer >= 2, got {frames!r}")
    t = np.arange(frames) / (frames - 1)
    base_R = euler_to_matrix(_PALM_RPY)
    qs = np.empty((frames, hand.nq))
    for k in range(frames):
        joints = {}
        for d, digit in enumerate(_DIGITS):
            if name == "wave":  # each digit bends over half the sequence, starting 1/8 later than the one before
                phase = (t[k] - d * 0.125) / 0.5
            else:
                phase = t[k]
            for j in flexion_joints(digit):
                joints[j] = float(_bend(np.array(phase)))
        R = base_R
        if name == "fold-turn":
            R = base_R @ euler_to_matrix(np.array([float(_bend(np.array(t[k]))), 0.0, 0.0]))
        qs[k] = hand.configuration(position=_PALM_POSITION, rotation=R, joints=joints)
    return qs
