"""Robot hands: a Pinocchio model read from a URDF or an MJCF file, with its :class:`~.mapping.HandMapping`.

Two are built in, read from the MJCF files (and meshes) that the ``gymnasium-robotics`` package ships, never
copied into this repository: the Shadow Dexterous Hand (``shadow``: ``envs/assets/hand/reach.xml``, the hand of the
Fetch/Shadow "HandReach" tasks) and the Adroit hand (``adroit``: ``envs/assets/adroit_hand/adroit_pen.xml``, the
hand on a fixed forearm). Install them with ``pip install handkin[robots]``.

Pinocchio's MJCF parser reads only the first body tree of a scene and does not follow ``<include>`` the way
MuJoCo does, so an MJCF file is first compiled by MuJoCo (which resolves includes, defaults and meshes), saved back
as one flat file, and the robot's body subtree (``mapping.root``) is cut out of it, without its geoms (kinematics
needs none), for Pinocchio to read. The result is tested against MuJoCo's own forward kinematics.

Coupled joints: the Shadow and Adroit fingers' distal joints J0 are tied to the middle joints J1 by a fixed tendon
(``T_FFJ1c``: ``0.00705 q_J0 - 0.00805 q_J1`` within +-0.001), so the built-in mappings make J0 follow
``q_J0 = (0.00805 / 0.00705) q_J1``, the tendon's rest length, and retargeting solves for J1 only. The wrist
joints (WRJ0, WRJ1) cannot change the palm-relative key vectors and are held at 0.
"""

from __future__ import annotations

import importlib.util
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from .exceptions import MappingError, MissingExtraError, RobotModelError, UnknownRobotError
from .kinematics import joint_axes
from .mapping import DIGITS, HandMapping, load_mapping

__all__ = ["ROBOTS", "RobotHand", "builtin_mapping", "gymnasium_assets", "load_robot", "robot_path"]

#: The built-in robots.
ROBOTS = ("shadow", "adroit")

#: The distal joints J0 follow J1 at the ratio of the coefficients of the coupling tendon T_xxJ1c.
_J0_RATIO = 0.00805 / 0.00705
_PALM_AXES = {"fingers": [0.0, 0.0, 1.0], "thumb": [1.0, 0.0, 0.0]}  # Shadow and Adroit palms alike


def _shadow_like(prefix: str, root: str) -> dict:
    return {
        "palm": f"{prefix}palm",
        "palm_axes": _PALM_AXES,
        "fingertips": {d: f"{prefix}S_{p}tip" for d, p in zip(DIGITS, ("th", "ff", "mf", "rf", "lf"), strict=True)},
        "missing": [],
        "fixed": {f"{prefix}WRJ1": 0.0, f"{prefix}WRJ0": 0.0},
        "coupled": {f"{prefix}{f}J0": {"joint": f"{prefix}{f}J1", "ratio": _J0_RATIO}
                    for f in ("FF", "MF", "RF", "LF")},
        "root": root,
    }


_BUILTIN = {
    "shadow": (("envs", "assets", "hand", "reach.xml"), _shadow_like("robot0:", "robot0:hand mount")),
    "adroit": (("envs", "assets", "adroit_hand", "adroit_pen.xml"), _shadow_like("", "forearm")),
}


