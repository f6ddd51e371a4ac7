"""Retargeting tracked human hand poses onto robot hands.

Usage (the built-in robots need ``pip install handkin[robots]``)::

    from handkin.io import load_poses
    from estimation.retarget import Retargeter, load_robot, save_robot_csv

    robot = load_robot("shadow")                      # or load_robot("my_hand.urdf", "my_hand.json")
    result = Retargeter(robot).retarget(load_poses("poses.npz"))
    save_robot_csv("shadow.csv", result.joint_names, result.q)
"""

from __future__ import annotations

from .exceptions import MappingError, MissingExtraError, RetargetError, RobotModelError, UnknownRobotError
from .io import load_robot_csv, save_robot_csv
from .mapping import DIGITS, HandMapping, load_mapping
from .metrics import RetargetFigures, figures
from .retargeter import Retargeter, RetargetResult, human_keypoints
from .robots import ROBOTS, RobotHand, builtin_mapping, gymnasium_assets, load_robot, robot_path

__all__ = [
    "DIGITS",
    "ROBOTS",
    "HandMapping",
    "MappingError",
    "MissingExtraError",
    "RetargetError",
    "RetargetFigures",
    "RetargetResult",
    "Retargeter",
    "RobotHand",
    "RobotModelError",
    "UnknownRobotError",
    "builtin_mapping",
    "figures",
    "gymnasium_assets",
    "human_keypoints",
    "load_mapping",
    "load_robot",
    "load_robot_csv",
    "robot_path",
    "save_robot_csv",
]
