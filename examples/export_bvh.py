"""Export the "wave" sequence as BVH for animation tools (Blender, MotionBuilder, ...) and read it back.

Run from the repository root::

    python examples/export_bvh.py

The BVH has one joint per hand segment (16), the palm as ROOT with 6 channels, End Sites at the fingertips,
lengths in centimetres and angles in degrees (see :mod:`estimation.export`). The script writes it to a temporary
folder, prints the joint list with each joint's channels and the frame count, and, when ``bvhio`` is installed,
reads the file back and prints the largest fingertip difference between the BVH's forward kinematics and
handkin's (expected about 1e-7 m: the file keeps 6 decimals and bvhio computes in single precision).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import handkin
from estimation.export import BVH_UNITS_PER_METRE, bvh_joint_names, write_bvh
from handkin.sequences import make_sequence

FRAMES = 60
FPS = 30.0
TIPS = ("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")


def bvh_fingertips(root, frame: int) -> dict[str, np.ndarray]:
    """World End Site positions (BVH units) of a bvhio ``BvhJoint`` tree at one frame, by joint name."""
    import glm

    out = {}

    def visit(joint, world: np.ndarray) -> None:
        key = joint.Keyframes[frame]
        local = np.eye(4)
        local[:3, :3] = np.array(glm.mat3_cast(key.Rotation), dtype=float)
        local[:3, 3] = np.array(key.Position, dtype=float)
        world = world @ local
        if not joint.Children:
            out[joint.Name] = world[:3, :3] @ np.array(joint.EndSite, dtype=float) + world[:3, 3]
        for child in joint.Children:
            visit(child, world)

    visit(root, np.eye(4))
    return out


def main() -> int:
    hand = handkin.HandModel()
    qs = make_sequence("wave", hand, FRAMES)
    with tempfile.TemporaryDirectory(prefix="handkin-bvh-") as tmp:
        path = write_bvh(Path(tmp) / "wave.bvh", hand, qs, fps=FPS)
        text = path.read_text()
        print(f"wrote {path.name}: {len(text.splitlines())} lines, {len(text)} bytes")
        channels = {}
        name = None
        for line in text.splitlines():
            words = line.split()
            if words and words[0] in ("ROOT", "JOINT"):
                name = words[1]
            elif words and words[0] == "CHANNELS":
                channels[name] = words[2:]
        print(f"{len(channels)} joints (expected {len(bvh_joint_names(hand))}):")
        for joint, chans in channels.items():
            print(f"  {joint:<18} {' '.join(chans)}")
        frames = next(int(line.split()[1]) for line in text.splitlines() if line.startswith("Frames:"))
        print(f"frames: {frames} (expected {FRAMES}), frame time {1 / FPS:.6f} s")
        try:
            import bvhio
        except ImportError:
            print("bvhio is not installed (pip install handkin[bvh]); skipped reading the file back")
            return 0 if frames == FRAMES else 1
        bvh = bvhio.readAsBvh(str(path))
    worst = 0.0
    for t, q in enumerate(qs):
        tips = bvh_fingertips(bvh.Root, t)
        computed = np.array([tips[n] for n in TIPS]) / BVH_UNITS_PER_METRE
        worst = max(worst, float(np.abs(computed - hand.fingertips(q)).max()))
    names = [j.Name for j, _, _ in bvh.Root.layout()]
    print(f"bvhio read back {len(names)} joints and {bvh.FrameCount} frames; largest fingertip difference to "
          f"handkin: {worst:.1e} m (expected about 1e-7 m)")
    ok = names == list(bvh_joint_names(hand)) and bvh.FrameCount == FRAMES and worst < 1e-6
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
