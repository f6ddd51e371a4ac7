"""Replay a CSV joint trajectory in MuJoCo and check its fingertips against handkin's forward kinematics.

Run from the repository root::

    python examples/replay_in_mujoco.py

The script makes a short "wave" sequence, writes it as the CSV of docs/design.md (``frame, x y z, qx qy qz qw``, then
one column per URDF joint, radians), and replays the file in MuJoCo the way a simulator user would: each row is
read with the standard ``csv`` module and put into ``qpos`` by joint name. MuJoCo's free joint stores the palm
quaternion scalar first (``qw qx qy qz``), the CSV (like Pinocchio) scalar last. After ``mj_kinematics`` each
fingertip is the end of its distal body's cylinder, the body frame plus the segment length along its x axis. It
prints the largest difference to ``hand.fingertips(q)``, expected at round-off (about 1e-16 m), and "OK" when it
is below 1e-9 m; otherwise it exits with status 1.
"""

from __future__ import annotations

import csv
import sys
import tempfile
from pathlib import Path

import mujoco
import numpy as np

import handkin
from estimation.export import read_csv, write_csv
from handkin.loaders import load_mujoco
from handkin.sequences import make_sequence

FRAMES = 20
TOLERANCE = 1e-9  # metres
TIPS = ("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")


def qpos_from_row(model: mujoco.MjModel, row: dict[str, str]) -> np.ndarray:
    """MuJoCo qpos from one CSV row, by column name."""
    qpos = np.array(model.qpos0, dtype=float)
    free = next(j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
    a = int(model.jnt_qposadr[free])
    qpos[a: a + 7] = [float(row[c]) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]  # scalar first in MuJoCo
    for j in range(model.njnt):
        if j != free:
            qpos[model.jnt_qposadr[j]] = float(row[model.joint(j).name])
    return qpos


def mujoco_fingertips(model: mujoco.MjModel, data: mujoco.MjData, hand: handkin.HandModel) -> np.ndarray:
    """(5, 3) fingertips, metres: each distal body's origin plus its segment length along the body's x axis."""
    out = []
    for name in TIPS:
        body = data.body(name)
        length = hand.description.link(name).collisions[0].length
        out.append(body.xpos + body.xmat.reshape(3, 3)[:, 0] * length)
    return np.array(out)


def main() -> int:
    hand = handkin.HandModel()
    qs = make_sequence("wave", hand, FRAMES)
    model = load_mujoco(handkin.URDF_PATH, free=True)  # MjSpec.from_file + a free joint on the palm
    data = mujoco.MjData(model)
    with tempfile.TemporaryDirectory(prefix="handkin-replay-") as tmp:
        path = write_csv(Path(tmp) / "wave.csv", hand, qs)
        with open(path, newline="") as stream:
            rows = list(csv.DictReader(stream))
        header = next(csv.reader(path.read_text().splitlines()))
        round_trip = read_csv(path, hand)
    print(f"CSV: {len(rows)} frames, {len(header)} columns: {', '.join(header[:9])}, ..., {header[-1]}")
    print(f"read_csv round trip: max |q - q_read| = {np.abs(round_trip - qs).max():.1e} (expected 0)")

    worst = 0.0
    print(f"{'frame':>5}  {'max |MuJoCo - handkin| fingertip (m)':>38}")
    for row, q in zip(rows, qs, strict=True):
        data.qpos[:] = qpos_from_row(model, row)
        mujoco.mj_kinematics(model, data)
        diff = float(np.abs(mujoco_fingertips(model, data, hand) - hand.fingertips(q)).max())
        worst = max(worst, diff)
        if int(row["frame"]) % 5 == 0:
            print(f"{row['frame']:>5}  {diff:38.2e}")
    print(f"largest fingertip difference over {len(rows)} frames: {worst:.2e} m (expected below {TOLERANCE:g} m)")
    if worst >= TOLERANCE or not np.array_equal(round_trip, qs):
        print("FAILED: the CSV replay in MuJoCo does not match handkin's forward kinematics")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
