"""The ``handpose`` command line.

Exit codes: 0 success; 1 the job ran but failed (e.g. a tracking run whose frames all failed); 2 bad usage or bad
input (a missing folder, a malformed or degenerate file, an option given where it does nothing, an output that
cannot be written or would replace an input), found before the work starts where it can be; 130 interrupted.
Errors are printed in one line; ``-v`` adds the traceback and info logging, ``-vv`` debug logging; ``--quiet``
hides progress bars and summaries.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pkgutil
import sys
import time
from importlib import import_module
from pathlib import Path

import numpy as np

from . import commands

__all__ = ["main"]

log = logging.getLogger("handpose")

METHODS = ("joint", "paper")
BOX_ARGUMENT = {"nargs": 6, "type": float, "metavar": ("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                "help": "depth input: the hand is what lies in this camera-frame box, metres (default: the nearest "
                        "blob)"}


class UsageError(Exception):
    """Bad input from the user: reported in one line with exit code 2."""


# ---------------------------------------------------------------------------------------------- helpers


def _progress(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=quiet, leave=False, file=sys.stderr)


def _ecm(hand, method: str, projection: str = "newton"):
    from .ecm import ECM

    if method == "paper":
        return ECM(hand, method="paper", projection=projection)
    return ECM(hand)  # the default: joint-space ECM


def _initial_pose(hand, init: str, sequence=None, *, side: str = "right", scale: float = 1.0, urdf=None):
    """The start pose of ``--init``; a pose file must have been made with the hand of ``--side`` / ``--scale``, or
    with ``hand`` itself when it is read from ``--urdf``. A pose that is not one of this hand is a usage error
    naming its file."""
    from handkin import ConfigurationError, HandMismatchError, HandModel
    from handkin.io import load_poses

    if init == "auto":
        return "auto"
    if init == "first-truth":
        truth = sequence.truth if sequence is not None else None
        if truth is None:
            raise UsageError("--init first-truth needs a truth.npz in the sequence folder; use --init auto or FILE")
        label, q0 = f"--init first-truth: {sequence.path / 'truth.npz'}", truth.q[0]
    else:
        path = Path(init)
        if not path.is_file():
            raise UsageError(f"--init must be first-truth, auto or a pose file; {init!r} is none of these")
        track = load_poses(path)
        label, q0 = f"--init {path}", track.q[0]
        try:  # a start pose of another hand would put the components where this one's are not
            if urdf is not None:
                hand.check_track(track)
            else:
                HandModel.for_track(track, side=side, scale=scale)
        except HandMismatchError as exc:
            hint = (f"give the --urdf it was made with, not {urdf}" if urdf
                    else "give the --side / --scale (or the --urdf) it was made with")
            raise UsageError(f"{label}: {exc}; {hint}") from None
        except ConfigurationError as exc:
            raise UsageError(f"{label}: not a pose of this hand: {exc}") from None
    try:
        return hand.validate(q0)
    except ConfigurationError as exc:
        raise UsageError(f"{label}: frame 0 is not a pose of this hand: {exc}") from None


def _resolved(path) -> Path:
    return Path(path).expanduser().resolve()


def _input_named(where: Path, inputs: dict[Path, str]) -> str | None:
    """What ``where`` (resolved) is among the inputs: one of their files, or a file inside one of their folders."""
    if where in inputs:
        return inputs[where]
    for folder in where.parents:
        if folder in inputs and folder.is_dir():
            return f"a file inside {inputs[folder]}"
    return None


def _check_folder(option: str, path, folder: Path) -> None:
    """Refuse an output whose folder cannot be made or written (checked on the nearest folder that exists)."""
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise UsageError(f"{option} {path}: cannot make a folder there, {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: cannot write in {existing} (permission denied)")


def _check_outputs(outputs: dict, inputs: dict[Path, str] | None = None) -> None:
    """Refuse, before any work, output files that cannot be written or would replace an input or each other.

    Parameters
    ----------
    outputs : dict of option -> path or None
        The files the command writes, by the option that names them (None: not asked for).
    inputs : dict of resolved path -> what it is, optional
        The files the command reads; a folder among them stands for every file inside it.
    """
    inputs = inputs or {}
    seen: dict[Path, str] = {}
    for option, path in outputs.items():
        if path is None:
            continue
        where = _resolved(path)
        what = _input_named(where, inputs)
        if what is not None:
            raise UsageError(f"{option} {path} would overwrite {what}: name another file")
        if where in seen:
            raise UsageError(f"{seen[where]} and {option} both name {path}: give each its own file")
        seen[where] = option
        if where.is_dir():
            raise UsageError(f"{option} {path} is a folder: give the name of a file")
        _check_folder(option, path, where.parent)


def _check_output_folder(option: str, path, inputs: dict[Path, str] | None = None) -> None:
    """Refuse, before any work, an output folder that is a file, cannot be made or written, or is an input."""
    where = _resolved(path)
    if where.exists() and not where.is_dir():
        raise UsageError(f"{option} {path} is a file: give a folder (several files are written into it)")
    if inputs and where in inputs:
        raise UsageError(f"{option} {path} is {inputs[where]}: give another folder")
    _check_folder(option, path, where)


def _make_folders(outputs: dict) -> None:
    """Make the missing folders of the output files, once every check has passed."""
    for path in outputs.values():
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)


def _file_inputs(args) -> dict[Path, str]:
    """The input files named by options (``--init`` pose file, ``--urdf``, ``--intrinsics``), resolved."""
    named = {"--init": getattr(args, "init", None), "--urdf": getattr(args, "urdf", None),
             "--intrinsics": getattr(args, "intrinsics", None)}
    return {_resolved(v): f"the {k} file" for k, v in named.items()
            if v is not None and Path(v).is_file()}


def _sequence_inputs(sequence) -> dict[Path, str]:
    """The files of a sequence folder that a track reads (its voxels/ folder, truth.npz, meta.json), resolved."""
    name = sequence.path
    return {_resolved(name / "voxels"): f"the voxel frames of the sequence {name}",
            _resolved(name / "truth.npz"): f"the ground truth of the sequence {name}",
            _resolved(name / "meta.json"): f"the meta.json of the sequence {name}",
            **{_resolved(sequence.frame_path(k)): f"frame {k} of the sequence {name}" for k in range(len(sequence))}}


def _depth_inputs(folder) -> dict[Path, str]:
    """The depth images of a folder (:func:`estimation.depth.list_depth_images`), resolved."""
    from .depth import list_depth_images

    return {_resolved(p): f"the depth image {p}" for p in list_depth_images(folder)}


def _check_frames(sequence, frames) -> None:
    """Refuse, before tracking, a frame the estimator cannot fit (too few voxels, no spread), naming its file.

    The estimator's own check (no fit, a few array reductions per frame), run over every frame up front so that
    a bad frame at the end of a long sequence is found before the work, not after it.
    """
    from .ecm import VoxelInputError, _points_of

    for k, image in enumerate(frames):
        try:
            _points_of(image)
        except VoxelInputError as exc:
            raise UsageError(f"{sequence.frame_path(k)}: {exc}") from None


def _frame_list(frames, most: int = 10) -> str:
    shown = ", ".join(str(int(k)) for k in frames[:most])
    more = f" and {len(frames) - most} more" if len(frames) > most else ""
    return f"frame{'s' if len(frames) > 1 else ''} {shown}{more}"


def _flag_summary(flags) -> str:
    """How many frames carry a flag (:data:`estimation.tracker.FLAG_BITS`), and which, by flag; '' if none."""
    from .tracker import FLAG_BITS

    flags = np.asarray(flags, dtype=int)
    flagged = int(np.count_nonzero(flags))
    if not flagged:
        return ""
    parts = [f"{name} in {_frame_list(np.flatnonzero(flags & bit))}"
             for name, bit in FLAG_BITS.items() if np.any(flags & bit)]
    return (f"{flagged} of {len(flags)} frames flagged: {'; '.join(parts)} (the pose file's 'flags', bits of "
            "estimation.tracker.FLAG_BITS)")


def _voxel_size(args, default: float) -> float:
    """``--voxel-size``, checked to lie in :data:`handkin.voxelize.HAND_VOXEL_SIZES`, or ``default``."""
    from handkin.voxelize import check_hand_voxel_size

    return default if args.voxel_size is None else check_hand_voxel_size(args.voxel_size, label="--voxel-size")


def _write_json(path: Path, data: dict) -> None:
    from handkin.io import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(data, indent=2))


# ---------------------------------------------------------------------------------------------- commands


def cmd_urdf(args) -> int:
    from handkin import DimensionError, HandDimensions, build_description, write_urdf
    from handkin.dimensions import FINGERS
    from handkin.urdf import urdf_string

    given = _digit_factors(args.digit_lengths) if args.digit_lengths else {}
    inputs = _file_inputs(args)
    if args.fit_fingers is not None and Path(args.fit_fingers).is_dir():
        inputs.update(_depth_inputs(args.fit_fingers))
    if args.limits is not None and Path(args.limits).is_file():
        inputs[_resolved(args.limits)] = "the --limits file"
    _check_outputs({"--out": args.out}, inputs)
    limits = _limits_file(args.limits) if args.limits is not None else None  # before a fit: a bad file is one line
    try:
        dims = HandDimensions.adult(side=args.side, scale=args.scale)
        if given:
            dims = dims.with_digit_lengths(given)
    except DimensionError as exc:
        raise UsageError(str(exc)) from None
    if args.fit_fingers is not None:
        dims, best = _fit_fingers(args, dims, given)
        given.update({f: best for f in FINGERS})
    elif args.intrinsics is not None or args.box is not None or args.factors is not None:
        raise UsageError("--intrinsics, --factors and --box go with --fit-fingers DEPTH_DIR")
    description = build_description(dims, limits=limits)
    if args.out is None:
        sys.stdout.write(urdf_string(description))
    else:
        write_urdf(description, args.out)
        if not args.quiet:
            digits = f"; digit lengths {' '.join(f'{d}={k:g}' for d, k in given.items())}" if given else ""
            changed = [] if limits is None else [n for n, src in limits.sources.items() if src == str(args.limits)]
            own = f"; limits of {', '.join(changed)} from {args.limits}" if changed else ""
            print(f"wrote {args.out} ({args.side} hand, scale {args.scale}{digits}{own})")
    return 0


def _limits_file(path):
    """``--limits FILE``: the published limits with those of the file (JSON or TOML, joint = [lower, upper] in
    degrees); its problems as one line naming the file and the joint."""
    from handkin.exceptions import InvalidLimitsError
    from handkin.limits import JointLimits

    try:
        return JointLimits.load(path)
    except InvalidLimitsError as exc:
        raise UsageError(f"--limits: {exc}") from None


def _fit_fingers(args, dims, given: dict):
    """``--fit-fingers DEPTH_DIR``: the fingers' length factor that best fits those frames
    (:func:`estimation.depth.fit_finger_lengths`); returns the hand's dimensions with it, and the factor. The
    scores go to standard error, so that the URDF alone goes to standard output."""
    from handkin.dimensions import FINGERS

    from .depth import fit_finger_lengths, load_intrinsics

    named = [f for f in FINGERS if f in given]
    if named:
        raise UsageError(f"--fit-fingers sets the fingers' lengths: leave {', '.join(named)} out of --digit-lengths")
    if args.intrinsics is None:
        raise UsageError("--fit-fingers DEPTH_DIR needs --intrinsics FILE")
    box = _box(args)
    intrinsics = load_intrinsics(args.intrinsics)

    def report(factor, score):
        if not args.quiet:
            print(f"fingers {factor:g} times the adult's: median IoU {score:.3f}", file=sys.stderr, flush=True)

    factors = {} if args.factors is None else {"factors": args.factors}
    best, _ = fit_finger_lengths(args.fit_fingers, intrinsics, dimensions=dims, box=box, progress=report, **factors)
    if not args.quiet:
        print(f"best fit: fingers {best:g} times the adult's", file=sys.stderr)
    return dims.with_digit_lengths({f: best for f in FINGERS}), best


def cmd_synth(args) -> int:
    from handkin.synth import make_synthetic_sequence

    voxel_size = _voxel_size(args, 0.006)
    _check_output_folder("--out", args.out)
    try:
        out = make_synthetic_sequence(args.sequence, args.out, frames=args.frames, voxel_size=voxel_size,
                                      overwrite=args.overwrite)
    except FileExistsError:  # raised before any frame is made
        raise UsageError(f"--out {args.out} already holds a sequence, or part of one: give --overwrite to replace "
                         "it") from None
    if not args.quiet:
        print(f"wrote {args.frames} frames of {args.sequence} at {voxel_size * 1000:g} mm to {out}")
    return 0


def _track_frames(hand, frames, q0, method: str, *, projection="newton", quiet=True, desc="tracking",
                  size: str = "auto"):
    from .tracker import Tracker

    tracker = Tracker(hand, _ecm(hand, method, projection), size=size)
    with _progress(len(frames), desc, quiet) as bar:
        track = tracker.track(frames, q0, progress=lambda k: bar.update(1))
    return track


def _save_track(args, hand, track) -> int:
    """Write the pose file (and, when asked, the CSV with the URDF of the tracked hand beside it); return how many
    frames kept the previous pose."""
    from handkin.io import save_poses

    save_poses(args.out, track)
    if args.csv:
        from .export import track_size, write_trajectory

        _, urdf = write_trajectory(args.csv, hand, track)
        if not args.quiet:
            size = track_size(track)
            print(f"joint trajectory in {args.csv}, for the hand in {urdf}"
                  + (f" (the tracked size, {size:.4f} times the model's)" if size != 1.0 else ""))
    return _kept_previous(track)


def _kept_previous(track) -> int:
    """How many of the track's frames kept the previous pose (no usable fit)."""
    from .tracker import FLAG_BITS

    return int(np.count_nonzero(np.asarray(track.flags) & FLAG_BITS["kept-previous"]))


