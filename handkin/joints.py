"""The paper's joint structure E: one record per anatomical joint, in the segments' component frames."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = ["JointSpec", "JointType"]


class JointType(str, enum.Enum):
    """The paper's three joint types (section 4.1) and their numbers of constraint equations."""

    BALL = "ball"  # 3 DOF, C_b (3 equations)
    HARDY_SPICER = "hardy-spicer"  # 2 DOF, C_b + C_h (4 equations)
    REVOLUTE = "revolute"  # 1 DOF, C_b + C_r (5 equations)

    @property
    def dof(self) -> int:
        return {"ball": 3, "hardy-spicer": 2, "revolute": 1}[self.value]

    @property
    def n_equations(self) -> int:
        return 6 - self.dof


@dataclass(frozen=True, eq=False)
class JointSpec:
    """One joint of the paper's E = (i, j, a_ij, a_ji, q_ij, q_ji).

    Attributes
    ----------
    name : str
        Anatomical name, e.g. ``"index_mcp"``.
    type : JointType
    parent, child : str
        Segment names (i and j); ``parent_index``, ``child_index`` index :data:`SEGMENT_NAMES`.
    a_ij : (3,) float, metres
        From the centroid of segment i to the joint centre, in i's component frame.
    a_ji : (3,) float, metres
        From the centroid of segment j to the joint centre, in j's component frame.
    q_ij, q_ji : (3,) float, unit, or None for a ball joint
        Revolute: the joint axis in i's and in j's frame (equal in the world on the manifold).
        Hardy-Spicer: the axis fixed in i (abduction) and the axis fixed in j (flexion), at right angles.
    urdf_joints : tuple of str
        The URDF revolute joints that realise this joint, proximal first.
    """

    name: str
    type: JointType
    parent: str
    child: str
    parent_index: int
    child_index: int
    a_ij: np.ndarray
    a_ji: np.ndarray
    q_ij: np.ndarray | None
    q_ji: np.ndarray | None
    urdf_joints: tuple[str, ...]
