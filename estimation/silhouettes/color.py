"""Color silhouettes: the statistical background model of Horprasert, Harwood and Davis (1999).

The paper segments its color views with "statistical background subtraction with shadow suppression [9]";
[9] is T. Horprasert, D. Harwood and L. S. Davis, *A statistical approach for real-time robust background
subtraction and shadow detection*, ICCV Frame-Rate Workshop, 1999. Per pixel ``i`` and channel ``c``:

- the background is the mean ``E_i`` and standard deviation ``s_i`` of ``K`` training frames;
- a frame's colour ``I_i`` is compared with ``E_i`` by its **brightness distortion**
  ``alpha_i = argmin_a sum_c ((I_ic - a E_ic) / s_ic)^2 = sum_c I_ic E_ic / s_ic^2 / sum_c (E_ic / s_ic)^2``
  and its **chromaticity distortion** ``CD_i = sqrt(sum_c ((I_ic - alpha_i E_ic) / s_ic)^2)``;
- both are normalised per pixel by their RMS over the training frames,
  ``a_i = RMS_t(alpha_i - 1)`` and ``b_i = RMS_t(CD_i)``: ``alpha_hat = (alpha - 1) / a``, ``CD_hat = CD / b``;
- the thresholds come from the training frames themselves: ``tau_CD`` is the ``r``-quantile of ``CD_hat``
  over all pixels of all training frames, and ``[tau_alpha2, tau_alpha1]`` the central ``r`` interval of
  ``alpha_hat`` (equal tails), where ``r`` is the desired detection rate of background pixels;
- a pixel is FOREGROUND if ``CD_hat > tau_CD`` or ``alpha_hat < tau_alpha_lo`` (the paper's guard: very dark
  pixels have an unreliable chromaticity and would otherwise all read as shadow), else BACKGROUND if
  ``tau_alpha2 < alpha_hat < tau_alpha1``, else SHADOW if ``alpha_hat < 0``, else HIGHLIGHT.

Names follow the paper: ``tau_alpha1`` is the *upper* (positive) brightness threshold and ``tau_alpha2`` the
*lower* (negative) one.

Implementation guards, not in the paper: ``s`` is floored at ``min_std`` intensity levels (compressed video
has pixels that never change, whose ``s`` would be zero), and ``a`` and ``b`` are floored at the distortions
that a change of ``min_std`` levels produces (a shift of every channel for ``a``, of one channel for ``b``),
so that pixels static in training do not turn a quantisation step into foreground (``b``'s floor is the RMS
over the three channels of the chromaticity distortion of a ``min_std`` step in one channel).
"""

from __future__ import annotations

import enum
import logging

import cv2
import numpy as np
from scipy import ndimage

__all__ = ["HorprasertModel", "Label", "SilhouetteError", "clean_mask"]

logger = logging.getLogger(__name__)


class SilhouetteError(ValueError):
    """Bad input to a silhouette model: frames of the wrong shape, an unfitted model, a bad parameter."""


class Label(enum.IntEnum):
    """Pixel classes of the Horprasert model (stored as uint8)."""

    BACKGROUND = 0
    FOREGROUND = 1
    SHADOW = 2
    HIGHLIGHT = 3


