"""Robot joint trajectories as CSV: ``frame``, then one column per robot joint name (radians; metres for a
prismatic joint), one row a frame. MuJoCo and Pinocchio order joints by tree; a reader maps columns by name."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from handkin.io import atomic_write

from .exceptions import RetargetError

__all__ = ["load_robot_csv", "save_robot_csv"]


def save_robot_csv(path: str | os.PathLike, joint_names, q) -> None:
    """Write a robot joint trajectory, atomically.

    Parameters
    ----------
    path : path-like
        Destination; its folder must exist.
    joint_names : sequence of str
        The robot's joint names, unique, one per column of ``q``.
    q : (T, J) float
        Joint values per frame, radians (metres for prismatic joints).
    """
    names = [str(n) for n in joint_names]
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(names):
        raise RetargetError(f"q must be (T, {len(names)}) joint values, got shape {q.shape}")
    if len(set(names)) != len(names) or "frame" in names:
        raise RetargetError("joint names must be unique and not 'frame'")
    if not np.all(np.isfinite(q)):
        raise RetargetError("q must be finite")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["frame", *names])
    for t, row in enumerate(q):
        writer.writerow([t, *(repr(float(v)) for v in row)])
    atomic_write(Path(path), buffer.getvalue())


def load_robot_csv(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray]:
    """Read a robot joint trajectory written by :func:`save_robot_csv`.

    Returns
    -------
    joint_names : tuple of str
    q : (T, J) float

    Raises
    ------
    RetargetError
        If the file is missing, has no ``frame`` column first, or holds a value that is not a finite number.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            rows = list(csv.reader(handle))
    except FileNotFoundError:
        raise RetargetError(f"{path}: no such robot trajectory file") from None
    if not rows or not rows[0] or rows[0][0] != "frame" or len(rows[0]) < 2:
        raise RetargetError(f"{path}: the first row must be 'frame' and the robot's joint names")
    names = tuple(rows[0][1:])
    try:
        q = np.array([[float(v) for v in row[1:]] for row in rows[1:]], dtype=float).reshape(-1, len(names))
    except ValueError:
        raise RetargetError(f"{path}: every row must hold a frame number and {len(names)} numbers") from None
    if not np.all(np.isfinite(q)):
        raise RetargetError(f"{path}: values must be finite")
    return names, q
