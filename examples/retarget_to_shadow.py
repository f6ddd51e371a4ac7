"""Track a synthetic hand, retarget it onto the Shadow Dexterous Hand, and draw both hands side by side.

Run from the repository root (needs ``pip install handkin[robots]`` for the Shadow hand's model)::

    python examples/retarget_to_shadow.py [--frames 24] [--out shadow.png]

The fist-pinch motion of :mod:`handkin.stress` (fingers close into a fist, then thumb and index tips meet) is
voxelized at 6 mm and tracked; the tracked poses are retargeted onto the Shadow hand of ``gymnasium-robotics``.
It prints, for a few frames, the thumb-index tip distance of the tracked human hand beside the robot's (a pinch,
under 1.5 cm on the human, is expected under 1 cm on the robot), the summary figures, and draws the human hand
(left) and the robot (right) in their palm frames at those frames into a PNG.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin

import handkin
from estimation.ecm import ECM, ConvergenceWarning
from estimation.retarget import MissingExtraError, Retargeter, figures, load_robot
from estimation.tracker import Tracker
from handkin.stress import fist_pinch_sequence
from handkin.voxelize import voxelize

DRAWN = 4  # frames drawn


def robot_skeleton(robot, q) -> list[np.ndarray]:
    """Per fingertip, the chain of joint origins from the palm to the tip, metres in the palm frame."""
    model, data = robot.model, robot.model.createData()
    pin.framesForwardKinematics(model, data, q)
    palm = data.oMf[robot.palm_frame]
    chains = []
    for f in robot.tip_frames:
        points, j = [data.oMf[f].translation], model.frames[f].parentJoint
        while j > 0 and model.names[j] not in robot.mapping.fixed:
            points.append(data.oMi[j].translation)
            j = model.parents[j]
        points.append(palm.translation)
        chains.append(np.array([palm.rotation.T @ (p - palm.translation) for p in points[::-1]]))
    return chains


def human_skeleton(hand, q) -> list[np.ndarray]:
    """Per digit, the chain of link origins from the palm to the tip, metres in the palm frame (the human palm
    frame turned into the robot's by the mapping is applied by the caller)."""
    links = hand.link_placements(q)
    palm = pin.XYZQUATToSE3(q[:7])
    tips = hand.fingertips(q)
    chains = []
    for k, digit in enumerate(("thumb", "index", "middle", "ring", "little")):
        names = [f"{digit}_{s}" for s in (("metacarpal", "proximal", "distal") if digit == "thumb"
                                           else ("proximal", "middle", "distal"))]
        points = [palm.translation] + [links[n][0] for n in names] + [tips[k]]
        chains.append(np.array([palm.rotation.T @ (p - palm.translation) for p in points]))
    return chains


def draw(path: Path, frames, hand, human_q, robot, robot_q, rotation) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(3.2 * len(frames), 6.4))
    for col, t in enumerate(frames):
        for row, (title, chains) in enumerate((
                ("tracked human", [c @ rotation.T for c in human_skeleton(hand, human_q[t])]),
                ("Shadow hand", robot_skeleton(robot, robot_q[t])))):
            ax = fig.add_subplot(2, len(frames), row * len(frames) + col + 1, projection="3d")
            for chain in chains:
                ax.plot(*chain.T, "-o", markersize=2)
            ax.set_title(f"{title}, frame {t}", fontsize=8)
            ax.set_xlim(-0.1, 0.1), ax.set_ylim(-0.1, 0.1), ax.set_zlim(0.0, 0.2)
            ax.view_init(elev=20, azim=-60)
            ax.tick_params(labelsize=5)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=90, format="png")  # written whole, then renamed
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--out", type=Path, default=Path("results/retarget_to_shadow.png"),
                        help="the PNG to write (default results/retarget_to_shadow.png)")
    args = parser.parse_args(argv)
    try:
        robot = load_robot("shadow")
    except MissingExtraError as exc:
        print(f"skipped: {exc}")
        return 0
    hand = handkin.HandModel()
    truth = fist_pinch_sequence(hand, args.frames)
    images = [voxelize(hand, q, 0.006) for q in truth]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        track = Tracker(hand, ECM(hand), size="fixed").track(images, truth[0])
    retargeter = Retargeter(robot)
    result = retargeter.retarget(track, hand)
    points = result.keypoints
    tips = np.array([robot.keypoints(q)[1:] for q in result.q])  # (T, 5, 3), thumb first
    human_gap = np.linalg.norm(points[:, 1] - points[:, 2], axis=1)
    robot_gap = np.linalg.norm(tips[:, 0] - tips[:, 1], axis=1)
    drawn = sorted({0, args.frames // 3, (2 * args.frames) // 3, args.frames - 1})[:DRAWN]
    print(f"tracked {track.frames} frames of the fist-pinch motion, retargeted onto {len(result.joint_names)} Shadow "
          f"joints (scale {result.scale:.3f})")
    print(f"{'frame':>5}  {'human thumb-index (mm)':>22}  {'robot thumb-index (mm)':>22}  expected")
    for t in drawn:
        expected = "robot < 10 mm (pinch)" if human_gap[t] < 0.015 else "-"
        print(f"{t:>5}  {1000 * human_gap[t]:22.1f}  {1000 * robot_gap[t]:22.1f}  {expected}")
    f = figures(retargeter, result)
    print(f"fingertip directions {f.direction_error_deg:.2f} deg off on average; pinch kept in {f.pinch_kept:.0%} of "
          f"{f.pinch_frames} frames (expected 100%); limit violations {f.limit_violations} (expected 0); jitter "
          f"{f.jitter:.1e} rad/frame^2")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    draw(args.out, drawn, hand, track.q, robot, result.q, robot.mapping.palm_rotation)
    print(f"drew frames {', '.join(map(str, drawn))} side by side: {args.out}")
    ok = f.limit_violations == 0 and (f.pinch_frames == 0 or f.pinch_kept == 1.0)
    print("OK" if ok else "NOT OK")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
