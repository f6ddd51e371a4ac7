"""``handpose demo``: the whole system on its embedded default, writing a report folder.

The default run: the synthetic capture rig (:class:`estimation.rig.SyntheticRig`, four color + thermal cameras
around a table) renders a short wave sequence of a hand whose surface is *not* the estimator's model (capsule
fingers, an ellipsoidal palm), with background frames, a cast shadow, sensor noise and thermal gain jumps. Color
(Horprasert) and thermal (temperature window, gain-compensated) silhouettes are combined per camera and carved
at the paper's 2.5 mm; the default (joint-space) ECM, with a uniform outlier component for the hull's phantom volume
(:data:`OUTLIER_WEIGHT`) and the silhouettes' own view terms (:class:`estimation.multiview.SilhouetteView`: the
model inside every silhouette, every silhouette pixel's ray on the model), tracks the voxel images from the first
true pose. It is one run of the streaming pipeline (:class:`estimation.pipeline.RigPipeline`) on the rendered
rig as its frame source, the stages in threads of their own; the report compares the estimate with the rendered
hand's true poses.

The report folder holds ``sequence/`` (the carved voxels, ``truth.npz`` and ``meta.json``, a sequence folder
that ``handpose track`` reads), ``poses.npz`` (the tracking result), ``poses.csv`` (joint trajectory for
simulators) with ``poses.urdf`` (the hand at its tracked size, to replay it on), ``accuracy.txt`` /
``accuracy.json`` (Table 1 layout against ground truth, plus the pipeline's timings and the carved hull's IoU
against the rendered solid), ``capture.png`` (the first frame's four color
and thermal views and their silhouettes) and ``figures/`` (figures like the paper's fig. 3, 6 and 7, and the
joint angles).
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from handkin.io import atomic_write

from .pipeline import OUTLIER_WEIGHT as _RIG_OUTLIER_WEIGHT

__all__ = ["OUTLIER_WEIGHT", "SEQUENCES", "TURN_DEG", "demo_poses", "run_demo"]

log = logging.getLogger(__name__)


def _capture_mosaic(color, thermal, masks, truth_masks, scale: float = 0.5) -> np.ndarray:
    """One column per camera: the color view, the thermal view (18-30 C, inferno), and the combined silhouette
    (white) with the true outline of the hand (red). BGR uint8."""
    rows: list[list[np.ndarray]] = [[], [], []]
    for img, therm, mask, true in zip(color, thermal, masks, truth_masks, strict=True):
        size = (int(img.shape[1] * scale), int(img.shape[0] * scale))
        grey = np.clip((np.asarray(therm, dtype=np.float32) - 18.0) / 12.0 * 255.0, 0, 255).astype(np.uint8)
        sil = np.repeat((np.asarray(mask, dtype=np.uint8) * 200)[..., None], 3, axis=2)
        contours, _ = cv2.findContours(np.asarray(true, dtype=np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(sil, contours, -1, (0, 0, 255), 1)
        for row, view in zip(rows, (np.ascontiguousarray(img[..., ::-1]), cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO),
                                    sil), strict=True):
            row.append(cv2.resize(view, size, interpolation=cv2.INTER_AREA))
    return np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)


#: Prior of the ECM's uniform outlier component in the demo's tracker: the rig pipeline's
#: (:data:`estimation.pipeline.OUTLIER_WEIGHT`). A visual hull from four views holds phantom volume the hand does not
#: (between curled fingers and under the palm); without the outlier component the mixture stretches over it
#: (``docs/benchmarks.md``, "The demo").
OUTLIER_WEIGHT = _RIG_OUTLIER_WEIGHT


#: The rendered sequences: the demo's wave, and a harder case, the fingers closing into a fist and then thumb and
#: index pinching (:func:`handkin.stress.fist_pinch_sequence`: fingers side by side, tips touching, which a visual hull
#: merges) while the palm rolls :data:`TURN_DEG` degrees about the hand's long axis (the views' aspect of the
#: hand changes as the fingers close).
SEQUENCES = ("wave", "fist-pinch-turn")
#: How far the palm rolls over the harder sequence, degrees.
TURN_DEG = 60.0


def demo_poses(hand, rig, sequence: str = "wave", frames: int = 40) -> np.ndarray:
    """World poses (frames, nq) of one of :data:`SEQUENCES`, placed in the rig's workspace: its 200-frame form
    sampled at ``frames`` evenly spaced instants."""
    import pinocchio as pin

    from handkin.sequences import make_sequence
    from handkin.stress import fist_pinch_sequence

    if sequence not in SEQUENCES:
        raise ValueError(f"sequence must be one of {SEQUENCES}, got {sequence!r}")
    pick = np.linspace(0, 199, frames).round().astype(int)
    if sequence == "wave":
        return np.array([rig.place(hand, q) for q in make_sequence("wave", hand, 200)[pick]])
    qs = np.array([rig.place(hand, q) for q in fist_pinch_sequence(hand, 200)[pick]])
    for k, q in enumerate(qs):  # roll about the world x axis (the fingers' direction) through the hand's centre
        mu, _ = hand.segment_frames(q)
        centre = mu.mean(axis=0)
        angle = np.radians(TURN_DEG) * k / max(frames - 1, 1)
        roll = pin.SE3(pin.utils.rotate("x", angle), np.zeros(3))
        move = pin.SE3(np.eye(3), centre) * roll * pin.SE3(np.eye(3), -centre)
        qs[k, :7] = pin.SE3ToXYZQUAT(move * pin.XYZQUATToSE3(q[:7]))
    return qs


def run_demo(out: str | Path, *, frames: int = 40, voxel_size: float = 0.0025, quiet: bool = False,
             seed: int = 0, outlier_weight: float = OUTLIER_WEIGHT, sequence: str = "wave") -> Path:
    """Run the demo and return the report folder.

    Parameters
    ----------
    out : path of the report folder (created; an existing demo report there is replaced)
    frames : int, frames of the wave sequence (the paper's 200-frame wave sampled at evenly spaced instants)
    voxel_size : float, metres
    quiet : bool, no progress bars and no printed table
    seed : int, the rig's backgrounds and the sensor noise
    outlier_weight : float, the tracker's ECM outlier prior (see :data:`OUTLIER_WEIGHT`; 0 is the ECM default)
    sequence : one of :data:`SEQUENCES`, the rendered motion (default the wave)

    Returns
    -------
    pathlib.Path, the report folder
    """
    from tqdm import tqdm

    from handkin import HandModel
    from handkin.io import SequenceWriter, VoxelImage, save_poses
    from handkin.synth import truth_track

    from .export import write_trajectory
    from .figures import make_report_figures
    from .metrics import evaluate_tracks, format_table1
    from .pipeline import MultiFrame, RigPipeline, rig_ecm
    from .rig import SilhouettePipeline, SyntheticRig

    if int(frames) != frames or frames < 2:
        raise ValueError(f"frames must be an integer >= 2, got {frames!r}")
    frames = int(frames)
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hand = HandModel()
    rig = SyntheticRig(seed=seed)
    surface = rig.surface(hand)
    qs = demo_poses(hand, rig, sequence, frames)
    truth = truth_track(hand, qs)

    bar_kw = {"disable": quiet, "leave": False, "file": sys.stderr, "unit": "frame"}
    rng = np.random.default_rng(seed + 1)
    t0 = time.perf_counter()
    silhouettes = SilhouettePipeline().fit(*rig.backgrounds(rng, 20))
    pipeline = RigPipeline(rig.rig, silhouettes, rig.bounds, voxel_size=voxel_size)
    fit_seconds = time.perf_counter() - t0
    first: list = []
    render_seconds = [0.0]

    def rendered():  # the rig's cameras as a frame source; the first frame's true hand outline kept for the mosaic
        for k, q in enumerate(qs):
            t = time.perf_counter()
            frame = rig.render_frame(hand, q, rng)
            render_seconds[0] += time.perf_counter() - t
            if k == 0:
                first.append(frame)
            yield MultiFrame(tuple(frame.color), tuple(frame.thermal), index=k, name=f"rendered frame {k}")

    observations: list = []
    masks: list = []
    tracker = pipeline.tracker(hand, rig_ecm(hand, outlier_weight=outlier_weight))
    t0 = time.perf_counter()
    with tqdm(total=frames, desc="render -> silhouettes -> carve -> track", **bar_kw) as bar:
        tracked = list(pipeline.stream(rendered(), qs[0], tracker=tracker, keep=observations, keep_masks=masks,
                                       progress=lambda k: bar.update(1)))
    stream_seconds = time.perf_counter() - t0
    track = tracker.pose_track(tracked)
    carver = pipeline.carver
    ious = []
    for obs, q in zip(observations, qs, strict=True):
        solid = surface.volume_grid(hand, q, carver.origin, carver.shape, carver.voxel_size)
        grid = obs.data.hull.grid
        ious.append(float(np.count_nonzero(grid & solid) / max(np.count_nonzero(grid | solid), 1)))
    images = [VoxelImage(points=o.data.hull.points, voxel_size=o.data.hull.voxel_size)  # no grids on disk
              for o in observations]
    meta = {"name": sequence, "frames": frames, "voxel_size": voxel_size, "hand_scale": 1.0,
            "source": "handpose demo: estimation.rig.SyntheticRig, 4 color + 4 thermal cameras, "
                      "Horprasert AND thermal-window silhouettes, shape-from-silhouette"}
    with SequenceWriter(out / "sequence", meta, overwrite=True) as writer:
        for k, image in enumerate(images):
            writer.write_frame(k, image)
        writer.write_truth(truth)
    mosaic = _capture_mosaic(first[0].color, first[0].thermal, masks[0], first[0].hand_masks)
    atomic_write(out / "capture.png", cv2.imencode(".png", mosaic)[1].tobytes())
    per_frame = {"render": render_seconds[0] / frames}
    for name in ("silhouettes", "carving", "view"):
        per_frame[name] = float(np.mean([f.timings.get(name, 0.0) for f in tracked]))
    timings = {"fit": fit_seconds}
    save_poses(out / "poses.npz", track)
    write_trajectory(out / "poses.csv", hand, track)
    acc = evaluate_tracks(track, truth)
    table = format_table1({sequence: acc}, title=f"handpose demo: rendered {sequence}, {frames} frames, "
                                               f"{voxel_size * 1000:g} mm voxels, 4 color + 4 thermal cameras")
    lines = [
        table,
        "",
        f"carved hull vs rendered solid: IoU mean {np.mean(ious):.3f} (min {np.min(ious):.3f}, "
        f"max {np.max(ious):.3f}); voxels per frame {np.mean([len(i) for i in images]):.0f}",
        "seconds per frame: " + ", ".join(f"{k} {v:.3f}" for k, v in per_frame.items())
        + f", tracking {float(np.mean(track.seconds)):.3f}; {frames / stream_seconds:.1f} frames/s end to end, the "
        "stages in threads of their own",
    ]
    with tqdm(total=1, desc="figures", **{**bar_kw, "unit": "report"}) as bar:
        figures = make_report_figures(hand, track, out / "figures", truth=truth, sequence=images)
        bar.update(1)
    wall = time.perf_counter() - t_start
    lines.append(f"wall time {wall:.1f} s")
    atomic_write(out / "accuracy.txt", "\n".join(lines) + "\n")
    report = {
        sequence: acc.as_dict(),
        "hull_iou": {"mean": float(np.mean(ious)), "min": float(np.min(ious)), "max": float(np.max(ious)),
                     "per_frame": ious},
        "seconds_per_frame": {**per_frame, "tracking": float(np.mean(track.seconds))},
        "frames_per_second": frames / stream_seconds,
        "seconds_fit": float(timings["fit"]),
        "wall_seconds": wall,
        "frames": frames,
        "voxel_size": voxel_size,
        "combine": "and",
        "outlier_weight": outlier_weight,
        "figures": {k: str(v.relative_to(out)) for k, v in figures.items()},
    }
    atomic_write(out / "accuracy.json", json.dumps(report, indent=2))
    if not quiet:
        print("\n".join(lines))
    log.info("demo report in %s", out)
    return out