def gymnasium_assets() -> Path:
    """The folder of ``gymnasium_robotics`` (found without importing it: its import prints warnings).

    Raises
    ------
    MissingExtraError
        When the package is not installed; the message names the ``robots`` extra.
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise MissingExtraError("the built-in robot hands (shadow, adroit) are read from the gymnasium-robotics "
                                "package, which is not installed: pip install handkin[robots]")
    return Path(next(iter(spec.submodule_search_locations)))


def robot_path(name: str) -> Path:
    """The MJCF file of a built-in robot (see the module's docstring)."""
    if name not in _BUILTIN:
        raise UnknownRobotError(name, ROBOTS)
    path = gymnasium_assets().joinpath(*_BUILTIN[name][0])
    if not path.is_file():
        raise RobotModelError(f"the installed gymnasium-robotics has no {path.name} where expected ({path}): "
                              "reinstall it (pip install handkin[robots])")
    return path


def builtin_mapping(name: str) -> HandMapping:
    """The mapping of a built-in robot (see the module's docstring)."""
    if name not in _BUILTIN:
        raise UnknownRobotError(name, ROBOTS)
    return HandMapping.from_dict(_BUILTIN[name][1], source=f"the {name} mapping")


def _mjcf_subtree(path: Path, palm: str, root: str | None) -> tuple[str, str]:
    """The robot's body subtree of an MJCF scene as a stand-alone MJCF document without geoms, and the name of
    its root body."""
    try:
        import mujoco
    except ImportError:
        raise MissingExtraError("reading an MJCF robot needs mujoco: pip install handkin[robots]") from None
    try:
        compiled = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:  # MuJoCo's compiler reports a bad file as ValueError
        raise RobotModelError(f"{path}: MuJoCo cannot read this MJCF file: {exc}") from None
    with tempfile.TemporaryDirectory(prefix="handkin-mjcf-") as folder:
        flat = Path(folder) / "flat.xml"
        mujoco.mj_saveLastXML(str(flat), compiled)
        document = ET.parse(flat).getroot()
    worldbody = document.find("worldbody")
    bodies = {b.get("name"): b for b in document.iter("body")}
    if palm not in bodies:
        raise MappingError(f"the mapping's palm {palm!r} is not a body of {path.name}", name=palm)
    if root is None:
        root = next(b.get("name") for b in worldbody.findall("body") if palm in {x.get("name") for x in b.iter("body")})
    if root not in bodies:
        raise MappingError(f"the mapping's root {root!r} is not a body of {path.name}", name=root)
    subtree = bodies[root]
    if palm not in {b.get("name") for b in subtree.iter("body")}:
        raise MappingError(f"the mapping's palm {palm!r} is not inside its root body {root!r}", name=palm)
    for element in list(subtree.iter()):
        for child in list(element):
            if child.tag in ("geom", "camera", "light"):
                element.remove(child)
    out = ET.Element("mujoco", model=document.get("model", "robot"))
    compiler = document.find("compiler")
    ET.SubElement(out, "compiler", angle=compiler.get("angle", "radian") if compiler is not None else "radian")
    defaults = document.find("default")
    if defaults is not None:
        out.append(defaults)
    ET.SubElement(out, "worldbody").append(subtree)
    return ET.tostring(out, encoding="unicode"), root


def _read_model(path: Path, mapping: HandMapping) -> pin.Model:
    suffix = path.suffix.lower()
    if suffix == ".urdf":
        try:
            return pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise RobotModelError(f"{path}: Pinocchio cannot read this URDF: {exc}") from None
    text, _ = _mjcf_subtree(path, mapping.palm, mapping.root)
    with tempfile.TemporaryDirectory(prefix="handkin-mjcf-") as folder:  # Pinocchio reads MJCF from a file only
        robot_file = Path(folder) / "robot.xml"
        robot_file.write_text(text, encoding="utf-8")
        try:
            return pin.buildModelFromMJCF(str(robot_file))
        except (RuntimeError, ValueError) as exc:
            raise RobotModelError(f"{path}: Pinocchio cannot read the robot of this MJCF file: {exc}") from None


def _frame_id(model: pin.Model, name: str, what: str, source: str) -> int:
    if not model.existFrame(name):
        links = sorted({f.name for f in model.frames if f.type in (pin.BODY, pin.OP_FRAME)})
        raise MappingError(f"the mapping's {what} {name!r} is not a link or site of the robot {source} (it has "
                           f"{', '.join(links[:40])}{', ...' if len(links) > 40 else ''})", name=name)
    for kind in (pin.BODY, pin.OP_FRAME):  # a body rather than a joint frame of the same name
        if model.existFrame(name, kind):
            return model.getFrameId(name, kind)
    return model.getFrameId(name)


@dataclass(frozen=True, eq=False)
class RobotHand:
    """A robot hand ready to retarget onto.

    Attributes
    ----------
    name : str
        A built-in name or the file's stem.
    path : pathlib.Path
        The URDF or MJCF file it was read from (MuJoCo replays it).
    model : pinocchio.Model
        Its kinematics; one coordinate per joint.
    mapping : HandMapping
    palm_frame : int
    tip_frames : tuple of int
        Pinocchio frame ids of the palm and of the mapped fingertips (``mapping.digits`` order).
    """

    name: str
    path: Path
    model: pin.Model
    mapping: HandMapping
    palm_frame: int
    tip_frames: tuple[int, ...]

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Every robot joint, Pinocchio (tree) order: the columns of the retargeted trajectory."""
        return tuple(self.model.names[1:])

    @cached_property
    def lower(self) -> np.ndarray:
        """(nq,) lower joint limits, radians (metres for prismatic joints), Pinocchio order."""
        return np.asarray(self.model.lowerPositionLimit, dtype=float).copy()

    @cached_property
    def upper(self) -> np.ndarray:
        """(nq,) upper joint limits."""
        return np.asarray(self.model.upperPositionLimit, dtype=float).copy()

    def keypoints(self, q) -> np.ndarray:
        """The palm origin and the mapped fingertips in the palm frame at ``q``, by Pinocchio.

        Parameters
        ----------
        q : (nq,) float
            Robot joint values, Pinocchio order.

        Returns
        -------
        (1 + D, 3) float, metres
            Row 0 the palm origin (zeros), then one row per digit of ``mapping.digits``.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"q must be ({self.model.nq},) robot joint values, got shape {q.shape}")
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, q)
        palm = data.oMf[self.palm_frame]
        points = [np.zeros(3)]
        for digit, f in zip(self.mapping.digits, self.tip_frames, strict=True):
            M = data.oMf[f]
            tip = M.translation + M.rotation @ self.mapping.tip_offsets.get(digit, np.zeros(3))
            points.append(palm.rotation.T @ (tip - palm.translation))
        return np.array(points)


