"""A synthetic capture rig: rendered color and thermal frames of a posed hand, and the pipeline that turns
them into voxel images (docs/design.md, "Data flow"; the integrated system of the paper).

The rendered hand (:mod:`estimation.render`, whose :class:`HandSurface` and :func:`render_depth` this module
re-exports) is deliberately **not** the estimator's model. :class:`HandSurface` builds, from the model's
collision cylinders, 15 finger and thumb *capsules* (a cylinder with hemispherical caps) whose radii are 5 %
smaller than the cylinders' and whose caps reach half a radius past each cylinder end, and replaces the
palm's five cylinders by one *ellipsoid* with the same second moments. The tracker is therefore judged on a
shape it does not share (rounder, thinner fingers, a smooth palm, no carpal cylinder).

:class:`SyntheticRig` places four 640 x 480 cameras (each from :func:`estimation.cameras.ring_rig`, 60 cm from
the centre of a 30 cm workspace over a table plane ``z = 0``): one nearly overhead and three low around the
hand, the layout that carved the tightest hulls of those tried; the hand is placed palm down about 10 cm above
the table (:meth:`SyntheticRig.place`). Each camera has a co-registered thermal channel (the same
calibration, as behind a beam splitter), so per camera a color and a thermal frame see the same rays and their
silhouettes can be combined pixel by pixel. Rendering, all vectorised:

- **silhouettes** exactly: every primitive is convex, so its image is the convex hull of the projections of
  its surface (sampled at 1 % of a radius), filled with :func:`cv2.fillConvexPoly`; primitives are painted
  far to near, and each hand pixel is then ray cast against its primitive (analytic capsule / ellipsoid
  intersection) for a Lambert shade of a skin color;
- **background**: a tiled, textured table and a wall, each pixel with its own random color (fixed per rig
  seed), plus Gaussian sensor noise every frame;
- **cast shadow**: each primitive's shadow on the table along the light direction is the convex hull of its
  points projected onto ``z = 0``; table pixels inside it are darkened by ``shadow_factor`` (chromaticity
  kept, as a shadow does), which the Horprasert model labels SHADOW;
- **a warm object**: a mug at skin temperature on the table, static (the color model learns it as
  background) but inside the thermal skin window;
- **thermal**: a structured 20-22 C background, the hand at 26.6-27.4 C (inside the paper's 26-28 C skin
  window), a 0.7 pixel blur of the optics, noise, and on some frames an automatic-gain jump
  ``I_t = m I_0`` with ``m`` uniform in ``[0.8, 1.2]`` applied to the whole frame.

:func:`run_pipeline` is the whole front end on these frames: Horprasert color silhouettes and gain-compensated
thermal silhouettes per camera, combined (AND by default, see :class:`SilhouettePipeline`), cleaned, and
carved by :class:`estimation.carving.VoxelCarver` at the paper's 2.5 mm over the workspace, with per-stage
timings.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from estimation.cameras import CameraRig, ring_rig
from estimation.carving import VoxelCarver
from estimation.render import HandSurface, _ray_capsules, _ray_ellipsoid, render_depth
from estimation.silhouettes import HorprasertModel, ThermalSilhouette, clean_mask
from handkin.io import VoxelImage
from handkin.model import HandModel
from handkin.rotations import rotvec_to_matrix

__all__ = [
    "HandSurface",
    "PipelineResult",
    "RigFrame",
    "SilhouettePipeline",
    "SyntheticRig",
    "place_before_camera",
    "render_depth",
    "run_pipeline",
    "write_depth_sequence",
]

logger = logging.getLogger(__name__)

_DEFAULT_ELEVATIONS = (80.0, 10.0, 10.0, 10.0)
_DEFAULT_AZIMUTHS = (0.0, 0.0, 90.0, 180.0)
_SHIFT = 4  # sub-pixel bits for cv2.fillConvexPoly
_SCALE = float(1 << _SHIFT)
_THERMAL_STEP = 0.01  # degrees C per count of the thermal images a rig folder holds


def place_before_camera(hand: HandModel, qs, *, distance: float = 0.5, roll_step: float = 0.0,
                        palm_toward_camera: bool = True) -> np.ndarray:
    """Poses of a sequence moved in front of a depth camera at the origin (looking along +z).

    The first frame's palm is put ``distance`` metres ahead with its fingers pointing up in the image and the
    palm (or, with ``palm_toward_camera=False``, the back of the hand) facing the camera; every frame keeps its
    motion relative to the first, and turns a further ``roll_step`` degrees about the optical axis per frame
    (clockwise in the image), like the SR305 open-palm sequence.

    Returns
    -------
    (T, nq) float
    """
    import pinocchio as pin

    qs = np.atleast_2d(np.asarray(qs, dtype=float))
    facing = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # palm x up, y right, back away
    if not palm_toward_camera:
        facing = facing @ np.diag([1.0, -1.0, -1.0])
    R0 = pin.XYZQUATToSE3(qs[0, :7]).rotation
    mu0, _ = hand.segment_frames(qs[0])
    centre = mu0.mean(axis=0)
    out = qs.copy()
    for k, q in enumerate(qs):
        M = rotvec_to_matrix(np.array([0.0, 0.0, math.radians(roll_step * k)])) @ facing @ R0.T
        place = pin.SE3(M, np.array([0.0, 0.0, distance]) - M @ centre)  # world -> camera, about the centroid
        out[k, :7] = pin.SE3ToXYZQUAT(place * pin.XYZQUATToSE3(q[:7]))
    return out


def write_depth_sequence(hand: HandModel, qs, intrinsics, folder, *, noise: float = 0.001, seed: int = 0,
                         surface: HandSurface | None = None) -> list:
    """Render each pose of ``qs`` (camera frame, :func:`place_before_camera`) with :func:`render_depth` and write
    ``0.png``, ``1.png``, ... (16-bit, the intrinsics' depth units) into ``folder``, each atomically.

    Returns
    -------
    list of pathlib.Path
    """
    from pathlib import Path

    from handkin.io import atomic_write

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    surf = surface or HandSurface(hand)
    paths = []
    for k, q in enumerate(np.atleast_2d(qs)):
        depth = render_depth(hand, q, intrinsics, surface=surf, noise=noise, rng=rng)
        ok, png = cv2.imencode(".png", depth)
        if not ok:
            raise RuntimeError("OpenCV could not encode a 16-bit PNG")
        paths.append(atomic_write(folder / f"{k}.png", png.tobytes()))
    return paths


# ---------------------------------------------------------------------------------------------- the rig
@dataclass(frozen=True)
class RigFrame:
    """One rendered instant of the rig.

    Attributes
    ----------
    color : list of (H, W, 3) uint8, one per camera
    thermal : list of (H, W) float32, degrees C (after the gain jump)
    hand_masks : list of (H, W) bool, the true image of the hand
    shadow_masks : list of (H, W) bool, visible cast shadow on the table (hand pixels excluded)
    gains : (n,) float, the thermal gain ``m`` applied to each camera's frame (1.0: no jump)
    """

    color: list
    thermal: list
    hand_masks: list
    shadow_masks: list
    gains: np.ndarray


class SyntheticRig:
    """Four color + thermal cameras around a table, rendering a posed hand (see the module notes).

    Parameters
    ----------
    seed : int
        Fixes the background textures (per-pixel colors and thermal structure) and the sensor noise bank.
    n_cameras, width, height, fov_deg : camera ring (:func:`estimation.cameras.ring_rig`)
    radius : float, metres, optical centres to the workspace centre
    elevation_deg, azimuth_deg : float or (n,) float, degrees, per camera: above the horizontal, and from the
        world ``x`` axis (the hand's fingers point along ``+x``). Default for four cameras: one nearly overhead
        (80 deg) and three low (10 deg) at azimuths 0, 90 and 180 deg - measured against an even ring at 15-40
        deg and other mixes, it carves the tightest hull of a palm-down hand (IoU 0.76 against the rendered
        solid at the open pose, 0.6-0.65 for an even ring), because the overhead view shows the gaps between
        the fingers and the low ones the hand's thickness; for other counts an even ring at 30 deg.
    workspace : float, metres, edge of the square workspace
    hand_height : float, metres, height of the workspace centre (and of the placed palm) above the table
    light : (3,) float, direction the light travels (towards the table)
    shadow_factor : float, brightness of the table in the cast shadow
    color_noise : float, intensity levels, std of the per-frame Gaussian sensor noise
    thermal_noise : float, degrees C
    thermal_blur : float, pixels, std of the thermal optics' Gaussian blur (0: sharp). The skin window then
        drops edge pixels that are less than ~80 % hand, so thermal silhouettes are a fraction of a pixel
        smaller than the hand's image
    gain_jump_probability : float, chance per camera and frame of an automatic-gain jump
    gain_range : (float, float), the jump's ``m`` is uniform in this range
    skin_rgb : (3,) float, the hand's albedo in intensity levels (channel order as the frames)
    warm_object : (x, y, radius, height, celsius) or None
        A static upright cylinder on the table at skin temperature (a mug of lukewarm tea): part of every
        background frame, so the color model ignores it, but inside the thermal skin window, so the thermal
        silhouette does not. Inside the workspace, so a voxel carved from thermal silhouettes alone holds it.
    surface : dict, keywords of :class:`HandSurface`

    Attributes
    ----------
    rig : CameraRig
    bounds : (2, 3) float, metres, the workspace box (for :class:`~estimation.carving.VoxelCarver`)
    centre : (3,) float, metres
    """

    def __init__(self, *, seed: int = 0, n_cameras: int = 4, width: int = 640, height: int = 480,
                 fov_deg: float = 50.0, radius: float = 0.6, elevation_deg=None, azimuth_deg=None,
                 workspace: float = 0.30,
                 hand_height: float = 0.10, light=(0.35, 0.2, -1.0), shadow_factor: float = 0.6,
                 color_noise: float = 2.0, thermal_noise: float = 0.08, thermal_blur: float = 0.7,
                 gain_jump_probability: float = 0.3,
                 gain_range=(0.8, 1.2), skin_rgb=(222.0, 170.0, 140.0),
                 warm_object=(0.0, -0.12, 0.03, 0.08, 27.0), surface: dict | None = None):
        if not 0.0 < shadow_factor < 1.0:
            raise ValueError(f"shadow_factor must be in (0, 1), got {shadow_factor}")
        if not 0.0 <= gain_jump_probability <= 1.0:
            raise ValueError(f"gain_jump_probability must be in [0, 1], got {gain_jump_probability}")
        g_lo, g_hi = (float(g) for g in gain_range)
        if not 0.0 < g_lo <= g_hi:
            raise ValueError(f"gain_range must be (lo, hi) with 0 < lo <= hi, got {gain_range}")
        light = np.asarray(light, dtype=np.float64)
        if light.shape != (3,) or not light[2] < 0:
            raise ValueError(f"light must be a (3,) direction pointing down (z < 0), got {light}")
        self.seed = int(seed)
        self.centre = np.array([0.0, 0.0, float(hand_height)])
        self.workspace = float(workspace)
        half = self.workspace / 2.0
        self.bounds = np.array([[-half, -half, 0.01], [half, half, float(hand_height) + 0.15]])
        n = int(n_cameras)
        if n < 1 or n != n_cameras:
            raise ValueError(f"n_cameras must be a positive integer, got {n_cameras}")
        if elevation_deg is None:
            elevation_deg = _DEFAULT_ELEVATIONS if n == 4 else 30.0
        if azimuth_deg is None:
            azimuth_deg = _DEFAULT_AZIMUTHS if n == 4 else 45.0 + 360.0 * np.arange(n) / n
        try:
            els = np.broadcast_to(np.asarray(elevation_deg, dtype=np.float64), (n,))
            azs = np.broadcast_to(np.asarray(azimuth_deg, dtype=np.float64), (n,))
        except ValueError as exc:
            raise ValueError(f"elevation_deg and azimuth_deg must be one angle or {n}, got {elevation_deg}, "
                             f"{azimuth_deg}") from exc
        cams = [ring_rig(self.centre, radius, 1, width=width, height=height, fov_deg=fov_deg, elevation_deg=float(e),
                         azimuth0_deg=float(a))[0] for e, a in zip(els, azs, strict=True)]
        self.rig: CameraRig = CameraRig(tuple(replace(cam, name=f"cam{i + 1}") for i, cam in enumerate(cams)))
        self.light = light / np.linalg.norm(light)
        self.shadow_factor = float(shadow_factor)
        self.color_noise = float(color_noise)
        self.thermal_noise = float(thermal_noise)
        self.gain_jump_probability = float(gain_jump_probability)
        self.gain_range = (g_lo, g_hi)
        self.skin_rgb = np.asarray(skin_rgb, dtype=np.float32)
        if warm_object is not None:
            warm_object = tuple(float(v) for v in warm_object)
            if len(warm_object) != 5 or warm_object[2] <= 0 or warm_object[3] <= 0:
                raise ValueError("warm_object must be (x, y, radius, height, celsius) with positive radius and "
                                 f"height, or None, got {warm_object}")
        self.warm_object = warm_object
        if not thermal_blur >= 0:
            raise ValueError(f"thermal_blur must be >= 0 pixels, got {thermal_blur}")
        self.thermal_blur = float(thermal_blur)
        self._surface_kw = dict(surface or {})
        self._surfaces: dict[int, tuple[HandModel, HandSurface]] = {}
        rng = np.random.default_rng(self.seed)
        self._build_backgrounds(rng)
        # a bank of unit Gaussian noise; each frame reads it at a random offset (fast, and per pixel independent
        # enough across frames for a per-pixel background model)
        self._noise = rng.standard_normal(2 * height * width * 3, dtype=np.float32)

    # ------------------------------------------------------------------ set-up
    @property
    def shape(self) -> tuple[int, int]:
        return self.rig[0].shape

    def _build_backgrounds(self, rng: np.random.Generator) -> None:
        """Static color (H, W, 3) float32 and thermal (H, W) float32 backgrounds and table masks per camera."""
        table_half = 0.5
        self._bg_color, self._bg_thermal, self._table, self._warm = [], [], [], []
        tile_colors = rng.uniform([70, 95, 90], [120, 150, 145], size=(16, 16, 3))  # grey-green tiles
        for cam in self.rig:
            h, w = cam.shape
            vv, uu = np.mgrid[0:h, 0:w]
            pix = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
            o, d = cam.pixel_to_ray(pix)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -o[:, 2] / d[:, 2]
            hit = o + t[:, None] * d
            table = (t > 0) & (np.abs(hit[:, 0]) < table_half) & (np.abs(hit[:, 1]) < table_half)
            # the table: tiles of 5 cm in world coordinates, a soft stain pattern, per-pixel color jitter
            x = np.where(table, hit[:, 0], 0.0)
            y = np.where(table, hit[:, 1], 0.0)
            ti = np.clip(((x + table_half) / 0.05).astype(int) % 16, 0, 15)
            tj = np.clip(((y + table_half) / 0.05).astype(int) % 16, 0, 15)
            stain = 0.85 + 0.15 * np.sin(40 * x + 3 * np.sin(25 * y)) * np.cos(31 * y)
            table_rgb = tile_colors[ti, tj] * stain[:, None]
            # the wall: bluish grey, a vertical gradient in the image and broad blotches
            ramp = 1.0 - 0.25 * vv.ravel() / h
            blot = cv2.GaussianBlur(rng.uniform(-1, 1, size=(h, w)).astype(np.float32), (0, 0), 25).ravel()
            blot = blot / max(float(np.abs(blot).max()), 1e-6)
            wall_rgb = np.array([150.0, 160.0, 185.0]) * (ramp + 0.1 * blot)[:, None]
            rgb = np.where(table[:, None], table_rgb, wall_rgb) + rng.uniform(-18, 18, size=(h * w, 3))
            # thermal: the table 21 +- 0.5 C with the tile seams and a warm patch, the wall 20.2-21.5 C
            seams = 0.3 * (np.minimum(np.abs(((x + table_half) % 0.05) - 0.025), 0.004) / 0.004 - 1.0)
            patch = 0.6 * np.exp(-((x - 0.2) ** 2 + (y + 0.15) ** 2) / 0.01)
            therm = np.where(table, 21.0 + 0.4 * np.sin(12 * x) * np.cos(9 * y) + seams + patch,
                             20.4 + 1.0 * vv.ravel() / h + 0.3 * blot)
            therm = np.clip(therm + rng.normal(0.0, 0.05, size=h * w), 20.0, 22.0)  # fixed pattern
            warm = np.zeros(h * w, dtype=bool)
            if self.warm_object is not None:
                warm, normal = self._ray_warm_object(o, d)
                shade = 0.35 + 0.65 * np.clip(normal @ -self.light, 0.0, None)
                rgb[warm] = np.array([150.0, 170.0, 210.0]) * shade[:, None] + rng.uniform(-8, 8, (len(shade), 3))
                therm[warm] = self.warm_object[4] + rng.normal(0.0, 0.05, size=len(shade))
            self._bg_color.append(np.clip(rgb, 15, 235).reshape(h, w, 3).astype(np.float32))
            therm = therm.reshape(h, w).astype(np.float32)
            if self.thermal_blur > 0:
                therm = cv2.GaussianBlur(therm, (0, 0), self.thermal_blur)
            self._bg_thermal.append(therm)
            self._table.append((table & ~warm).reshape(h, w))
            self._warm.append(warm.reshape(h, w))

    def _ray_warm_object(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N,) bool whose rays hit the warm object (an upright cylinder on the table), and its normals."""
        cx, cy, r, height, _ = self.warm_object
        ox, oy = o[:, 0] - cx, o[:, 1] - cy
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = ox * d[:, 0] + oy * d[:, 1]
        c = ox * ox + oy * oy - r * r
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(b * b - a * c)) / a
            z_side = o[:, 2] + t_side * d[:, 2]
            side = (t_side > 0) & (z_side >= 0.0) & (z_side <= height)
            t_top = (height - o[:, 2]) / d[:, 2]
            top_xy = o[:, :2] + t_top[:, None] * d[:, :2] - np.array([cx, cy])
            top = (t_top > 0) & (np.einsum("ij,ij->i", top_xy, top_xy) <= r * r)
        t = np.where(side & (~top | (t_side < t_top)), t_side, np.where(top, t_top, np.nan))
        hit = np.isfinite(t)
        p = o[hit] + t[hit, None] * d[hit]
        normal = np.zeros((int(hit.sum()), 3))
        on_top = top[hit] & ~(side[hit] & (t_side[hit] < t_top[hit]))
        normal[on_top, 2] = 1.0
        radial = p[~on_top, :2] - np.array([cx, cy])
        normal[~on_top, :2] = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
        return hit, normal

    @property
    def warm_masks(self) -> list[np.ndarray]:
        """Per camera, (H, W) bool: the pixels of the warm object (empty without one)."""
        return [m.copy() for m in self._warm]

    def surface(self, hand: HandModel) -> HandSurface:
        """The rendered surface of ``hand`` (built once per model)."""
        entry = self._surfaces.get(id(hand))
        if entry is None or entry[0] is not hand:
            entry = (hand, HandSurface(hand, **self._surface_kw))
            self._surfaces[id(hand)] = entry
        return entry[1]

    def place(self, hand: HandModel, q) -> np.ndarray:
        """A pose of the paper's sequences (palm link near the origin) moved into the workspace, palm down.

        The sequences hold the hand with its palmar side towards ``-z`` (fingers flex towards ``-z``), so the
        pose is only translated: the middle of the hand goes to the workspace centre, ``hand_height`` above
        the table.
        """
        q = np.array(hand.validate(q), dtype=np.float64)
        q[:3] += self.centre + np.array([-0.075, 0.0, 0.0])
        return q

    def _noise_block(self, rng: np.random.Generator, size: int) -> np.ndarray:
        start = int(rng.integers(0, self._noise.size - size))
        return self._noise[start:start + size]

    # ------------------------------------------------------------------ frames
    def backgrounds(self, rng: np.random.Generator, k: int = 10) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """``k`` empty-scene frames per camera.

        Returns
        -------
        color : list (one per camera) of (K, H, W, 3) uint8
        thermal : list (one per camera) of (K, H, W) float32, degrees C, without gain jumps (the reference)
        """
        if int(k) != k or k < 2:
            raise ValueError(f"k must be an integer >= 2, got {k}")
        color, thermal = [], []
        for bg_c, bg_t in zip(self._bg_color, self._bg_thermal, strict=True):
            h, w = bg_t.shape
            c = np.empty((int(k), h, w, 3), dtype=np.uint8)
            t = np.empty((int(k), h, w), dtype=np.float32)
            for i in range(int(k)):
                noise = self._noise_block(rng, h * w * 3).reshape(h, w, 3)
                c[i] = np.clip(bg_c + self.color_noise * noise, 0, 255)
                t[i] = bg_t + self.thermal_noise * self._noise_block(rng, h * w).reshape(h, w)
            color.append(c)
            thermal.append(t)
        return color, thermal

    def render(self, hand: HandModel, q, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Color frames (list of (H, W, 3) uint8) and thermal frames (list of (H, W) float32, degrees C) of the
        hand at world pose ``q`` (see :meth:`place`)."""
        frame = self.render_frame(hand, q, rng)
        return frame.color, frame.thermal

    def render_frame(self, hand: HandModel, q, rng: np.random.Generator) -> RigFrame:
        """:meth:`render` with the ground truth of the images: hand and shadow masks and the thermal gains."""
        surf = self.surface(hand)
        pl = surf.placed(hand, q)
        outline = pl["outline"]
        n_prim = surf.n_primitives
        # shadow polygons on the table, one per primitive (parallel projection of a convex set is convex)
        lx, ly, lz = self.light
        on_table = outline[..., :2] - outline[..., 2:3] * np.array([lx / lz, ly / lz])
        shadow_polys = []
        for p in range(n_prim):
            hull = cv2.convexHull(on_table[p].astype(np.float32)).reshape(-1, 2).astype(np.float64)
            shadow_polys.append(np.concatenate([hull, np.zeros((len(hull), 1))], axis=1))
        shadow_split = np.cumsum([len(s) for s in shadow_polys])[:-1]
        shadow_pts = np.concatenate(shadow_polys)
        flat_outline = outline.reshape(-1, 3)
        m = outline.shape[1]
        temps = self._temperatures(hand, surf)
        color, thermal, hand_masks, shadow_masks, gains = [], [], [], [], []
        for c, cam in enumerate(self.rig):
            h, w = cam.shape
            # cast shadow
            shadow = np.zeros((h, w), dtype=np.uint8)
            for poly in np.split(cam.project(shadow_pts), shadow_split):
                cv2.fillConvexPoly(shadow, np.round(poly * _SCALE).astype(np.int32), 1, cv2.LINE_8, _SHIFT)
            shadow = shadow.astype(bool) & self._table[c]
            # hand: primitives painted far to near into an id map
            uv = cam.project(flat_outline).reshape(n_prim, m, 2)
            depth = cam.to_camera(pl["centres"])[:, 2]
            ids = np.zeros((h, w), dtype=np.uint8)
            for p in np.argsort(-depth):
                hull = cv2.convexHull(np.round(uv[p] * _SCALE).astype(np.int32))
                cv2.fillConvexPoly(ids, hull, int(p) + 1, cv2.LINE_8, _SHIFT)
            flat = np.flatnonzero(ids)
            prim = ids.ravel()[flat].astype(np.int64) - 1
            shade = self._shade(cam, flat, prim, pl, surf)
            # color frame
            img = self._bg_color[c].copy()
            img[shadow] *= self.shadow_factor
            img = img.reshape(-1, 3)
            img[flat] = shade[:, None] * self.skin_rgb
            img = img.reshape(h, w, 3)
            img += self.color_noise * self._noise_block(rng, h * w * 3).reshape(h, w, 3)
            color.append(np.clip(img, 0, 255).astype(np.uint8))
            # thermal frame
            therm = self._bg_thermal[c].copy().ravel()
            if self.thermal_blur > 0:  # the optics of a thermal camera: edge pixels mix skin and background
                delta = np.zeros(h * w, dtype=np.float32)
                delta[flat] = temps[prim] - therm[flat]
                therm += cv2.GaussianBlur(delta.reshape(h, w), (0, 0), self.thermal_blur).ravel()
            else:
                therm[flat] = temps[prim]
            therm = therm.reshape(h, w) + self.thermal_noise * self._noise_block(rng, h * w).reshape(h, w)
            g = 1.0
            if rng.random() < self.gain_jump_probability:
                g = float(rng.uniform(*self.gain_range))
                therm *= np.float32(g)
            thermal.append(therm.astype(np.float32, copy=False))
            hand_mask = ids.astype(bool)
            hand_masks.append(hand_mask)
            shadow_masks.append(shadow & ~hand_mask)
            gains.append(g)
        return RigFrame(color=color, thermal=thermal, hand_masks=hand_masks, shadow_masks=shadow_masks,
                        gains=np.array(gains))

    def frames(self, hand: HandModel, qs, rng: np.random.Generator, *, bgr: bool = False):
        """The rendered frames of the poses ``qs`` (world, :meth:`place`) as a frame source: an iterator of
        :class:`estimation.pipeline.MultiFrame`, each rendered when it is reached. ``bgr`` swaps the color
        frames' channels to OpenCV's order (as a recorded folder holds them)."""
        from estimation.pipeline import MultiFrame

        for k, q in enumerate(np.atleast_2d(np.asarray(qs, dtype=np.float64))):
            color, thermal = self.render(hand, q, rng)
            if bgr:
                color = [np.ascontiguousarray(c[..., ::-1]) for c in color]
            yield MultiFrame(tuple(color), tuple(thermal), index=k, name=f"rendered frame {k}")

    def write_folder(self, folder, hand: HandModel, qs, rng: np.random.Generator, *, n_backgrounds: int = 20,
                     calibration=None, voxel_size: float = 0.0025):
        """Render the poses ``qs`` and write them as a recorded rig folder (:mod:`estimation.rigfolder`): per camera
        ``color/`` (PNG, OpenCV's channel order) and ``thermal/`` (16-bit PNG, hundredths of a degree C),
        ``background/``
        frames of the empty scene (``n_backgrounds`` each, rendered first from ``rng``, as :func:`run_pipeline`
        does), the calibration (``calibration``, default ``folder/calibration``), ``rig.json`` (workspace, voxel
        size, the thermal window) and ``truth.npz``.

        Returns
        -------
        pathlib.Path, the folder
        """
        from handkin.synth import truth_track

        from .rigfolder import write_rig_folder

        qs = np.atleast_2d(np.asarray(qs, dtype=np.float64))
        color_bg, thermal_bg = self.backgrounds(rng, n_backgrounds)
        color_bg = [np.ascontiguousarray(c[..., ::-1]) for c in color_bg]
        truth = truth_track(hand, qs)
        meta = {"voxel_size": float(voxel_size), "thermal_window": [26.0, 28.0], "thermal_scale": _THERMAL_STEP,
                "thermal_offset": 0.0, "source": "estimation.rig.SyntheticRig (rendered)", "seed": self.seed}

        def counts(frames):  # degrees C as 16-bit counts of _THERMAL_STEP (well below the sensor noise)
            for f in frames:
                yield replace(f, thermal=tuple(np.round(t / _THERMAL_STEP).astype(np.uint16) for t in f.thermal))

        thermal_bg = [np.round(t / _THERMAL_STEP).astype(np.uint16) for t in thermal_bg]
        return write_rig_folder(folder, self.rig, counts(self.frames(hand, qs, rng, bgr=True)),
                                (color_bg, thermal_bg), workspace=self.bounds, calibration=calibration, meta=meta,
                                truth=truth)

    def _temperatures(self, hand: HandModel, surf: HandSurface) -> np.ndarray:
        """Skin temperature of each primitive, degrees C: the palm warmest, the fingertips coolest."""
        names = [hand.segment_names[s] for s in surf.segments]
        table = {"palm": 27.4, "metacarpal": 27.3, "proximal": 27.15, "middle": 26.95, "distal": 26.7}
        return np.array([next(v for k, v in table.items() if n.endswith(k)) for n in names], dtype=np.float32)

    def _shade(self, cam, flat, prim, pl, surf: HandSurface) -> np.ndarray:
        """Lambert shade (N,) of hand pixels ``flat`` (flat indices) by ray casting their primitives ``prim``."""
        w = cam.width
        pix = np.stack([flat % w, flat // w], axis=1).astype(np.float64)
        o, d = cam.pixel_to_ray(pix)
        normal = -d.copy()  # pixels whose ray grazes past the exact solid face the camera
        capsule = prim < surf.n_capsules
        if np.any(capsule):
            k = prim[capsule]
            t, n = _ray_capsules(o[capsule], d[capsule], pl["cap_a"][k], pl["cap_b"][k], pl["cap_r"][k])
            normal[capsule] = np.where(np.isfinite(t)[:, None], n, normal[capsule])
        if np.any(~capsule):
            t, n = _ray_ellipsoid(o[~capsule], d[~capsule], pl["ell_centre"], pl["ell_axes"], pl["ell_semi"])
            normal[~capsule] = np.where(np.isfinite(t)[:, None], n, normal[~capsule])
        lambert = np.clip(normal @ -self.light, 0.0, None)
        fill = np.clip(np.einsum("ij,ij->i", normal, -d), 0.0, None)
        return (0.3 + 0.5 * lambert + 0.2 * fill).astype(np.float32)


# ---------------------------------------------------------------------------------------------- the pipeline
class SilhouettePipeline:
    """Per-camera color and thermal silhouettes combined into one mask per camera.

    Parameters
    ----------
    combine : {"and", "or"}
        ``"and"`` (default): a pixel is hand when both modalities say so. Each modality's false positives are
        vetoed by the other: the color model's (background pixels whose noise crosses its thresholds, cast
        shadows it might misread, moving objects) and the thermal window's (anything else at skin
        temperature, which no background model removes because the window is absolute). A false positive
        that every camera shares - a warm mug on the table, which every thermal camera sees in the skin
        window - is not removed by carving either: with OR, the rig's warm object is carved into ~15 000 ghost
        voxels beside the hand; with AND, none. What AND loses - pixels one modality misses, such as holes
        where the background happens to match the skin's chromaticity - are scattered pixels that
        :func:`~estimation.silhouettes.clean_mask` closes, and the thermal optics' blur at the outline: the
        combined mask follows the thermal edge, about half a pixel inside the hand's image (measured at the
        open pose: IoU 0.93-0.95 against the true hand images, 0.995 for cleaned color alone). That makes the
        hull tighter (IoU 0.82 against the rendered solid instead of 0.76), keeping 98 % of the solid. ``"or"``
        suits a rig where one modality may fail outright (a color camera in the dark).
    detection_rate, min_brightness : Horprasert parameters (:class:`~estimation.silhouettes.HorprasertModel`)
    window : (float, float), the thermal skin window, degrees C
    clean : dict or None, keywords of :func:`~estimation.silhouettes.clean_mask` for the combined mask;
        None skips cleaning. The default does not fill enclosed holes: a curled finger and the palm seen from
        the side enclose the background, and a filled loop carves phantom volume inside the curl that the
        fitted finger then curls into (the demo's frames 14-16 were lost to it)
    """

    def __init__(self, *, combine: str = "and", detection_rate: float = 0.9999, min_brightness: float = 0.3,
                 window=(26.0, 28.0), clean: dict | None = None):
        if combine not in ("and", "or"):
            raise ValueError(f"combine must be 'and' or 'or', got {combine!r}")
        self.combine = combine
        self.detection_rate = float(detection_rate)
        self.min_brightness = float(min_brightness)
        self.window = tuple(float(v) for v in window)
        self.clean = {"opening": 3, "min_area": 300, "closing": 5, "fill_holes": False} if clean is None else clean

    def fit(self, color_backgrounds: Sequence, thermal_backgrounds: Sequence) -> SilhouettePipeline:
        """Fit one Horprasert model per camera on (K, H, W, 3) frames and a thermal reference on the mean of
        (K, H, W) frames. A camera without one of the modalities has None in its place (its silhouettes then
        come from the other alone); every camera needs one of them."""
        if len(color_backgrounds) != len(thermal_backgrounds):
            raise ValueError("need as many color as thermal background stacks (one per camera, None for a camera "
                             f"without that modality), got {len(color_backgrounds)} and {len(thermal_backgrounds)}")
        for c, (cb, tb) in enumerate(zip(color_backgrounds, thermal_backgrounds, strict=True)):
            if cb is None and tb is None:
                raise ValueError(f"camera {c} has neither color nor thermal background frames")
        self.color_ = [None if frames is None else
                       HorprasertModel(detection_rate=self.detection_rate, min_brightness=self.min_brightness)
                       .fit(frames) for frames in color_backgrounds]
        self.thermal_ = [None if frames is None else
                         ThermalSilhouette(window=self.window, compensate_gain=True)
                         .fit(np.mean(np.asarray(frames, dtype=np.float64), axis=0))
                         for frames in thermal_backgrounds]
        return self

    @property
    def n_cameras(self) -> int:
        """Cameras the pipeline was fitted for."""
        if not hasattr(self, "color_"):
            raise ValueError("SilhouettePipeline is not fitted: call fit(color_backgrounds, thermal_backgrounds)")
        return len(self.color_)

    def camera_mask(self, c: int, color, thermal, *, details: bool = False, into: np.ndarray | None = None):
        """Camera ``c``'s combined, cleaned (H, W) bool silhouette from its color and thermal frames (either None
        when the camera has no such modality, or dropped that frame); None when there is neither. With
        ``details``, ``(mask, color_mask, thermal_mask)`` (None for a missing modality). ``into``: an (H, W) bool
        array of zeros the silhouette may be written into (and then returned)."""
        model, therm = self.color_[c], self.thermal_[c]
        if (self.combine == "and" and not details and model is not None and color is not None and therm is not None
                and thermal is not None):  # both at once, with the mask's box (one compiled pass over the frames)
            mask, box = therm.segment_with(thermal, model, color)
            return self._clean(mask, box=box, into=into)
        tm = therm.segment(thermal) if therm is not None and thermal is not None else None
        cm = None
        if model is not None and color is not None:
            # combined by AND, the color model is needed only where the thermal window holds (the same mask)
            where = tm if (tm is not None and self.combine == "and" and not details) else None
            cm = model.segment(color, where=where)
        if cm is None and tm is None:
            m = None
        elif cm is None or tm is None:
            m = self._clean(cm if tm is None else tm)
        else:
            m = self._clean(cm & tm if self.combine == "and" else cm | tm)
        return (m, cm, tm) if details else m

    def masks(self, color: Sequence, thermal: Sequence, *, details: bool = False):
        """One combined, cleaned (H, W) bool mask per camera (None for a camera with neither frame); with
        ``details`` also the raw color and thermal masks, as ``(masks, color_masks, thermal_masks)``.

        Without ``details``, when the cameras' images are all alike, the masks are the planes of one (n, H, W)
        array, in order (what :meth:`estimation.carving.VoxelCarver.carve` reads without a copy), and each
        camera's color and thermal silhouettes are made together in one compiled pass
        (:meth:`~estimation.silhouettes.ThermalSilhouette.segment_with`, which also gives the cleanup its box)."""
        n = self.n_cameras
        if len(color) != n or len(thermal) != n:
            raise ValueError(f"need {n} color and thermal frames (None for one a camera lacks), got {len(color)} and "
                             f"{len(thermal)}")
        if not details:
            # the planes of one (n, H, W) array when the cameras' images are alike: the carver reads it as it is
            shapes = {np.shape(color[c])[:2] if color[c] is not None else np.shape(thermal[c]) for c in range(n)
                      if color[c] is not None or thermal[c] is not None}
            if len(shapes) != 1 or len(next(iter(shapes))) != 2:
                return [self.camera_mask(c, color[c], thermal[c]) for c in range(n)]
            stack = np.zeros((n, *next(iter(shapes))), dtype=bool)
            out = []
            for c in range(n):
                m = self.camera_mask(c, color[c], thermal[c], into=stack[c])
                if m is not None and m.shape == stack.shape[1:] and not np.shares_memory(m, stack):
                    stack[c] = m
                    m = stack[c]
                out.append(m)
            return out
        out, cms, tms = [], [], []
        for c in range(n):
            m, cm, tm = self.camera_mask(c, color[c], thermal[c], details=True)
            out.append(m)
            cms.append(cm)
            tms.append(tm)
        return out, cms, tms

    def _clean(self, mask: np.ndarray, pad: int = 16, box=None, into: np.ndarray | None = None) -> np.ndarray:
        """:func:`clean_mask` on the bounding box of the mask (plus ``pad`` pixels): the same result, faster.
        ``box``: the mask's box when known (first and one past the last row, first and one past the last
        column); ``into``: an array of zeros like the mask to write the result into."""
        if self.clean is None:
            return mask
        if box is None:
            rows = np.flatnonzero(mask.any(axis=1))
            if rows.size == 0:
                return mask.copy()
            cols = np.flatnonzero(mask.any(axis=0))
            box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        elif box[1] <= box[0]:
            return np.zeros_like(mask, dtype=bool) if into is None else into
        r0, r1 = max(int(box[0]) - pad, 0), min(int(box[1]) + pad, mask.shape[0])
        c0, c1 = max(int(box[2]) - pad, 0), min(int(box[3]) + pad, mask.shape[1])
        kw = dict(self.clean)
        area = kw.get("min_area", 0.002)
        if 0 < area < 1:  # a fraction of the whole image, not of the box
            kw["min_area"] = max(area * mask.size, 1.0)
        out = np.zeros_like(mask, dtype=bool) if into is None or into.shape != mask.shape else into
        out[r0:r1, c0:c1] = clean_mask(mask[r0:r1, c0:c1], **kw)
        return out


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` returns.

    Attributes
    ----------
    images : list of VoxelImage, one per frame
    truth_q : (T, nq) float, the rendered (world) poses
    first_frame : RigFrame, the rendering of frame 0
    first_masks : list of (H, W) bool, its combined silhouettes
    timings : dict of str -> float, seconds in total over the frames: ``render``, ``silhouettes``, ``carving``,
        and ``fit`` (background models, once)
    carver : VoxelCarver
    """

    images: list[VoxelImage]
    truth_q: np.ndarray
    first_frame: RigFrame
    first_masks: list
    timings: dict = field(default_factory=dict)
    carver: VoxelCarver | None = None

    def per_frame(self) -> dict[str, float]:
        """Mean seconds per frame of the per-frame stages."""
        n = max(len(self.images), 1)
        return {k: v / n for k, v in self.timings.items() if k != "fit"}


