"""Accuracy of estimated hand poses against ground truth (docs/design.md, "Metrics"; the paper's Table 1).

Per component (segment) and frame the errors are

* position: the estimated minus the true centroid, per coordinate, and its Euclidean length;
* orientation: per Euler angle, as the paper pools "all component parameters", with Z-Y-X angles
  ``theta = (theta_x, theta_y, theta_z)``, ``R = Rz(theta_z) Ry(theta_y) Rx(theta_x)`` (the paper's eq. 1),
  differences wrapped to (-180, 180] degrees; and the geodesic angle between the two frames,
  ``arccos((trace(R_est^T R_true) - 1) / 2)``.

Euler-angle errors are the paper's measure and are what Table 1 compares; they are unstable near
``theta_y = +-90 deg`` (gimbal lock), where small rotations change theta_x and theta_z a lot. The geodesic angle
has no such defect and is the one to trust when the two disagree.

:func:`evaluate` summarises these as (min, max) abs, mean abs +- std, RMS (pooled over frames, components and
angles or coordinates), plus the RMS geodesic angle, the RMS centroid distance and a count of lost frames.
:func:`format_table1` prints the result in the layout of the paper's Table 1 beside the paper's figures.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from handkin.rotations import geodesic_angle, matrix_to_euler

__all__ = [
    "Accuracy",
    "FrameErrors",
    "LOST_DEG",
    "LOST_MM",
    "PAPER_TABLE1",
    "euler_zyx",
    "evaluate",
    "evaluate_tracks",
    "format_comparison",
    "format_table1",
    "geodesic_angle",
    "wrap_degrees",
]

logger = logging.getLogger(__name__)

#: A frame is lost when any component's centroid is more than this far from the truth, millimetres.
LOST_MM = 15.0
#: ... or when any component's frame is more than this geodesic angle off, degrees.
LOST_DEG = 30.0

#: The paper's Table 1 as printed (degrees and centimetres), keyed like :meth:`Accuracy.as_dict`.
#: Note that the paper's figures are not self-consistent: its "rms" is below its "mean abs" for the angles
#: (e.g. fold: mean 29.9, rms 21.2), which cannot hold for one set of numbers (RMS >= mean |e|); they are kept
#: as printed. Do not mutate.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "fold": {
        "min_deg": 0.021,
        "max_deg": 61.1,
        "mean_deg": 29.9,
        "std_deg": 15.6,
        "rms_deg": 21.2,
        "min_cm": 2.59e-5,
        "max_cm": 1.1924,
        "mean_cm": 0.3319,
        "std_cm": 0.2665,
        "rms_cm": 0.4250,
    },
    "fold-turn": {
        "min_deg": 0.129,
        "max_deg": 91.7,
        "mean_deg": 31.7,
        "std_deg": 16.0,
        "rms_deg": 21.3,
        "min_cm": 1.6795e-4,
        "max_cm": 1.572,
        "mean_cm": 0.3427,
        "std_cm": 0.2850,
        "rms_cm": 0.4441,
    },
    "wave": {
        "min_deg": 0.0284,
        "max_deg": 75.9,
        "mean_deg": 20.9,
        "std_deg": 11.9,
        "rms_deg": 16.2,
        "min_cm": 2.886e-4,
        "max_cm": 1.6524,
        "mean_cm": 0.38085,
        "std_cm": 0.2939,
        "rms_cm": 0.47755,
    },
}

_PAPER_HEADINGS = {"fold": "Fold-Only", "fold-turn": "Fold-and-Turn", "wave": "Wave"}
_ROTATION_ATOL = 1e-6


# --------------------------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------------------------


def wrap_degrees(angles: np.ndarray | float) -> np.ndarray:
    """Wrap angles to the interval (-180, 180] degrees.

    Parameters
    ----------
    angles : array_like, degrees

    Returns
    -------
    ndarray, degrees
        Same shape; 180 stays 180 and -180 becomes 180.
    """
    angles = np.asarray(angles, dtype=np.float64)
    return angles - 360.0 * np.ceil((angles - 180.0) / 360.0)


#: Z-Y-X Euler angles ``(theta_x, theta_y, theta_z)`` of rotation matrices, ``R = Rz Ry Rx`` (paper eq. 1);
#: the project's one implementation, :func:`handkin.rotations.matrix_to_euler`.
euler_zyx = matrix_to_euler


# --------------------------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FrameErrors:
    """Per-frame statistics over the components of one error measure (the curves of the paper's fig. 7).

    Attributes
    ----------
    max, mean, min, rms : (T,) float
        Over the components (and, for Euler errors, their three angles) of each frame.
    """

    max: np.ndarray
    mean: np.ndarray
    min: np.ndarray
    rms: np.ndarray

    @classmethod
    def over_components(cls, errors: np.ndarray) -> FrameErrors:
        """Statistics of absolute ``errors`` (T, ...) over all axes but the first."""
        flat = np.abs(errors).reshape(errors.shape[0], -1)
        return cls(flat.max(axis=1), flat.mean(axis=1), flat.min(axis=1), np.sqrt(np.mean(flat**2, axis=1)))


@dataclass(frozen=True, eq=False)
class Accuracy:
    """Accuracy of a pose sequence against ground truth; see :func:`evaluate`.

    Summary statistics pool all frames and components: ``*_deg`` the absolute per-Euler-angle errors
    (degrees), ``*_cm`` the absolute per-coordinate centroid errors (centimetres), as the paper's Table 1.
    ``std`` is the population standard deviation (ddof = 0) of the absolute errors.

    Attributes
    ----------
    rms_deg, mean_deg, std_deg, max_deg, min_deg : float, degrees
    rms_cm, mean_cm, std_cm, max_cm, min_cm : float, centimetres
    rms_geodesic_deg : float, degrees
        RMS over frames and components of the geodesic angle between estimated and true frames.
    rms_distance_mm : float, millimetres
        RMS over frames and components of the centroid distance.
    lost_frames : int
        Frames where some component is more than ``lost_mm`` or ``lost_deg`` (geodesic) off.
    frames : int
        T.
    frames_per_second : float or None
        Tracking speed if known.
    lost_mm, lost_deg : float
        The thresholds used for ``lost_frames``.
    lost : (T,) bool
        Which frames are lost.
    frame_distance_mm : FrameErrors
        Per frame, over components, of the centroid distance, millimetres (fig. 7a).
    frame_geodesic_deg : FrameErrors
        Per frame, over components, of the geodesic angle, degrees (fig. 7b).
    frame_euler_deg : FrameErrors
        Per frame, over components and their three Euler angles, of the absolute Euler error, degrees.
    position_error_m : (T, S, 3) float, metres
        Estimated minus true centroids.
    distance_m : (T, S) float, metres
    euler_error_deg : (T, S, 3) float, degrees
        Estimated minus true ``(theta_x, theta_y, theta_z)``, wrapped to (-180, 180].
    geodesic_deg : (T, S) float, degrees
    """

    rms_deg: float
    mean_deg: float
    std_deg: float
    max_deg: float
    min_deg: float
    rms_cm: float
    mean_cm: float
    std_cm: float
    max_cm: float
    min_cm: float
    rms_geodesic_deg: float
    rms_distance_mm: float
    lost_frames: int
    frames: int
    frames_per_second: float | None
    lost_mm: float
    lost_deg: float
    lost: np.ndarray
    frame_distance_mm: FrameErrors
    frame_geodesic_deg: FrameErrors
    frame_euler_deg: FrameErrors
    position_error_m: np.ndarray
    distance_m: np.ndarray
    euler_error_deg: np.ndarray
    geodesic_deg: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        """The summary as plain JSON-serialisable numbers (``frames_per_second`` may be None).

        Returns
        -------
        dict
            Keys ``rms_deg, rms_cm, mean_deg, std_deg, max_deg, min_deg, mean_cm, std_cm, max_cm, min_cm,
            rms_geodesic_deg, rms_distance_mm, lost_frames, frames, frames_per_second``.
        """
        out: dict[str, Any] = {
            key: float(getattr(self, key))
            for key in (
                "rms_deg",
                "rms_cm",
                "mean_deg",
                "std_deg",
                "max_deg",
                "min_deg",
                "mean_cm",
                "std_cm",
                "max_cm",
                "min_cm",
                "rms_geodesic_deg",
                "rms_distance_mm",
            )
        }
        out["lost_frames"] = int(self.lost_frames)
        out["frames"] = int(self.frames)
        out["frames_per_second"] = None if self.frames_per_second is None else float(self.frames_per_second)
        return out


# --------------------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------------------


def _shape(array: np.ndarray) -> str:
    return "(" + ", ".join(str(n) for n in array.shape) + (",)" if array.ndim == 1 else ")")


def _array(value: Any, name: str, tail: tuple[int, ...], expected: str) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be {expected}, got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    if array.ndim != 2 + len(tail) or array.shape[2:] != tail or 0 in array.shape[:2]:
        raise ValueError(f"{name} must be {expected} with T, S >= 1, got {_shape(array)}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got {int((~np.isfinite(array)).sum())} NaN/inf entries")
    return array


def _check_rotations(rotations: np.ndarray, name: str) -> None:
    gram = np.einsum("...ji,...jk->...ik", rotations, rotations)
    off = np.abs(gram - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(rotations)
    bad = (off > _ROTATION_ATOL) | (det <= 0.0)
    if bad.any():
        t, s = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name} must hold rotation matrices (R^T R = I within {_ROTATION_ATOL:g}, det = +1); "
            f"frame {t}, component {s} has |R^T R - I| = {off[t, s]:.3g}, det = {det[t, s]:.6g}"
        )


def _positive(value: Any, name: str, unit: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive finite number of {unit}, got {value!r}") from exc
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f"{name} must be a positive finite number of {unit}, got {value!r}")
    return number


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def evaluate(
    est_positions: np.ndarray,
    est_rotations: np.ndarray,
    true_positions: np.ndarray,
    true_rotations: np.ndarray,
    *,
    frames_per_second: float | None = None,
    lost_mm: float = LOST_MM,
    lost_deg: float = LOST_DEG,
) -> Accuracy:
    """Accuracy of estimated component centroids and frames against the truth.

    Parameters
    ----------
    est_positions, true_positions : (T, S, 3) float, metres
        Component centroids, world frame (S = 16 for the hand), same component order in both.
    est_rotations, true_rotations : (T, S, 3, 3) float
        Component frames, world from component (rotation matrices).
    frames_per_second : float, optional
        Tracking speed, carried into the result and the tables.
    lost_mm : float, default :data:`LOST_MM`
        Centroid distance above which a component, and so its frame, counts as lost, millimetres.
    lost_deg : float, default :data:`LOST_DEG`
        Geodesic angle above which a component counts as lost, degrees.

    Returns
    -------
    Accuracy

    Raises
    ------
    ValueError
        If an array has the wrong shape or dtype, holds NaN/inf, the shapes disagree, a rotation is not a
        rotation matrix, or a threshold or ``frames_per_second`` is not positive and finite.
    """
    est_p = _array(est_positions, "est_positions", (3,), "(T, S, 3) float metres")
    true_p = _array(true_positions, "true_positions", (3,), "(T, S, 3) float metres")
    est_r = _array(est_rotations, "est_rotations", (3, 3), "(T, S, 3, 3) float")
    true_r = _array(true_rotations, "true_rotations", (3, 3), "(T, S, 3, 3) float")
    t, s = est_p.shape[:2]
    for name, array in (("true_positions", true_p), ("est_rotations", est_r), ("true_rotations", true_r)):
        if array.shape[:2] != (t, s):
            raise ValueError(
                f"{name} has {array.shape[0]} frames and {array.shape[1]} components but est_positions has "
                f"(T, S) = ({t}, {s}); got {_shape(array)}"
            )
    _check_rotations(est_r, "est_rotations")
    _check_rotations(true_r, "true_rotations")
    lost_mm = _positive(lost_mm, "lost_mm", "millimetres")
    lost_deg = _positive(lost_deg, "lost_deg", "degrees")
    if frames_per_second is not None:
        frames_per_second = _positive(frames_per_second, "frames_per_second", "frames per second")

    position_error = est_p - true_p
    distance = np.linalg.norm(position_error, axis=-1)
    euler_error = wrap_degrees(np.degrees(euler_zyx(est_r) - euler_zyx(true_r)))
    geodesic = np.degrees(geodesic_angle(est_r, true_r))
    distance_mm = 1e3 * distance
    lost = (distance_mm > lost_mm).any(axis=1) | (geodesic > lost_deg).any(axis=1)

    abs_deg = np.abs(euler_error).ravel()
    abs_cm = 100.0 * np.abs(position_error).ravel()
    accuracy = Accuracy(
        rms_deg=_rms(abs_deg),
        mean_deg=float(abs_deg.mean()),
        std_deg=float(abs_deg.std()),
        max_deg=float(abs_deg.max()),
        min_deg=float(abs_deg.min()),
        rms_cm=_rms(abs_cm),
        mean_cm=float(abs_cm.mean()),
        std_cm=float(abs_cm.std()),
        max_cm=float(abs_cm.max()),
        min_cm=float(abs_cm.min()),
        rms_geodesic_deg=_rms(geodesic),
        rms_distance_mm=_rms(distance_mm),
        lost_frames=int(lost.sum()),
        frames=int(t),
        frames_per_second=frames_per_second,
        lost_mm=lost_mm,
        lost_deg=lost_deg,
        lost=lost,
        frame_distance_mm=FrameErrors.over_components(distance_mm),
        frame_geodesic_deg=FrameErrors.over_components(geodesic),
        frame_euler_deg=FrameErrors.over_components(euler_error),
        position_error_m=position_error,
        distance_m=distance,
        euler_error_deg=euler_error,
        geodesic_deg=geodesic,
    )
    logger.debug(
        "evaluated %d frames x %d components: rms %.3g deg, %.3g cm, geodesic %.3g deg, %d lost",
        t,
        s,
        accuracy.rms_deg,
        accuracy.rms_cm,
        accuracy.rms_geodesic_deg,
        accuracy.lost_frames,
    )
    return accuracy


def evaluate_tracks(
    estimate: Any,
    truth: Any,
    *,
    frames_per_second: float | None = None,
    lost_mm: float = LOST_MM,
    lost_deg: float = LOST_DEG,
) -> Accuracy:
    """:func:`evaluate` two :class:`handkin.io.PoseTrack` objects, matching components by segment name.

    Parameters
    ----------
    estimate, truth : handkin.io.PoseTrack
        Same number of frames and the same segment names (in any order); the result is in truth's order.
    frames_per_second : float, optional
        Defaults to ``T / sum(estimate.seconds)`` when the estimate records its per-frame seconds.
    lost_mm, lost_deg : float
        As for :func:`evaluate`.

    Returns
    -------
    Accuracy

    Raises
    ------
    ValueError
        If the frame counts or the segment names differ.
    """
    if estimate.frames != truth.frames:
        raise ValueError(f"estimate has {estimate.frames} frames but truth has {truth.frames}")
    if set(estimate.segment_names) != set(truth.segment_names):
        only_est = sorted(set(estimate.segment_names) - set(truth.segment_names))
        only_true = sorted(set(truth.segment_names) - set(estimate.segment_names))
        raise ValueError(f"segment names differ: only in estimate {only_est}, only in truth {only_true}")
    order = [estimate.segment_names.index(name) for name in truth.segment_names]
    if frames_per_second is None and estimate.seconds is not None and float(np.sum(estimate.seconds)) > 0.0:
        frames_per_second = estimate.frames / float(np.sum(estimate.seconds))
    return evaluate(
        estimate.positions[:, order],
        estimate.rotations[:, order],
        truth.positions,
        truth.rotations,
        frames_per_second=frames_per_second,
        lost_mm=lost_mm,
        lost_deg=lost_deg,
    )


# --------------------------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------------------------


def _num(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def _render(table: list[list[str]], left: int = 1) -> str:
    """Columns padded to their widths; the first ``left`` columns left-aligned, the others right-aligned."""
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    lines = []
    for row in table:
        cells = [c.ljust(w) if i < left else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def _table1_rows(acc: Accuracy | None, paper: Mapping[str, float] | None) -> list[str]:
    """The cells of one Table 1 column, from an Accuracy (ours) or a paper entry."""
    if acc is not None:
        get = acc.as_dict().get
        digits = 4
    elif paper is not None:
        get = paper.get
        digits = 5  # as many as the paper prints
    else:
        return ["-"] * 10

    def pair(a: str, b: str, fmt: str) -> str:
        x, y = get(a), get(b)
        return "-" if x is None or y is None else fmt.format(_num(x, digits), _num(y, digits))

    frames = get("frames")
    lost = get("lost_frames")
    return [
        pair("min_deg", "max_deg", "({}, {})"),
        pair("mean_deg", "std_deg", "{} ± {}"),
        _num(get("rms_deg"), digits),
        pair("min_cm", "max_cm", "({}, {})"),
        pair("mean_cm", "std_cm", "{} ± {}"),
        _num(get("rms_cm"), digits),
        _num(get("rms_geodesic_deg"), digits),
        _num(get("rms_distance_mm"), digits),
        "-" if lost is None else f"{lost}/{frames}",
        _num(get("frames_per_second"), 3),
    ]


_TABLE1_LABELS = [
    "(min,max) abs error [deg]",
    "mean abs error ± std [deg]",
    "rms error [deg]",
    "(min,max) abs error [cm]",
    "mean abs error ± std [cm]",
    "rms error [cm]",
    "rms geodesic [deg]",
    "rms distance [mm]",
    "lost frames",
    "frames per second",
]


def format_table1(
    results: Mapping[str, Accuracy],
    *,
    paper: Mapping[str, Mapping[str, float]] | None = PAPER_TABLE1,
    title: str = "Table 1. Error results averaged over all component parameters (ours beside the paper's)",
) -> str:
    """Plain-text table in the layout of the paper's Table 1, our column beside the paper's per sequence.

    Parameters
    ----------
    results : mapping of sequence name to Accuracy
        In column order; names of the paper (``fold``, ``fold-turn``, ``wave``) get the paper's column.
    paper : mapping, default :data:`PAPER_TABLE1`
        The reference figures; None prints our columns only. Missing entries print as ``-``.
    title : str
        First line of the table; empty for none.

    Returns
    -------
    str
        Rows as Table 1 (angles in degrees, positions in centimetres), then the extra rows rms geodesic
        [deg], rms distance [mm], lost frames (lost/total) and frames per second.
    """
    if not results:
        raise ValueError("results must hold at least one sequence")
    for name, acc in results.items():
        if not isinstance(acc, Accuracy):
            raise TypeError(f"results[{name!r}] must be an Accuracy, got {type(acc).__name__}")
    header = [""]
    sub = [""]
    columns: list[list[str]] = []
    for name, acc in results.items():
        heading = _PAPER_HEADINGS.get(name, name)
        columns.append(_table1_rows(acc, None))
        header.append(heading)
        sub.append("ours")
        if paper is not None:
            columns.append(_table1_rows(None, paper.get(name)))
            header.append("")
            sub.append("paper")
    table = [header, sub] + [[label] + [col[i] for col in columns] for i, label in enumerate(_TABLE1_LABELS)]
    body = _render(table)
    rule = "-" * max(len(line) for line in body.splitlines())
    lines = body.splitlines()
    text = "\n".join([lines[0], lines[1], rule] + lines[2:])
    return f"{title}\n{text}" if title else text


def format_comparison(
    rows: Mapping[str, Mapping[str, Accuracy]],
    *,
    paper: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """Several methods side by side, one line per (method, sequence).

    Parameters
    ----------
    rows : mapping of method name to (mapping of sequence name to Accuracy)
        E.g. ``{"default": {...}, "paper settings": {...}}``.
    paper : mapping, optional
        Reference figures such as :data:`PAPER_TABLE1`; when given, a ``paper`` line is added per sequence
        that it covers, as method ``published`` (with ``-`` for what the paper does not report).

    Returns
    -------
    str
        Columns: method, sequence, rms_deg, rms_cm, rms_geo_deg, rms_mm, max_deg, lost, fps.
    """
    table = [["method", "sequence", "rms_deg", "rms_cm", "rms_geo_deg", "rms_mm", "max_deg", "lost", "fps"]]
    sequences: list[str] = []
    for method, results in rows.items():
        for sequence, acc in results.items():
            if not isinstance(acc, Accuracy):
                raise TypeError(f"rows[{method!r}][{sequence!r}] must be an Accuracy, got {type(acc).__name__}")
            if sequence not in sequences:
                sequences.append(sequence)
            table.append(
                [
                    method,
                    sequence,
                    _num(acc.rms_deg),
                    _num(acc.rms_cm),
                    _num(acc.rms_geodesic_deg),
                    _num(acc.rms_distance_mm),
                    _num(acc.max_deg),
                    f"{acc.lost_frames}/{acc.frames}",
                    _num(acc.frames_per_second, 3),
                ]
            )
    if paper is not None:
        for sequence in sequences:
            ref = paper.get(sequence)
            if ref is not None:
                table.append(
                    ["published", sequence]
                    + [_num(ref.get(k), 5) for k in ("rms_deg", "rms_cm")]
                    + ["-", "-", _num(ref.get("max_deg"), 5), "-", "-"]
                )
    return _render(table, left=2)
