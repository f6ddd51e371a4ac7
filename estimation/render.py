"""The rendered hand and a depth camera's image of it: the shape behind every synthetic frame.

The rendered hand is deliberately **not** the estimator's model. :class:`HandSurface` builds, from the model's
collision cylinders, 15 finger and thumb *capsules* (a cylinder with hemispherical caps) whose radii are 5 %
smaller than the cylinders' and whose caps reach half a radius past each cylinder end, and replaces the
palm's five cylinders by one *ellipsoid* with the same second moments. The tracker is therefore judged on a
shape it does not share (rounder, thinner fingers, a smooth palm, no carpal cylinder).

:func:`render_depth` ray casts that surface for a single depth camera (analytic capsule / ellipsoid
intersection). Both the synthetic capture rig (:mod:`estimation.rig`, its color, thermal and depth frames) and
the real-data depth path (:func:`estimation.depth.model_surface_bends`, the model's own image at a fitted pose)
use them; this module holds no rig and no real-data code, so each side imports only what it needs.
"""

from __future__ import annotations

import math

import numpy as np

from handkin.model import HandModel

__all__ = [
    "HandSurface",
    "render_depth",
]


def _fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


class HandSurface:
    """The rendered hand: capsules for the digit segments and an ellipsoid for the palm, in component frames.

    Parameters
    ----------
    hand : HandModel
        Gives the segments, their component frames and the collision cylinders the shapes are derived from.
    radius_scale : float
        Capsule radius over cylinder radius (0.95: 5 % thinner than the estimator's model).
    cap_overhang : float
        How far each hemispherical cap reaches past its cylinder's end, in capsule radii (0.5).
    palm_scale : float
        Scale of the second-moment ellipsoid of the palm's cylinders.
    samples : int
        Surface samples per primitive for its image outline (accuracy ``~ 5 / samples`` of a radius).

    Attributes
    ----------
    n_capsules : int
        Capsules come first (indices ``0 .. n_capsules - 1``), the palm ellipsoid is the last primitive.
    segments : (P,) int
        Segment of each primitive.
    """

    def __init__(self, hand: HandModel, *, radius_scale: float = 0.95, cap_overhang: float = 0.5,
                 palm_scale: float = 1.0, samples: int = 400):
        if not 0.0 < radius_scale <= 2.0:
            raise ValueError(f"radius_scale must be in (0, 2], got {radius_scale}")
        if not 0.0 <= cap_overhang <= 1.0:
            raise ValueError(f"cap_overhang must be in [0, 1] radii, got {cap_overhang}")
        if int(samples) != samples or samples < 40:
            raise ValueError(f"samples must be an integer >= 40, got {samples}")
        palm = hand.segment_index("palm")
        seg, a, b, r = [], [], [], []
        palm_solids = []
        for s in hand.solids:
            if s.segment == palm:
                palm_solids.append(s)
                continue
            rad = radius_scale * s.radius
            half = max(s.length / 2.0 - (1.0 - cap_overhang) * rad, 0.0)
            seg.append(s.segment)
            a.append(s.centre - half * s.axis)
            b.append(s.centre + half * s.axis)
            r.append(rad)
        self.n_capsules = len(seg)
        self.cap_a = np.array(a)
        self.cap_b = np.array(b)
        self.cap_r = np.array(r)
        self.ell_centre, self.ell_axes, self.ell_semi = self._palm_ellipsoid(palm_solids, palm_scale)
        self.segments = np.array(seg + [palm], dtype=np.int64)
        self.palm_segment = palm
        # outline samples in component frames, (P, M, 3)
        half_n = int(samples) // 2
        sphere = _fibonacci_sphere(half_n)
        caps = np.concatenate([self.cap_a[:, None] + self.cap_r[:, None, None] * sphere,
                               self.cap_b[:, None] + self.cap_r[:, None, None] * sphere], axis=1)
        ell = self.ell_centre + (_fibonacci_sphere(2 * half_n) * self.ell_semi) @ self.ell_axes.T
        self._outline = np.concatenate([caps, ell[None]], axis=0)

    @staticmethod
    def _palm_ellipsoid(solids, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ellipsoid with the mean and second moments of the union of the palm cylinders (1 mm lattice)."""
        ends = np.concatenate([[s.centre - s.axis * s.length / 2, s.centre + s.axis * s.length / 2] for s in solids])
        rmax = max(s.radius for s in solids)
        lo, hi = ends.min(axis=0) - rmax, ends.max(axis=0) + rmax
        axes = [np.arange(lo[i], hi[i], 0.001) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = np.zeros(len(pts), dtype=bool)
        for s in solids:
            d = pts - s.centre
            t = d @ s.axis
            radial2 = np.einsum("ij,ij->i", d, d) - t * t
            inside |= (np.abs(t) <= s.length / 2) & (radial2 <= s.radius**2)
        pts = pts[inside]
        centre = pts.mean(axis=0)
        lam, vec = np.linalg.eigh(np.cov(pts.T))
        if np.linalg.det(vec) < 0:
            vec[:, 0] = -vec[:, 0]
        return centre, vec, scale * np.sqrt(5.0 * lam)  # a uniform solid ellipsoid has variance a^2 / 5

    @property
    def n_primitives(self) -> int:
        return self.n_capsules + 1

    def placed(self, hand: HandModel, q) -> dict[str, np.ndarray]:
        """World placement of every primitive at pose ``q``.

        Returns
        -------
        dict with ``cap_a``, ``cap_b`` (C, 3) capsule axis ends, metres; ``cap_r`` (C,); ``ell_centre`` (3,),
        ``ell_axes`` (3, 3) columns, ``ell_semi`` (3,); ``outline`` (P, M, 3) surface samples; ``centres``
        (P, 3) primitive centres.
        """
        mu, R = hand.segment_frames(q)
        s = self.segments
        cs = s[: self.n_capsules]
        cap_a = mu[cs] + np.einsum("cij,cj->ci", R[cs], self.cap_a)
        cap_b = mu[cs] + np.einsum("cij,cj->ci", R[cs], self.cap_b)
        p = self.palm_segment
        ell_centre = mu[p] + R[p] @ self.ell_centre
        ell_axes = R[p] @ self.ell_axes
        outline = mu[s][:, None] + np.einsum("pij,pmj->pmi", R[s], self._outline)
        centres = np.concatenate([(cap_a + cap_b) / 2, ell_centre[None]])
        return {"cap_a": cap_a, "cap_b": cap_b, "cap_r": self.cap_r, "ell_centre": ell_centre,
                "ell_axes": ell_axes, "ell_semi": self.ell_semi, "outline": outline, "centres": centres}

    def contains(self, hand: HandModel, q, points) -> np.ndarray:
        """Whether world points (N, 3) metres are inside the rendered solid at pose ``q``, (N,) bool."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pl = self.placed(hand, q)
        local = (pts - pl["ell_centre"]) @ pl["ell_axes"] / pl["ell_semi"]
        inside = np.einsum("ij,ij->i", local, local) <= 1.0
        for a, b, r in zip(pl["cap_a"], pl["cap_b"], pl["cap_r"], strict=True):
            ba = b - a
            h = np.clip((pts - a) @ ba / max(ba @ ba, 1e-18), 0.0, 1.0)
            d = pts - a - h[:, None] * ba
            inside |= np.einsum("ij,ij->i", d, d) <= r * r
        return inside

    def volume_grid(self, hand: HandModel, q, origin, shape, voxel_size: float) -> np.ndarray:
        """The rendered solid voxelised on a lattice (voxel centre inside), (X, Y, Z) bool.

        ``origin`` (3,) is the centre of voxel (0, 0, 0), as :class:`~estimation.carving.VoxelCarver` uses.
        """
        origin = np.asarray(origin, dtype=np.float64)
        shape = tuple(int(s) for s in shape)
        outline = self.placed(hand, q)["outline"].reshape(-1, 3)
        lo = np.clip(np.floor((outline.min(axis=0) - origin) / voxel_size).astype(int) - 1, 0, None)
        hi = np.minimum(np.ceil((outline.max(axis=0) - origin) / voxel_size).astype(int) + 2, shape)
        grid = np.zeros(shape, dtype=bool)
        if np.any(hi <= lo):
            return grid
        idx = np.stack(np.meshgrid(*[np.arange(lo[i], hi[i]) for i in range(3)], indexing="ij"), axis=-1)
        centres = origin + voxel_size * idx.reshape(-1, 3)
        grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = self.contains(hand, q, centres).reshape(idx.shape[:3])
        return grid


def _ray_capsules(o, d, a, b, r) -> tuple[np.ndarray, np.ndarray]:
    """First hit ``t`` (N,) (NaN on a miss) and unit normals (N, 3) of rays ``o + t d`` with capsules (per ray)."""
    ba = b - a
    oa = o - a
    baba = np.einsum("ij,ij->i", ba, ba)
    bard = np.einsum("ij,ij->i", ba, d)
    baoa = np.einsum("ij,ij->i", ba, oa)
    rdoa = np.einsum("ij,ij->i", d, oa)
    oaoa = np.einsum("ij,ij->i", oa, oa)
    A = baba - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - r * r * baba
    h = B * B - A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-B - np.sqrt(h)) / A
        y = baoa + t * bard
        body = (h >= 0) & (A > 1e-18) & (y > 0) & (y < baba)
        # caps: the sphere at the nearer end
        oc = np.where((y <= 0)[:, None] | ~np.isfinite(y)[:, None], oa, o - b)
        bb = np.einsum("ij,ij->i", d, oc)
        cc = np.einsum("ij,ij->i", oc, oc) - r * r
        hc = bb * bb - cc
        tc = -bb - np.sqrt(hc)
    t = np.where(body, t, np.where(hc >= 0, tc, np.nan))
    p = o + t[:, None] * d
    hh = np.clip(np.einsum("ij,ij->i", p - a, ba) / np.maximum(baba, 1e-18), 0.0, 1.0)
    n = p - a - hh[:, None] * ba
    return t, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _ray_ellipsoid(o, d, centre, axes, semi) -> tuple[np.ndarray, np.ndarray]:
    """First hit ``t`` (N,) and unit normals (N, 3) of rays with one ellipsoid."""
    ol = (o - centre) @ axes / semi
    dl = d @ axes / semi
    aa = np.einsum("ij,ij->i", dl, dl)
    bb = np.einsum("ij,ij->i", ol, dl)
    cc = np.einsum("ij,ij->i", ol, ol) - 1.0
    with np.errstate(invalid="ignore"):
        t = (-bb - np.sqrt(bb * bb - aa * cc)) / aa
    pl = ol + t[:, None] * dl
    n = (pl / semi) @ axes.T
    return t, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render_depth(hand: HandModel, q, intrinsics, *, surface: HandSurface | None = None, noise: float = 0.0,
                 rng: np.random.Generator | None = None) -> np.ndarray:
    """A single depth camera's image of the rendered hand (:class:`HandSurface`), for ground truth on the depth
    path (:mod:`estimation.depth`).

    The camera sits at the origin of the world frame looking along +z (OpenCV's convention, the frame the depth
    module works in); ``q`` places the hand in that frame. Every pixel of the primitives' image bounding box is
    ray cast against the capsules and the palm ellipsoid (the nearest hit wins); the image holds the hit's z in
    the intrinsics' depth units, 0 where no primitive is hit. Pinhole only (distortion is ignored).

    Parameters
    ----------
    hand : HandModel
    q : (nq,) float
    intrinsics : estimation.depth.Intrinsics
    surface : HandSurface, optional
        Default ``HandSurface(hand)`` (capsules 5 % thinner than the model's cylinders, an ellipsoid palm).
    noise : float, metres
        Standard deviation of Gaussian depth noise per pixel.
    rng : numpy.random.Generator, optional
        For the noise.

    Returns
    -------
    (H, W) uint16
    """
    surf = surface or HandSurface(hand)
    pl = surf.placed(hand, q)
    outline = pl["outline"].reshape(-1, 3)
    if np.any(outline[:, 2] <= 0.01):
        raise ValueError("the hand must lie in front of the camera (z > 1 cm everywhere)")
    K = intrinsics.camera_matrix
    uv = (outline[:, :2] / outline[:, 2:3]) * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    w, h = intrinsics.width, intrinsics.height
    u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 1, 0, [w, h])
    u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 2, 0, [w, h])
    depth = np.zeros((h, w), dtype=np.uint16)
    if u1 <= u0 or v1 <= v0:
        return depth
    vv, uu = np.mgrid[v0:v1, u0:u1]
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(uu.shape)], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.zeros_like(d)
    t_best = np.full(len(d), np.inf)
    for a, b, r in zip(pl["cap_a"], pl["cap_b"], pl["cap_r"], strict=True):
        n = len(d)
        t, _ = _ray_capsules(o, d, np.broadcast_to(a, (n, 3)), np.broadcast_to(b, (n, 3)), np.full(n, r))
        t_best = np.fmin(t_best, np.where(t > 0, t, np.inf))
    t, _ = _ray_ellipsoid(o, d, pl["ell_centre"], pl["ell_axes"], pl["ell_semi"])
    t_best = np.fmin(t_best, np.where(t > 0, t, np.inf))
    z = t_best * d[:, 2]
    hit = np.isfinite(z)
    if noise > 0:
        z[hit] += noise * (rng or np.random.default_rng()).normal(size=int(hit.sum()))
    raw = np.where(hit, np.round(z / intrinsics.depth_scale), 0.0)
    depth[v0:v1, u0:u1] = np.clip(raw, 0, 65535).astype(np.uint16).reshape(uu.shape)
    return depth
