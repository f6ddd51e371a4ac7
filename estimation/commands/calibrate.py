"""``handpose calibrate SEQUENCE_OR_DEPTH_DIR [--intrinsics FILE] --out OWN.urdf``: the user's own hand.

The frames (a voxel sequence folder, or with ``--intrinsics`` a folder of depth images) are tracked with the adult
hand, then its proportions and the frames' poses fitted together (:mod:`estimation.calibration`); the URDF of the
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
                                   "or depth images with --intrinsics. Writes the hand's URDF (for track --urdf) "
                                   "and prints each parameter with how well the data constrained it.")
    s.add_argument("dir", type=Path, metavar="SEQUENCE_OR_DEPTH_DIR")
    s.add_argument("--intrinsics", type=Path, help="depth images: the camera's intrinsics (JSON, or the SR305 readme)")
    s.add_argument("--box", **BOX_ARGUMENT)
    s.add_argument("--side", choices=("right", "left"), default="right")
    s.add_argument("--frames", type=int, help="use at most this many frames, evenly spread (default all)")
    s.add_argument("--init", default=None,
                   help="voxel sequence: the tracker's start, auto (default) or first-truth")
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
    if args.intrinsics is not None:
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
        init = args.init or "auto"
        if init == "first-truth":
            truth = sequence.truth
            if truth is None:
                raise UsageError(f"--init first-truth: {args.dir} has no truth.npz")
            q0 = truth.q[keep[0]]
        elif init == "auto":
            q0 = "auto"
        else:
            raise UsageError(f"--init must be auto or first-truth, got {init!r}")
        result = calibrate_voxels(images, side=args.side, q0=q0)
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