def _frames(frames) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise SilhouetteError(f"frames must be (K, H, W, 3) color images, got shape {arr.shape}")
    if arr.shape[0] < 2:
        raise SilhouetteError(f"need at least 2 background frames to estimate a spread, got {arr.shape[0]}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise SilhouetteError(f"frames must be integer or float intensities, got dtype {arr.dtype}")
    return arr


class HorprasertModel:
    """Per-pixel color background model with brightness and chromaticity distortion (Horprasert et al. 1999).

    Parameters
    ----------
    detection_rate : float
        ``r`` in (0, 1): the fraction of training (background) pixel values that the thresholds accept.
    tau_alpha_lo : float or None
        Lower bound on the normalised brightness distortion below which a pixel is foreground, not
        shadow (the paper's ``tau_alpha_lo``, in units of ``a``, so negative). ``None`` turns the guard off.
    min_brightness : float or None
        The same guard stated on the raw brightness ratio: a pixel darker than ``min_brightness`` times its
        background (``alpha < min_brightness``) is foreground. Easier to choose across cameras than
        ``tau_alpha_lo`` because it does not depend on each pixel's noise ``a``. ``None`` turns it off.
    min_std : float
        Floor on the per-channel standard deviation, intensity levels (see the module notes). The default,
        2 levels, is OpenCV MOG2's floor (``varMin`` 4); raise it for video whose background frames were
        encoded separately from the frames to segment.
    chunk : int
        Training frames processed at a time (memory only).

    Attributes
    ----------
    mean_, std_ : (H, W, 3) float32
        ``E`` and ``s``.
    a_, b_ : (H, W) float32
        RMS brightness and chromaticity distortion over the training frames.
    tau_cd_, tau_alpha1_, tau_alpha2_ : float
        Thresholds on ``CD_hat`` and the upper and lower thresholds on ``alpha_hat``.
    n_frames_ : int
    """

    def __init__(
        self,
        *,
        detection_rate: float = 0.999,
        tau_alpha_lo: float | None = None,
        min_brightness: float | None = 0.3,
        min_std: float = 2.0,
        chunk: int = 16,
    ):
        if not 0.0 < detection_rate < 1.0:
            raise SilhouetteError(f"detection_rate must be in (0, 1), got {detection_rate}")
        if tau_alpha_lo is not None and not tau_alpha_lo < 0:
            raise SilhouetteError(f"tau_alpha_lo must be negative (units of a) or None, got {tau_alpha_lo}")
        if min_brightness is not None and not 0.0 <= min_brightness < 1.0:
            raise SilhouetteError(f"min_brightness must be in [0, 1) or None, got {min_brightness}")
        if not min_std > 0:
            raise SilhouetteError(f"min_std must be positive intensity levels, got {min_std}")
        if int(chunk) != chunk or chunk < 1:
            raise SilhouetteError(f"chunk must be a positive integer, got {chunk}")
        self.detection_rate = float(detection_rate)
        self.tau_alpha_lo = tau_alpha_lo
        self.min_brightness = min_brightness
        self.min_std = float(min_std)
        self.chunk = int(chunk)

    # ------------------------------------------------------------------ training
    def fit(self, frames) -> HorprasertModel:
        """Learn the background from ``frames`` (K, H, W, 3), intensities (any channel order), K >= 2."""
        frames = _frames(frames)
        k, h, w, _ = frames.shape
        total = np.zeros((h, w, 3), dtype=np.float64)
        total_sq = np.zeros((h, w, 3), dtype=np.float64)
        for start in range(0, k, self.chunk):
            block = frames[start : start + self.chunk].astype(np.float64)
            total += block.sum(axis=0)
            total_sq += np.square(block).sum(axis=0)
        mean = total / k
        var = np.maximum(total_sq / k - np.square(mean), 0.0)
        self._table_ = None
        self.mean_ = mean.astype(np.float32)
        self.std_ = np.maximum(np.sqrt(var), self.min_std).astype(np.float32)
        self._prepare(a=None, b=None)

        alpha = np.empty((k, h, w), dtype=np.float32)
        cd = np.empty((k, h, w), dtype=np.float32)
        for start in range(0, k, self.chunk):
            stop = min(start + self.chunk, k)
            alpha[start:stop], cd[start:stop] = self._distortions(frames[start:stop])
        a = np.sqrt(np.mean(np.square(alpha - 1.0, dtype=np.float32), axis=0, dtype=np.float64))
        b = np.sqrt(np.mean(np.square(cd, dtype=np.float32), axis=0, dtype=np.float64))
        a_floor, b_floor = self._quantisation_floors()
        self.a_ = np.maximum(a, a_floor).astype(np.float32)
        self.b_ = np.maximum(b, b_floor).astype(np.float32)
        self._prepare(a=self.a_, b=self.b_)

        alpha -= 1.0
        alpha *= self._inv_a
        cd *= self._inv_b
        r = self.detection_rate
        self.tau_cd_ = float(np.quantile(cd, r))
        lo, hi = np.quantile(alpha, [(1.0 - r) / 2.0, 1.0 - (1.0 - r) / 2.0])
        self.tau_alpha1_ = float(max(hi, 1e-6))
        self.tau_alpha2_ = float(min(lo, -1e-6))
        self.n_frames_ = int(k)
        logger.debug(
            "Horprasert fit on %d frames %dx%d: tau_CD %.3g, tau_alpha [%.3g, %.3g], median a %.3g, b %.3g",
            k,
            w,
            h,
            self.tau_cd_,
            self.tau_alpha2_,
            self.tau_alpha1_,
            float(np.median(self.a_)),
            float(np.median(self.b_)),
        )
        return self

    def _prepare(self, a, b) -> None:
        mean = self.mean_
        inv_s = 1.0 / self.std_
        self._w = mean * np.square(inv_s)  # E / s^2
        den = np.sum(np.square(mean * inv_s), axis=-1)
        self._inv_den = (1.0 / np.maximum(den, 1e-12)).astype(np.float32)
        self._inv_s = inv_s.astype(np.float32)
        if a is not None:
            self._inv_a = (1.0 / a).astype(np.float32)
            self._inv_b = (1.0 / b).astype(np.float32)

    def _quantisation_floors(self) -> tuple[np.ndarray, np.ndarray]:
        q = np.float32(self.min_std)
        shifted = self.mean_ + q
        alpha, _ = self._distortions(shifted[None])
        a_floor = np.abs(alpha[0] - 1.0)
        b_sq = np.zeros(self.mean_.shape[:2], dtype=np.float32)
        for c in range(3):
            one = self.mean_.copy()
            one[..., c] += q
            _, cd = self._distortions(one[None])
            b_sq += np.square(cd[0])
        return a_floor, np.sqrt(b_sq / 3.0)

    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise SilhouetteError("HorprasertModel is not fitted: call fit(background_frames) first")

    def _distortions(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw ``alpha`` and ``CD`` of frames (k, H, W, 3), each (k, H, W) float32."""
        img = frames.astype(np.float32, copy=False)
        alpha = np.einsum("khwc,hwc->khw", img, self._w, dtype=np.float32) * self._inv_den
        resid = img - alpha[..., None] * self.mean_
        resid *= self._inv_s
        cd = np.sqrt(np.einsum("khwc,khwc->khw", resid, resid, dtype=np.float32))
        return alpha, cd

    # ------------------------------------------------------------------ use
    def _frame(self, frame) -> np.ndarray:
        self._check_fitted()
        img = np.asarray(frame)
        if img.shape != self.mean_.shape:
            raise SilhouetteError(f"frame must be {self.mean_.shape} like the training frames, got {img.shape}")
        return img

    def distortions(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """Brightness and chromaticity distortion ``(alpha, CD)`` of one (H, W, 3) frame, each (H, W) float32."""
        alpha, cd = self._distortions(self._frame(frame)[None])
        return alpha[0], cd[0]

    def normalized_distortions(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """``(alpha_hat, CD_hat)`` of one (H, W, 3) frame, each (H, W) float32."""
        alpha, cd = self.distortions(frame)
        return (alpha - 1.0) * self._inv_a, cd * self._inv_b

    def classify(self, frame) -> np.ndarray:
        """Label every pixel of an (H, W, 3) frame: (H, W) uint8 with :class:`Label` values."""
        alpha, cd = self.distortions(frame)
        alpha_hat = (alpha - 1.0) * self._inv_a
        cd_hat = cd * self._inv_b
        labels = np.full(alpha.shape, Label.HIGHLIGHT, dtype=np.uint8)
        labels[alpha_hat < 0] = Label.SHADOW
        labels[(alpha_hat < self.tau_alpha1_) & (alpha_hat > self.tau_alpha2_)] = Label.BACKGROUND
        fg = cd_hat > self.tau_cd_
        if self.tau_alpha_lo is not None:
            fg |= alpha_hat < self.tau_alpha_lo
        if self.min_brightness is not None:
            fg |= alpha < self.min_brightness
        labels[fg] = Label.FOREGROUND
        return labels

    def segment(self, frame, *, where=None) -> np.ndarray:
        """Foreground mask of an (H, W, 3) frame, (H, W) bool (shadows and highlights are background).

        :meth:`classify`'s foreground in one compiled pass over the frame (:mod:`._kernels` says why); it
        differs from ``classify(frame) == Label.FOREGROUND`` only where float32 rounding meets a threshold.
        ``where`` ((H, W) bool): test only those pixels, the others are background (a silhouette combined by AND
        with another one needs only that one's pixels)."""
        from ._kernels import horprasert_foreground, horprasert_foreground_at

        img, table, tau_cd, lo, dark = self._kernel_args(frame)
        out = np.empty(img.shape[:2], dtype=bool)
        if where is None:
            horprasert_foreground(img, table, tau_cd, lo, dark, out)
        else:
            where = np.asarray(where, dtype=bool)
            if where.shape != out.shape:
                raise SilhouetteError(f"where must be the frame's {out.shape}, got {where.shape}")
            horprasert_foreground_at(img, table, tau_cd, lo, dark, np.ascontiguousarray(where), out)
        return out

    def _kernel_args(self, frame) -> tuple:
        """The compiled foreground test's arguments but its output: the checked, contiguous frame (uint8 or
        float32), the per-pixel table and the three thresholds."""
        img = self._frame(frame)
        if img.dtype != np.uint8 and img.dtype != np.float32:
            img = img.astype(np.float32)
        lo = -np.inf if self.tau_alpha_lo is None else float(self.tau_alpha_lo)
        dark = -np.inf if self.min_brightness is None else float(self.min_brightness)
        return np.ascontiguousarray(img), self._table, self.tau_cd_, lo, dark

    @property
    def _table(self) -> np.ndarray:
        """(H, W, 12) float32 per-pixel constants of :func:`._kernels.horprasert_foreground`, built once."""
        table = getattr(self, "_table_", None)
        if table is None or table.shape[:2] != self.mean_.shape[:2]:
            table = np.ascontiguousarray(np.concatenate(
                [self._w, self.mean_, self._inv_s, self._inv_den[..., None], self._inv_a[..., None],
                 self._inv_b[..., None]], axis=-1).astype(np.float32))
            self._table_ = table
        return table


def clean_mask(
    mask,
    *,
    opening: int = 3,
    min_area: float = 0.002,
    closing: int = 7,
    fill_holes: bool = True,
) -> np.ndarray:
    """Tidy a per-pixel silhouette (color or thermal) before carving.

    In order: a morphological opening with an ``opening`` x ``opening`` square (drops speckle), removal of
    8-connected blobs smaller than ``min_area`` (a fraction of the image, or a pixel count when >= 1), a
    closing with a ``closing`` x ``closing`` square (bridges seams), and filling of enclosed holes. Not part
    of the Horprasert model; 0 (or False) skips a step.

    Parameters
    ----------
    mask : (H, W) bool or integer, non-zero = inside

    Returns
    -------
    (H, W) bool
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise SilhouetteError(f"mask must be (H, W), got shape {m.shape}")
    for name, size in (("opening", opening), ("closing", closing)):
        if int(size) != size or size < 0:
            raise SilhouetteError(f"{name} must be a non-negative integer kernel size in pixels, got {size}")
    if not min_area >= 0:
        raise SilhouetteError(f"min_area must be >= 0 (image fraction, or pixels when >= 1), got {min_area}")
    out = (m != 0).astype(np.uint8)
    if opening > 1:
        out = cv2.morphologyEx(out, cv2.MORPH_OPEN, np.ones((int(opening), int(opening)), np.uint8))
    area = min_area * out.size if min_area < 1 else min_area
    if area > 0:
        # the blobs' areas from their labels (OpenCV's labelling with statistics costs five times more), and the
        # mask rewritten only when one is dropped
        n, labels = cv2.connectedComponents(out, connectivity=8)
        if n == 2:
            if np.count_nonzero(out) < area:
                out = np.zeros_like(out)
        elif n > 2:
            keep = np.bincount(labels.ravel(), minlength=n) >= area
            keep[0] = False
            if not keep[1:].all():
                out = keep[labels].astype(np.uint8)
    if closing > 1:
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((int(closing), int(closing)), np.uint8))
    result = out.astype(bool)
    if fill_holes:
        result = ndimage.binary_fill_holes(result)
    return result
