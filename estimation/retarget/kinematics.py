"""Forward kinematics of a Pinocchio model as CasADi expressions.

Pinocchio's own CasADi bindings (``pinocchio.casadi``) are not part of the PyPI wheel, so the chain is written
out here from the model's own numbers: each joint's placement in its parent (``model.jointPlacements``), its
motion axis (the joint's motion subspace ``S``, from Pinocchio's ``JointModel.calc``), and each frame's placement
in its joint (``model.frames[i].placement``). The expressions are tested against ``pin.framesForwardKinematics``.
Only joints of one coordinate (revolute or prismatic, about any axis) are supported: robot hands have no other.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

from .exceptions import RobotModelError

__all__ = ["frame_placements", "joint_axes"]


def joint_axes(model: pin.Model) -> list[tuple[str, np.ndarray]]:
    """The kind and unit axis of every joint of ``model`` after the universe.

    Returns
    -------
    list of (kind, axis)
        ``kind`` is "revolute" or "prismatic"; ``axis`` (3,) float, unit, in the joint's own frame.

    Raises
    ------
    RobotModelError
        For a joint of more than one coordinate (a free-flyer, a spherical joint...) or a mimic joint.
    """
    out = []
    for i in range(1, model.njoints):
        joint = model.joints[i]
        if joint.nq != 1 or joint.nv != 1:
            raise RobotModelError(f"joint {model.names[i]!r} ({joint.shortname()}) has {joint.nq} coordinates: "
                                  "only revolute and prismatic joints of one coordinate are supported")
        data = joint.createData()
        joint.calc(data, np.zeros(1))
        S = np.asarray(data.S, dtype=float).reshape(6)
        linear, angular = S[:3], S[3:]
        if np.linalg.norm(angular) > 1e-12 and np.linalg.norm(linear) < 1e-12:
            out.append(("revolute", angular / np.linalg.norm(angular)))
        elif np.linalg.norm(linear) > 1e-12 and np.linalg.norm(angular) < 1e-12:
            out.append(("prismatic", linear / np.linalg.norm(linear)))
        else:
            raise RobotModelError(f"joint {model.names[i]!r} ({joint.shortname()}) is neither a revolute nor a "
                                  "prismatic joint")
    return out


def _rotation(axis: np.ndarray, angle) -> ca.SX:
    """Rodrigues' formula, ``I + sin(a) [k]x + (1 - cos(a)) [k]x^2``, as a (3, 3) SX; terms of zero axis
    components vanish (CasADi drops products with constant zeros), so a joint about x, y or z costs two
    trigonometric nodes and a few products."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    K2 = K @ K
    s, c = ca.sin(angle), 1 - ca.cos(angle)
    R = ca.SX.eye(3)
    for r in range(3):
        for col in range(3):
            term = 0
            if K[r, col] != 0.0:
                term = term + s * K[r, col]
            if K2[r, col] != 0.0:
                term = term + c * K2[r, col]
            if not isinstance(term, int):
                R[r, col] = R[r, col] + term
    return R


def _constant(M: pin.SE3) -> tuple[ca.SX, ca.SX]:
    R = ca.SX(ca.DM(np.asarray(M.rotation)))
    p = ca.SX(ca.DM(np.asarray(M.translation).reshape(3, 1)))
    return R, p


def frame_placements(model: pin.Model, frame_ids, q: ca.SX) -> list[tuple[ca.SX, ca.SX]]:
    """World placements of some frames of ``model`` at the symbolic configuration ``q``.

    Parameters
    ----------
    model : pinocchio.Model
        Joints of one coordinate each (:func:`joint_axes`).
    frame_ids : sequence of int
        Frame indices (``model.getFrameId``).
    q : (nq, 1) casadi.SX
        The configuration, Pinocchio order (radians, metres).

    Returns
    -------
    list of (R, p)
        Per frame: rotation (3, 3) SX, world from frame, and position (3, 1) SX, metres; the same numbers as
        ``pin.framesForwardKinematics`` gives in ``data.oMf``.
    """
    axes = joint_axes(model)
    if q.shape != (model.nq, 1):
        raise RobotModelError(f"q must be ({model.nq}, 1), got {q.shape}")
    needed = set()
    for f in frame_ids:  # only the chains that lead to the frames asked for
        j = model.frames[f].parentJoint
        while j > 0:
            needed.add(j)
            j = model.parents[j]
    placements: dict[int, tuple[ca.SX, ca.SX]] = {0: (ca.SX.eye(3), ca.SX.zeros(3, 1))}
    for j in range(1, model.njoints):
        if j not in needed:
            continue
        R_parent, p_parent = placements[model.parents[j]]
        R_fixed, p_fixed = _constant(model.jointPlacements[j])
        R, p = R_parent @ R_fixed, p_parent + R_parent @ p_fixed  # the joint's frame at q = 0
        kind, axis = axes[j - 1]
        angle = q[model.joints[j].idx_q]
        if kind == "revolute":
            R = R @ _rotation(axis, angle)
        else:
            p = p + R @ ca.SX(ca.DM(axis.reshape(3, 1))) * angle
        placements[j] = (R, p)
    out = []
    for f in frame_ids:
        frame = model.frames[f]
        R_joint, p_joint = placements[frame.parentJoint]
        R_fixed, p_fixed = _constant(frame.placement)
        out.append((R_joint @ R_fixed, p_joint + R_joint @ p_fixed))
    return out
