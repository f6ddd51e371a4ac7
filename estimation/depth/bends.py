"""How far each finger's seen surface bends at its PIP joint, to check a fit's flexion without taking its word for it.

:func:`surface_bends` measures the bend on the seen points; :func:`model_surface_bends` measures it on the
model's own image at the fitted pose, for comparison.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from handkin.dimensions import FINGERS
from handkin.model import HandModel

from ..render import render_depth
from .images import backproject
from .intrinsics import Intrinsics
from .surface import nearest_surface

__all__ = [
    "model_surface_bends",
    "surface_bends",
]

log = logging.getLogger(__name__)


#: :func:`surface_bends`: a point within this of a finger's solids is that finger's (metres), and the ends left out
#: of the two lines: the fingertip's rounded end and the first points, where the palm's pad meets the finger.
_BEND_TOLERANCE, _BEND_TIP, _BEND_BASE = 0.006, 0.004, 0.003
#: :func:`surface_bends`: fewest points per line.
_BEND_MIN_POINTS = 20


def _robust_line(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of y on x by least squares, refitted twice without the points beyond 2.5 robust sigmas (at least 1 mm
    off): a depth edge's flying pixels should not tilt it."""
    keep = np.ones(len(x), dtype=bool)
    slope = 0.0
    for _ in range(3):
        A = np.column_stack([x[keep], np.ones(int(keep.sum()))])
        (slope, offset), *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        r = y - (slope * x + offset)
        keep = np.abs(r) < max(2.5 * 1.4826 * np.median(np.abs(r[keep])), 1e-3)
    return float(slope)


def surface_bends(hand: HandModel, q, points, *, fingers=FINGERS) -> dict[str, float]:
    """How far each finger's seen surface bends at its PIP joint, degrees: a check of a fit's flexion that does not
    take the fitted flexion's word for it.

    The pose ``q`` only says which points are a finger's (within 6 mm of its three solids) and where its PIP lies
    along it. In the plane of the finger's line (proximal to distal component centre) and its flexion direction
    (perpendicular to the line and the PIP's axis), a line is fitted to the points along the proximal phalanx and
    one to those past the PIP (:func:`_robust_line`, trimmed least squares), leaving out the points before the MCP
    (the palm's) and the last 4 mm (the rounded tip). The bend is the angle from the first line to the second,
    positive toward flexion: the surface of a straight finger reads about 0 whichever side the camera sees, and the
    fitted pose's own flexion does not enter. (Leaving out the first 40% of the proximal phalanx as well, where the
    web between the fingers and the palm's pad are, hardly moves the result: the pad does not bias the measure.)

    The same measure on the model's own image at the fitted pose (:func:`model_surface_bends`) says whether the fit
    bends a finger as much as its surface bends. On rendered hands it reads about 1.2 times the PIP (DIP = 2/3 PIP),
    whichever side faces the camera, good to about 6 deg a finger-frame, and saturates past about 45 deg
    (``docs/benchmarks.md``); a real finger's pads and creases add to the spread.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres
        The seen surface, camera frame (:func:`backproject` of the hand's pixels).
    fingers : sequence of str

    Returns
    -------
    dict
        Finger -> bend, degrees; NaN where fewer than 20 of the finger's points lie on either side of the PIP.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    q = hand.validate(q)
    mu, R = hand.segment_frames(q)
    segment, _, _, signed = nearest_surface(hand, mu, R, points)
    out = {}
    for finger in fingers:
        ids = [hand.segment_index(f"{finger}_{part}") for part in ("proximal", "middle", "distal")]
        mine = points[np.isin(segment, ids) & (signed < _BEND_TOLERANCE)]
        line = mu[ids[2]] - mu[ids[0]]
        line /= np.linalg.norm(line)
        spec = next(j for j in hand.joint_specs if j.child == f"{finger}_middle")  # the PIP, in the proximal's frame
        pip = mu[ids[0]] + R[ids[0]] @ spec.a_ij
        # flexion direction: where the middle segment's centre goes as the PIP flexes, off the finger's line
        flex = np.cross(R[ids[0]] @ spec.q_ij, mu[ids[1]] - pip)
        flex -= (flex @ line) * line
        flex /= np.linalg.norm(flex)
        x, y = (mine - pip) @ line, (mine - pip) @ flex
        mcp = next(j for j in hand.joint_specs if j.child == f"{finger}_proximal")
        proximal = np.linalg.norm(pip - (mu[ids[0]] + R[ids[0]] @ mcp.a_ji))  # MCP to PIP: the palm's points before
        before = (x > max(x.min(initial=0.0) + _BEND_BASE, -proximal)) & (x < 0.0)
        after = (x > _BEND_BASE) & (x < x.max(initial=0.0) - _BEND_TIP)
        if before.sum() < _BEND_MIN_POINTS or after.sum() < _BEND_MIN_POINTS:
            out[finger] = float("nan")
            continue
        out[finger] = math.degrees(math.atan(_robust_line(x[after], y[after])) -
                                   math.atan(_robust_line(x[before], y[before])))
    return out


def model_surface_bends(hand: HandModel, q, intrinsics: Intrinsics, *, fingers=FINGERS) -> dict[str, float]:
    """:func:`surface_bends` of the model's own image at pose q: the hand rendered by this camera
    (:func:`estimation.render.render_depth`, noise-free) and back-projected, for comparison with the real points'.
    A pose that puts part of the hand behind the camera has no image: every finger's bend is NaN."""
    try:
        depth = render_depth(hand, q, intrinsics)
    except ValueError as exc:  # the hand not wholly in front of the camera
        log.warning("no model image to measure bends on: %s", exc)
        return {f: float("nan") for f in fingers}
    return surface_bends(hand, q, backproject(depth, intrinsics), fingers=fingers)
