"""Joint-limit experiments: batched forward kinematics against the per-configuration loop, the reachable
workspace under narrowed limits, and tracking with a hand whose PIPs are narrowed below what the motions bend.

Run: ``.venv/bin/python bench/bench_limits.py [--samples 100000] [--loop 2000] [--frames 200] [--paper-frames 40]
[--pip-upper 40] [--parts 1 2 3]``. Prints figures; asserts nothing (speed is measured here, never in a unit test).

1. Fingertips of ``--samples`` random configurations by :class:`handkin.kinematics.BatchKinematics`, and per
   configuration in a Python loop over ``--loop`` of them: :meth:`HandModel.fingertips` (validation, all 16
   component frames) and the bare Pinocchio calls (``forwardKinematics``, then ``updateFramePlacement`` of the
   five distal links); each the best of 3 runs. The ratio is per configuration.
2. The index fingertip's workspace (:func:`handkin.workspace.reachable_workspace`, 100,000 samples a draw, 5
   draws) at the published limits and with the index PIP at ``--pip-upper``.
3. ``handpose bench --urdf``'s comparison: the wave sequence (PIPs to 60 deg) and the fist-pinch stress motion
   (PIPs to 100 deg), made by the hand at the published limits, tracked by it and by the same hand with all
   four PIPs at ``[-10, --pip-upper]`` deg: the joint-space ECM on ``--frames`` frames, the paper's ECM (Newton
   and IPOPT projections) on ``--paper-frames``; accuracy, lost frames, and whether every pose is within the
   tracking hand's limits.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import pinocchio as pin

from estimation.ecm import ECM, ConvergenceWarning
from estimation.metrics import evaluate, format_comparison
from estimation.tracker import FLAG_BITS, Tracker
from handkin import FINGERS, HandModel
from handkin.kinematics import BatchKinematics
from handkin.sequences import make_sequence
from handkin.stress import make_stress_sequence
from handkin.voxelize import voxelize
from handkin.workspace import reachable_workspace


def best_of(f, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def bare_pinocchio_tips(hand: HandModel, qs: np.ndarray) -> np.ndarray:
    """The per-configuration loop at its leanest: Pinocchio's FK and five frame placements per configuration."""
    model, data = hand.model, hand.data
    frames = [model.getFrameId(name) for name, _ in hand.fingertip_links]
    offsets = [tip for _, tip in hand.fingertip_links]
    out = np.empty((len(qs), 5, 3))
    for k, q in enumerate(qs):
        pin.forwardKinematics(model, data, q)
        for j, (f, o) in enumerate(zip(frames, offsets, strict=True)):
            out[k, j] = pin.updateFramePlacement(model, data, f).act(o)
    return out


def kinematics_speed(hand: HandModel, samples: int, loop: int) -> None:
    rng = np.random.default_rng(0)
    qs = np.array([hand.random_configuration(rng, position_range=0.2) for _ in range(min(samples, 5000))])
    qs = np.resize(qs, (samples, hand.nq))  # repeated rows cost the batch the same as fresh ones
    fk = BatchKinematics(hand)
    batched = best_of(lambda: fk.fingertips(qs))
    model_loop = best_of(lambda: [hand.fingertips(q) for q in qs[:loop]]) / loop
    bare_loop = best_of(lambda: bare_pinocchio_tips(hand, qs[:loop])) / loop
    diff = np.abs(fk.fingertips(qs[:loop]) - bare_pinocchio_tips(hand, qs[:loop])).max()
    per = batched / samples
    print(f"1. fingertips of {samples:,} configurations (load average {os.getloadavg()[0]:.1f})")
    print(f"   batched (BatchKinematics.fingertips):   {batched:7.3f} s  ({per * 1e6:6.2f} us a configuration)")
    print(f"   loop of HandModel.fingertips:           {model_loop * samples:7.3f} s  ({model_loop * 1e6:6.2f} us, "
          f"measured on {loop:,}; {model_loop / per:5.1f} x the batched)")
    print(f"   loop of bare Pinocchio calls:           {bare_loop * samples:7.3f} s  ({bare_loop * 1e6:6.2f} us, "
          f"measured on {loop:,}; {bare_loop / per:5.1f} x the batched)")
    print(f"   largest difference batched - Pinocchio: {diff:.1e} m")


