"""``handpose demo``: the whole system on its embedded default, writing a report folder.

The default run: a short wave sequence of the default hand, voxelized at the paper's 2.5 mm, tracked from the
first true pose by the default (joint-space) ECM, then the accuracy table against ground truth and the
paper-style figures. The report folder holds ``voxels/`` + ``truth.npz`` + ``meta.json`` (the sequence),
``poses.npz`` (the tracking result), ``poses.csv`` (joint trajectory), ``accuracy.txt`` / ``accuracy.json`` and
the figures.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

__all__ = ["run_demo"]

log = logging.getLogger(__name__)


def run_demo(out: str | Path, *, frames: int = 40, voxel_size: float = 0.0025, quiet: bool = False) -> Path:
    """Run the demo and return the report folder.

    Parameters
    ----------
    out : path of the report folder (created; an existing demo report there is replaced frame by frame)
    frames : int, frames of the wave sequence
    voxel_size : float, metres
    quiet : bool, no progress bar
    """
    from tqdm import tqdm

    from handkin import HandModel
    from handkin.io import PoseTrack, SequenceWriter, save_poses
    from handkin.sequences import make_sequence
    from handkin.voxelize import voxelize

    from .metrics import evaluate_tracks, format_table1
    from .tracker import Tracker

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hand = HandModel()
    # Sample the paper's 200-frame wave at `frames` evenly spaced instants, so a short demo shows the whole wave.
    qs = make_sequence("wave", hand, 200)[np.linspace(0, 199, frames).round().astype(int)]
    images = []
    meta = {"name": "wave", "frames": frames, "voxel_size": voxel_size, "hand_scale": 1.0,
            "source": "handpose demo: synthetic voxel-filled cylinders (handkin.voxelize)"}
    with SequenceWriter(out / "sequence", meta, overwrite=True) as writer:
        for k, q in enumerate(tqdm(qs, desc="voxelizing", unit="frame", disable=quiet, leave=False, file=sys.stderr)):
            image = voxelize(hand, q, voxel_size)
            writer.write_frame(k, image)
            images.append(image)
        positions, rotations = zip(*(hand.segment_frames(q) for q in qs), strict=True)
        truth = PoseTrack(q=qs, joint_names=np.array(hand.joint_names), segment_names=np.array(hand.segment_names),
                          positions=np.array(positions), rotations=np.array(rotations))
        writer.write_truth(truth)
    with tqdm(total=frames, desc="tracking", unit="frame", disable=quiet, leave=False, file=sys.stderr) as bar:
        track = Tracker(hand).track(images, qs[0], progress=lambda k: bar.update(1))
    save_poses(out / "poses.npz", track)
    acc = evaluate_tracks(track, truth)
    table = format_table1({"wave": acc}, title=f"handpose demo: wave, {frames} frames, {voxel_size * 1000:g} mm voxels")
    (out / "accuracy.txt").write_text(table + "\n")
    (out / "accuracy.json").write_text(json.dumps({"wave": acc.as_dict()}, indent=2))
    try:
        from .export import write_csv

        write_csv(out / "poses.csv", hand, track)
    except ImportError:  # the export module is optional in a partial checkout
        log.info("estimation.export not available; no CSV written")
    try:
        from .figures import make_report_figures
    except ImportError:
        log.info("estimation.figures not available; no figures written")
    else:
        from handkin.io import open_sequence

        make_report_figures(hand, track, out / "figures", truth=truth, sequence=open_sequence(out / "sequence"))
    if not quiet:
        print(table)
    return out
