"""Speed of shape-from-silhouette: voxel images per second from 4 cameras of 640x480 over a 30 cm cube.

The targets: at least 100 voxel images per second at 6 mm voxels and 20 per second at 2.5 mm. The
silhouettes are those of a synthetic hand (``handkin.voxelize`` at 2 mm, re-projected into each camera of
``ring_rig``); the worst case, every pixel inside every silhouette, is timed too, and so is the cleanup that
keeps the largest connected component.

Run: ``.venv/bin/python bench/bench_carving.py [--repeats 50]``. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from estimation.cameras import ring_rig
from estimation.carving import VoxelCarver, reproject
from handkin import HandModel
from handkin.io import VoxelImage
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize

TARGETS = {0.006: 100.0, 0.0025: 20.0}  # voxel images per second


def rate(fn, repeats: int) -> float:
    fn()  # warm up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return repeats / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50, help="carvings timed per case")
    parser.add_argument("--radius", type=float, default=0.8, help="camera distance from the workspace centre, m")
    args = parser.parse_args()

    hand = HandModel()
    q = make_sequence("wave", hand, 10)[5]
    fine = voxelize(hand, q, 0.002)
    centre = 0.5 * (fine.points.min(axis=0) + fine.points.max(axis=0))
    bounds = [centre - 0.15, centre + 0.15]
    rig = ring_rig(centre, args.radius, n=4, width=640, height=480, fov_deg=50.0, elevation_deg=30.0)
    hand_masks = [reproject(VoxelImage(points=fine.points, voxel_size=0.002), cam) for cam in rig]
    full_masks = [np.ones(cam.shape, dtype=bool) for cam in rig]
    fg = np.mean([m.mean() for m in hand_masks])
    print(f"4 cameras 640x480 at {args.radius} m, 30 cm cube, hand silhouettes cover {fg:.1%} of each image")
    print(f"{'voxel':>7} {'grid':>15} {'set-up s':>9} {'hand /s':>9} {'hand+largest /s':>16} {'all-inside /s':>14}"
          f" {'target /s':>10} {'voxels kept':>12}")
    for vs, target in TARGETS.items():
        t0 = time.perf_counter()
        carver = VoxelCarver(rig, bounds, vs)
        setup = time.perf_counter() - t0
        cleaner = VoxelCarver(rig, bounds, vs, cleanup="largest")
        kept = len(carver.carve(hand_masks).points)
        r_hand = rate(lambda c=carver: c.carve(hand_masks), args.repeats)
        r_clean = rate(lambda c=cleaner: c.carve(hand_masks), max(5, args.repeats // 5))
        r_full = rate(lambda c=carver: c.carve(full_masks), max(5, args.repeats // 5))
        grid = "x".join(map(str, carver.shape))
        print(f"{vs * 1000:>5.1f}mm {grid:>15} {setup:>9.2f} {r_hand:>9.1f} {r_clean:>16.1f} {r_full:>14.1f}"
              f" {target:>10.0f} {kept:>12d}")


if __name__ == "__main__":
    main()
