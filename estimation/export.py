"""Exports of pose sequences: a CSV joint trajectory for simulators and BVH for animation tools.

**CSV** (docs/design.md, "Files"): one header line, then one row a frame::

    frame,x,y,z,qx,qy,qz,qw,thumb_cmc_flexion,thumb_cmc_abduction,...,little_dip_flexion

``frame`` is the frame index (0, 1, ...); ``x y z`` (metres) and ``qx qy qz qw`` (unit quaternion, scalar last
as in Pinocchio) the pose of the palm link frame, the URDF root, in the world; then one column per URDF
revolute joint, radians, **in the URDF file's order of joints** (``hand.description.joints``), which is neither
Pinocchio's, MuJoCo's nor PyBullet's order: readers map columns by name. Numbers are written with Python's
shortest round-trip ``repr``, so :func:`read_csv` gives back exactly the ``q`` that :func:`write_csv` was given.
To replay a row in MuJoCo, note that a free joint's ``qpos`` is ``x y z qw qx qy qz`` (scalar first); see
``examples/replay_in_mujoco.py``.

**BVH** (Biovision hierarchy), written as text by this module and read back in the tests with ``bvhio``. bvhio's
writer does not fit: it stores poses as single-precision ``glm`` quaternions and re-derives every joint's
Euler angles from them in a fixed completed order (e.g. Z-Y-X for a Z-Y joint), so it cannot write the known
joint angles as they are, and it breaks down where that order is singular, which for a finger MCP is 90 degrees
of flexion, inside the joint's limits. The file:

* one BVH joint per segment (16; named as the URDF links), following the URDF link tree; the virtual links of a
  multi-DOF joint are merged into the segment they lead to (e.g. ``index_mcp_abduction`` and
  ``index_mcp_flexion`` drive the BVH joint ``index_proximal``);
* ``ROOT palm`` with 6 channels ``Xposition Yposition Zposition Zrotation Yrotation Xrotation``: the palm link
  frame's position and its orientation as intrinsic Z-Y-X Euler angles, ``R = Rz Ry Rx``;
* each ``JOINT`` with ``OFFSET`` = the URDF joint origin in the parent link frame, and its frame = the URDF
  link frame, so that the channel values are the joint angles: ``Yrotation`` for a flexion joint (PIP, DIP,
  thumb MCP and IP), ``Zrotation Yrotation`` for a finger MCP (abduction about z plus the finger's rest spread,
  then flexion about y); the thumb CMC, whose URDF origin carries a fixed rest rotation, gets
  ``Zrotation Yrotation Xrotation`` = the Euler angles of ``rest * Ry(flexion) Rz(abduction) Rx(rotation)``.
  Axes that point the negative way (a mirrored left hand) flip the sign of the channel;
* ``End Site`` at each fingertip (the end of the distal segment's cylinder, :meth:`HandModel.fingertips`);
* units: **centimetres** for offsets and positions, degrees for rotations (the usual BVH units); the world
  frame is handkin's (z up in the paper's sequences), not converted to a Y-up convention.

Because the joint frames are the URDF link frames, the BVH rest pose (all channels zero) is not handkin's
neutral pose: there the thumb lies without its rest rotation and the fingers without their spread.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handkin import ConfigurationError, HandModel
from handkin.io import PoseTrack, atomic_write
from handkin.rotations import matrix_to_euler, rotvec_to_matrix

__all__ = ["BVH_UNITS_PER_METRE", "CSV_POSE_COLUMNS", "bvh_joint_names", "csv_header", "read_csv", "track_size",
           "tracked_hand", "write_bvh", "write_csv", "write_trajectory"]

logger = logging.getLogger(__name__)

#: The columns of a CSV row before the joint angles: frame index, palm position (m), palm quaternion (x, y, z, w).
CSV_POSE_COLUMNS: tuple[str, ...] = ("frame", "x", "y", "z", "qx", "qy", "qz", "qw")
#: BVH lengths are centimetres.
BVH_UNITS_PER_METRE = 100.0

_AXIS_LETTER = "XYZ"
_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
_EULER_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
_BVH_DIGITS = 6


# --------------------------------------------------------------------------------------------- helpers


def _atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`handkin.io.atomic_write`)."""
    path = atomic_write(path, text)
    logger.debug("wrote %s", path)
    return path