def _digit_factors(items) -> dict[str, float]:
    """``--digit-lengths ring=0.9 little=0.85`` as {digit: factor}; HandDimensions checks the names and values."""
    factors = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            factors[name] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise UsageError(f"--digit-lengths takes DIGIT=FACTOR items (e.g. ring=0.9), got {item!r}")
    return factors


def _urdf_hand(args):
    """The hand of ``--urdf``, a URDF file of one's own, which ``--side`` and ``--scale`` must not contradict; its
    problems as one line."""
    from handkin import HandModel, URDFError

    if getattr(args, "side", None) is not None or getattr(args, "scale", None) is not None:
        raise UsageError("--urdf gives the hand: leave out --side and --scale")
    try:
        return HandModel(args.urdf)
    except URDFError as exc:
        raise UsageError(f"--urdf: {exc}") from None


def _track_hand(args, track):
    """The hand the poses of ``track`` (read from ``args.poses``) were made with: the ``--urdf`` one, checked against
    the file, or the one read back from the file (checked against ``--side`` / ``--scale`` where the command has
    them); a mismatch is one line naming the pose file."""
    from handkin import ConfigurationError, HandMismatchError, HandModel

    try:
        if args.urdf is not None:
            hand = _urdf_hand(args)
            hand.check_track(track)
            return hand
        return HandModel.for_track(track, side=getattr(args, "side", None), scale=getattr(args, "scale", None))
    except HandMismatchError as exc:
        hint = "" if args.urdf is not None else " (a hand of your own: give its --urdf)"
        raise UsageError(f"{args.poses}: {exc}{hint}") from None
    except ConfigurationError as exc:
        raise UsageError(f"{args.poses}: not a pose file of this hand: {exc}") from None


