"""Load the hand in other simulators and set a handkin ``q`` in them by joint name.

In the style of ``robot_descriptions.loaders``: one small function per simulator, each importing its simulator
lazily, so that ``import handkin.loaders`` costs nothing and works without any of them. A missing simulator
raises :class:`ImportError` that names the extra to install (``pip install handkin[test]``).

Joints are always mapped by URDF name: Pinocchio, MuJoCo and PyBullet order joints by tree, yourdfpy by file.

>>> import handkin
>>> from handkin.loaders import load_mujoco, mujoco_qpos
>>> hand = handkin.HandModel()
>>> model = load_mujoco()                       # doctest: +SKIP
>>> qpos = mujoco_qpos(model, hand, hand.neutral())  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType

import numpy as np

from . import URDF_PATH
from .exceptions import ConfigurationError, UnknownJointError, URDFError

__all__ = [
    "load_mujoco",
    "load_pybullet",
    "load_yourdfpy",
    "mujoco_qpos",
    "pybullet_link_placements",
    "pybullet_set_configuration",
]

_EXTRA = "pip install handkin[test]"


def _require(module: str) -> ModuleType:
    """Import a simulator module, or raise ImportError saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{module} is not installed; handkin.loaders needs it: `{_EXTRA}`") from exc


def _urdf_file(urdf_path: str | os.PathLike) -> Path:
    path = Path(urdf_path)
    if not path.is_file():
        raise URDFError(f"{path}: no such URDF file")
    return path


# --------------------------------------------------------------------------------------------- MuJoCo


def load_mujoco(urdf_path: str | os.PathLike = URDF_PATH, *, free: bool = True):
    """The hand as a :class:`mujoco.MjModel`.

    Parameters
    ----------
    urdf_path : path-like
        A hand URDF; default :data:`handkin.URDF_PATH`.
    free : bool
        True (default): the palm gets a free joint, so that ``qpos`` holds the palm pose like handkin's ``q``.
        False: MuJoCo's plain URDF import, which welds the palm to the world at the identity.

    Returns
    -------
    mujoco.MjModel
        One body per URDF link (the file asks MuJoCo not to fuse any), named as the links; joints named as
        the URDF joints.

    Raises
    ------
    ImportError
        MuJoCo is not installed.
    URDFError
        The file is missing or MuJoCo cannot compile it.
    """
    mujoco = _require("mujoco")
    path = _urdf_file(urdf_path)
    try:
        if not free:
            return mujoco.MjModel.from_xml_path(str(path))
        spec = mujoco.MjSpec.from_file(str(path))
        root = spec.worldbody.first_body()
        if root is None:
            raise URDFError(f"{path}: MuJoCo found no body to attach a free joint to")
        root.add_freejoint()
        return spec.compile()
    except ValueError as exc:  # MuJoCo reports parse and compile errors as ValueError
        raise URDFError(f"{path}: MuJoCo could not load the URDF ({exc})") from exc


def mujoco_qpos(model, hand, q) -> np.ndarray:
    """MuJoCo's ``qpos`` for a handkin configuration, joint by joint name.

    Parameters
    ----------
    model : mujoco.MjModel
        From :func:`load_mujoco`.
    hand : HandModel
    q : (hand.nq,) float
        Palm position (metres), quaternion (x, y, z, w) and joint angles (radians) in Pinocchio order.

    Returns
    -------
    (model.nq,) float
        Set it with ``data.qpos[:] = mujoco_qpos(model, hand, q)`` then ``mujoco.mj_kinematics(model, data)``.
        A free joint's quaternion is stored (w, x, y, z), as MuJoCo wants.

    Raises
    ------
    ConfigurationError
        q is malformed, or the model's palm is welded (``free=False``) and q's palm is not at the identity.
    UnknownJointError
        The model lacks one of the hand's joints.
    """
    mujoco = _require("mujoco")
    q = hand.validate(q)
    qpos = np.array(model.qpos0, dtype=float)
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if free:
        a = int(model.jnt_qposadr[free[0]])
        qpos[a: a + 3] = q[:3]
        qpos[a + 3: a + 7] = np.roll(q[3:7], 1)  # (x, y, z, w) -> (w, x, y, z)
    elif not (np.allclose(q[:3], 0.0, atol=1e-12) and np.isclose(abs(q[6]), 1.0, atol=1e-12)):
        raise ConfigurationError(
            "this MuJoCo model welds the palm to the world at the identity; load it with "
            f"load_mujoco(free=True) or pass q with the palm at the origin, got palm pose {q[:7].tolist()}"
        )
    known = tuple(model.joint(j).name for j in range(model.njnt))
    for name, angle in hand.joint_angles(q).items():
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise UnknownJointError(name, known)
        qpos[model.jnt_qposadr[j]] = angle
    return qpos


# --------------------------------------------------------------------------------------------- PyBullet