def _configurations(hand: HandModel, track_or_qs) -> np.ndarray:
    """(T, nq) validated configurations from a PoseTrack, a (T, nq) array or a single (nq,) q."""
    if isinstance(track_or_qs, PoseTrack):
        names = tuple(track_or_qs.joint_names)
        qs = np.array(track_or_qs.q, dtype=float)
        if names != hand.joint_names:
            if set(names) != set(hand.joint_names) or qs.shape[1] != hand.nq:
                missing = sorted(set(hand.joint_names) - set(names))
                extra = sorted(set(names) - set(hand.joint_names))
                raise ValueError(f"the track's joints differ from the hand's: missing {missing}, unexpected {extra}")
            # q columns 7: are in the track's joint order; put them in the hand's (Pinocchio) order by name
            angles = {n: qs[:, 7 + k].copy() for k, n in enumerate(names)}
            for n in hand.joint_names:
                qs[:, hand.joint_index(n)] = angles[n]
    else:
        try:
            qs = np.array(track_or_qs, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigurationError(f"qs must be a PoseTrack or a (T, {hand.nq}) float array: {exc}") from exc
        if qs.ndim == 1:
            qs = qs[None, :]
    if qs.ndim != 2 or qs.shape[0] == 0 or qs.shape[1] != hand.nq:
        raise ConfigurationError(f"qs must be (T, {hand.nq}) float with T >= 1, got shape {qs.shape}")
    for t, q in enumerate(qs):
        try:
            hand.validate(q)
        except ConfigurationError as exc:
            raise ConfigurationError(f"frame {t}: {exc}") from exc
    return qs


# --------------------------------------------------------------------------------------------- CSV


def csv_header(hand: HandModel) -> tuple[str, ...]:
    """The CSV columns: :data:`CSV_POSE_COLUMNS`, then the URDF joint names in the URDF file's order."""
    return CSV_POSE_COLUMNS + tuple(j.name for j in hand.description.joints)


def write_csv(path: str | os.PathLike, hand: HandModel, track_or_qs) -> Path:
    """Write a joint trajectory for simulators (the CSV of docs/design.md), atomically.

    Parameters
    ----------
    path : path-like
        Destination; its folder must exist.
    hand : HandModel
    track_or_qs : PoseTrack or (T, nq) float or (nq,) float
        Configurations in Pinocchio order (palm position in metres, quaternion (x, y, z, w), joint angles in
        radians). A PoseTrack's joints are mapped by name.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigurationError
        A configuration has the wrong shape, is not finite, or its quaternion is not unit.
    FileNotFoundError
        The folder of ``path`` does not exist.
    """
    if isinstance(track_or_qs, PoseTrack) and track_size(track_or_qs) != 1.0:
        raise ValueError(f"the track is of a hand {track_size(track_or_qs):g} times this one's size, which a CSV "
                         "cannot hold: write it with write_trajectory (the CSV and the URDF of the tracked hand), or "
                         "pass tracked_hand(hand, track)")
    qs = _configurations(hand, track_or_qs)
    header = csv_header(hand)
    columns = [hand.joint_index(name) for name in header[len(CSV_POSE_COLUMNS):]]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for t, q in enumerate(qs):
        writer.writerow([t] + [repr(float(v)) for v in q[:7]] + [repr(float(q[c])) for c in columns])
    logger.info("CSV trajectory: %d frames, %d joints -> %s", len(qs), len(columns), path)
    return _atomic_write_text(path, buffer.getvalue())


def track_size(track: PoseTrack) -> float:
    """The size of a track's hand against the model it was tracked with: its ``extras["scale"]``, 1 without one.

    Raises
    ------
    ValueError
        The size differs between frames (a pose file written with one size per frame): no one URDF replays it.
    """
    scale = np.asarray(track.extras.get("scale", [1.0]), float)
    if scale.size == 0 or not np.all(np.isfinite(scale)) or np.ptp(scale) > 1e-12 * scale.max():
        raise ValueError(f"the track's hand size varies between frames ({scale.min():g} to {scale.max():g}): no "
                         "one hand replays it; track it again to get one size")
    return float(scale[0])


def tracked_hand(hand: HandModel, track: PoseTrack) -> HandModel:
    """The hand ``track`` is of: ``hand`` at the track's size (:func:`track_size`, :meth:`HandModel.scaled`)."""
    return hand.scaled(track_size(track))


def write_trajectory(path: str | os.PathLike, hand: HandModel, track: PoseTrack) -> tuple[Path, Path]:
    """Write a track as a CSV joint trajectory and, beside it with the suffix ``.urdf``, the URDF of the hand it
    is of (:func:`tracked_hand`), so that a simulator replaying the CSV on that URDF puts every segment where
    the pose file has it.

    Parameters
    ----------
    path : path-like
        The CSV; the URDF is ``path`` with its suffix replaced by ``.urdf``.
    hand : HandModel
        The hand the track was made with.
    track : PoseTrack

    Returns
    -------
    (csv_path, urdf_path)
    """
    from handkin.urdf import write_urdf

    path = Path(path)
    urdf_path = path.with_suffix(".urdf")
    if urdf_path == path:
        raise ValueError(f"{path}: the trajectory's CSV needs another suffix than .urdf (its URDF goes beside it)")
    own = tracked_hand(hand, track)
    write_csv(path, own, _configurations(hand, track))  # the joints mapped by name onto hand's (and own's) order
    write_urdf(own.description, urdf_path)
    return path, urdf_path


def read_csv(path: str | os.PathLike, hand: HandModel) -> np.ndarray:
    """Read a CSV joint trajectory back into configurations, mapping columns by name.

    Parameters
    ----------
    path : path-like
    hand : HandModel
        The hand whose joints the columns name.

    Returns
    -------
    (T, nq) float
        One configuration a row, in file order, Pinocchio order of q (metres, quaternion (x, y, z, w), radians).

    Raises
    ------
    ValueError
        The file is empty, a column is missing, duplicated or unexpected (the message names it), a row has the
        wrong number of fields, or a value is not a finite number (the message names line and column).
    ConfigurationError
        A row's quaternion is not unit (to 1e-6).
    FileNotFoundError
        No such file.
    """
    path = Path(path)
    with open(path, encoding="utf-8", newline="") as stream:
        rows = list(csv.reader(stream))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise ValueError(f"{path}: empty file, expected a header line {','.join(csv_header(hand)[:9])},...")
    header = [cell.strip() for cell in rows[0]]
    expected = csv_header(hand)
    duplicates = sorted({c for c in header if header.count(c) > 1})
    if duplicates:
        raise ValueError(f"{path}: duplicate column {duplicates[0]!r} in the header")
    for name in expected:
        if name not in header:
            raise ValueError(f"{path}: missing column {name!r} (the header has: {', '.join(header)})")
    unexpected = [c for c in header if c not in expected]
    if unexpected:
        raise ValueError(f"{path}: unexpected column {unexpected[0]!r}; expected exactly: {', '.join(expected)}")
    where = {name: header.index(name) for name in expected}
    targets = [(where[n], k) for n, k in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), range(7), strict=True)]
    targets += [(where[n], hand.joint_index(n)) for n in expected[len(CSV_POSE_COLUMNS):]]
    qs = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or (len(row) == 1 and not row[0].strip()):
            continue  # a blank line, e.g. at the end
        if len(row) != len(header):
            raise ValueError(f"{path}, line {line}: {len(row)} fields, expected {len(header)} (one per column)")
        q = hand.neutral()
        for column, index in targets:
            cell = row[column]
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ValueError(f"{path}, line {line}, column {header[column]!r}: expected a finite number, "
                                 f"got {cell!r}")
            q[index] = value
        try:
            hand.validate(q)
        except ConfigurationError as exc:
            raise ConfigurationError(f"{path}, line {line}: {exc}") from exc
        qs.append(q)
    if not qs:
        raise ValueError(f"{path}: no frames after the header")
    return np.array(qs)


