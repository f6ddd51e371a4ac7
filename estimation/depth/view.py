"""The camera's view in a depth fit: free space in front of the seen surface, the silhouette, the surface points.

:class:`DepthView` gives :class:`estimation.ecm.ECM` the model-to-data terms of one depth camera (and, when
asked, its data-to-model point term); ``free_space=True``, the default of
:func:`~estimation.depth.track_depth_sequence`, fits each frame with it.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from handkin.model import HandModel

from .exceptions import DepthError
from .intrinsics import Intrinsics
from .parts import _closed
from .segmentation import VIEW_POINTS, HandSegmentation, _bounds, _segmentation_depth, visible_points
from .surface import nearest_surface

__all__ = [
    "POINT_WEIGHT",
    "DepthView",
]


#: Weight of :class:`DepthView`'s data-to-model term (each visible point on the model's surface), against its
#: free-space and silhouette terms at the same sigma, in every fit of a frame. Off by default: it helps a palm
#: facing the camera and hurts a back facing it (where curled fingers are hidden), and a frame takes 1.6-1.9 times
#: as long; :data:`SURFACE_REFINE` takes most of the gain.
POINT_WEIGHT = 0.0
#: Pixels around the hand's bounding box over which :class:`DepthView` keeps its maps (the distance transform
#: of the hand's pixels, the observed depth): 4 cm at half a metre, more than a fit between frames moves a
#: segment past the hand's edge.
_VIEW_MARGIN = 48


class DepthView:
    """What one depth camera says about where the hand is *not*: the model-to-data terms of a depth fit.

    The voxels (:func:`depth_to_voxels`) tell the estimator where the hand is; the mixture is blind to the empty
    space around them. One view leaves that space open in front of the surface: a finger bent toward the camera,
    or lying beside the hand's pixels, explains nearly the same voxels as the straight finger it is, and stray
    points in front of the surface pull it there. The camera has seen through that space, so a model there
    contradicts the data. This class turns that into penalties on points along the model's axes,
    the two model-to-data terms of articulated ICP on depth data (Tagliasacchi et al. 2015, "Robust
    articulated-ICP for real-time hand tracking", SGP; their 2D silhouette term and a free-space form of their
    depth term):

    * **free space**: a segment whose front (its axis point moved a radius toward the camera) lies more than
      ``margin`` in front of the observed depth at its pixel costs ``(violation / sigma)^2 / 2``;
    * **silhouette**: an axis point that projects outside the hand's pixels costs ``(d / sigma)^2 / 2`` for its
      metric distance ``d`` to the nearest hand pixel (distance transform x depth / focal length);
    * **surface points** (data-to-model, with ``points``): each visible point of the hand costs
      ``point_weight (d / sigma)^2 / 2`` for its distance ``d`` to the model's surface along the normal at its
      nearest surface point (:meth:`point_residuals`, point-to-plane ICP), on the surfaces that face the camera
      (:meth:`correspondences`). The voxels stand in for this term, but their back side is a guess (the chord
      fill); this one holds the model to what the camera saw. The estimator matches the points to the model in
      its E-step and holds the matches through the M-step. Off by default (:data:`POINT_WEIGHT`, its figures).

    A segment *behind* the observed surface is occluded, not wrong, and costs nothing. Both costs turn from
    quadratic to linear beyond ``robust`` sigmas (Huber), so that one segment far off, at a start pose or over a
    wrong depth reading, does not outweigh the rest of the fit. The hand's pixels (:meth:`from_segmentation`)
    are the hand with the forearm near it: the blob's pixels within ``band`` of the hand's depths, without the
    body behind; they are closed over 5 pixels so that sensor holes inside the hand do not count as free space.
    Projection and its Jacobian are OpenCV's (:func:`cv2.projectPoints`, with the camera's distortion); the
    penalties themselves are written here, no library provides them.

    :class:`estimation.ecm.ECM` adds these residuals to its joint-space M-step (``fit(..., view=...)``) and
    reports their cost as ``FitResult.view_cost``; :func:`initial_pose_from_depth` ranks its candidates by
    log-likelihood minus that cost. :func:`track_depth_sequence` uses it by default (``free_space``): on rendered
    frames it helps most where the back of the hand faces the camera.

    Parameters
    ----------
    depth : (H, W) float, metres
        The frame's depth, 0 = no data.
    mask : (H, W) bool
        The hand's pixels (with the forearm).
    intrinsics : Intrinsics
    sigma : float, metres
        Spread of both penalties.
    margin : float, metres
        Free-space tolerance (sensor noise, the model's round sections against a real finger's flatter ones).
    robust : float
        Huber threshold in sigmas.
    points : (N, 3) float, metres, optional
        The hand's visible surface points (camera frame) for the data-to-model term, see :meth:`point_residuals`;
        :meth:`from_segmentation` gives those of the hand's pixels, without the forearm.
    point_weight : float
        That term's weight, relative to the others at the same ``sigma``; 0 turns it off.
    """

    def __init__(self, depth: np.ndarray, mask: np.ndarray, intrinsics: Intrinsics, *, sigma: float = 0.003,
                 margin: float = 0.004, robust: float = 3.0, points: np.ndarray | None = None,
                 point_weight: float = POINT_WEIGHT):
        depth = np.asarray(depth, dtype=float)
        mask = np.asarray(mask, dtype=bool)
        if depth.shape != (intrinsics.height, intrinsics.width) or mask.shape != depth.shape:
            raise DepthError(f"depth {depth.shape} and mask {mask.shape} must both be the intrinsics' "
                             f"{(intrinsics.height, intrinsics.width)}")
        self._configure(intrinsics, sigma, margin, robust, points, point_weight)
        self._set_maps(depth, _closed(mask).astype(bool), (0, 0))

    def _configure(self, intrinsics, sigma, margin, robust, points, point_weight) -> None:
        if not (sigma > 0 and margin >= 0 and robust > 0):
            raise ValueError(f"sigma and robust must be > 0 and margin >= 0, got {sigma!r}, {robust!r}, {margin!r}")
        self.intrinsics, self.sigma, self.margin, self.robust = intrinsics, float(sigma), float(margin), float(robust)
        self._set_points(points, point_weight)
        self._K = intrinsics.camera_matrix
        self._dist = np.zeros(5) if intrinsics.distortion is None else np.array(intrinsics.distortion)
        self._f = 0.5 * (intrinsics.fx + intrinsics.fy)

    def _set_maps(self, depth: np.ndarray, hand: np.ndarray, origin: tuple[int, int]) -> None:
        """The maps of the hand's pixels (closed): ``hand`` is a window of the image, its first pixel at ``origin``
        (row, column), that holds all of them; ``depth`` is the whole image's (metres).

        The maps are kept over the hand's window (its pixels' bounding box and :data:`_VIEW_MARGIN` around it),
        not the whole image: the distance transform and its derivatives over a 640 x 480 image cost about 10 ms
        a frame, over the hand's window 1-2. A point projecting outside the window is at least the margin from
        every hand pixel; its distance is the window's edge pixel's plus the way to it (the whole image's edge is
        treated the same way)."""
        import cv2

        rows, cols = slice(0, depth.shape[0]), slice(0, depth.shape[1])
        if hand.any():
            top, left, bottom, right = _bounds(hand)
            rows = slice(max(origin[0] + top - _VIEW_MARGIN, 0), min(origin[0] + bottom + 1 + _VIEW_MARGIN,
                                                                     depth.shape[0]))
            cols = slice(max(origin[1] + left - _VIEW_MARGIN, 0), min(origin[1] + right + 1 + _VIEW_MARGIN,
                                                                      depth.shape[1]))
        window = np.zeros((rows.stop - rows.start, cols.stop - cols.start), dtype=bool)
        # the part of ``hand`` that overlaps the window, copied in (the rest of ``hand`` is empty)
        r = slice(max(rows.start, origin[0]), min(rows.stop, origin[0] + hand.shape[0]))
        c = slice(max(cols.start, origin[1]), min(cols.stop, origin[1] + hand.shape[1]))
        window[r.start - rows.start:r.stop - rows.start, c.start - cols.start:c.stop - cols.start] = \
            hand[r.start - origin[0]:r.stop - origin[0], c.start - origin[1]:c.stop - origin[1]]
        depth = depth[rows, cols]
        self._origin = (rows.start, cols.start)
        self._front = np.where(window & (depth > 0), depth, np.inf)  # observed depth of the hand's pixels
        self._dt = cv2.distanceTransform((~window).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
        # the central differences (Sobel / 8); the scale applied inside the filter, exact as a power of 2
        self._dt_du = cv2.Sobel(self._dt, cv2.CV_64F, 1, 0, ksize=3, scale=0.125)
        self._dt_dv = cv2.Sobel(self._dt, cv2.CV_64F, 0, 1, ksize=3, scale=0.125)

    @classmethod
    def from_segmentation(cls, segmentation: HandSegmentation, intrinsics: Intrinsics, *, band: float = 0.05,
                          max_points: int = VIEW_POINTS, sigma: float = 0.003, margin: float = 0.004,
                          robust: float = 3.0, points: np.ndarray | None = None,
                          point_weight: float = POINT_WEIGHT) -> DepthView:
        """The view of a segmented frame (:func:`segment_hand` keeps the frame's depth for this): the hand's
        pixels and those of its blob within ``band`` metres of the hand's depth range (the forearm near the
        wrist, not the body the arm leads to); for the data-to-model term, at most ``max_points`` of the hand's
        own surface points (the forearm's left out: the model has none), evenly taken in pixel order (unless
        ``points`` are given). The other parameters are the class's."""
        z = _segmentation_depth(segmentation)
        seen = np.asarray(segmentation.mask, dtype=bool)
        if z.shape != (intrinsics.height, intrinsics.width) or seen.shape != z.shape:
            raise DepthError(f"the segmentation's depth {z.shape} and mask {seen.shape} must both be the "
                             f"intrinsics' {(intrinsics.height, intrinsics.width)}")
        if points is None and point_weight > 0:
            points = visible_points(segmentation, intrinsics, max_points)
        view = cls.__new__(cls)
        view._configure(intrinsics, sigma, margin, robust, points, point_weight)
        if not seen.any():
            view._set_maps(z, seen, (0, 0))
            return view
        # All in a window of the blob and the hand, 6 pixels around them: the 5 x 5 closing then meets the same
        # zeros there as in the whole image (its dilation reaches 2 pixels, its erosion 2 more), so the maps are
        # the whole image's, at a fraction of the cost of whole-image masks.
        top, left, bottom, right = _bounds(seen | segmentation.blob)
        rows = slice(max(top - 6, 0), min(bottom + 7, z.shape[0]))
        cols = slice(max(left - 6, 0), min(right + 7, z.shape[1]))
        zw, seen_w = z[rows, cols], seen[rows, cols]
        near, far = np.percentile(zw[seen_w], [1, 99])
        mask = seen_w | (segmentation.blob[rows, cols] & (zw > near - band) & (zw < far + band))
        view._set_maps(z, _closed(mask).astype(bool), (rows.start, cols.start))
        return view

    def _set_points(self, points, point_weight: float) -> None:
        if not (math.isfinite(point_weight) and point_weight >= 0):
            raise ValueError(f"point_weight must be finite and >= 0, got {point_weight!r}")
        self.point_weight = float(point_weight)
        self.points = None  # None: no data-to-model term
        if points is not None:
            points = np.asarray(points, dtype=float)
            if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
                raise DepthError(f"the view's points must be finite (N, 3) metres, got shape {points.shape}")
            if self.point_weight > 0 and len(points):
                self.points = points

    def with_points(self, points: np.ndarray | None, point_weight: float) -> DepthView:
        """A copy of this view with its data-to-model term set to these points and weight; the free space and
        silhouette (the distance transform) are shared, not computed again."""
        view = copy.copy(self)
        view._set_points(points, point_weight)
        return view

    def residuals(self, points: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The penalties' residuals at axis points of the model and their gradients.

        Parameters
        ----------
        points : (n, 3) float, metres
            Points on the model's axes, camera frame.
        radii : (n,) float, metres
            The radius of the solid each point is on.

        Returns
        -------
        r : (n, 2) float
            Per point, the free-space and the silhouette residual (0 where there is no violation); the cost is
            ``r.ravel() @ r.ravel() / 2``.
        G : (n, 2, 3) float
            d r / d point, per metre.
        """
        import cv2

        from ._kernels import view_terms

        points = np.ascontiguousarray(points, dtype=float)
        ahead = points[:, 2] > 1e-3
        if not ahead.any():
            return np.zeros((len(points), 2)), np.zeros((len(points), 2, 3))
        uv, jac = cv2.projectPoints(points[ahead].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self._K, self._dist)
        duv_dP = np.ascontiguousarray(jac[:, 3:6].reshape(-1, 2, 3))  # d pixel / d tvec = d pixel / d point
        # the penalties point by point, compiled (:mod:`._kernels` says why)
        return view_terms(points, np.ascontiguousarray(radii, dtype=float), uv.reshape(-1, 2), duv_dP, self._front,
                          self._dt, self._dt_du, self._dt_dv, self._origin[0], self._origin[1], self.margin,
                          self.sigma, self._f, self.robust)

    def correspondences(self, hand: HandModel, means: np.ndarray, rotations: np.ndarray,
                        scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Match each of the view's :attr:`points` to the model's surface (:func:`nearest_surface`) at the given
        component frames: (segment (N,), the matched point and the surface normal there in that segment's
        component frame, unscaled, (N, 3) each); None without points. The estimator calls this in its E-step
        and holds the matches through the M-step, as ICP does.

        The camera sees only surfaces that face it. A point whose nearest surface faces away (a point deep inside
        the model, matched to its back) gets a zero normal, so no residual: pulling the model's back onto it
        would move the model toward the camera, the wrong way. The free-space term pushes the model back instead."""
        if self.points is None:
            return None
        seg, closest, normal, _ = nearest_surface(hand, means, rotations, self.points, scale=scale)
        away = np.einsum("ni,ni->n", normal, closest) > 0  # the surface faces away from the camera (at the origin)
        normal = np.where(away[:, None], 0.0, normal)
        R = rotations[seg]
        local = np.einsum("nji,nj->ni", R, closest - means[seg]) / scale
        return seg, local, np.einsum("nji,nj->ni", R, normal)

    def point_residuals(self, closest: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The data-to-model term: each visible point should lie on the model's surface.

        The term of articulated ICP on depth data that the voxels stand in for (Tagliasacchi et al. 2015,
        point-to-plane form): per point, its distance along the surface normal to its matched surface point,
        ``sqrt(point_weight) * normal . (point - closest) / sigma``, Huber beyond ``robust``. Points in front of
        the model and inside it cost alike; a stray point (a neighbour's pixels, a depth edge) costs linearly.

        Parameters
        ----------
        closest, normal : (N, 3) float
            The matched surface points and normals, camera frame, in the order of :attr:`points`.

        Returns
        -------
        r : (N,) float
        G : (N, 3) float
            d r / d closest, per metre (the normal held fixed, Gauss-Newton).
        """
        from .._multiview_kernels import point_plane  # the silhouette view's data-to-model term, compiled

        gain = math.sqrt(self.point_weight) / self.sigma
        r, G = np.empty(len(closest)), np.empty((len(closest), 3))
        point_plane(np.ascontiguousarray(self.points, dtype=float), np.ascontiguousarray(closest, dtype=float),
                    np.ascontiguousarray(normal, dtype=float), gain, self.robust, r, G)
        return r, G

