"""Speed of the multi-camera pipeline without the renderer: 4 color + 4 thermal silhouettes, carving, tracking.

The demo's rig (:class:`estimation.rig.SyntheticRig`, four 640 x 480 color + thermal cameras) renders the demo's
wave and the harder fist-and-pinch with the palm rolling (:data:`estimation.demo.SEQUENCES`, ``--frames`` frames
each, not timed) first; the frames are then fed from memory to
:class:`estimation.pipeline.RigPipeline`, once with every stage in the calling thread (per-stage times, a stage
alone) and once with the stages in threads of their own (the end-to-end rate, stages overlapping on the cores).
Each rate is given over the whole run and sustained, after the first ``--settle`` frames (a voxel track refits its
first frames once it has settled the hand's size, a cost paid once a stream). At 2.5 mm (the target: 30 frames/s
end to end) and 6 mm. Beside it, in the same run on the same frames: Horprasert
per color frame against OpenCV's ``BackgroundSubtractorMOG2.apply`` (shadows on, history warmed on the background
frames), and the accuracy of the threaded run against the rendered truth.

Run: ``.venv/bin/python bench/bench_pipeline.py [--frames 120] [--settle 20] [--voxel-sizes 0.0025 0.006]
[--sequences ...] [--repeat 1]``. With ``--repeat N`` each row runs the serial and the threaded pipeline N
times, one after the other, and gives the median rate with the lowest and highest beside it (the machine's own
speed varies run to run by more than most changes measured here); the stage times are the medians of the serial
runs.
Prints figures; asserts nothing. The machine's load matters: note ``uptime`` beside the figures.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from estimation.demo import SEQUENCES, demo_poses
from estimation.metrics import evaluate_tracks
from estimation.pipeline import RigPipeline
from estimation.rig import SilhouettePipeline, SyntheticRig
from handkin import HandModel
from handkin.synth import truth_track

TARGET_FPS = 30.0


def _per_frame(frames, key: str) -> float:
    return float(np.mean([f.timings.get(key, 0.0) for f in frames]))


def _rates(stream, n: int, settle: int) -> tuple[float, float, list]:
    """Frames/s over the whole stream and after its first ``settle`` frames (from the arrival of frame
    ``settle - 1`` to the last), and the frames it yielded."""
    t0 = time.perf_counter()
    arrivals, out = [], []
    for frame in stream:
        arrivals.append(time.perf_counter())
        out.append(frame)
    whole = n / (arrivals[-1] - t0)
    sustained = (n - settle) / (arrivals[-1] - arrivals[settle - 1]) if 0 < settle < n else float("nan")
    return whole, sustained, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=120, help="frames of each sequence (the demo tracks 40)")
    parser.add_argument("--settle", type=int, default=20, help="frames left out of the sustained rate")
    parser.add_argument("--voxel-sizes", type=float, nargs="+", default=[0.0025, 0.006])
    parser.add_argument("--sequences", nargs="+", default=list(SEQUENCES), choices=SEQUENCES,
                        help="the demo's wave, and the harder fist and pinch with the palm rolling")
    parser.add_argument("--repeat", type=int, default=1, help="serial and threaded runs of each row, interleaved")
    args = parser.parse_args()

    hand = HandModel()
    rig = SyntheticRig(seed=0)
    rng = np.random.default_rng(1)
    color_bg, thermal_bg = rig.backgrounds(rng, 20)
    t0 = time.perf_counter()
    silhouettes = SilhouettePipeline().fit(color_bg, thermal_bg)
    fit = time.perf_counter() - t0
    rendered = {}
    for name in args.sequences:
        qs = demo_poses(hand, rig, name, args.frames)
        rendered[name] = (qs, list(rig.frames(hand, qs, rng)), truth_track(hand, qs))
    frames = rendered[args.sequences[0]][1]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{args.frames} frames of each sequence, 4 cameras 640x480 color + thermal, background models "
          f"{fit:.1f} s (20 frames); load average {load:.2f} on {os.cpu_count()} cores at the start")

    # Horprasert against MOG2, the same color frames
    models = silhouettes.color_
    mog = [cv2.createBackgroundSubtractorMOG2(detectShadows=True) for _ in models]
    for m, stack in zip(mog, color_bg, strict=True):
        for img in stack:
            m.apply(img)
    for model in models:  # compile once
        model.segment(frames[0].color[0])
    timings = {"horprasert": 0.0, "mog2": 0.0, "thermal": 0.0}
    for f in frames:
        for c, (model, m) in enumerate(zip(models, mog, strict=True)):
            t = time.perf_counter()
            model.segment(f.color[c])
            timings["horprasert"] += time.perf_counter() - t
            t = time.perf_counter()
            m.apply(f.color[c])
            timings["mog2"] += time.perf_counter() - t
            t = time.perf_counter()
            silhouettes.thermal_[c].segment(f.thermal[c])
            timings["thermal"] += time.perf_counter() - t
    n = len(frames) * len(models)
    print(f"per color frame: Horprasert {1000 * timings['horprasert'] / n:.2f} ms, OpenCV MOG2 apply (shadows on) "
          f"{1000 * timings['mog2'] / n:.2f} ms; thermal window with gain {1000 * timings['thermal'] / n:.2f} ms")
    print()
    print(f"{'sequence':>16} {'voxel':>6} {'silh ms':>8} {'carve ms':>9} {'view ms':>8} {'track ms':>9} "
          f"{'serial f/s (sust.)':>19} {'threaded f/s (sust.)':>21} {'target':>7} {'voxels':>7} {'geo deg':>8} "
          f"{'mm':>6} {'lost':>5}")
    spreads = []
    for (name, (qs, frames, truth)), vs in ((item, vs) for item in rendered.items() for vs in args.voxel_sizes):
        pipe = RigPipeline(rig.rig, silhouettes, rig.bounds, voxel_size=vs)
        list(pipe.stream(frames[:2], qs[0], hand=hand, threads=False))  # warm up: compilation, caches
        n = len(frames)
        runs = {"serial": [], "threaded": []}
        stage_ms = []
        for _ in range(max(args.repeat, 1)):
            serial_fps, serial_sus, serial = _rates(pipe.stream(frames, qs[0], hand=hand, threads=False), n,
                                                    args.settle)
            kept: list = []
            tracker = pipe.tracker(hand)
            threaded_fps, threaded_sus, threaded = _rates(pipe.stream(frames, qs[0], tracker=tracker, keep=kept), n,
                                                          args.settle)
            runs["serial"].append((serial_fps, serial_sus))
            runs["threaded"].append((threaded_fps, threaded_sus))
            stage_ms.append([1000 * _per_frame(serial, k) for k in ("silhouettes", "carving", "view")]
                            + [1000 * float(np.mean([f.seconds for f in serial]))])
        acc = evaluate_tracks(tracker.pose_track(threaded), truth)
        stages = np.median(np.array(stage_ms), axis=0)
        voxels = np.mean([o.data.hull.n_points for o in kept])
        serial_fps, serial_sus = np.median(np.array(runs["serial"]), axis=0)
        threaded_fps, threaded_sus = np.median(np.array(runs["threaded"]), axis=0)
        print(f"{name:>16} {vs * 1000:>4.1f}mm {stages[0]:>8.1f} {stages[1]:>9.1f} {stages[2]:>8.1f} {stages[3]:>9.1f} "
              f"{serial_fps:>12.1f} ({serial_sus:4.1f}) {threaded_fps:>14.1f} ({threaded_sus:4.1f}) {TARGET_FPS:>7.0f} "
              f"{voxels:>7.0f} "
              f"{acc.rms_geodesic_deg:>8.2f} {acc.rms_distance_mm:>6.2f} {acc.lost_frames:>5d}")
        if args.repeat > 1:
            spreads.append((name, vs, runs))
    if spreads:
        print()
        print(f"sustained f/s over {args.repeat} runs each (median, lowest-highest), the target {TARGET_FPS:.0f}:")
        for name, vs, runs in spreads:
            cells = []
            for kind in ("serial", "threaded"):
                sus = np.array([r[1] for r in runs[kind]])
                cells.append(f"{kind} {np.median(sus):5.1f} ({sus.min():4.1f}-{sus.max():4.1f}, "
                             f"{np.count_nonzero(sus >= TARGET_FPS)} of {sus.size} at {TARGET_FPS:.0f} or more)")
            print(f"{name:>16} {vs * 1000:>4.1f}mm  " + "   ".join(cells))
            print(f"{'':>24}threaded runs: " + " ".join(f"{r[1]:.1f}" for r in runs["threaded"]))


if __name__ == "__main__":
    main()
