"""Synthetic sequence folders: the paper's sequences (and the stress variants) voxelized and written to disk.

:func:`make_synthetic_sequence` poses the hand along a sequence (:func:`handkin.sequences.make_sequence`, or a
variant of :mod:`handkin.stress`), fills the hand's 20 cylinders with voxels frame by frame
(:func:`handkin.voxelize.voxelize`) and writes the sequence folder of docs/design.md ("Files") through
:class:`handkin.io.SequenceWriter`: ``voxels/NNNNNN.npz``, ``truth.npz`` (a :class:`~handkin.io.PoseTrack` of the
poses and of the component frames of the hand that made the voxels) and ``meta.json``. 200 frames at 6 mm take
about a second.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .dimensions import HandDimensions
from .exceptions import SyntheticDataError, UnknownSequenceError
from .io import PoseTrack, SequenceWriter
from .model import HandModel
from .sequences import SEQUENCES, make_sequence
from .voxelize import check_hand_voxel_size, voxelize

__all__ = [
    "SOURCE",
    "SyntheticDataError",
    "UnknownSequenceError",
    "check_frames",
    "check_voxel_size",
    "hand_scale",
    "make_synthetic_sequence",
    "truth_track",
]

logger = logging.getLogger(__name__)

#: The ``source`` written to ``meta.json`` of every folder made here.
SOURCE = "handkin.synth"


def check_frames(frames: object, minimum: int = 2) -> int:
    """``frames`` as an int, or :class:`SyntheticDataError` unless it is an integer >= ``minimum``."""
    if isinstance(frames, (bool, np.bool_)) or not isinstance(frames, (int, np.integer)) or frames < minimum:
        raise SyntheticDataError(f"frames must be an integer >= {minimum}, got {frames!r}")
    return int(frames)


def check_voxel_size(voxel_size: object) -> float:
    """``voxel_size`` as a float, or :class:`SyntheticDataError` unless it is a positive finite number of metres
    within :data:`handkin.voxelize.HAND_VOXEL_SIZES` (:class:`~handkin.exceptions.VoxelSizeError` outside it)."""
    return check_hand_voxel_size(voxel_size)


def hand_scale(hand: HandModel) -> float:
    """The size of a hand relative to the default adult hand (:meth:`HandDimensions.adult`), 1 = default.

    Read from the length of the middle finger's proximal segment, which every hand of
    :func:`handkin.urdf.build_description` scales with the others, to 7 digits (a URDF file keeps lengths to
    :data:`handkin.urdf.LENGTH_PRECISION`, 1e-9 m, of a segment about 5 cm long).
    """
    default = HandDimensions.adult().lengths["middle_proximal"]
    length = hand.description.link("middle_proximal").collisions[0].length
    return round(float(length / default), 7)


def truth_track(hand: HandModel, qs: np.ndarray) -> PoseTrack:
    """Ground truth of a pose sequence: the poses and the 16 component frames of ``hand`` at each.

    Parameters
    ----------
    hand : HandModel
        The hand that makes the voxels.
    qs : (T, nq) float
        Configurations, Pinocchio order.

    Returns
    -------
    PoseTrack
        ``positions`` (T, 16, 3) metres and ``rotations`` (T, 16, 3, 3) from :meth:`HandModel.segment_frames`.
    """
    qs = np.asarray(qs, dtype=float)
    if qs.ndim != 2 or qs.shape[1] != hand.nq or len(qs) == 0:
        raise SyntheticDataError(f"qs must be (T, nq) = (T, {hand.nq}) float with T >= 1, got shape {qs.shape}")
    frames = [hand.segment_frames(q) for q in qs]
    return PoseTrack(
        q=qs,
        joint_names=hand.joint_names,
        segment_names=hand.segment_names,
        positions=np.array([p for p, _ in frames]),
        rotations=np.array([R for _, R in frames]),
    )


def make_synthetic_sequence(
    name: str,
    out_dir: str | os.PathLike,
    *,
    frames: int = 200,
    voxel_size: float = 0.006,
    hand: HandModel | None = None,
    variant: str | None = None,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Generate a synthetic voxel sequence with ground truth and write it as a sequence folder.

    Parameters
    ----------
    name : {"fold", "fold-turn", "wave"}
        The paper's sequence (:data:`handkin.sequences.SEQUENCES`). With a ``variant`` that perturbs a sequence
        (all but "fist-pinch" and "pip-dip", which have motions of their own and ignore ``name``), the sequence
        it perturbs.
    out_dir : path-like
        The sequence folder; created if missing.
    frames : int, >= 2
        Poses of the sequence. The "fast" variant keeps every 4th of them, so it writes ``ceil(frames / 4)``.
    voxel_size : float, metres
        Edge of a voxel (the paper: 6 mm).
    hand : HandModel, optional
        The hand the estimator will use; default :class:`HandModel` (the default adult right hand). The voxels
        and truth come from it, except for "larger" and "smaller" (a hand 10% larger or smaller).
    variant : str, optional
        One of :data:`handkin.stress.STRESS_VARIANTS`; None for the paper's sequence as it is.
    seed : int
        Seeds the random perturbations (``np.random.default_rng(seed)``); recorded in ``meta.json``.
    overwrite : bool
        Replace a sequence already in ``out_dir`` (else ``FileExistsError``).

    Returns
    -------
    pathlib.Path
        ``out_dir``. It holds ``voxels/000000.npz`` ..., ``truth.npz`` (``q``, ``joint_names``,
        ``segment_names``, ``positions``, ``rotations``) and ``meta.json`` with ``name``, ``frames``,
        ``voxel_size``, ``hand_scale`` (of the hand that made the voxels), ``source`` = ``"handkin.synth"``,
        ``variant`` (None or the variant), ``seed``, ``init`` ("first-truth", or "auto" where the tracker must
        find the first pose itself) and, for a variant, ``stress`` (its settings).

    Raises
    ------
    UnknownSequenceError
        For an unknown sequence or variant name.
    SyntheticDataError
        For frames < 2 or a voxel size that is not a positive number.
    VoxelSizeError
        For a voxel size outside :data:`handkin.voxelize.HAND_VOXEL_SIZES` (1 to 20 mm).
    FileExistsError
        If ``out_dir`` already holds a sequence and ``overwrite`` is False.
    """
    if name not in SEQUENCES and variant not in ("fist-pinch", "pip-dip"):
        raise UnknownSequenceError("sequence", name, SEQUENCES)
    frames = check_frames(frames)
    voxel_size = check_voxel_size(voxel_size)
    hand = hand if hand is not None else HandModel()
    if variant is None:
        qs = make_sequence(name, hand, frames)
        images = (voxelize(hand, q, voxel_size) for q in qs)  # one frame in memory at a time
        truth = truth_track(hand, qs)
        meta_name, scale, extra = name, hand_scale(hand), {"init": "first-truth"}
    else:
        from .stress import make_stress_sequence  # stress builds on this module

        qs, images, info = make_stress_sequence(variant, hand, frames, voxel_size, seed, base=name)
        truth = PoseTrack(q=qs, joint_names=hand.joint_names, segment_names=hand.segment_names,
                          positions=info["positions"], rotations=info["rotations"])
        meta_name, scale = info["base"], info["truth_hand_scale"]
        settings = {k: v for k, v in info.items() if k not in ("positions", "rotations", "source_frames")}
        extra = {"init": info["init"], "stress": settings}
    meta = {"name": meta_name, "voxel_size": float(voxel_size), "hand_scale": scale, "source": SOURCE,
            "variant": variant, "seed": int(seed), **extra}
    out_dir = Path(out_dir)
    with SequenceWriter(out_dir, meta, overwrite=overwrite) as writer:
        for k, image in enumerate(images):
            writer.write_frame(k, image)
        writer.write_truth(truth)
    logger.info("synthetic %s%s: %d frames at %g m in %s", meta_name, f" ({variant})" if variant else "",
                truth.frames, voxel_size, out_dir)
    return out_dir