# --------------------------------------------------------------------------------------------- BVH


@dataclass(frozen=True)
class _BvhJoint:
    """One BVH joint: a segment link and the URDF joints from its parent segment that drive it."""

    name: str
    depth: int
    offset: np.ndarray  # (3,) metres, in the parent link frame
    channels: tuple[str, ...]
    joints: tuple[str, ...]  # URDF joint names, proximal first
    rest: np.ndarray  # (3, 3) rotation of the first joint's origin
    axes: tuple[np.ndarray, ...]  # unit axis of each URDF joint, in its own frame
    folded: tuple[tuple[int, float], ...] | None  # per channel (URDF joint index, sign); None: Euler channels
    rest_angle: float  # the rest rotation folded into the first channel, radians
    end_site: np.ndarray | None  # (3,) metres, in this link frame


def _axis_of(a: np.ndarray) -> tuple[int, float] | None:
    """(k, sign) when ``a`` is +-e_k, else None."""
    k = int(np.argmax(np.abs(a)))
    if np.isclose(abs(a[k]), 1.0, atol=1e-12) and np.allclose(np.delete(a, k), 0.0, atol=1e-12):
        return k, float(np.sign(a[k]))
    return None


def _rotation_about(R: np.ndarray, k: int) -> float | None:
    """The angle phi with ``R = Rot(e_k, phi)``, or None when R is not a rotation about e_k."""
    i, j = (k + 1) % 3, (k + 2) % 3
    phi = math.atan2(R[j, i], R[i, i])
    e = np.zeros(3)
    e[k] = phi
    return phi if np.allclose(R, rotvec_to_matrix(e), atol=1e-12) else None


