"""A scripted joint-limit experiment: how the index fingertip's reachable workspace shrinks as limits narrow.

Run from the repository root::

    python examples/sweep_joint_limits.py

The index finger has four joints (MCP abduction and flexion, PIP, DIP). We draw one seeded set of joint
angles uniformly within the URDF limits, compute the fingertip of each (palm fixed at the origin), and then,
for each narrowed limit, keep the samples that respect it. Because the narrowed sets are subsets of one
sample, every figure changes monotonically, which the script checks. Figures per row: the share of the
joint-space box that is kept, the convex-hull volume of the fingertip positions (cm^3), how far the tip gets
along the palm (x) and toward the palm side (-z), all in the palm frame.

Sweep 1 narrows the upper limit of MCP flexion; sweep 2 applies the paper's synthetic bending range
(-9..60 degrees, Cheng & Trivedi section 5) to all three flexion joints at once.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull

import handkin

SAMPLES = 6000
SEED = 2024
FINGER = "index"
JOINTS = tuple(f"{FINGER}_{j}" for j in ("mcp_abduction", "mcp_flexion", "pip_flexion", "dip_flexion"))


def fingertips(hand: handkin.HandModel, angles: np.ndarray) -> np.ndarray:
    """(N, 3) index fingertips in the palm frame for (N, 4) joint angles (radians, JOINTS order)."""
    q = hand.neutral()
    index = [hand.joint_index(n) for n in JOINTS]
    tip = []
    for a in angles:
        q[index] = a
        tip.append(hand.fingertips(q)[1])
    return np.array(tip)


def row(label: str, keep: np.ndarray, tips: np.ndarray) -> tuple[float, float, float, float]:
    share = float(keep.mean())
    kept = tips[keep]
    volume = ConvexHull(kept).volume * 1e6 if len(kept) >= 10 else 0.0
    reach_x, deepest = float(kept[:, 0].max()), float(-kept[:, 2].min())
    print(f"  {label:<34} {100 * share:6.1f} %   {volume:8.2f} cm^3   x max {1000 * reach_x:6.1f} mm   "
          f"-z max {1000 * deepest:6.1f} mm")
    return share, volume, reach_x, deepest


def main() -> None:
    hand = handkin.HandModel()
    dims = handkin.HandDimensions.adult()
    rng = np.random.default_rng(SEED)
    k = [hand.joint_names.index(n) for n in JOINTS]
    lower, upper = hand.joint_lower[k], hand.joint_upper[k]
    angles = rng.uniform(lower, upper, size=(SAMPLES, len(JOINTS)))
    tips = fingertips(hand, angles)
    print(f"{SAMPLES} seeded samples of the {FINGER} finger's joints within the URDF limits:")
    for n, lo, hi in zip(JOINTS, lower, upper, strict=True):
        print(f"  {n:<22} [{math.degrees(lo):6.1f}, {math.degrees(hi):6.1f}] deg")

    # Closed-form check of the reach: the finger straight, from the MCP at x = carpal + metacarpal length.
    finger = sum(dims.lengths[f"{FINGER}_{s}"] for s in ("proximal", "middle", "distal"))
    mcp_x = dims.carpal_length + dims.lengths[f"{FINGER}_metacarpal"]
    expected = mcp_x + finger  # abduction -10 deg cancels the rest spread: the finger lies along x
    straight = fingertips(hand, np.array([[-math.radians(10.0), 0.0, 0.0, 0.0]]))[0, 0]
    print(f"\nreach along the palm with the finger straight and pointing distally: expected {1000 * expected:.2f} mm,"
          f" computed {1000 * straight:.2f} mm")

    print("\nsweep 1: narrowing the upper limit of MCP flexion")
    figures = []
    for top in (90, 75, 60, 45, 30, 15, 0):
        keep = angles[:, 1] <= math.radians(top)
        figures.append(row(f"mcp_flexion <= {top:3d} deg", keep, tips))
    volumes = [f[1] for f in figures]
    monotone = all(a >= b for a, b in zip(volumes, volumes[1:], strict=False))
    print(f"  workspace volume at 0 deg is {100 * volumes[-1] / volumes[0]:.1f} % of the full range "
          f"(expected: non-increasing as the limit narrows: {'yes' if monotone else 'NO'})")

    print("\nsweep 2: the paper's bending range, -9..60 deg, on MCP, PIP and DIP flexion")
    full = row("URDF limits", np.ones(SAMPLES, bool), tips)
    lo9, hi60 = math.radians(-9.0), math.radians(60.0)
    paper = row("flexion in [-9, 60] deg", np.all((angles[:, 1:] >= lo9) & (angles[:, 1:] <= hi60), axis=1), tips)
    expected_share = np.prod([(hi60 - lo9) / (hi - lo) for lo, hi in zip(lower[1:], upper[1:], strict=True)])
    print(f"  share of joint space kept: expected {100 * expected_share:.1f} % (product of the range ratios), "
          f"computed {100 * paper[0]:.1f} %")
    print(f"  fingertip workspace kept: {100 * paper[1] / full[1]:.1f} % of the full volume")
    if abs(straight - expected) > 1e-8 or not monotone:  # the URDF keeps lengths to 1e-9 m
        raise SystemExit("the joint-limit sweep does not behave as expected")


if __name__ == "__main__":
    main()