def workspace_figures(hand: HandModel, pip_upper: float) -> None:
    print(f"\n2. index fingertip workspace, 100,000 samples a draw, 5 draws, 4 mm cubes (load average "
          f"{os.getloadavg()[0]:.1f})")
    fk = BatchKinematics(hand)
    for label, limits in (("published", None), (f"PIP -10..{pip_upper:g} deg", {"index_pip_flexion": (-10.0,
                                                                                                  pip_upper)})):
        t0 = time.perf_counter()
        w = reachable_workspace(hand, "index", repeats=5, limits=limits, degrees=True, kinematics=fk)
        seconds = time.perf_counter() - t0
        print(f"   {label:<18} volume {w.volume * 1e6:6.1f} +- {w.volume_std * 1e6:.2f} cm^3 (half the samples: "
              f"{w.volume_half * 1e6:6.1f}; hull {w.hull_volume * 1e6:6.1f})  extent "
              + " x ".join(f"{v * 1000:.0f}" for v in w.extent) + f" mm   {seconds:.1f} s")


def track(hand, images, q0, method, projection):
    ecm = ECM(hand, method=method, projection=projection) if method == "paper" else ECM(hand)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return Tracker(hand, ecm).track(images, hand.clip_to_limits(q0))


def tracking_figures(frames: int, paper_frames: int, pip_upper: float) -> None:
    published = HandModel()
    narrow = published.with_limits({f"{f}_pip_flexion": (-10.0, pip_upper) for f in FINGERS}, degrees=True)
    motions = {}
    qs = make_sequence("wave", published, frames)
    motions["wave"] = (qs, [voxelize(published, q, 0.006) for q in qs])
    qs, images, _ = make_stress_sequence("fist-pinch", published, frames=frames)
    motions["fist-pinch"] = (qs, images)
    print(f"\n3. tracking with every PIP at -10..{pip_upper:g} deg against the published limits; motions by the "
          f"published hand, 6 mm voxels (load average {os.getloadavg()[0]:.1f})")
    for name, (qs, _) in motions.items():
        pip = np.degrees(qs[:, [published.joint_index(f"{f}_pip_flexion") for f in FINGERS]])
        print(f"   {name}: the PIPs bend to {pip.max():.0f} deg; {np.mean(pip.max(axis=1) > pip_upper) * 100:.0f} % "
              f"of the frames have one past {pip_upper:g}")
    rows, outside = {}, []
    runs = [("joint", "newton", frames), ("paper", "newton", paper_frames), ("paper", "ipopt", paper_frames)]
    for method, projection, n in runs:
        if n <= 0:
            continue
        label = "joint" if method == "joint" else f"paper ({projection})"
        for hand, which in ((published, "published"), (narrow, f"PIP <= {pip_upper:g}")):
            for name, (qs, images) in motions.items():
                truth = [published.segment_frames(q) for q in qs[:n]]
                tp, tr = np.array([t[0] for t in truth]), np.array([t[1] for t in truth])
                t = track(hand, images[:n], qs[0], method, projection)
                acc = evaluate(t.positions, t.rotations, tp, tr, frames_per_second=n / t.seconds.sum())
                rows.setdefault(f"{label}, {which}", {})[name] = acc
                bad = sum(not hand.within_limits(q) for q in t.q)
                kept = int(np.count_nonzero(t.flags & FLAG_BITS["kept-previous"]))
                outside.append(f"{label}, {which}, {name}: {bad} of {n} poses outside the limits, {kept} kept the "
                               "previous pose")
    print(format_comparison(rows))
    print("\n".join("   " + line for line in outside))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--loop", type=int, default=2000, help="configurations the per-sample loops are timed on")
    parser.add_argument("--frames", type=int, default=200, help="frames of each motion for the joint-space ECM")
    parser.add_argument("--paper-frames", type=int, default=40, help="frames for the paper's ECM (0: skip it)")
    parser.add_argument("--pip-upper", type=float, default=40.0, help="the narrowed PIPs' upper limit, degrees")
    parser.add_argument("--parts", type=int, nargs="+", choices=(1, 2, 3), default=[1, 2, 3],
                        help="which of the three parts to run (default all)")
    args = parser.parse_args()
    hand = HandModel()
    if 1 in args.parts:
        kinematics_speed(hand, args.samples, args.loop)
    if 2 in args.parts:
        workspace_figures(hand, args.pip_upper)
    if 3 in args.parts:
        tracking_figures(args.frames, args.paper_frames, args.pip_upper)


if __name__ == "__main__":
    main()
