"""A scripted joint-limit experiment: narrow the index finger's PIP and see what it does to the reachable space
and to tracking.

Run from the repository root::

    python examples/sweep_joint_limits.py                        # 4 steps, 40 frames: about 20 s
    python examples/sweep_joint_limits.py --steps 110 100 90 80 70 60 50 40 30 20 --frames 200

For each upper bound of ``index_pip_flexion`` (the published 110 deg down to 20) the script

1. builds the hand with that limit (``HandModel.with_limits``; the same URDF as ``handpose urdf --limits``),
2. samples the index fingertip's reachable workspace (``handkin.workspace.reachable_workspace``: voxel-occupancy
   volume over 3 seeded draws, their spread as the sampling error, the box of the tips),
3. tracks the fist-pinch stress motion (``handkin.stress``; the fist bends the PIPs to 100 deg) made by the hand
   at the published limits, with the narrowed hand, and measures the accuracy against the truth,

prints one row a step and draws volume and accuracy against the limit (``--out``, a PNG). The expected answers
printed beside the computed ones: the volume never grows as the limit narrows (beyond 3 standard deviations of
its sampling error), and the tracked index PIP never passes its limit and reaches it where the motion bends past
it (the fist's 100 deg).
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

import numpy as np

import handkin
from estimation.ecm import ECM, ConvergenceWarning
from estimation.metrics import evaluate
from estimation.tracker import Tracker
from handkin.kinematics import BatchKinematics
from handkin.stress import make_stress_sequence
from handkin.workspace import reachable_workspace

JOINT = "index_pip_flexion"
FIST_PIP_DEG = 100.0  # handkin.stress.fist_pinch_sequence bends every PIP to this
INDEX_SEGMENTS = ("index_proximal", "index_middle", "index_distal")


def sweep_step(hand, upper_deg: float, images, truth, q0, *, samples: int, kinematics) -> dict:
    """Workspace and tracking figures of the hand with ``JOINT``'s upper limit at ``upper_deg``."""
    lower_deg = math.degrees(hand.limits[JOINT][0])
    narrow = hand.with_limits({JOINT: (lower_deg, upper_deg)}, degrees=True)
    space = reachable_workspace(narrow, "index", samples=samples, repeats=3, kinematics=kinematics)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        track = Tracker(narrow, ECM(narrow)).track(images, narrow.clip_to_limits(q0))
    positions, rotations = truth
    acc = evaluate(track.positions, track.rotations, positions, rotations)
    index = [hand.segment_index(s) for s in INDEX_SEGMENTS]
    index_mm = 1000 * float(np.sqrt(np.mean(np.sum((track.positions[:, index] - positions[:, index]) ** 2, -1))))
    pip = track.q[:, narrow.joint_index(JOINT)]
    return {"upper_deg": upper_deg, "volume_cm3": 1e6 * space.volume, "volume_std_cm3": 1e6 * space.volume_std,
            "extent_mm": 1000 * space.extent, "rms_deg": acc.rms_deg, "rms_mm": acc.rms_distance_mm,
            "index_mm": index_mm, "lost": acc.lost_frames, "frames": acc.frames,
            "pip_max_deg": math.degrees(float(pip.max())), "within": all(narrow.within_limits(q) for q in track.q)}


def draw(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["upper_deg"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6), constrained_layout=True)
    ax1.errorbar(x, [r["volume_cm3"] for r in rows], yerr=[2 * r["volume_std_cm3"] for r in rows], marker="o",
                 capsize=3)
    ax1.set(xlabel=f"{JOINT} upper limit (deg)", ylabel="index fingertip workspace (cm$^3$)",
            title="reachable space (error bars: 2 s.d. over seeds)")
    ax2.plot(x, [r["rms_mm"] for r in rows], marker="o", label="all 16 segments")
    ax2.plot(x, [r["index_mm"] for r in rows], marker="s", label="index segments")
    ax2.set(xlabel=f"{JOINT} upper limit (deg)", ylabel="RMS centroid error (mm)",
            title="tracking the fist-pinch motion")
    ax2.axvline(FIST_PIP_DEG, color="grey", lw=0.8, ls="--", label=f"the fist's PIP, {FIST_PIP_DEG:g} deg")
    ax2.legend()
    for ax in (ax1, ax2):
        ax.invert_xaxis()  # narrowing to the right
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=float, nargs="+", default=[110.0, 80.0, 50.0, 20.0],
                        help="upper limits of index_pip_flexion to try, degrees (default 110 80 50 20)")
    parser.add_argument("--frames", type=int, default=40, help="frames of the fist-pinch motion (default 40)")
    parser.add_argument("--samples", type=int, default=50_000, help="workspace samples per draw (default 50,000)")
    parser.add_argument("--out", type=Path, default=Path("results/sweep_joint_limits.png"), help="the figure")
    args = parser.parse_args(argv)

    hand = handkin.HandModel()
    qs, images, info = make_stress_sequence("fist-pinch", hand, frames=args.frames)
    truth = (info["positions"], info["rotations"])
    kinematics = BatchKinematics(hand)
    print(f"{JOINT} published limits {[round(math.degrees(v), 1) for v in hand.limits[JOINT]]} deg "
          f"({hand.limits.sources[JOINT].split(',')[0]} et al.); fist-pinch, {len(images)} frames, "
          f"the PIPs bent to {FIST_PIP_DEG:g} deg in the fist")
    print(f"{'upper':>6} {'volume cm^3':>16} {'extent x y z mm':>18} {'rms deg':>8} {'rms mm':>7} {'index mm':>9} "
          f"{'lost':>6} {'PIP limit / tracked max':>24}")
    rows = []
    for upper in sorted(args.steps, reverse=True):
        r = sweep_step(hand, upper, images, truth, qs[0], samples=args.samples, kinematics=kinematics)
        rows.append(r)
        extent = " ".join(f"{v:5.0f}" for v in r["extent_mm"])
        pip = f"{upper:5.1f} / {r['pip_max_deg']:5.1f}"
        print(f"{upper:6.0f} {r['volume_cm3']:9.1f} +- {r['volume_std_cm3']:4.1f} {extent:>18} {r['rms_deg']:8.2f} "
              f"{r['rms_mm']:7.2f} {r['index_mm']:9.2f} {r['lost']:>3d}/{r['frames']:<3d} {pip:>23}")
    volumes = [r["volume_cm3"] for r in rows]
    noise = [3 * r["volume_std_cm3"] for r in rows]
    monotone = all(b <= a + na + nb for a, b, na, nb in zip(volumes, volumes[1:], noise, noise[1:], strict=False))
    within = all(r["within"] and r["pip_max_deg"] <= r["upper_deg"] + 1e-6 for r in rows)
    held = [r for r in rows if r["upper_deg"] < FIST_PIP_DEG - 5.0]  # the fist bends the PIP past these limits
    reached = all(abs(r["pip_max_deg"] - r["upper_deg"]) < 1.0 for r in held)
    print(f"volume never grows as the limit narrows (to 3 s.d.): expected yes, computed {'yes' if monotone else 'NO'}")
    print(f"every tracked pose within the narrowed hand's limits: expected yes, computed {'yes' if within else 'NO'}")
    print(f"the tracked PIP reaches a limit the fist bends past (to 1 deg): expected yes, computed "
          f"{'yes' if reached else 'NO'}")
    draw(rows, args.out)
    print(f"figure: {args.out}")
    return 0 if monotone and within and reached else 1


if __name__ == "__main__":
    raise SystemExit(main())