def _hand(args):
    """The hand model: that of ``--urdf`` if given, else the adult hand of ``--side`` and ``--scale`` (``handpose
    urdf``'s options; right and 1 by default)."""
    from handkin import DimensionError, HandModel

    if getattr(args, "urdf", None) is not None:
        return _urdf_hand(args)
    args.side, args.scale = args.side or "right", 1.0 if args.scale is None else args.scale
    try:
        return HandModel.adult(side=args.side, scale=args.scale)  # argparse has checked the side
    except DimensionError:
        raise UsageError(f"--scale must be a positive number (1 = the adult hand), got {args.scale}") from None


def _box(args):
    """``--box XMIN YMIN ZMIN XMAX YMAX ZMAX`` as the (2, 3) array of :func:`estimation.depth.segment_hand`."""
    if args.box is None:
        return None
    if args.intrinsics is None:
        raise UsageError("--box selects the hand in depth images: give --intrinsics FILE with it")
    box = np.array(args.box, dtype=float).reshape(2, 3)
    if not np.all(np.isfinite(box)) or np.any(box[1] <= box[0]):
        raise UsageError(f"--box takes XMIN YMIN ZMIN XMAX YMAX ZMAX in metres (camera frame) with each min below "
                         f"its max, got {args.box}")
    return box


def _depth_size(args) -> dict:
    """A depth track estimates the hand's size unless --scale, --urdf or --fix-scale gives it
    (:func:`estimation.depth.track_depth_sequence`'s ``size``)."""
    from handkin import HandDimensions

    if getattr(args, "size_given", True):
        return {"size": "fixed"}
    return {"size": "estimate", "dimensions": HandDimensions.adult(side=args.side)}


