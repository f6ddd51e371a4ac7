"""Calibrating hands that are not the model: recovered lengths, and test-sequence errors with and without it.

For each of ``--hands`` seeded random hands (:func:`estimation.calibration.random_hand`: each phalanx and metacarpal
within 15 % of the adult's, palm width and carpal length within 10 %, radii within 10 %, overall size 0.9-1.1) and
each input (``--inputs``: ``vox6`` and ``vox2.5``, voxels of the rendered solid at 6 and 2.5 mm; ``sfs``, the
rendered 4-camera rig: calibrated from its silhouettes' outlines
(:func:`~estimation.calibration.rig.calibrate_rig`), tracked by the rig pipeline, shape-from-silhouette voxels at
2.5 mm with the silhouettes' view terms; ``depth``, single-view depth images), the hand's calibration sequence
(:func:`~estimation.calibration.calibration_poses`, 20 frames) is calibrated and the test sequences (fold,
fold-turn, wave, fist-pinch; ``--frames`` each) tracked from the first frame's true pose with four hands: the adult
model at its size ("adult"), the adult model with its overall size estimated as it tracks ("scaled"), the calibrated
hand ("calibrated"), and the rendered hand's own proportions ("true": the floor that a perfect calibration would
reach with this tracker and input). Printed per input: the lengths' RMS error (the 19 digit and metacarpal lengths,
palm width and carpal length) against the truth, in mm, for the adult, the adult at the tracked size and the
calibration; the calibration's seconds; and the test sequences' mean fingertip and joint-centre errors (mm) of the
four hands side by side.

Run: ``.venv/bin/python bench/bench_calibration.py [--hands 10] [--inputs vox6 vox2.5 sfs depth] [--frames 30]
[--quick]``. ``--quick``: 1 hand, 6 mm voxels, 8 frames per test sequence.
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings

import numpy as np

from estimation.calibration import (
    calibrate_depth,
    calibrate_voxels,
    calibration_poses,
    depth_frames,
    parameter_vector,
    random_hand,
    rendered_voxels,
    test_poses,
)
from estimation.calibration.hands import TEST_SEQUENCES
from estimation.calibration.rig import calibrate_rig
from handkin import HandDimensions, HandModel

INPUTS = ("vox6", "vox2.5", "sfs", "depth")
LENGTHS = slice(0, 21)


def _points(hand: HandModel, q, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Fingertips (5, 3) and the 15 digit segments' joint centres (link origins) of a pose, sized about q[:3]."""
    tips = hand.fingertips(q)
    links = hand.link_placements(q)
    joints = np.array([links[n][0] for n in hand.segment_names[1:]])
    if scale != 1.0:
        tips, joints = q[:3] + scale * (tips - q[:3]), q[:3] + scale * (joints - q[:3])
    return tips, joints


def _errors(hand, track, truth_hand, truth_q) -> tuple[float, float]:
    scale = np.asarray(track.extras.get("scale", np.ones(track.frames)), float)
    tip, joint = [], []
    for k in range(track.frames):
        t_est, j_est = _points(hand, track.q[k], float(scale[k]))
        t_true, j_true = _points(truth_hand, truth_q[k])
        tip.append(np.linalg.norm(t_est - t_true, axis=1).mean())
        joint.append(np.linalg.norm(j_est - j_true, axis=1).mean())
    return float(np.mean(tip)) * 1e3, float(np.mean(joint)) * 1e3


def _rig_frames(hand: HandModel, qs, rig_state: dict):
    """The rendered rig's frames of poses qs (a lazy source) and the world poses they show; the rig, its noise and
    its pipeline made once into ``rig_state``."""
    if "rig" not in rig_state:
        from estimation.pipeline import RigPipeline
        from estimation.rig import SilhouettePipeline, SyntheticRig

        rig = SyntheticRig(seed=0)
        rng = np.random.default_rng(0)
        rig_state["rig"], rig_state["rng"] = rig, rng
        silhouettes = SilhouettePipeline().fit(*rig.backgrounds(rng, 20))
        rig_state["pipe"] = RigPipeline(rig.rig, silhouettes, rig.bounds, voxel_size=0.0025)
    rig = rig_state["rig"]
    placed = np.array([rig.place(hand, q) for q in qs])
    return rig.frames(hand, placed, rig_state["rng"]), placed


def _frames(kind: str, hand: HandModel, qs, rig_state: dict):
    """The input frames of poses qs (world poses for voxels), and the poses they show."""
    if kind in ("vox6", "vox2.5"):
        return rendered_voxels(hand, qs, 0.006 if kind == "vox6" else 0.0025), qs
    if kind == "sfs":
        frames, placed = _rig_frames(hand, qs, rig_state)
        return list(rig_state["pipe"].observations(frames, threads=False)), placed
    from estimation.depth import SR305_INTRINSICS, depth_observation

    images, placed = depth_frames(hand, qs, SR305_INTRINSICS)
    return [depth_observation(d, SR305_INTRINSICS) for d in images], placed


