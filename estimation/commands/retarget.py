"""``handpose retarget POSES.npz --robot shadow|adroit|PATH --out ROBOT.csv``: tracked human poses onto a robot
hand (:mod:`estimation.retarget`).

Exit codes: 0 written; 2 bad usage or bad input (a missing or malformed pose file, an unknown robot, a mapping that
names a link the robot does not have, gymnasium-robotics missing for a built-in robot), found before the work.
"""

from __future__ import annotations

import time
from pathlib import Path


def register(sub, common) -> None:
    """Add ``retarget`` to the ``handpose`` subparsers."""
    s = sub.add_parser(
        "retarget", parents=[common], help="retarget a pose file onto a robot hand (joint angles as CSV)",
        description="Per frame, the robot joint angles whose palm-to-fingertip and thumb-to-fingertip vectors best "
                    "match the human's, scaled to the robot's size, within the robot's joint limits, smooth from "
                    "frame to frame, with DexPilot's pinch weighting. The CSV has a frame column and one column per "
                    "robot joint name (radians), to replay in MuJoCo.")
    s.add_argument("poses", type=Path, help="a pose file (handpose track --out, or a sequence's truth.npz)")
    s.add_argument("--robot", required=True, metavar="shadow|adroit|PATH",
                   help="a built-in robot (shadow, adroit: from pip install handkin[robots]) or a URDF / MJCF file "
                        "(with --mapping)")
    s.add_argument("--mapping", type=Path, help="the robot's mapping file (JSON: palm and fingertip links, fixed "
                   "and coupled joints; see the README); required with a robot file")
    s.add_argument("--out", type=Path, required=True, help="the robot joint trajectory to write (.csv)")
    s.add_argument("--urdf", type=Path, help="the poses were made with the hand of this URDF (default: the adult "
                   "hand the file was made with, read back from it)")
    s.add_argument("--smoothness", type=float, help="weight of the joint change from the previous frame "
                   "(default 2e-3)")
    s.add_argument("--jit", action="store_true", help="compile the solver to machine code first (gcc; a few "
                   "seconds, then about 10x faster per frame)")
    s.set_defaults(func=cmd_retarget)


def cmd_retarget(args) -> int:
    from estimation.cli import UsageError, _check_outputs, _resolved, _track_hand
    from estimation.retarget import Retargeter, figures, load_robot, save_robot_csv
    from handkin.io import load_poses

    inputs = {_resolved(p): f"the {label} file" for p, label in ((args.poses, "pose"), (args.mapping, "--mapping"),
                                                                 (args.urdf, "--urdf")) if p is not None}
    if Path(args.robot).is_file():
        inputs[_resolved(args.robot)] = "the --robot file"
    _check_outputs({"--out": args.out}, inputs)
    if args.smoothness is not None and not args.smoothness >= 0:
        raise UsageError(f"--smoothness must be a number >= 0, got {args.smoothness}")
    track = load_poses(args.poses)
    hand = _track_hand(args, track)
    robot = load_robot(args.robot, args.mapping)
    options = {} if args.smoothness is None else {"smoothness": args.smoothness}
    retargeter = Retargeter(robot, jit=args.jit, **options)
    t0 = time.perf_counter()
    result = retargeter.retarget(track, hand)
    seconds = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_robot_csv(args.out, result.joint_names, result.q)
    if not args.quiet:
        f = figures(retargeter, result)
        pinch = (f"thumb-index pinch kept in {f.pinch_kept:.0%} of {f.pinch_frames} frames"
                 if f.pinch_frames else "no thumb-index pinch")
        print(f"wrote {result.frames} frames of {len(result.joint_names)} {robot.name} joints to {args.out} "
              f"({result.frames / seconds:.0f} frames/s; scale {result.scale:.3f}); fingertip directions "
              f"{f.direction_error_deg:.2f} deg off on average, {pinch}, {f.limit_violations} limit violations, "
              f"jitter {f.jitter:.2e} rad/frame^2")
    return 0