def _track_depth(args, hand) -> int:
    from .depth import (
        DEFAULT_VOXEL_SIZE,
        MIN_SUPPORT,
        POINT_WEIGHT,
        list_depth_images,
        load_intrinsics,
        track_depth_sequence,
    )

    if args.init not in (None, "auto"):
        raise UsageError("a depth folder is tracked from --init auto, the default (no truth exists for real depth "
                         "images)")
    for option, value in (("--method", args.method), ("--projection", args.projection)):
        if value is not None:
            raise UsageError(f"{option} is for voxel sequences: depth images are tracked by the depth fit "
                             "(estimation.depth) alone")
    args.init, args.redetect = "auto", args.redetect or "always"
    voxel_size = _voxel_size(args, DEFAULT_VOXEL_SIZE)
    weight = POINT_WEIGHT if args.point_weight is None else args.point_weight
    if not (np.isfinite(weight) and weight >= 0):
        raise UsageError(f"--point-weight must be a number >= 0 (0 = off), got {weight}")
    box = _box(args)
    intrinsics = load_intrinsics(args.intrinsics)  # before the progress bar, so that a bad file is one line
    total = len(list_depth_images(args.dir))
    outputs = {"--out": args.out, "--csv": args.csv}
    if args.csv is not None:  # the URDF of the tracked hand goes beside the CSV
        outputs["--csv's URDF"] = args.csv.with_suffix(".urdf")
    _check_outputs(outputs, {**_depth_inputs(args.dir), **_file_inputs(args)})
    _make_folders(outputs)
    with _progress(total, "tracking depth", args.quiet) as bar:
        track, _, flags = track_depth_sequence(args.dir, intrinsics, voxel_size=voxel_size, hand=hand,
                                               box=box, redetect=args.redetect, point_weight=weight,
                                               progress=lambda k: bar.update(1), **_depth_size(args))
    kept = _save_track(args, hand, track)
    if not args.quiet:
        no_hand = [k for k, f in enumerate(flags) if "no-hand" in f]
        failed = [k for k, f in enumerate(flags) if "kept-previous" in f and "no-hand" not in f]
        print(f"tracked {track.frames} depth frames at {track.frames / max(track.seconds.sum(), 1e-9):.1f} frames/s "
              f"(fits only); poses in {args.out} (camera frame)"
              + (f"; frames {no_hand} had no usable hand and kept the previous pose" if no_hand else "")
              + (f"; the fits of frames {failed} failed and kept the previous pose" if failed else ""))
        flagged = _flag_summary(track.flags)
        if flagged:
            print(flagged)
        unseen = _unseen_by_segment(hand, track)
        if unseen:
            print(f"segments backed by fewer than {MIN_SUPPORT} of the hand's pixels (their poses are the priors', "
                  "not the data's; extras['support'] in the pose file): "
                  + "; ".join(f"{name} in frames {frames}" for name, frames in unseen.items()))
    return 1 if kept == track.frames else 0


def _track_rig(args, hand) -> int:
    """``handpose track RIG_DIR --calibration ...``: a recorded rig folder through the streaming pipeline."""
    from .pipeline import RigPipeline
    from .rigfolder import open_rig_folder

    for option, value in (("--intrinsics", args.intrinsics), ("--box", args.box), ("--redetect", args.redetect),
                          ("--point-weight", args.point_weight), ("--projection", args.projection)):
        if value is not None:
            raise UsageError(f"{option} is not for a rig folder (--calibration)")
    if args.method not in (None, "joint"):
        raise UsageError("a rig folder is tracked by the joint method with the silhouettes' view terms")
    workspace = None if args.workspace is None else np.array(args.workspace, dtype=float).reshape(2, 3)
    rig = open_rig_folder(args.dir, args.calibration, workspace=workspace)  # every file checked before the work
    voxel_size = _voxel_size(args, float(rig.meta.get("voxel_size", 0.0025)))
    args.init = args.init or ("first-truth" if rig.truth is not None else "auto")
    q0 = _initial_pose(hand, args.init, rig, side=args.side, scale=args.scale, urdf=args.urdf)
    outputs = {"--out": args.out, "--csv": args.csv}
    if args.csv is not None:
        outputs["--csv's URDF"] = args.csv.with_suffix(".urdf")
    _check_outputs(outputs, {**_file_inputs(args), _resolved(Path(args.dir) / "truth.npz"): "the rig's truth.npz"})
    _make_folders(outputs)
    t0 = time.perf_counter()
    pipeline: RigPipeline = rig.pipeline(voxel_size=voxel_size)
    fit_seconds = time.perf_counter() - t0
    tracker = pipeline.tracker(hand, size="fixed" if args.fix_scale else "auto")
    t0 = time.perf_counter()
    with _progress(len(rig.frame_numbers), "tracking rig", args.quiet) as bar:
        frames = list(pipeline.stream(rig.frames(), q0, tracker=tracker, progress=lambda k: bar.update(1)))
    wall = time.perf_counter() - t0
    track = tracker.pose_track(frames)
    kept = _save_track(args, hand, track)
    if not args.quiet:
        stages = {}
        for f in frames:
            for k, v in f.timings.items():
                stages[k] = stages.get(k, 0.0) + v / len(frames)
        print(f"tracked {track.frames} frames of {len(rig.cameras)} cameras at {track.frames / wall:.1f} frames/s end "
              f"to end ({voxel_size * 1000:g} mm voxels; background models {fit_seconds:.1f} s); poses in {args.out}")
        print("ms per frame by stage: " + ", ".join(f"{k} {1000 * v:.1f}" for k, v in stages.items()))
        dropped = rig.dropouts()
        if dropped:
            print("cameras that missed frames (tracked from the others, flagged camera-missing): "
                  + "; ".join(f"{name} {_frame_list(ks)}" for name, ks in dropped.items()))
        flagged = _flag_summary(track.flags)
        if flagged:
            print(flagged)
        if rig.truth is not None and rig.truth.frames == track.frames:
            from .metrics import evaluate_tracks, format_table1

            print(format_table1({rig.root.name: evaluate_tracks(track, rig.truth)},
                                title=f"accuracy against {Path(args.dir) / 'truth.npz'}"))
    return 1 if kept == track.frames else 0


