"""Accuracy of the single-view depth path against ground truth: synthetic depth frames of the paper's sequences.

The real SR305 frames (``examples/track_real_depth.py``) have no ground truth. Here the hand of
:class:`estimation.rig.HandSurface` (capsules and an ellipsoid palm, not the estimator's cylinders) is rendered by
one depth camera (:func:`estimation.rig.render_depth`, SR305 intrinsics, 1 mm noise, 0.5 m away, the palm or the
back of the hand toward the camera, turning in the image plane) and tracked by
:func:`estimation.depth.track_depth_sequence` from ``--init auto`` (its defaults: digit search on), without and
with the camera's free space and silhouette (``free_space``). Every ``--step``-th frame of each sequence is used
(the SR305 data are 20 raw frames apart). The last columns split the segment-frames by their support
(:func:`estimation.depth.segment_support`, fewer than 20 of the hand's pixels = unseen): how many are unseen,
their centroids' RMS distance from the truth against the seen ones', and how many of those more than 10 mm off
are unseen. Speed is of the whole frame (reading the PNG, segmenting, voxelising, fitting, diagnostics), frames
streamed one at a time through :func:`estimation.depth.stream_depth` as from a camera, over all frames and over
those after the first (the sustained rate: the first frame's detection, and the loading of the compiled kernels,
left out), with the time of each stage a frame (milliseconds), the process's CPU time a frame after the first (all
its threads: on a loaded machine the clock's figures measure the load, this one less so) and the share of frames
that re-detected.

Run: ``.venv/bin/python bench/bench_depth.py [--sequences wave fold-turn] [--step 10] [--views off]``. Prints
figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from estimation.depth import MIN_SUPPORT, SR305_INTRINSICS, list_depth_images, read_depth_image, stream_depth
from estimation.metrics import evaluate_tracks, wrap_degrees
from estimation.rig import place_before_camera, write_depth_sequence
from handkin import HandModel
from handkin.sequences import make_sequence
from handkin.synth import truth_track

FINGERS = ("index", "middle", "ring", "little")


def run(hand: HandModel, name: str, step: int, roll_step: float, palm_toward_camera: bool, free_space: bool,
        noise: float, redetect: str = "always", model: HandModel | None = None,
        point_weight: float | None = None, surface_refine: float | None = None, ahead: int | None = None) -> dict:
    """One row: ``hand`` is rendered, ``model`` (default the same hand) tracks it."""
    model = model or hand
    qs = make_sequence(name, hand)[::step]
    truth = place_before_camera(hand, qs, roll_step=roll_step, palm_toward_camera=palm_toward_camera)
    reading = []

    def read(paths):
        for path in paths:
            t = time.perf_counter()
            depth = read_depth_image(path)
            reading.append(time.perf_counter() - t)
            yield depth

    with tempfile.TemporaryDirectory() as tmp:
        write_depth_sequence(hand, truth, SR305_INTRINSICS, tmp, noise=noise)
        extra = {} if point_weight is None else {"point_weight": point_weight}
        if surface_refine is not None:
            extra["surface_refine"] = surface_refine
        if ahead is not None:
            extra["ahead"] = ahead
        t0 = time.perf_counter()
        frames, done, cpu = [], [], []  # done, cpu: the clock and the process's CPU time when each frame came
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for frame in stream_depth(read(list_depth_images(Path(tmp))), SR305_INTRINSICS, hand=model,
                                      free_space=free_space, redetect=redetect, **extra):
                frames.append(frame)
                done.append(time.perf_counter())
                cpu.append(time.process_time())
        seconds = time.perf_counter() - t0
    from estimation.tracker import Tracker

    track = Tracker(model).pose_track(frames)
    flags = [f.flags for f in frames]
    stages = {"read": 1e3 * float(np.mean(reading))}
    for name in ("segmentation", "voxels", "view", "fit", "detect", "refine", "score", "diagnostics"):
        stages[name] = 1e3 * float(np.mean([f.timings.get(name, 0.0) for f in frames]))
    true_track = truth_track(hand, truth)
    acc = evaluate_tracks(track, true_track)
    # the segments the data do not back (segment_support) against the others: how far each is off
    unseen = track.extras["support"] < MIN_SUPPORT
    off = 1e3 * np.linalg.norm(track.positions - true_track.positions, axis=2)
    flex = [f"{f}_{j}_flexion" for f in FINGERS for j in ("mcp", "pip", "dip")]
    idx = [hand.joint_index(n) for n in flex]
    joint_err = wrap_degrees(np.degrees(track.q[:, idx] - truth[:, idx]))
    return {"geo": acc.rms_geodesic_deg, "mm": acc.rms_distance_mm, "lost": acc.lost_frames, "frames": len(truth),
            "flex_rms": float(np.sqrt(np.mean(joint_err**2))), "flex_max": float(np.abs(joint_err).max()),
            "s_per_frame": seconds / len(truth),
            "sustained": (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else float("nan"),
            "cpu_ms": 1e3 * (cpu[-1] - cpu[0]) / (len(cpu) - 1) if len(cpu) > 1 else float("nan"),
            "flagged": sum(bool(f) for f in flags),
            "redetected": sum("re-detected" in f for f in flags), "stages": stages,
            "unseen": int(unseen.sum()), "unseen_mm": _rms(off[unseen]), "seen_mm": _rms(off[~unseen]),
            "far_unseen": int(np.sum(unseen & (off > 10.0))), "far": int(np.sum(off > 10.0))}


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", nargs="+", default=["fold", "fold-turn", "wave"])
    parser.add_argument("--step", type=int, default=10, help="use every step-th frame of the 200")
    parser.add_argument("--roll-step", type=float, default=10.0, help="in-plane turn per used frame, degrees")
    parser.add_argument("--noise", type=float, default=0.001, help="depth noise, metres")
    parser.add_argument("--views", nargs="+", choices=["off", "on"], default=["off", "on"],
                        help="track without and/or with the camera's free space and silhouette (DepthView)")
    parser.add_argument("--facings", nargs="+", choices=["palm", "back"], default=["palm", "back"],
                        help="which side of the hand faces the camera")
    parser.add_argument("--redetect", nargs="+", choices=["always", "on-failure"], default=["always"],
                        help="track_depth_sequence's re-detection (on-failure: for consecutive frames)")
    parser.add_argument("--hand-scale", type=float, default=1.0, help="size of the rendered hand (adult = 1)")
    parser.add_argument("--model-scale", type=float, help="size of the tracking model (default: the hand's)")
    parser.add_argument("--point-weight", type=float, nargs="+", default=[None],
                        help="weight(s) of the view's data-to-model term in every fit "
                             "(default: track_depth_sequence's)")
    parser.add_argument("--surface-refine", type=float,
                        help="weight of that term in the last fit of palm-facing frames "
                             "(default: track_depth_sequence's)")
    parser.add_argument("--ahead", type=int,
                        help="frames made into observations ahead of the fit in a thread (0: none; default: "
                             "depth_observations')")
    args = parser.parse_args()
    hand = HandModel.adult(scale=args.hand_scale)
    model = hand if args.model_scale is None else HandModel.adult(scale=args.model_scale)
    print(f"{'sequence':10s} {'facing':6s} {'view':5s} {'redetect':10s} {'points':>6s} {'geo deg':>8s} {'mm':>6s} "
          f"{'lost':>6s} {'finger flexion RMS/max deg':>27s} {'frames/s':>8s} {'after 1st':>9s} {'re-det':>6s}   "
          f"unseen segments: n, "
          f"RMS mm (seen), of those >10 mm off")
    for name in args.sequences:
        for palm in (facing == "palm" for facing in args.facings):
            for free_space, redetect, weight in ((v == "on", policy, w) for v in args.views for policy in args.redetect
                                                 for w in (args.point_weight if v == "on" else [None])):
                r = run(hand, name, args.step, args.roll_step, palm, free_space, args.noise, redetect, model, weight,
                        args.surface_refine, args.ahead)
                shown = "-" if not free_space else ("dflt" if weight is None else f"{weight:g}")
                print(f"{name:10s} {'palm' if palm else 'back':6s} {'on' if free_space else 'off':5s} {redetect:10s} "
                      f"{shown:>6s} "
                      f"{r['geo']:8.2f} {r['mm']:6.2f} {r['lost']:>3d}/{r['frames']:<3d}"
                      f"{r['flex_rms']:14.1f} / {r['flex_max']:5.1f}    {1.0 / r['s_per_frame']:8.1f} "
                      f"{r['sustained']:9.1f} "
                      f"{r['redetected'] / r['frames']:6.0%}   "
                      f"{r['unseen']:3d}, {r['unseen_mm']:5.1f} ({r['seen_mm']:4.1f}), {r['far_unseen']} of {r['far']}",
                      flush=True)
                print("    ms a frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items() if v > 0.05)
                      + f"; CPU {r['cpu_ms']:.1f} ms a frame after the 1st (all threads)", flush=True)


if __name__ == "__main__":
    main()