def _bvh_layout(hand: HandModel) -> list[_BvhJoint]:
    """The BVH joints in depth-first (file and motion) order, palm first."""
    segments = set(hand.segment_names)
    joints = hand.description.joints
    by_child = {j.child: j for j in joints}

    def chain_to(segment: str) -> list:
        """The URDF joints from the parent segment to ``segment``, through virtual links, proximal first."""
        chain = [by_child[segment]]
        while chain[0].parent not in segments:
            chain.insert(0, by_child[chain[0].parent])
        return chain

    children: dict[str, list[str]] = {}
    for j in joints:  # file order
        if j.child in segments:
            children.setdefault(chain_to(j.child)[0].parent, []).append(j.child)
    root = hand.description.links[0].name
    tips = {}
    for link in hand.description.links:
        if link.name in segments and link.name not in children and link.collisions:
            c = link.collisions[0]
            tips[link.name] = c.origin.xyz + c.origin.rotation[:, 2] * c.length / 2

    out: list[_BvhJoint] = []

    def visit(name: str, depth: int) -> None:
        if name == root:
            out.append(_BvhJoint(name, depth, np.zeros(3), _ROOT_CHANNELS, (), np.eye(3), (), None, 0.0, None))
        else:
            chain = chain_to(name)
            for inner in chain[1:]:
                if not (np.allclose(inner.origin.xyz, 0.0, atol=1e-12)
                        and np.allclose(inner.origin.rotation, np.eye(3), atol=1e-12)):
                    raise ValueError(f"cannot merge URDF joint {inner.name!r} into BVH joint {name!r}: its origin "
                                     "is not the identity (virtual links must not move or turn the frame)")
            rest = chain[0].origin.rotation
            signed = [_axis_of(j.axis) for j in chain]
            folded, rest_angle, channels = None, 0.0, _EULER_CHANNELS
            if all(s is not None for s in signed) and len({k for k, _ in signed}) == len(signed):
                phi = _rotation_about(rest, signed[0][0])
                if phi is not None:
                    folded = tuple((i, s) for i, (_, s) in enumerate(signed))
                    rest_angle = phi
                    channels = tuple(f"{_AXIS_LETTER[k]}rotation" for k, _ in signed)
            out.append(_BvhJoint(name, depth, chain[0].origin.xyz.copy(), channels, tuple(j.name for j in chain),
                                 rest, tuple(j.axis / np.linalg.norm(j.axis) for j in chain), folded, rest_angle,
                                 tips.get(name)))
        for child in children.get(name, ()):
            visit(child, depth + 1)

    visit(root, 0)
    return out


def bvh_joint_names(hand: HandModel) -> tuple[str, ...]:
    """The BVH joints :func:`write_bvh` writes, in file order: the segment names along the link tree, palm first."""
    return tuple(j.name for j in _bvh_layout(hand))