def load_pybullet(client: int, urdf_path: str | os.PathLike = URDF_PATH, *, fixed_base: bool = False) -> int:
    """Load the hand into a PyBullet physics client.

    Parameters
    ----------
    client : int
        A physics client id, e.g. ``pybullet.connect(pybullet.DIRECT)``.
    urdf_path : path-like
        Default :data:`handkin.URDF_PATH`.
    fixed_base : bool
        Weld the palm to the world.

    Returns
    -------
    int
        The body id. The inertias are the file's (``URDF_USE_INERTIA_FROM_FILE``), not recomputed from the
        cylinders. Note that PyBullet's base pose is the palm's inertial (centroid) frame, not its link frame:
        use :func:`pybullet_set_configuration` and :func:`pybullet_link_placements`, which convert.

    Raises
    ------
    ImportError
        PyBullet is not installed.
    URDFError
        The file is missing or PyBullet cannot load it.
    """
    p = _require("pybullet")
    path = _urdf_file(urdf_path)
    try:
        return p.loadURDF(str(path), useFixedBase=fixed_base, flags=p.URDF_USE_INERTIA_FROM_FILE,
                          physicsClientId=client)
    except p.error as exc:
        raise URDFError(f"{path}: PyBullet could not load the URDF ({exc})") from exc


def _pybullet_joints(p, client: int, body: int) -> dict[str, tuple[int, str]]:
    """URDF joint name -> (PyBullet joint index, child link name)."""
    out = {}
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        info = p.getJointInfo(body, i, physicsClientId=client)
        out[info[1].decode()] = (i, info[12].decode())
    return out


def pybullet_set_configuration(client: int, body: int, hand, q) -> None:
    """Put a handkin configuration into a PyBullet body (palm pose and joint angles by name).

    Parameters
    ----------
    client, body : int
        From ``pybullet.connect`` and :func:`load_pybullet`.
    hand : HandModel
    q : (hand.nq,) float
        The palm pose is that of its URDF link frame; it is converted to PyBullet's centroid frame here.

    Raises
    ------
    ConfigurationError
        q is malformed.
    UnknownJointError
        The body lacks one of the hand's joints.
    """
    p = _require("pybullet")
    q = hand.validate(q)
    joints = _pybullet_joints(p, client, body)
    local_pos, local_orn = p.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]
    pos, orn = p.multiplyTransforms(q[:3].tolist(), q[3:7].tolist(), local_pos, local_orn)
    p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=client)
    for name, angle in hand.joint_angles(q).items():
        if name not in joints:
            raise UnknownJointError(name, tuple(joints))
        p.resetJointState(body, joints[name][0], angle, physicsClientId=client)


def pybullet_link_placements(client: int, body: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World (position (3,) metres, rotation (3, 3)) of every URDF link frame of a PyBullet body, by link name.

    The base's link frame is recovered from PyBullet's base (centroid) pose; the others are
    ``getLinkState(..., computeForwardKinematics=True)[4:6]``.
    """
    p = _require("pybullet")

    def pose(position, orientation) -> tuple[np.ndarray, np.ndarray]:
        R = np.array(p.getMatrixFromQuaternion(orientation), dtype=float).reshape(3, 3)
        return np.array(position, dtype=float), R

    base_name = p.getBodyInfo(body, physicsClientId=client)[0].decode()
    com_pos, com_orn = p.getBasePositionAndOrientation(body, physicsClientId=client)
    local_pos, local_orn = p.getDynamicsInfo(body, -1, physicsClientId=client)[3:5]
    inv_pos, inv_orn = p.invertTransform(local_pos, local_orn)
    out = {base_name: pose(*p.multiplyTransforms(com_pos, com_orn, inv_pos, inv_orn))}
    for index, child in _pybullet_joints(p, client, body).values():
        state = p.getLinkState(body, index, computeForwardKinematics=True, physicsClientId=client)
        out[child] = pose(state[4], state[5])
    return out


# --------------------------------------------------------------------------------------------- yourdfpy


def load_yourdfpy(urdf_path: str | os.PathLike = URDF_PATH):
    """The hand as a :class:`yourdfpy.URDF` with its scene graph built (no meshes are loaded).

    Set a configuration by joint name with ``robot.update_cfg(hand.joint_angles(q))``; yourdfpy's root is the
    palm, so ``robot.get_transform(link, "palm")`` is a link's pose in the palm frame.

    Raises
    ------
    ImportError
        yourdfpy is not installed.
    URDFError
        The file is missing or yourdfpy cannot parse it.
    """
    yourdfpy = _require("yourdfpy")
    path = _urdf_file(urdf_path)
    try:  # yourdfpy recovers from broken XML with a partial robot; refuse it instead
        ET.parse(path)
    except ET.ParseError as exc:
        raise URDFError(f"{path}: not valid XML ({exc})") from exc
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except (ValueError, KeyError) as exc:
        raise URDFError(f"{path}: yourdfpy could not load the URDF ({exc})") from exc