def load_robot(robot: str | os.PathLike, mapping: str | os.PathLike | HandMapping | None = None) -> RobotHand:
    """A robot hand: a built-in name (:data:`ROBOTS`) or a URDF / MJCF path with its mapping.

    Parameters
    ----------
    robot : str or path-like
        "shadow", "adroit", or the path of a ``.urdf`` or ``.xml`` (MJCF) file.
    mapping : path-like or HandMapping, optional
        The mapping file (JSON, :mod:`~.mapping`); required for a path, optional for a built-in robot (replaces
        its own mapping).

    Raises
    ------
    UnknownRobotError
        For a name that is not built in and not an existing ``.urdf`` / ``.xml`` file.
    MissingExtraError
        For a built-in robot without ``gymnasium-robotics`` installed.
    MappingError
        For a missing or malformed mapping, or one naming a link or joint the robot does not have.
    RobotModelError
        For a file Pinocchio or MuJoCo cannot read, or with joints of more than one coordinate.
    """
    name = str(robot)
    if name in _BUILTIN:
        path = robot_path(name)
        default = builtin_mapping(name)
    else:
        path = Path(robot)
        if path.suffix.lower() not in (".urdf", ".xml") or not path.is_file():
            raise UnknownRobotError(name, ROBOTS)
        name, default = path.stem, None
    if isinstance(mapping, HandMapping):
        chosen = mapping
    elif mapping is not None:
        chosen = load_mapping(mapping)
    elif default is not None:
        chosen = default
    else:
        raise MappingError(f"robot {path}: give its mapping file (which link is the palm and which each fingertip)")
    model = _read_model(path, chosen)
    try:
        joint_axes(model)  # every joint revolute or prismatic, of one coordinate
    except RobotModelError as exc:
        raise RobotModelError(f"{path}: {exc}") from None
    names = set(model.names[1:])
    for joint in [*chosen.fixed, *chosen.coupled, *(d for d, _ in chosen.coupled.values())]:
        if joint not in names:
            raise MappingError(f"the mapping names joint {joint!r}, which the robot {path.name} does not have",
                               name=joint)
    palm = _frame_id(model, chosen.palm, "palm", path.name)
    tips = tuple(_frame_id(model, chosen.fingertips[d], f"{d} fingertip", path.name) for d in chosen.digits)
    return RobotHand(name=name, path=path, model=model, mapping=chosen, palm_frame=palm, tip_frames=tips)