def _unseen_by_segment(hand, track) -> dict[str, list[int]]:
    """Segment name -> the frames in which it is unseen (:func:`estimation.depth.unseen_segments`), in the
    hand's segment order."""
    from .depth import unseen_segments

    per_frame = unseen_segments(hand, track.extras["support"])
    out = {name: [k for k, names in enumerate(per_frame) if name in names] for name in hand.segment_names}
    return {name: frames for name, frames in out.items() if frames}


def cmd_track(args) -> int:

    from .metrics import evaluate_tracks, format_table1

    args.size_given = args.urdf is not None or args.scale is not None or args.fix_scale
    hand = _hand(args)
    if args.calibration is not None:
        return _track_rig(args, hand)
    if args.workspace is not None:
        raise UsageError("--workspace is for a rig folder: give --calibration with it")
    if args.intrinsics is not None:
        return _track_depth(args, hand)
    _box(args)  # --box without --intrinsics is a usage error
    for option, value in (("--redetect", args.redetect), ("--point-weight", args.point_weight),
                          ("--voxel-size", args.voxel_size)):
        if value is not None:
            own = " (a voxel sequence has its own, in meta.json)" if option == "--voxel-size" else ""
            raise UsageError(f"{option} is for depth images: give --intrinsics FILE with it{own}")
    if args.projection is not None and args.method != "paper":
        raise UsageError("--projection goes with --method paper (the joint-space method has no projection step)")
    if args.fix_scale and args.method == "paper":
        raise UsageError("--fix-scale goes with the joint method: the paper's method always fits at --scale")
    args.method, args.projection = args.method or "joint", args.projection or "newton"
    if not Path(args.dir).is_dir():
        raise UsageError(f"{args.dir}: no such folder")
    from .rigfolder import is_rig_folder

    if not (Path(args.dir) / "meta.json").is_file() and is_rig_folder(args.dir):
        raise UsageError(f"{args.dir} is a recorded rig folder: give --calibration CALIBRATION (a folder of "
                         "<camera>/config.xml, or a rig JSON file) to track it")
    sequence = _voxel_sequence(args.dir, "track")
    outputs = {"--out": args.out, "--csv": args.csv}
    if args.csv is not None:  # the URDF of the tracked hand goes beside the CSV
        outputs["--csv's URDF"] = args.csv.with_suffix(".urdf")
    _check_outputs(outputs, {**_file_inputs(args), **_sequence_inputs(sequence)})
    args.init = args.init or "first-truth"
    q0 = _initial_pose(hand, args.init, sequence, side=args.side, scale=args.scale, urdf=args.urdf)
    frames = list(sequence)  # every file read and checked before the work
    _check_frames(sequence, frames)
    _make_folders(outputs)
    track = _track_frames(hand, frames, q0, args.method, projection=args.projection, quiet=args.quiet,
                          size="fixed" if args.fix_scale else "auto")
    failed = _save_track(args, hand, track)
    if not args.quiet:
        size = track.extras.get("scale")
        print(f"tracked {len(frames)} frames at {len(frames) / track.seconds.sum():.0f} frames/s; poses in {args.out}"
              + (f"; the hand's size {size[0]:.4f} times the model's, estimated" if size is not None else "")
              + (f"; {failed} frames kept the previous pose" if failed else ""))
        flagged = _flag_summary(track.flags)
        if flagged:
            print(flagged)
        if sequence.truth is not None:
            acc = evaluate_tracks(track, sequence.truth)
            print(format_table1({sequence.name: acc}, title=f"accuracy against {Path(args.dir) / 'truth.npz'}"))
    return 1 if failed == len(frames) else 0


def run_benchmark(sequences, *, frames: int, voxel_size: float, methods, init: str = "first-truth",
                  quiet: bool = True, stress: bool = False, projection: str = "newton", hand=None,
                  data_hand=None) -> dict:
    """Track the paper's sequences (and optionally the stress variants) in memory; returns the JSON dict.

    ``hand`` tracks (default the adult hand); ``data_hand`` makes the voxels and the truth (default ``hand``):
    a hand of other limits (``handpose bench --urdf``) is given the same motions as the published limits allow,
    from the first true pose clipped into its limits.
    """
    from handkin import HandModel
    from handkin.sequences import make_sequence
    from handkin.voxelize import voxelize

    from .metrics import evaluate

    hand = hand if hand is not None else HandModel()
    data_hand = data_hand if data_hand is not None else hand
    out: dict = {"sequences": {}, "paper": {}, "stress": {}, "accuracy": {}, "kept_previous": {}}

    for name in sequences:
        qs = make_sequence(name, data_hand, frames)
        images = [voxelize(data_hand, q, voxel_size) for q in qs]
        truth = [data_hand.segment_frames(q) for q in qs]
        tp, tr = np.array([t[0] for t in truth]), np.array([t[1] for t in truth])
        for method in methods:
            q0 = hand.clip_to_limits(qs[0]) if init == "first-truth" else "auto"
            track = _track_frames(hand, images, q0, method, projection=projection, quiet=quiet,
                                  desc=f"{name} ({method})")
            acc = evaluate(track.positions, track.rotations, tp, tr,
                           frames_per_second=len(images) / track.seconds.sum())
            key = "sequences" if method == "joint" else "paper"
            out[key][name] = acc.as_dict()
            out["accuracy"][(method, name)] = acc
            out["kept_previous"][f"{method}/{name}"] = _kept_previous(track)
    if stress:
        from handkin.stress import STRESS_VARIANTS, make_stress_sequence

        for variant in STRESS_VARIANTS:
            qs, images, info = make_stress_sequence(variant, data_hand, frames=frames, voxel_size=voxel_size)
            tp, tr = info["positions"], info["rotations"]
            q0 = "auto" if info.get("init") == "auto" else hand.clip_to_limits(qs[0])
            track = _track_frames(hand, images, q0, "joint", quiet=quiet, desc=f"stress {variant}")
            acc = evaluate(track.positions, track.rotations, tp, tr,
                           frames_per_second=len(images) / track.seconds.sum())
            out["stress"][variant] = acc.as_dict()
            out["accuracy"][("stress", variant)] = acc
            out["kept_previous"][f"stress/{variant}"] = _kept_previous(track)
    out["settings"] = {"frames": frames, "voxel_size": voxel_size, "init": init, "methods": list(methods),
                       "default_method": "joint", "paper_projection": projection}
    return out


