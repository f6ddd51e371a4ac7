"""Load the hand in MuJoCo with a free-flying palm, pose it by joint name, and compare fingertips with Pinocchio.

Run from the repository root::

    python examples/load_in_mujoco.py

MuJoCo prints a warning per segment while importing the URDF (each visual and collision solid share a name);
they are harmless. The script prints the five fingertip positions from MuJoCo and from handkin (Pinocchio) for a
few poses, and the largest difference, which should be at round-off (about 1e-16 m).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

import handkin
from handkin.loaders import load_mujoco, mujoco_qpos

TIPS = ("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")


def mujoco_fingertips(model: mujoco.MjModel, data: mujoco.MjData, hand: handkin.HandModel) -> np.ndarray:
    """(5, 3) fingertips from MuJoCo's body frames: each distal body's x axis, one segment length along."""
    out = []
    for name in TIPS:
        length = hand.description.link(name).collisions[0].length
        body = data.body(name)
        out.append(body.xpos + body.xmat.reshape(3, 3)[:, 0] * length)
    return np.array(out)


def _xyz(p: np.ndarray) -> str:
    return " ".join(f"{v + 0.0:+10.6f}" for v in np.round(p, 9))


def main() -> None:
    hand = handkin.HandModel()
    model = load_mujoco(handkin.URDF_PATH, free=True)
    data = mujoco.MjData(model)
    print(f"MuJoCo model: nq = {model.nq} (handkin nq = {hand.nq}), nv = {model.nv} (handkin nv = {hand.nv}), "
          f"{model.nbody - 1} bodies (16 segments + 6 virtual links)")

    rng = np.random.default_rng(0)
    grasp = {f"{f}_{j}": math.radians(a) for f in ("index", "middle", "ring", "little")
             for j, a in (("mcp_flexion", 45.0), ("pip_flexion", 60.0), ("dip_flexion", 30.0))}
    grasp |= {"thumb_cmc_flexion": math.radians(30.0), "thumb_mcp_flexion": math.radians(20.0)}
    poses = {
        "neutral": hand.neutral(),
        "power grasp, palm moved": hand.configuration(position=(0.05, 0.0, 0.3), joints=grasp),
        "random within limits": hand.random_configuration(rng),
    }
    worst = 0.0
    for label, q in poses.items():
        data.qpos[:] = mujoco_qpos(model, hand, q)
        mujoco.mj_kinematics(model, data)
        from_mujoco = mujoco_fingertips(model, data, hand)
        from_pinocchio = hand.fingertips(q)
        print(f"\n{label}:")
        print(f"  {'fingertip':<14} {'MuJoCo x y z (m)':>33}   {'Pinocchio x y z (m)':>33}")
        for name, a, b in zip(TIPS, from_mujoco, from_pinocchio, strict=True):
            print(f"  {name:<14} {_xyz(a)}   {_xyz(b)}")
        worst = max(worst, float(np.abs(from_mujoco - from_pinocchio).max()))
    print(f"\nlargest MuJoCo - Pinocchio fingertip difference: {worst:.2e} m (expected below 1e-9 m)")
    if worst > 1e-9:
        raise SystemExit("MuJoCo and Pinocchio disagree")


if __name__ == "__main__":
    main()
