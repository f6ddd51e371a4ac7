"""How well a pose explains the seen points: their distance to the model's solids, the points backing each segment.

:func:`nearest_surface` matches points to the model's 20 cylinders (which solid, where, its normal, how far);
:func:`surface_distance` is that distance, metres. :func:`segment_support` counts the seen points that back
each segment of a fit and :func:`unseen_segments` names the segments fewer than :data:`MIN_SUPPORT` back.
"""

from __future__ import annotations

import math

import numpy as np

from handkin.model import HandModel

from .intrinsics import Intrinsics
from .segmentation import VIEW_POINTS, HandSegmentation, visible_points

__all__ = [
    "MIN_SUPPORT",
    "SUPPORT_TOLERANCE",
    "nearest_surface",
    "segment_support",
    "surface_distance",
    "unseen_segments",
]


def nearest_surface(hand: HandModel, means: np.ndarray, rotations: np.ndarray, points, *,
                    scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The nearest point of the hand model's surface to each point: which solid, where, its normal, how far.

    The solids are the model's 20 cylinders (:attr:`HandModel.solids`, flat caps) placed by the component frames
    ``means`` / ``rotations`` (:meth:`HandModel.segment_frames`), sized by ``scale`` about each component's centre
    as :class:`~estimation.ecm.ECM` does. A point outside every cylinder is matched to the nearest one (the exact
    distance to their union); a point inside is matched to the cylinder it is deepest in and gets its depth below
    that one's surface, negative (exact when a single cylinder holds it). Written here: it is the cylinders'
    closed-form geometry, which no library used by the project offers. The cylinder is picked by a compiled loop
    over all point-cylinder pairs (:func:`_nearest_solid`); the geometry is then the point's against that one.

    Parameters
    ----------
    hand : HandModel
    means : (16, 3) float, rotations : (16, 3, 3) float
        Component frames, camera frame.
    points : (N, 3) float, metres
    scale : float

    Returns
    -------
    segment : (N,) int
        The segment of the matched solid.
    closest : (N, 3) float
        The nearest surface point.
    normal : (N, 3) float
        The surface's outward unit normal there.
    signed : (N,) float, metres
        Distance to the surface, negative inside.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    solids = hand.placed_solids(means, rotations, scale)
    seg, j, (t, radial, rho, dr, dt, inside, signed) = _match(points, *solids)
    _, radius, half, centre, axis = (a[j] for a in solids)
    u = radial / np.maximum(rho, 1e-12)[:, None]  # radial unit vector
    on_side = inside & (dr >= dt)  # inside, nearer the round side than a cap
    on_cap = inside & ~on_side
    closest = centre + np.clip(t, -half, half)[:, None] * axis + np.minimum(rho, radius)[:, None] * u
    closest = np.where(on_side[:, None], centre + t[:, None] * axis + radius[:, None] * u, closest)
    cap = np.sign(t)[:, None] * axis
    closest = np.where(on_cap[:, None], centre + half[:, None] * cap + radial, closest)
    away = points - closest
    normal = away / np.maximum(np.linalg.norm(away, axis=1), 1e-12)[:, None]
    normal = np.where(on_side[:, None], u, np.where(on_cap[:, None], cap, normal))
    return seg, closest, normal, signed


def _match(points, seg, radius, half, centre, axis):
    """Each point's solid (the one it is deepest in, else the nearest) and its geometry against that solid.

    Returns
    -------
    segment : (N,) int
    j : (N,) int
        The solid's index.
    (t, radial, rho, dr, dt, inside, signed)
        Along the axis from the centre (N,), the radial offset (N, 3), its length (N,), the distances outside the
        round side and outside the caps (N,), inside the solid (N,) bool, and the signed distance to its surface
        (N,), negative inside: the distance outside, the depth below the nearer of side and caps inside.
    """
    j = _nearest_solid(points, radius, half, centre, axis)
    d = points - centre[j]
    a = axis[j]
    t = np.einsum("ni,ni->n", d, a)
    radial = d - t[:, None] * a
    rho = np.linalg.norm(radial, axis=1)
    dr, dt = rho - radius[j], np.abs(t) - half[j]
    inside = (dr <= 0) & (dt <= 0)
    signed = np.where(inside, np.maximum(dr, dt), np.hypot(np.maximum(dr, 0.0), np.maximum(dt, 0.0)))
    return seg[j], j, (t, radial, rho, dr, dt, inside, signed)


def _nearest_solid(points, radius, half, centre, axis) -> np.ndarray:
    """(N,) index of the solid each point is deepest in, or else nearest to: the solid :func:`_match` takes.

    Every point against every solid from their own difference, ``p - c``: along the axis ``t``, the radial
    distance, the depth inside (the deeper of side and caps) or the squared distance outside; the least depth
    inside, else the least squared distance. A compiled loop (:mod:`._kernels`): the whole-array form, (N, S, 3)
    differences and einsums over them, took 20-40 ms for the 15,000 pixels of a hand; this takes about 3.
    """
    from ._kernels import nearest_solid

    return nearest_solid(np.ascontiguousarray(points, dtype=float), radius, half, centre, axis)


def surface_distance(hand: HandModel, q, points) -> np.ndarray:
    """Distance from each point to the surface of the hand model's solids at pose q.

    The solids are the model's 20 cylinders (:attr:`HandModel.solids`, flat caps) placed by
    :meth:`HandModel.segment_frames`. A point outside every cylinder gets its distance to the nearest one (the
    exact distance to their union); a point inside gets its depth below the surface of the cylinder it is
    deepest in (exact when a single cylinder holds it). See :func:`nearest_surface`.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres

    Returns
    -------
    (N,) float, metres
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    mu, R = hand.segment_frames(q)
    return np.abs(_match(points, *hand.placed_solids(mu, R))[2][6])


#: :func:`segment_support`: a visible point within this of the model's surface (metres) supports the segment it
#: lies nearest to.
SUPPORT_TOLERANCE = 0.006
#: :func:`track_depth_sequence` reports a segment as unseen in a frame when fewer of the hand's pixels than this
#: support it: its pose there is the priors' and its neighbours', not the data's.
MIN_SUPPORT = 20


def segment_support(hand: HandModel, q, points, *, tolerance: float = SUPPORT_TOLERANCE) -> np.ndarray:
    """How many of the seen points back each segment of a fit: the points nearest to the segment's solids
    (:func:`nearest_surface`) and within ``tolerance`` of their surface.

    A single view sees one side of the hand; a digit curled behind the palm, the thumb's tip past the real one's
    (the SR305 subject's shorter thumb) or a finger hidden by another has next to no support, and its fitted pose
    says what the priors and its neighbours put there, not what the data show. :func:`track_depth_sequence`
    stores these counts with each frame (``extras["support"]``) and ``handpose track`` names the segments below
    :data:`MIN_SUPPORT`.

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    points : (N, 3) float, metres
        The seen surface, camera frame (:func:`visible_points`, one point a pixel).
    tolerance : float, metres

    Returns
    -------
    (16,) int
        Per segment, in ``hand.segment_names`` order.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3) float metres, got shape {points.shape}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be positive finite metres, got {tolerance!r}")
    from ._kernels import support_counts

    mu, R = hand.segment_frames(hand.validate(q))
    seg, radius, half, centre, axis = hand.placed_solids(mu, R)
    # the match of :func:`nearest_surface` and its signed distance, counted in one compiled pass (:mod:`._kernels`)
    return support_counts(np.ascontiguousarray(points), np.asarray(seg, dtype=np.int64), radius, half, centre, axis,
                          float(tolerance), len(hand.segment_names)).astype(int)


def unseen_segments(hand: HandModel, support) -> list[list[str]]:
    """Per frame of a depth track's ``extras["support"]`` (T, 16), the names of the segments fewer than
    :data:`MIN_SUPPORT` pixels back; none in a frame without a hand (all counts 0: nothing was fitted there)."""
    return [[] if not row.any() else [n for n, c in zip(hand.segment_names, row, strict=True) if c < MIN_SUPPORT]
            for row in np.asarray(support)]


def _surface_error(hand: HandModel, q, segmentation: HandSegmentation, intrinsics: Intrinsics,
                   max_points: int = VIEW_POINTS) -> float:
    """Mean :func:`surface_distance` of the visible hand points (:func:`visible_points`), metres: the same match
    and distances in one compiled pass (:mod:`._kernels` says why)."""
    from ._kernels import surface_distances

    points = np.ascontiguousarray(visible_points(segmentation, intrinsics, max_points), dtype=float)
    mu, R = hand.segment_frames(q)
    _, radius, half, centre, axis = hand.placed_solids(mu, R)
    return float(surface_distances(points, radius, half, centre, axis).mean())