def _track(kind: str, hand: HandModel, frames, q0, size: str, rig_state: dict):
    from estimation.tracker import Tracker

    if kind == "sfs":  # the rig pipeline's tracker: the hulls with their silhouettes' view terms
        return rig_state["pipe"].tracker(hand, size=size).track(frames, q0)
    if kind == "depth":
        from estimation.depth import SR305_INTRINSICS, track_depth_sequence

        sizing = {"size": "estimate", "dimensions": HandDimensions.adult()} if size == "estimate" else {}
        track, _, _ = track_depth_sequence(None, SR305_INTRINSICS, hand=hand, observations=frames, q0=q0,
                                           redetect="on-failure", **sizing)
        return track
    return Tracker(hand, size=size).track(frames, q0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hands", type=int, default=10)
    ap.add_argument("--inputs", nargs="+", choices=INPUTS, default=list(INPUTS))
    ap.add_argument("--frames", type=int, default=30, help="frames per test sequence")
    ap.add_argument("--sequences", nargs="+", choices=TEST_SEQUENCES, default=list(TEST_SEQUENCES))
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.hands, args.inputs, args.frames = 1, ["vox6"], 8
    logging.basicConfig(level=logging.ERROR)
    warnings.simplefilter("ignore")
    adult_dims = HandDimensions.adult()
    adult = HandModel.adult()
    print(f"{args.hands} random hands, test sequences {', '.join(args.sequences)} of {args.frames} frames each\n")
    print("| input | lengths RMS mm: adult / adult at tracked size / calibrated | calibration s (track + fit) | "
          "fingertip mm: adult / scaled / calibrated / true | joints mm: adult / scaled / calibrated / true |")
    print("| --- | --- | --- | --- | --- |")
    for kind in args.inputs:
        rig_state: dict = {}
        rms, secs, tips, joints = [], [], {k: [] for k in ("adult", "scaled", "calibrated", "true")}, None
        joints = {k: [] for k in tips}
        for seed in range(args.hands):
            dims = random_hand(seed)
            truth_hand = HandModel.from_dimensions(dims)
            cal_q = calibration_poses(truth_hand)
            if kind == "sfs":  # the rig's frames themselves: the calibration segments and carves them
                frames, shown = _rig_frames(truth_hand, cal_q, rig_state)
            else:
                frames, shown = _frames(kind, truth_hand, cal_q, rig_state)
            t0 = time.perf_counter()
            if kind == "depth":
                from estimation.depth import SR305_INTRINSICS

                result = calibrate_depth(frames, SR305_INTRINSICS)
            elif kind == "sfs":  # the silhouettes' outlines (the hull is larger than the hand)
                result = calibrate_rig(rig_state["pipe"], frames, q0=shown[0])
            else:
                result = calibrate_voxels(frames, q0=shown[0])
            secs.append((time.perf_counter() - t0, result.timings.get("fit", 0.0)))
            truth = parameter_vector(dims)[LENGTHS]
            scaled = adult_dims.scaled(result.parameters[0].prior / adult_dims.lengths["thumb_metacarpal"])
            rms.append([np.sqrt(np.mean((parameter_vector(d)[LENGTHS] - truth) ** 2)) * 1e3
                        for d in (adult_dims, scaled, result.dimensions)])
            own = HandModel.from_dimensions(result.dimensions)
            for name in args.sequences:
                qs = test_poses(truth_hand, name, args.frames)
                test_frames, test_q = _frames(kind, truth_hand, qs, rig_state)
                for label, hand, size in (("adult", adult, "fixed"), ("scaled", adult, "estimate"),
                                          ("calibrated", own, "fixed"), ("true", truth_hand, "fixed")):
                    track = _track(kind, hand, test_frames, test_q[0], size, rig_state)
                    tip, joint = _errors(hand, track, truth_hand, test_q)
                    tips[label].append(tip)
                    joints[label].append(joint)
            n = len(args.sequences)
            print(f"    {kind} hand {seed}: lengths RMS {rms[-1][2]:.2f} mm, calibration {secs[-1][0]:.1f} s, "
                  "fingertips " + " / ".join(f"{np.mean(tips[k][-n:]):.1f}" for k in tips) + " mm", flush=True)
        r = np.mean(rms, axis=0)
        s = np.mean(secs, axis=0)
        print(f"| {kind} | {r[0]:.2f} / {r[1]:.2f} / {r[2]:.2f} | {s[0]:.1f} ({s[0] - s[1]:.1f} + {s[1]:.1f}) | "
              + " / ".join(f"{np.mean(tips[k]):.1f}" for k in tips) + " | "
              + " / ".join(f"{np.mean(joints[k]):.1f}" for k in joints) + " |", flush=True)


if __name__ == "__main__":
    main()