def _bench_hands(args):
    """``bench --urdf``: the hand of that URDF, and the same hand at the published limits (which makes the voxels
    and the truth, and is tracked beside it); (None, None) without ``--urdf``."""
    from handkin import HandModel, URDFError
    from handkin.limits import JointLimits

    if args.urdf is None:
        return None, None
    try:
        own = HandModel(args.urdf)
    except URDFError as exc:
        raise UsageError(f"--urdf: {exc}") from None
    return own, own.with_limits(JointLimits.published())


def cmd_bench(args) -> int:
    from .metrics import format_comparison, format_table1

    voxel_size = _voxel_size(args, 0.006)
    methods = ("joint", "paper") if args.method == "both" else (args.method,)
    if args.projection is not None and "paper" not in methods:
        raise UsageError("--projection goes with --method paper or both (the joint-space method has no projection "
                         "step)")
    args.voxel_size, args.projection = voxel_size, args.projection or "newton"
    _check_outputs({"--json": args.json}, _file_inputs(args))
    own, published = _bench_hands(args)
    t0 = time.perf_counter()
    options = {"frames": args.frames, "voxel_size": args.voxel_size, "methods": methods, "init": args.init,
               "quiet": args.quiet, "stress": args.stress, "projection": args.projection}
    if own is not None:
        return _bench_own_limits(args, own, published, options, t0)
    result = run_benchmark(args.sequences, **options)
    acc = result.pop("accuracy")
    result["settings"]["seconds"] = time.perf_counter() - t0
    if not args.quiet:
        for method in methods:
            label = "joint-space ECM (default)" if method == "joint" else f"paper ECM ({args.projection})"
            rows = {name: acc[(method, name)] for name in args.sequences}
            print(format_table1(rows, title=f"Table 1, {label}, {args.frames} frames, "
                                            f"{args.voxel_size * 1000:g} mm voxels"))
            print()
        comparison = {m: {n: acc[(m, n)] for n in args.sequences} for m in methods}
        if args.stress:
            comparison["stress"] = {k[1]: v for k, v in acc.items() if k[0] == "stress"}
        print(format_comparison(comparison))
    if args.json:
        _write_json(Path(args.json), result)
        if not args.quiet:
            print(f"wrote {args.json}")
    return 0


def _bench_own_limits(args, own, published, options: dict, t0: float) -> int:
    """``bench --urdf OWN.urdf``: the motions made by the hand at the published limits, tracked by it and by the
    URDF's hand, side by side: accuracy, lost frames (a component over 15 mm or 30 degrees off) and the frames
    that kept the previous pose."""
    from handkin.limits import JointLimits

    from .metrics import format_comparison

    runs = {"published limits": run_benchmark(args.sequences, hand=published, **options),
            f"{args.urdf.name}": run_benchmark(args.sequences, hand=own, data_hand=published, **options)}
    default = JointLimits.published()
    changed = {n: [round(v, 3) for v in own.limits.degrees()[n]] for n in own.limits
               if not np.allclose(own.limits[n], default[n], rtol=0.0, atol=1e-8)}  # a URDF keeps 1e-9 rad
    accuracy = {label: run.pop("accuracy") for label, run in runs.items()}
    result = {"urdf": str(args.urdf), "changed_limits_deg": changed, "runs": runs,
              "seconds": time.perf_counter() - t0}
    if not args.quiet:
        print(f"{args.urdf}: limits other than the published ones (deg): "
              + (", ".join(f"{n} {lo:g}..{hi:g}" for n, (lo, hi) in changed.items()) or "none"))
        rows: dict = {}
        for method in (*options["methods"], "stress"):
            for label, acc in accuracy.items():
                for (m, name), a in acc.items():
                    if m == method:
                        rows.setdefault(f"{method}, {label}", {})[name] = a
        print(format_comparison(rows))
        print("frames that kept the previous pose: " + "; ".join(
            f"{label}: " + ", ".join(f"{k} {v}" for k, v in run["kept_previous"].items())
            for label, run in runs.items()))
    if args.json:
        _write_json(Path(args.json), result)
        if not args.quiet:
            print(f"wrote {args.json}")
    return 0


