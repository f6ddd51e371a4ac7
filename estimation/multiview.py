"""The calibrated cameras' silhouettes in a voxel fit: what the images say beyond their visual hull.

The visual hull of a few views holds phantom volume: where fingers curl together, a region that every camera sees
inside its silhouette but that no finger fills. The mixture fitted to the hull's voxels may put a finger there, and
the hull cannot object: every point of it projects inside every silhouette. The silhouettes still can. A finger
placed in phantom volume leaves the pixels where the real finger is uncovered in the views that see it apart
from the others. :class:`SilhouetteView` gives :class:`estimation.ecm.ECM`'s joint-space M-step the two
silhouette terms of articulated ICP (Tagliasacchi et al. 2015, "Robust articulated-ICP for real-time hand
tracking", SGP; their 2D term, here for several calibrated cameras):

* **model to data**: every point on the model's axes, moved ``inset`` of its radius across the viewing ray,
  must project inside each camera's silhouette; a point outside costs ``(d / sigma)^2 / 2`` for the metric
  distance ``d`` (pixels from the silhouette's signed distance transform, times depth over focal length);
* **data to model**: the ray through every sampled silhouette pixel must meet the model; a ray that misses it
  costs ``ray_weight (d / sigma)^2 / 2`` for its distance ``d`` from the nearest solid's surface. The estimator
  matches the rays to the model at each E-step (:meth:`SilhouetteView.correspondences`) and holds the matches
  through the M-step, as ICP does.

Both turn from quadratic to linear beyond ``robust`` sigmas (Huber). A camera without a silhouette (dropped out
of the frame, or the hand out of its view) adds nothing. Projection and its Jacobian are OpenCV's
(:func:`cv2.projectPoints`, with the cameras' distortion); the distance transforms OpenCV's; the penalties and the
ray-to-solid distances are written here, no library provides them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from estimation.cameras import Camera, CameraRig
from handkin.model import HandModel

__all__ = [
    "RAY_WEIGHT",
    "SilhouetteView",
    "signed_distance",
]

#: Weight of the data-to-model (ray) term against the model-to-data term at the same sigma.
RAY_WEIGHT = 1.0
_PAD = 24  # pixels of signed distance kept around each silhouette's bounding box


def signed_distance(window: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mask's signed distance transform and its gradient, by OpenCV.

    Parameters
    ----------
    window : (h, w) uint8, non-zero inside the silhouette

    Returns
    -------
    sdf : (h, w) float32, pixels: positive outside, negative inside, half a pixel either side of the outline (the
        boundary between an inside and an outside pixel centre; -0.5 at an inside pixel with an outside one among
        its four neighbours)
    d_du, d_dv : (h, w) float32, its derivatives along the columns and the rows (Sobel), per pixel
    """
    outside = cv2.distanceTransform(1 - window, cv2.DIST_L2, 5)
    inside = cv2.distanceTransform(window, cv2.DIST_L2, 5)
    sdf = outside - np.float32(0.5)
    np.subtract(np.float32(0.5), inside, out=sdf, where=window.view(bool))
    return (sdf, cv2.Sobel(sdf, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
            cv2.Sobel(sdf, cv2.CV_32F, 0, 1, ksize=3, scale=0.125))


class _CameraSilhouette:
    """One camera's signed distance transform (pixels, positive outside) on a window around its silhouette."""

    def __init__(self, camera: Camera, mask: np.ndarray, ray_pixels: int, rows: np.ndarray):
        h, w = camera.shape
        cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
        self.r0, self.r1 = max(int(rows[0]) - _PAD, 0), min(int(rows[-1]) + _PAD + 1, h)
        self.c0, self.c1 = max(int(cols[0]) - _PAD, 0), min(int(cols[-1]) + _PAD + 1, w)
        win = np.ascontiguousarray(mask[self.r0:self.r1, self.c0:self.c1], dtype=np.uint8)
        self.sdf, self.d_du, self.d_dv = signed_distance(win)
        self.camera = camera
        self.rvec = camera.rvec
        self.K = np.asarray(camera.K)
        self.dist = np.asarray(camera.dist) if len(camera.dist) else np.zeros(5)
        self.f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        self.centre = camera.center
        # the rays of an even sample of the silhouette's pixels, at most about ``ray_pixels`` of them
        stride = max(1, int(math.ceil(math.sqrt(np.count_nonzero(win) / max(ray_pixels, 1)))))
        half = stride // 2
        vv, uu = np.nonzero(win[half::stride, half::stride])  # the pixels at (half, half) modulo the stride
        pix = np.stack([uu * stride + (half + self.c0), vv * stride + (half + self.r0)], axis=1).astype(np.float64)
        _, d = camera.pixel_to_ray(pix)
        self.ray_dirs = d[np.all(np.isfinite(d), axis=1)]

    def residuals(self, points: np.ndarray, radii: np.ndarray, inset: float):
        """Signed pixel distance (n,) of the points pushed ``inset`` radii toward the outline, metres per pixel
        (n,), and d(pixel distance)/d(point) (n, 3)."""
        pc = points @ self.camera.R.T + self.camera.t
        z = np.maximum(pc[:, 2], 1e-3)
        uv, jac = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        uv = uv.reshape(-1, 2)
        duv_dp = jac[:, 3:6].reshape(-1, 2, 3) @ self.camera.R  # d pixel / d world point
        u = uv[:, 0] - self.c0
        v = uv[:, 1] - self.r0
        hw, ww = self.sdf.shape
        uc = np.clip(u, 0.0, ww - 1.0)
        vc = np.clip(v, 0.0, hw - 1.0)
        beyond = np.hypot(u - uc, v - vc)  # outside the window the distance grows away from it
        # bilinear interpolation, so that the residual is continuous in the point (not constant over a pixel)
        i0 = np.minimum(uc.astype(np.intp), ww - 2)
        j0 = np.minimum(vc.astype(np.intp), hw - 2)
        fu, fv = uc - i0, vc - j0
        w00, w01, w10, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv

        def sample(a):
            return (w00 * a[j0, i0] + w01 * a[j0, i0 + 1] + w10 * a[j0 + 1, i0] + w11 * a[j0 + 1, i0 + 1])

        metres_per_px = z / self.f
        d_px = sample(self.sdf) + beyond + inset * radii / metres_per_px
        grad = np.stack([sample(self.d_du), sample(self.d_dv)], axis=1)
        far = beyond > 0
        if np.any(far):
            away = np.stack([u - uc, v - vc], axis=1)[far]
            grad[far] = away / np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        return d_px, metres_per_px, np.einsum("na,nab->nb", grad, duv_dp)


class SilhouetteView:
    """The silhouettes of calibrated cameras as model-to-data and data-to-model terms of a voxel fit.

    Parameters
    ----------
    rig : CameraRig or sequence of Camera
        The cameras, world frame (the voxels' frame).
    masks : sequence of (H, W) bool or None
        One silhouette per camera, in rig order; None (or an empty mask) for a camera without one this frame.
    sigma : float, metres
        Spread of both penalties.
    inset : float
        The model-to-data term tests each axis point moved this fraction of its solid's radius across the
        viewing ray (1: the solid's whole projected width inside the silhouette; less allows for a model
        thicker than the hand and silhouettes a fraction of a pixel thin).
    robust : float
        Huber threshold in sigmas.
    ray_weight : float
        Weight of the data-to-model term; 0 turns it off.
    rays_per_camera : int
        About how many silhouette pixels per camera are cast as rays.

    Attributes
    ----------
    cameras : tuple of int
        The cameras (rig indices) with a silhouette this frame.
    points : (M, 3) float or None
        The rays' points nearest the model at the last :meth:`correspondences` (what :meth:`point_residuals`
        holds on the model); None without rays.
    """

    def __init__(self, rig: CameraRig | Sequence[Camera], masks: Sequence, *, sigma: float = 0.003,
                 inset: float = 0.5, robust: float = 3.0, ray_weight: float = RAY_WEIGHT,
                 rays_per_camera: int = 150):
        cams = tuple(rig)
        if len(masks) != len(cams):
            raise ValueError(f"need one mask (or None) per camera: {len(cams)} cameras, got {len(masks)} masks")
        if not (sigma > 0 and robust > 0 and 0.0 <= inset <= 1.0):
            raise ValueError(f"sigma and robust must be > 0 and inset in [0, 1], got {sigma!r}, {robust!r}, "
                             f"{inset!r}")
        if not (math.isfinite(ray_weight) and ray_weight >= 0):
            raise ValueError(f"ray_weight must be finite and >= 0, got {ray_weight!r}")
        self.sigma, self.inset, self.robust, self.ray_weight = float(sigma), float(inset), float(robust), \
            float(ray_weight)
        self._views: list[_CameraSilhouette] = []
        used = []
        for c, (cam, mask) in enumerate(zip(cams, masks, strict=True)):
            if mask is None:
                continue
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != cam.shape:
                raise ValueError(f"mask {c} must be the camera's {cam.shape}, got {mask.shape}")
            rows = np.flatnonzero(mask.any(axis=1))
            if rows.size == 0:
                continue
            self._views.append(_CameraSilhouette(cam, mask, int(rays_per_camera) if ray_weight > 0 else 0, rows))
            used.append(c)
        self.cameras = tuple(used)
        self._pack()
        origins, dirs = [], []
        if self.ray_weight > 0:
            for v in self._views:
                origins.append(np.broadcast_to(v.centre, v.ray_dirs.shape))
                dirs.append(v.ray_dirs)
        self._ray_o = np.concatenate(origins) if origins else np.zeros((0, 3))
        self._ray_d = np.concatenate(dirs) if dirs else np.zeros((0, 3))
        self.points = self._ray_o.copy() if len(self._ray_o) else None
        self._best = np.zeros(len(self._ray_o), dtype=np.int64)

    def _pack(self) -> None:
        """Every camera's window in one flat array each, for :func:`._multiview_kernels.silhouette_residuals`."""
        views = self._views
        self._compiled = bool(views) and all(len(v.dist) <= 12 or not np.any(v.dist[12:]) for v in views)
        if not self._compiled:
            return
        sizes = [v.sdf.size for v in views]
        self._base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._flat = [np.concatenate([getattr(v, name).ravel() for v in views]) for name in ("sdf", "d_du", "d_dv")]
        self._window = np.array([[v.r0, v.c0, v.sdf.shape[0], v.sdf.shape[1]] for v in views], dtype=np.int64)
        self._rot = np.array([v.camera.R for v in views])
        self._trans = np.array([v.camera.t for v in views])
        self._intr = np.array([[v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]] for v in views])
        dist = np.zeros((len(views), 14))
        for i, v in enumerate(views):
            dist[i, :len(v.dist)] = v.dist
        self._dist = dist

    @property
    def n_rays(self) -> int:
        return len(self._ray_o)

    def residuals(self, points: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model-to-data term at points on the model's axes.

        Parameters
        ----------
        points : (n, 3) float, metres, world frame
        radii : (n,) float, metres, the radius of each point's solid

        Returns
        -------
        r : (n, C) float, one residual per camera with a silhouette (0 inside it)
        G : (n, C, 3) float, d r / d point, per metre
        """
        points = np.asarray(points, dtype=float)
        n = len(points)
        r = np.zeros((n, len(self._views)))
        G = np.zeros((n, len(self._views), 3))
        if self._compiled:  # one compiled pass (:mod:`estimation._multiview_kernels` says why)
            from ._multiview_kernels import silhouette_residuals

            silhouette_residuals(np.ascontiguousarray(points), np.ascontiguousarray(radii, dtype=float), self._rot,
                                 self._trans, self._intr, self._dist, *self._flat, self._base, self._window,
                                 self.inset, self.sigma, self.robust, r, G)
            return r, G
        for c, view in enumerate(self._views):
            d_px, mpp, grad = view.residuals(points, radii, self.inset)
            off = d_px > 0
            r[off, c] = d_px[off] * mpp[off] / self.sigma
            G[off, c] = grad[off] * (mpp[off, None] / self.sigma)
        return _huber(r, G, self.robust)

    def correspondences(self, hand: HandModel, means: np.ndarray, rotations: np.ndarray, scale: float = 1.0):
        """Match every ray to the model at these component frames: its nearest solid and the point of that
        solid's surface nearest to it; the ray's point nearest the solid becomes :attr:`points`.

        Returns
        -------
        (segment (K,), matched surface point (K, 3) and normal (K, 3) in the segment's component frame, unscaled)
        of the K rays that miss the model, or None without rays. A ray that passes through the model is
        explained and left out until the next match (its residual would be 0). The ray-to-solid distances are
        one compiled loop over the ray-solid pairs (:mod:`estimation._multiview_kernels`).
        """
        if self.points is None:
            return None
        from ._multiview_kernels import match_rays, nearest_solids

        seg_s, radius, half, centre, axis = hand.placed_solids(means, rotations, scale)
        o, d = self._ray_o, self._ray_d
        m = len(o)
        best = self._best  # each ray's last match, tried first (the model moves little between matches)
        xb, pb, gb = np.empty((m, 3)), np.empty((m, 3)), np.empty(m)
        nearest_solids(o, d, np.ascontiguousarray(centre - half[:, None] * axis),
                       np.ascontiguousarray(2.0 * half[:, None] * axis), np.ascontiguousarray(radius), best, xb, pb, gb)
        # a ray through the model is explained and costs nothing: only the others are matched
        seg, local, normal, points = np.empty(m, dtype=np.int64), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
        k = match_rays(best, xb, pb, gb, np.ascontiguousarray(radius), np.asarray(seg_s, dtype=np.int64),
                       np.ascontiguousarray(rotations), np.ascontiguousarray(means), float(scale), seg, local, normal,
                       points)
        self.points = points[:k]
        return seg[:k], local[:k], normal[:k]

    def point_residuals(self, closest: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The data-to-model term: each ray's point (:attr:`points`) on its matched solid's surface, point to
        plane, ``sqrt(ray_weight) normal . (point - closest) / sigma``, Huber beyond ``robust``.

        Returns
        -------
        r : (M,) float
        G : (M, 3) float, d r / d closest (the normal held fixed)
        """
        from ._multiview_kernels import point_plane  # compiled: its NumPy form is some ten small operations

        gain = math.sqrt(self.ray_weight) / self.sigma
        r, G = np.empty(len(closest)), np.empty((len(closest), 3))
        point_plane(self.points, np.ascontiguousarray(closest, dtype=float), np.ascontiguousarray(normal, dtype=float),
                    gain, self.robust, r, G)
        return r, G


def _huber(r: np.ndarray, G: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber residuals in place: ``r -> sign(r) sqrt(2 c |r| - c^2)`` beyond ``c`` (a cost linear in ``|r|``), the
    gradient rows (last axis 3) scaled by ``c / |r_new|``."""
    big = np.abs(r) > c
    r_big = np.sign(r[big]) * np.sqrt(2.0 * c * np.abs(r[big]) - c * c)
    G[big] *= (c / np.abs(r_big))[:, None]
    r[big] = r_big
    return r, G