def _channel_values(hand: HandModel, joint: _BvhJoint, qs: np.ndarray) -> np.ndarray:
    """(T, len(channels)) BVH channel values of one joint: centimetres and degrees."""
    if not joint.joints:  # the root
        quats = qs[:, 3:7] / np.linalg.norm(qs[:, 3:7], axis=1, keepdims=True)
        R = _quaternion_matrices(quats)
        theta = np.degrees(matrix_to_euler(R))  # (x, y, z)
        return np.hstack([qs[:, :3] * BVH_UNITS_PER_METRE, theta[:, [2, 1, 0]]])
    angles = np.stack([qs[:, hand.joint_index(n)] for n in joint.joints], axis=1)  # (T, k) radians
    if joint.folded is not None:
        values = np.stack([s * angles[:, i] for i, s in joint.folded], axis=1)
        values[:, 0] += joint.rest_angle
        return np.degrees(values)
    R = np.broadcast_to(joint.rest, (len(qs), 3, 3)).copy()
    for k, axis in enumerate(joint.axes):
        R = R @ rotvec_to_matrix(angles[:, k, None] * axis)
    theta = np.degrees(matrix_to_euler(R))
    return theta[:, [2, 1, 0]]  # Zrotation Yrotation Xrotation


def _quaternion_matrices(quats: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices of (T, 4) unit quaternions (x, y, z, w)."""
    x, y, z, w = quats.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def _num(value: float) -> str:
    return f"{value + 0.0:.{_BVH_DIGITS}f}"  # + 0.0 turns -0.0 into 0.0


def write_bvh(path: str | os.PathLike, hand: HandModel, qs, *, fps: float = 30.0) -> Path:
    """Write a pose sequence as BVH for animation tools, atomically (layout and units: see the module notes).

    Parameters
    ----------
    path : path-like
        Destination; its folder must exist.
    hand : HandModel
    qs : PoseTrack or (T, nq) float
        Configurations in Pinocchio order. A PoseTrack's skeleton is that of the hand it is of
        (:func:`tracked_hand`), since a BVH file holds its skeleton.
    fps : float, frames per second
        Written as ``Frame Time: 1 / fps`` seconds.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ConfigurationError
        A configuration is malformed.
    ValueError
        ``fps`` is not positive and finite, or the hand's URDF has a virtual link that moves its frame (cannot
        be merged into a BVH joint).
    FileNotFoundError
        The folder of ``path`` does not exist.
    """
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0.0):
        raise ValueError(f"fps must be a positive finite number of frames per second, got {fps}")
    if isinstance(qs, PoseTrack):
        hand = tracked_hand(hand, qs)
    qs = _configurations(hand, qs)
    layout = _bvh_layout(hand)
    lines = ["HIERARCHY"]
    for k, joint in enumerate(layout):
        nxt = layout[k + 1].depth if k + 1 < len(layout) else 0
        pad = "\t" * joint.depth
        lines.append(f"{pad}{'ROOT' if joint.depth == 0 else 'JOINT'} {joint.name}")
        lines.append(f"{pad}{{")
        offset = joint.offset * BVH_UNITS_PER_METRE
        lines.append(f"{pad}\tOFFSET {' '.join(_num(v) for v in offset)}")
        lines.append(f"{pad}\tCHANNELS {len(joint.channels)} {' '.join(joint.channels)}")
        if joint.end_site is not None:
            tip = joint.end_site * BVH_UNITS_PER_METRE
            lines += [f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {' '.join(_num(v) for v in tip)}",
                      f"{pad}\t}}"]
        for depth in range(joint.depth, nxt - 1, -1):  # close this joint and the ancestors the next one leaves
            lines.append("\t" * depth + "}")
    motion = np.hstack([_channel_values(hand, joint, qs) for joint in layout])
    lines += ["MOTION", f"Frames: {len(qs)}", f"Frame Time: {1.0 / fps:.9g}"]
    lines += [" ".join(_num(v) for v in row) for row in motion]
    logger.info("BVH: %d joints, %d frames at %g fps -> %s", len(layout), len(qs), fps, path)
    return _atomic_write_text(path, "\n".join(lines) + "\n")