def cmd_plot(args) -> int:
    from handkin.io import load_poses, open_sequence

    from .figures import CAMERA_VIEW, make_report_figures

    if args.depth is None and args.voxel_size is not None:
        raise UsageError("--voxel-size goes with --depth DIR (a voxel sequence has its own, in meta.json)")
    if args.depth is not None:
        args.voxel_size = _voxel_size(args, 0.004)
    folders = {_resolved(p): f"the {o} folder" for o, p in (("--depth", args.depth), ("--voxels", args.voxels))
               if p is not None}
    _check_output_folder("--out", args.out, folders)
    track = load_poses(args.poses)
    hand = _track_hand(args, track)
    truth = load_poses(args.truth) if args.truth else None
    if truth is not None and truth.frames != track.frames:
        raise UsageError(f"{args.truth} has {truth.frames} frames but {args.poses} has {track.frames}")
    if args.voxels and args.depth:
        raise UsageError("give --voxels (a voxel sequence) or --depth (depth images), not both")
    if (args.depth is None) != (args.intrinsics is None):
        raise UsageError("--depth DIR and --intrinsics FILE go together")
    box = _box(args)
    view, every_frame, agreements, bends = None, args.every_frame, {}, {}
    if args.depth:
        from .depth import (
            load_depth_sequence,
            load_intrinsics,
            model_surface_bends,
            silhouette_agreement,
            surface_bends,
            visible_points,
        )

        # The bare visible surface (no back-side extrusion): the real points under the model, as in fig. 9.
        intrinsics = load_intrinsics(args.intrinsics)
        pairs = load_depth_sequence(args.depth, intrinsics, args.voxel_size, box=box, fill_back=0.0,
                                    with_segmentation=True)
        if len(pairs) != track.frames:
            raise UsageError(f"{args.depth} holds {len(pairs)} depth images but {args.poses} has {track.frames} "
                             "frames")
        sequence = [image for image, _ in pairs]
        agreements = {k: silhouette_agreement(hand, q, seg, intrinsics)
                      for k, (q, (_, seg)) in enumerate(zip(track.q, pairs, strict=True)) if seg is not None}
        bends = {k: (surface_bends(hand, track.q[k], visible_points(pairs[k][1], intrinsics)),
                     model_surface_bends(hand, track.q[k], intrinsics)) for k in agreements}
        view, every_frame = CAMERA_VIEW, True
    else:
        sequence = open_sequence(args.voxels) if args.voxels else None
    paths = make_report_figures(hand, track, args.out, truth=truth, sequence=sequence, view=view,
                                every_frame=every_frame)
    if agreements:  # the model's image over the hand's pixels and its bends: the model-to-data side of the fit
        from .figures import plot_silhouettes, plot_surface_bends

        paths["silhouettes"] = Path(args.out) / "silhouettes.png"
        plot_silhouettes(agreements.values(), frames=agreements.keys(), path=paths["silhouettes"])
        paths["surface_bends"] = Path(args.out) / "surface_bends.png"
        plot_surface_bends([b for b, _ in bends.values()], [m for _, m in bends.values()], frames=bends.keys(),
                           path=paths["surface_bends"])
    if not args.quiet:
        for name, path in paths.items():
            print(f"{name}: {path}")
        if agreements:
            print("model's image against the hand's pixels, IoU per frame: "
                  + " ".join(f"{a.iou:.2f}" for a in agreements.values()))
            fingers = next(iter(bends.values()))[0]
            print("surface bend at the PIP per frame, seen/model deg (about 1.2 x the PIP flexion):")
            for k, (seen, model) in bends.items():
                print(f"  {k:3d}  " + "  ".join(f"{f} {seen[f]:4.0f}/{model[f]:4.0f}" for f in fingers))
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    _check_output_folder("--out", args.out)
    report = run_demo(args.out, frames=args.frames, quiet=args.quiet)
    print(f"report written to {report}")
    return 0


# ---------------------------------------------------------------------------------------------- parser


