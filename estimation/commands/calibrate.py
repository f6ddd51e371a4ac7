"""``handpose calibrate DIR [--intrinsics FILE | --calibration CAL] --out OWN.urdf``: the user's own hand.

The frames (a voxel sequence folder; with ``--intrinsics`` a folder of depth images; with ``--calibration`` a
recorded rig folder, calibrated from its silhouettes' outlines) are tracked with the adult hand, then its
proportions and the frames' poses fitted together (:mod:`estimation.calibration`); the URDF of the
calibrated hand is written (atomically) and the per-parameter table printed: value, prior, how well the data told
it. ``handpose track ... --urdf OWN.urdf`` then tracks with it.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(sub, common) -> None:
    from ..cli import BOX_ARGUMENT

    s = sub.add_parser("calibrate", parents=[common],
                       help="calibrate the hand's proportions from a short sequence and write its URDF",
                       description="Fit the hand's segment lengths, palm and radii, jointly with the frames' poses, "
                                   "to a short sequence (open, spread, each digit bent): a voxel sequence folder, "
                                   "depth images with --intrinsics, or a recorded rig folder with --calibration "
                                   "(fitted to its silhouettes' outlines). Writes the hand's URDF (for track --urdf) "
                                   "and prints each parameter with how well the data constrained it.")
    s.add_argument("dir", type=Path, metavar="SEQUENCE_DEPTH_OR_RIG_DIR")
    s.add_argument("--intrinsics", type=Path, help="depth images: the camera's intrinsics (JSON, or the SR305 readme)")
    s.add_argument("--calibration", type=Path,
                   help="DIR is a recorded rig folder and this its cameras' calibration: a folder of "
                        "<camera>/config.xml (OpenCV) or a rig JSON file")
    s.add_argument("--box", **BOX_ARGUMENT)
    s.add_argument("--side", choices=("right", "left"), default="right")
    s.add_argument("--frames", type=int, help="use at most this many frames, evenly spread (default all)")
    s.add_argument("--init", default=None,
                   help="voxel sequence or rig folder: the tracker's start, auto (default) or first-truth")
    s.add_argument("--out", type=Path, required=True, help="the calibrated hand's URDF")
    s.set_defaults(func=cmd_calibrate)


def _pick(n: int, most: int | None) -> list[int]:
    import numpy as np

    if most is None or most >= n:
        return list(range(n))
    return sorted({int(k) for k in np.round(np.linspace(0, n - 1, most))})


def cmd_calibrate(args) -> int:
    from handkin.exceptions import DimensionError, URDFError
    from handkin.urdf import build_description, write_urdf

    from ..calibration import calibrate_depth, calibrate_voxels
    from ..cli import UsageError, _box, _check_outputs, _depth_inputs, _file_inputs, _sequence_inputs, _voxel_sequence

    if not args.dir.is_dir():
        raise UsageError(f"{args.dir}: no such folder")
    if args.frames is not None and args.frames < 2:
        raise UsageError(f"--frames must be at least 2, got {args.frames}")
    if args.calibration is not None and args.intrinsics is not None:
        raise UsageError("give --intrinsics (depth images) or --calibration (a rig folder), not both")
    if args.calibration is not None:
        result, what = _calibrate_rig(args)
    elif args.intrinsics is not None:
        from ..depth import folder_observations, list_depth_images, load_intrinsics

        if args.init not in (None, "auto"):
            raise UsageError("depth images are tracked from --init auto (no truth exists for real depth images)")
        box = _box(args)
        _check_outputs({"--out": args.out}, {**_depth_inputs(args.dir), **_file_inputs(args)})
        intrinsics = load_intrinsics(args.intrinsics)
        keep = _pick(len(list_depth_images(args.dir)), args.frames)
        observations = list(folder_observations(args.dir, intrinsics, indices=keep, box=box))
        result = calibrate_depth(observations, intrinsics, side=args.side)
        what = f"{len(observations)} depth frames"
    else:
        _box(args)  # --box without --intrinsics is a usage error
        sequence = _voxel_sequence(args.dir, "calibrate from")
        _check_outputs({"--out": args.out}, {**_file_inputs(args), **_sequence_inputs(sequence)})
        keep = _pick(len(sequence), args.frames)
        images = [sequence[k] for k in keep]
        result = calibrate_voxels(images, side=args.side, q0=_start(args, sequence.truth, keep[0]))
        what = f"{len(images)} voxel frames"
    try:
        write_urdf(build_description(result.dimensions), args.out)
    except (DimensionError, URDFError) as exc:
        raise UsageError(f"the calibrated hand cannot be written: {exc}") from None
    if not args.quiet:
        print(result.table())
        timing = ", ".join(f"{k} {v:.1f} s" for k, v in result.timings.items())
        print(f"calibrated from {what} in {result.seconds:.1f} s ({timing}); the points' RMS distance to the "
              f"surface {result.start_rms * 1e3:.2f} -> {result.rms * 1e3:.2f} mm; "
              f"{len(result.unconstrained)} of {len(result.parameters)} parameters unconstrained and "
              f"{sum(p.held for p in result.parameters)} held (kept at the prior); wrote {args.out}")
    return 0


def _start(args, truth, first: int):
    """The tracker's start of a voxel sequence or rig folder: "auto", or the truth's pose of the first frame kept."""
    from ..cli import UsageError

    init = args.init or "auto"
    if init == "first-truth":
        if truth is None:
            raise UsageError(f"--init first-truth: {args.dir} has no truth.npz")
        return truth.q[first]
    if init != "auto":
        raise UsageError(f"--init must be auto or first-truth, got {init!r}")
    return "auto"


def _calibrate_rig(args):
    """A recorded rig folder (:mod:`estimation.rigfolder`) calibrated from its silhouettes' outlines."""
    from ..calibration.rig import calibrate_rig
    from ..cli import _box, _check_outputs, _file_inputs
    from ..rigfolder import open_rig_folder

    _box(args)  # --box is for depth images
    rig = open_rig_folder(args.dir, args.calibration)  # every file checked before the work
    _check_outputs({"--out": args.out}, _file_inputs(args))
    keep = _pick(len(rig.frame_numbers), args.frames)
    numbers = {rig.frame_numbers[k] for k in keep}
    q0 = _start(args, rig.truth, keep[0])
    frames = (f for f in rig.frames() if f.index in numbers)
    return (calibrate_rig(rig.pipeline(), frames, side=args.side, q0=q0),
            f"{len(keep)} frames of {len(rig.cameras)} cameras")
