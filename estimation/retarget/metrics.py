"""Figures of a retargeted trajectory: how well the robot follows the human, keeps pinches, limits and smoothness."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .retargeter import Retargeter, RetargetResult

__all__ = ["RetargetFigures", "figures"]


@dataclass(frozen=True)
class RetargetFigures:
    """Attributes
    ----------
    direction_error_deg : float
        Mean angle between the robot's and the human's palm-to-fingertip directions (palm frames), degrees.
    pinch_frames : int
        Frames where the human thumb and index tips are closer than ``pinch_human`` (1.5 cm).
    pinch_kept : float
        Fraction of those where the robot's thumb and index tips are closer than ``pinch_robot`` (1 cm); NaN
        without such frames.
    limit_violations : int
        Joint values outside the robot's limits (by more than 1e-9), over all frames and joints.
    jitter : float
        Mean absolute joint acceleration ``|q[t+1] - 2 q[t] + q[t-1]|``, radians per frame^2.
    """

    direction_error_deg: float
    pinch_frames: int
    pinch_kept: float
    limit_violations: int
    jitter: float


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def figures(retargeter: Retargeter, result: RetargetResult, human_keypoints: np.ndarray | None = None, *,
            pinch_human: float = 0.015, pinch_robot: float = 0.01) -> RetargetFigures:
    """The figures of ``result`` against the human keypoints it was made from.

    Parameters
    ----------
    retargeter : Retargeter
    result : RetargetResult
        Or any trajectory of the robot's joints in ``result.q`` (another retargeting method's).
    human_keypoints : (T, 6, 3) float, metres, optional
        :func:`~.retargeter.human_keypoints` of the poses; default ``result.keypoints`` (needed when ``result``
        is another method's trajectory).
    pinch_human, pinch_robot : float, metres
    """
    if human_keypoints is None:
        human_keypoints = result.keypoints
    robot = retargeter.robot
    q = np.asarray(result.q, dtype=float)
    points = np.array([robot.keypoints(row) for row in q])  # by Pinocchio, not the solver's expressions
    digits = robot.mapping.digits
    human = human_keypoints[:, [0] + [1 + ("thumb", "index", "middle", "ring", "little").index(d) for d in digits]]
    human = human @ robot.mapping.palm_rotation.T
    direction = float(_angles(points[:, 1:], human[:, 1:]).mean())
    thumb, index = 1 + digits.index("thumb"), (1 + digits.index("index") if "index" in digits else None)
    pinch_frames, kept = 0, float("nan")
    if index is not None:
        near = np.linalg.norm(human[:, thumb] - human[:, index], axis=1) < pinch_human
        pinch_frames = int(near.sum())
        if pinch_frames:
            kept = float(np.mean(np.linalg.norm(points[near, thumb] - points[near, index], axis=1) < pinch_robot))
    violations = int(np.sum((q < robot.lower - 1e-9) | (q > robot.upper + 1e-9)))
    jitter = float(np.abs(np.diff(q, 2, axis=0)).mean()) if len(q) > 2 else 0.0
    return RetargetFigures(direction, pinch_frames, kept, violations, jitter)
