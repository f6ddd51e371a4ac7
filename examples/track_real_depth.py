"""Track the hand model on real depth frames (RealSense SR305), like the paper's fig. 9 on real data.

Runs on ``../shared/data/sr305_hand_depth`` (beside the repository); exits 0 with a message when it is absent.
Prints per frame the palm's in-plane roll, the main joint angles (degrees), the mean distance (mm) from the
real surface points to the fitted model's solids and, the other way round, how well the model's image covers the
hand's pixels (IoU), and the segments that fewer than 20 of the hand's pixels back ("unseen",
``estimation.depth.segment_support``: their poses are the priors'); then how far each finger's seen surface
bends at the PIP against the model's at the fit (``estimation.depth.surface_bends``, about 1.2 times the PIP
flexion; the fitted angles do not enter it). Writes a
PNG per frame (model over the voxels), the model's image over the hand's pixels and the joint angles over each
sequence into ``--out`` (default a temporary folder).

    .venv/bin/python examples/track_real_depth.py [--out DIR] [--sequence 20210326-230536] [--urdf OWN.urdf]

``--urdf`` tracks with a hand of one's own proportions, e.g. this subject's shorter fingers::

    .venv/bin/handpose urdf --digit-lengths index=0.85 middle=0.85 ring=0.85 little=0.85 --out sr305.urdf
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from estimation.depth import (
    load_depth_sequence,
    load_intrinsics,
    model_surface_bends,
    palm_roll,
    silhouette_agreement,
    surface_bends,
    surface_distance,
    track_depth_sequence,
    unseen_segments,
    visible_points,
)
from estimation.figures import CAMERA_VIEW, plot_joint_angles, plot_model_over_voxels, plot_silhouettes
from handkin import HandModel, URDFError
from handkin.dimensions import FINGERS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sr305_hand_depth"
SEQUENCES = {"20210326-230536": "open palm, fingers stretched and apart, turning in the image plane",
             "20210326-231615": "fingers apart but bent"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="folder for the figures (default: a temp folder)")
    parser.add_argument("--sequence", choices=sorted(SEQUENCES), action="append", help="default: both")
    parser.add_argument("--urdf", type=Path, help="track with the hand of this URDF (default: the adult hand)")
    args = parser.parse_args()
    try:
        hand = HandModel(args.urdf) if args.urdf else HandModel()
    except URDFError as exc:
        print(f"--urdf: {exc}", file=sys.stderr)
        return 2
    if not DATA.is_dir():
        print(f"SR305 depth frames not found at {DATA}; nothing to do")
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="track_real_depth_"))
    out.mkdir(parents=True, exist_ok=True)
    intrinsics = load_intrinsics(DATA / "readme.txt")
    for name in args.sequence or sorted(SEQUENCES):
        folder = DATA / name
        print(f"\n{name}: {SEQUENCES[name]}")
        track, images, flags = track_depth_sequence(folder, intrinsics, hand=hand)
        unseen_per_frame = unseen_segments(hand, track.extras["support"])  # segments no data back, per frame
        pairs = load_depth_sequence(folder, intrinsics, fill_back=0.0, with_segmentation=True)  # the bare surface
        agreements = {}
        print("frame  roll  " + "  ".join(f"{f[:3]}:mcp/pip/dip" for f in FINGERS) + "  thumb:mcp/ip  dist[mm]  IoU")
        for k, (q, image, (surface, seg)) in enumerate(zip(track.q, images, pairs, strict=True)):
            a = {n: np.degrees(v) for n, v in hand.joint_angles(q).items()}
            fingers = "  ".join("/".join(f"{a[f + j]:4.0f}" for j in ("_mcp_flexion", "_pip_flexion", "_dip_flexion"))
                                for f in FINGERS)
            thumb = f"{a['thumb_mcp_flexion']:4.0f}/{a['thumb_ip_flexion']:4.0f}"
            dist, iou, bends = "   -", "   -", ""
            if surface is not None:
                dist = f"{1e3 * surface_distance(hand, q, surface.points).mean():4.1f}"
                agreements[k] = silhouette_agreement(hand, q, seg, intrinsics)
                iou = f"{agreements[k].iou:4.2f}"
                seen = surface_bends(hand, q, visible_points(seg, intrinsics))
                model = model_surface_bends(hand, q, intrinsics)
                bends = "\n       surface bend at the PIP, seen/model: " + "  ".join(
                    f"{f[:3]} {seen[f]:4.0f}/{model[f]:4.0f}" for f in FINGERS)
            unseen = unseen_per_frame[k]
            listed = f"  unseen: {', '.join(unseen)}" if unseen else ""
            print(f"{k:5d} {palm_roll(hand, q):5.0f}  {fingers}    {thumb}   {dist}     {iou}  "
                  f"{','.join(sorted(flags[k]))}{listed}{bends}")
            plot_model_over_voxels(hand, q, image, path=out / f"{name}_{k:02d}.png", view=CAMERA_VIEW, unseen=unseen,
                                   title=f"{name} frame {k}: model over the real voxels")
        plot_joint_angles(hand, track, path=out / f"{name}_joint_angles.png", title=f"{name}: joint angles")
        if agreements:
            plot_silhouettes(agreements.values(), frames=agreements.keys(), path=out / f"{name}_silhouettes.png")
        angles = [{n: np.degrees(v) for n, v in hand.joint_angles(q).items()} for q in track.q]
        pip = np.array([[a[f + "_pip_flexion"] for f in FINGERS] for a in angles])
        dip = np.array([[a[f + "_dip_flexion"] for f in FINGERS] for a in angles])
        straight = (np.abs(pip) <= 15) & (np.abs(dip) <= 15)
        spread = []
        for q in track.q:
            _, R = hand.segment_frames(q)
            index, little = (R[hand.segment_index(f + "_proximal")][:, 0] for f in ("index", "little"))
            spread.append(np.degrees(np.arccos(np.clip(index @ little, -1.0, 1.0))))
        print(f"median PIP flexion over the sequence: {np.median(pip):.0f} deg; fingers with PIP and DIP within 15 deg"
              f" of straight: {straight.sum()} of {straight.size}; index-to-little spread "
              f"{min(spread):.0f}-{max(spread):.0f} deg")
    print(f"\nfigures in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