def run_pipeline(rig: SyntheticRig, hand: HandModel, qs, *, rng: np.random.Generator | None = None,
                 voxel_size: float = 0.0025, combine: str = "and", n_backgrounds: int = 20,
                 silhouettes: SilhouettePipeline | None = None, progress: Callable[[int], None] | None = None,
                 on_image: Callable | None = None) -> PipelineResult:
    """Render, segment and carve a pose sequence with the synthetic rig.

    Parameters
    ----------
    rig : SyntheticRig
    hand : HandModel, whose pose ``qs`` the rendered surface follows
    qs : (T, nq) float, world poses (e.g. :meth:`SyntheticRig.place` of a sequence)
    rng : numpy Generator for the sensor noise and gain jumps (default seeded 0)
    voxel_size : float, metres (the paper's real data: 2.5 mm)
    combine : {"and", "or"}, see :class:`SilhouettePipeline`
    n_backgrounds : int, empty frames per camera for the background models (20: with fewer, the per-pixel
        spreads are so uncertain that Horprasert's thresholds pass several % of background pixels)
    silhouettes : SilhouettePipeline, optional, already fitted (then no background frames are rendered and
        ``combine`` and ``n_backgrounds`` are not used)
    progress : callable, called with the frame index after each frame
    on_image : callable, called with each VoxelImage as it is carved

    Returns
    -------
    PipelineResult
    """
    rng = np.random.default_rng(0) if rng is None else rng
    qs = np.atleast_2d(np.asarray(qs, dtype=np.float64))
    timings = {"fit": 0.0, "render": 0.0, "silhouettes": 0.0, "carving": 0.0}
    t0 = time.perf_counter()
    sil = silhouettes or SilhouettePipeline(combine=combine).fit(*rig.backgrounds(rng, n_backgrounds))
    carver = VoxelCarver(rig.rig, rig.bounds, voxel_size, cleanup="largest")
    timings["fit"] = time.perf_counter() - t0
    images, first_frame, first_masks = [], None, None
    for k, q in enumerate(qs):
        t0 = time.perf_counter()
        frame = rig.render_frame(hand, q, rng)
        t1 = time.perf_counter()
        masks = sil.masks(frame.color, frame.thermal)
        t2 = time.perf_counter()
        image = carver.carve(masks)
        t3 = time.perf_counter()
        timings["render"] += t1 - t0
        timings["silhouettes"] += t2 - t1
        timings["carving"] += t3 - t2
        if k == 0:
            first_frame, first_masks = frame, masks
        images.append(image)
        if on_image is not None:
            on_image(image)
        if progress is not None:
            progress(k)
    logger.info("pipeline over %d frames: %s", len(qs),
                ", ".join(f"{k} {v:.3f} s" for k, v in timings.items()))
    return PipelineResult(images=images, truth_q=qs, first_frame=first_frame, first_masks=first_masks,
                          timings=timings, carver=carver)
