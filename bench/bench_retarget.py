"""Retargeting human poses onto the Shadow (and Adroit) hand, beside dex-retargeting's DexPilot on the same poses.

The human poses are synthetic (:mod:`handkin.sequences`, and the fist-pinch stress motion of :mod:`handkin.stress`,
whose thumb and index tips meet). Per method and sequence it prints: frames per second for the whole frame (human
keypoints, targets, solve; the first frame's multi-start included), the mean angle between the robot's and the
human's palm-to-fingertip directions, the pinch kept (thumb-index tips under 1 cm on the robot where under 1.5 cm on
the human), joint-limit violations, and jitter (mean absolute joint acceleration, rad/frame^2).

dex-retargeting (``pip install dex-retargeting``, which imports torch) runs its ``DexPilotOptimizer`` (NLopt
SLSQP per frame, Huber loss, its own pinch projection and weights) on the same Pinocchio model of the Shadow hand
(the MJCF subtree this project reads; its fingertip sites given as body frames), with the J0 joints coupled to J1
by its ``MimicJointKinematicAdaptor``, warm-started from the previous frame, without its optional low-pass filter.
It is skipped, with the reason, when it does not import.

Run: ``.venv/bin/python bench/bench_retarget.py [--frames 200] [--jit] [--no-dex]``.
"""

from __future__ import annotations

import argparse
import time
from types import SimpleNamespace

import numpy as np
import pinocchio as pin

from estimation.retarget import Retargeter, figures, human_keypoints, load_robot
from handkin import HandModel
from handkin.sequences import make_sequence
from handkin.stress import fist_pinch_sequence
from handkin.synth import truth_track

SEQUENCES = ("fist-pinch", "wave", "fold-turn")


def _poses(name: str, hand: HandModel, frames: int):
    qs = fist_pinch_sequence(hand, frames) if name == "fist-pinch" else make_sequence(name, hand, frames)
    return truth_track(hand, qs)


def _row(method: str, sequence: str, fps: float, f, robot, q) -> str:
    kept = "-" if f.pinch_frames == 0 else f"{f.pinch_kept:.0%} of {f.pinch_frames}"
    worst = float(np.max(np.maximum(robot.lower - q, q - robot.upper)).clip(0.0))
    violations = f"{f.limit_violations}" + (f" (up to {worst:.1e} rad)" if f.limit_violations else "")
    return (f"| {method} | {sequence} | {fps:,.0f} | {f.direction_error_deg:.2f} | {kept} | {violations} | "
            f"{f.jitter:.2e} |")


def _dex_optimizer(retargeter: Retargeter, scale: float):
    """dex-retargeting's DexPilot optimizer on our Pinocchio model of the robot (raises ImportError without it)."""
    from dex_retargeting.kinematics_adaptor import MimicJointKinematicAdaptor
    from dex_retargeting.optimizer import DexPilotOptimizer
    from dex_retargeting.robot_wrapper import RobotWrapper

    robot = retargeter.robot
    model = robot.model.copy()
    tips = []
    for f in robot.tip_frames:  # dex-retargeting looks links up as BODY frames; the tips are MJCF sites
        frame = model.frames[f]
        name = f"{frame.name}_body"
        model.addFrame(pin.Frame(name, frame.parentJoint, frame.parentFrame, frame.placement, pin.BODY), False)
        tips.append(name)

    class Wrapper(RobotWrapper):
        def __init__(self):  # the model given, not read from a URDF
            self.model, self.data = model, model.createData()
            self.q0 = pin.neutral(model)

    wrapper = Wrapper()
    coupled = robot.mapping.coupled
    targets = list(retargeter.free_joints)
    optimizer = DexPilotOptimizer(wrapper, targets, tips, robot.mapping.palm, scaling=scale)
    optimizer.set_joint_limit(np.column_stack([retargeter.lower, retargeter.upper]))  # J1 kept where J0 can follow
    adaptor = MimicJointKinematicAdaptor(wrapper, targets, [d for d, _ in coupled.values()], list(coupled),
                                         [r for _, r in coupled.values()], [0.0] * len(coupled))
    optimizer.set_kinematic_adaptor(adaptor)
    return optimizer, adaptor