def _voxel_sequence(folder: Path, verb: str):
    """The voxel sequence folder ``folder`` opened (:func:`handkin.io.open_sequence`); a folder of PNG images, or
    one that is not a sequence, is a usage error that says so (``verb``: what the command does with it)."""
    from handkin.io import open_sequence

    if not (Path(folder) / "meta.json").is_file() and any(Path(folder).glob("*.png")):
        raise UsageError(f"{folder} holds PNG images, not a voxel sequence: give --intrinsics FILE to {verb} "
                         "depth images")
    try:
        return open_sequence(folder)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summaries")

    p = argparse.ArgumentParser(prog="handpose", description="Hand pose estimation from volume data (handkin).",
                                parents=[common])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("urdf", parents=[common], help="write the hand URDF")
    s.add_argument("--side", choices=("right", "left"), default="right")
    s.add_argument("--scale", type=float, default=1.0, help="multiplies every length (default 1)")
    s.add_argument("--digit-lengths", nargs="+", metavar="DIGIT=FACTOR",
                   help="lengthen or shorten digits' phalanges, the palm kept (e.g. ring=0.9 little=0.85; digits "
                        "thumb, index, middle, ring, little)")
    s.add_argument("--fit-fingers", type=Path, metavar="DEPTH_DIR",
                   help="fit the four fingers' length to these depth images of the hand (with --intrinsics; an open "
                        "hand, fingers apart, shows it best): each factor 0.75-1.15 tracked and scored, about 3 "
                        "minutes for the 8 SR305 frames")
    s.add_argument("--intrinsics", type=Path, help="camera intrinsics of --fit-fingers (JSON, or the SR305 readme)")
    s.add_argument("--factors", type=float, nargs="+", help="--fit-fingers: the factors to try (default 0.75 to "
                   "1.15 in steps of 0.05)")
    s.add_argument("--box", **BOX_ARGUMENT)
    s.add_argument("--limits", type=Path, metavar="FILE",
                   help="joint limits of one's own: a JSON or TOML file of joint = [lower, upper] in degrees by URDF "
                        "joint name (e.g. index_pip_flexion = [0, 40]); the joints it leaves out keep the published "
                        "limits")
    s.add_argument("--out", type=Path, help="output file (default: standard output)")
    s.set_defaults(func=cmd_urdf)

    s = sub.add_parser("synth", parents=[common], help="make one of the paper's synthetic sequences")
    s.add_argument("sequence", choices=("fold", "fold-turn", "wave"))
    s.add_argument("--frames", type=int, default=200)
    s.add_argument("--voxel-size", type=float, help="metres, 0.001 to 0.02 (default 0.006)")
    s.add_argument("--out", type=Path, required=True, help="the sequence folder to write")
    s.add_argument("--overwrite", action="store_true",
                   help="replace a sequence (or an interrupted one) already in --out")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("track", parents=[common], help="track a voxel sequence folder")
    s.add_argument("dir", type=Path)
    s.add_argument("--out", type=Path, required=True, help="pose file to write (.npz)")
    s.add_argument("--init",
                   help="first-truth (default for a voxel sequence), auto (default for depth images), or a pose file "
                        "made with the same hand (--side, --scale)")
    s.add_argument("--csv", type=Path, help="also write the joint trajectory as CSV, and beside it (suffix .urdf) the "
                   "URDF of the tracked hand, at its tracked size, to replay it on")
    s.add_argument("--method", choices=METHODS,
                   help="voxel sequences: joint, joint-space ECM (default); paper, the paper's ECM")
    s.add_argument("--projection", choices=("newton", "ipopt"),
                   help="projection step of --method paper (default newton)")
    s.add_argument("--intrinsics", type=Path,
                   help="DIR is a folder of depth PNGs with these camera intrinsics (JSON, or the SR305 readme)")
    s.add_argument("--calibration", type=Path,
                   help="DIR is a recorded rig folder (per camera color/ and/or thermal/ images, background/ frames) "
                        "and this its calibration: a folder of <camera>/config.xml (OpenCV) or a rig JSON file")
    s.add_argument("--workspace", nargs=6, type=float, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="rig folder: the box to carve, metres, world frame (default: rig.json's)")
    s.add_argument("--voxel-size", type=float,
                   help="depth input: voxel size, metres, 0.001 to 0.02 (default 0.004); rig folder: default "
                        "rig.json's, else 0.0025")
    s.add_argument("--box", **BOX_ARGUMENT)
    s.add_argument("--redetect", choices=("always", "on-failure"),
                   help="depth input: re-detect the hand in every frame (default; frames far apart) or only when the "
                        "fit from the previous frame fails (video, about 8x faster)")
    s.add_argument("--point-weight", type=float, default=None,
                   help="depth input: weight of the term holding every visible point on the model's surface "
                        "(default 0, off; 1 helps a palm facing the camera, see the README)")
    s.add_argument("--side", choices=("right", "left"), help="which hand (default right)")
    s.add_argument("--scale", type=float,
                   help="size of the hand against the adult model's (default 1; a voxel track estimates one size "
                        "for the whole track from its first 10 frames, unless --fix-scale)")
    s.add_argument("--fix-scale", action="store_true",
                   help="track at exactly --scale (or the --urdf hand's size), without estimating it (a depth "
                        "track estimates it only without --scale and --urdf)")
    s.add_argument("--urdf", type=Path, help="track with the hand of this URDF (e.g. from handpose urdf "
                   "--digit-lengths) instead of the adult hand of --side / --scale")
    s.set_defaults(func=cmd_track)

    s = sub.add_parser("bench", parents=[common], help="the paper's Table 1 on fold, fold-turn and wave")
    s.add_argument("--sequences", nargs="+", default=["fold", "fold-turn", "wave"],
                   choices=("fold", "fold-turn", "wave"))
    s.add_argument("--frames", type=int, default=200)
    s.add_argument("--voxel-size", type=float, help="metres, 0.001 to 0.02 (default 0.006)")
    s.add_argument("--init", choices=("first-truth", "auto"), default="first-truth")
    s.add_argument("--method", choices=("joint", "paper", "both"), default="both")
    s.add_argument("--projection", choices=("newton", "ipopt"),
                   help="projection step of the paper's method (default newton)")
    s.add_argument("--stress", action="store_true", help="also run the stress variants")
    s.add_argument("--urdf", type=Path, help="track with the hand of this URDF (e.g. handpose urdf --limits), beside "
                   "the same hand at the published limits, on the motions the published limits allow")
    s.add_argument("--json", type=Path, help="write the figures as JSON")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("plot", parents=[common], help="figures of a pose file")
    s.add_argument("poses", type=Path)
    s.add_argument("--truth", type=Path)
    s.add_argument("--voxels", type=Path, help="sequence folder of the voxels")
    s.add_argument("--depth", type=Path, help="folder of the depth images the poses were tracked in (with "
                   "--intrinsics): the model over their points, every frame (fig. 9), seen from the camera")
    s.add_argument("--intrinsics", type=Path, help="camera intrinsics of --depth (JSON, or the SR305 readme)")
    s.add_argument("--voxel-size", type=float, help="voxel size for --depth, metres, 0.001 to 0.02 (default 0.004)")
    s.add_argument("--box", **BOX_ARGUMENT)
    s.add_argument("--every-frame", action="store_true", help="also draw the model over the voxels of every frame")
    s.add_argument("--side", choices=("right", "left"),
                   help="check that the poses are of this hand (default: the hand they were made with, read back)")
    s.add_argument("--scale", type=float, help="check that the poses are of a hand of this size (default: read back)")
    s.add_argument("--urdf", type=Path, help="the hand of this URDF made the poses (a hand of one's own, handpose "
                   "track --urdf); checked against the file")
    s.add_argument("--out", type=Path, required=True, help="the folder to write the figures into")
    s.set_defaults(func=cmd_plot)

    s = sub.add_parser("demo", parents=[common], help="the whole system on its embedded default")
    s.add_argument("--out", type=Path, default=Path("results/demo"))
    s.add_argument("--frames", type=int, default=40)
    s.set_defaults(func=cmd_demo)

    # Subcommands with a module of their own in ``estimation.commands`` (see its docstring), in name order.
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        import_module(f"{commands.__name__}.{info.name}").register(sub, common)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 else logging.DEBUG
    if args.quiet and args.verbose == 0:
        level = logging.ERROR
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from handkin.exceptions import HandkinError

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("handpose: interrupted", file=sys.stderr)
        return 130
    except (UsageError, HandkinError, ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
            NotADirectoryError, PermissionError) as exc:
        if args.verbose:
            raise
        print(f"handpose {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # the command failed for another reason: one line, traceback with -v
        if args.verbose:
            raise
        print(f"handpose {args.command}: failed: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    """An error's message: an ``OSError`` as ``FILE: what went wrong`` (without its errno), others as they are."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        where = f"{exc.filename} -> {exc.filename2}" if exc.filename2 is not None else f"{exc.filename}"
        return f"{where}: {exc.strerror}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