def run_dex(retargeter: Retargeter, track, hand) -> tuple[np.ndarray, float]:
    """DexPilot over the frames: (T, nq) robot joint values and seconds (targets included)."""
    scale = retargeter.scale_for(hand)
    optimizer, adaptor = _dex_optimizer(retargeter, scale)
    robot = retargeter.robot
    rest = retargeter.robot_configuration(retargeter.rest)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, rest)
    palm_in_root = data.oMf[robot.palm_frame].rotation  # the wrist joints are held at 0
    origin, task = optimizer.generate_link_indices(len(robot.mapping.digits))
    fixed = np.array([robot.mapping.fixed[robot.joint_names[i]] for i in optimizer.idx_pin2fixed])
    t0 = time.perf_counter()
    points = human_keypoints(track, hand) @ robot.mapping.palm_rotation.T @ palm_in_root.T  # robot root frame
    last = retargeter.rest.copy()
    lower, upper = np.array(optimizer.opt.get_lower_bounds()), np.array(optimizer.opt.get_upper_bounds())
    out = np.empty((track.frames, robot.model.nq))
    for t in range(track.frames):
        ref = points[t, task] - points[t, origin]
        last = optimizer.retarget(ref, fixed, last)
        q = np.zeros(robot.model.nq)
        q[optimizer.idx_pin2target] = last
        q[optimizer.idx_pin2fixed] = fixed
        out[t] = adaptor.forward_qpos(q)
        # as its SeqRetargeting does: the next start clipped into the bounds (the float32 result may pass them)
        last = np.clip(np.asarray(last, dtype=float), lower, upper)
    return out, time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--sequences", nargs="+", choices=SEQUENCES, default=list(SEQUENCES))
    parser.add_argument("--jit", action="store_true", help="also run the solver compiled (gcc, a few seconds)")
    parser.add_argument("--no-dex", action="store_true", help="leave dex-retargeting out")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of ours per sequence (the best is shown)")
    args = parser.parse_args(argv)

    hand = HandModel()
    tracks = {name: _poses(name, hand, args.frames) for name in args.sequences}
    robots = {"shadow": load_robot("shadow"), "adroit": load_robot("adroit")}
    print(f"{args.frames} frames per sequence; whole frame timed (human keypoints, targets, solve)\n")
    print("| method | sequence | frames/s | fingertip direction error (deg) | pinch kept | limit violations | "
          "jitter (rad/frame^2) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    variants = [("ours (CasADi, Gauss-Newton)", False)] + ([("ours, jit", True)] if args.jit else [])
    retargeters = {}
    for label, jit in variants:
        for robot_name, robot in robots.items():
            t0 = time.perf_counter()
            retargeter = Retargeter(robot, jit=jit)
            built = time.perf_counter() - t0
            retargeters[robot_name] = retargeters.get(robot_name, retargeter)
            for name, track in tracks.items():
                best, result = np.inf, None
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    result = retargeter.retarget(track, hand)
                    best = min(best, time.perf_counter() - t0)
                f = figures(retargeter, result)
                print(_row(f"{label}, {robot_name}", name, track.frames / best, f, robot, result.q))
            if jit:
                print(f"| (jit compile, {robot_name}: {built:.1f} s) | | | | | | |")
    if not args.no_dex:
        try:
            import dex_retargeting  # noqa: F401
            import torch  # noqa: F401
        except ImportError as exc:
            print(f"\ndex-retargeting skipped: it does not import here ({exc})")
        else:
            retargeter = retargeters["shadow"]
            for name, track in tracks.items():
                q, seconds = run_dex(retargeter, track, hand)
                f = figures(retargeter, SimpleNamespace(q=q), human_keypoints(track, hand))
                print(_row("dex-retargeting 0.5 DexPilot, shadow", name, track.frames / seconds, f,
                           retargeter.robot, q))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
