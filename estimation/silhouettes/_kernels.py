"""Compiled loops (numba) for the per-frame silhouettes of the multi-camera rig, where the whole-array NumPy form
costs most.

* :func:`horprasert_foreground`, for :meth:`~estimation.silhouettes.HorprasertModel.segment`: per pixel the
  brightness and chromaticity distortions and the foreground test in one pass over the frame, from one
  interleaved table of the model's per-pixel constants, instead of an einsum, a (H, W, 3) residual, a second
  einsum, a square root and six label passes over whole-frame float32 arrays (about 12 ms a 640 x 480 frame
  against 1-2 here; OpenCV's MOG2 ``apply`` takes about 3).
* :func:`gain_window`, for :meth:`~estimation.silhouettes.ThermalSilhouette.segment`: the gain's least squares
  over the border and the temperature window on the compensated frame in two passes, instead of float64 copies
  of both frames, a border mask and boolean indexing.
* :func:`window_and_foreground`, for :meth:`~estimation.silhouettes.ThermalSilhouette.segment_with` (the rig's
  silhouettes combined by AND): the two above in one pass over a camera's pair of frames, Horprasert's test only
  where the window holds, and the result's bounding box, so that the cleanup and the view terms that follow
  need not scan the whole frame for it. On this machine's memory a pass over a frame costs as much as the
  arithmetic in it.

They are the plain loops of what their callers document, in IEEE arithmetic (no fast-math): float32 as the NumPy
form, so that the foreground differs from it only where a sum's order changes its last bit at a threshold. They
release the GIL (``nogil``), so that the rig pipeline's silhouette stage runs beside its tracking stage. They are
imported by the methods that use them, not with the package.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["gain_window", "horprasert_foreground", "horprasert_foreground_at", "window_and_foreground"]


@numba.njit(cache=True, nogil=True, inline="always")
def _foreground(frame, table, y, x, tau_cd32, tau_lo, min_brightness):  # pragma: no cover - compiled
    """Horprasert's foreground test of pixel (y, x) (see :func:`horprasert_foreground`)."""
    t = table[y, x]
    i0 = np.float32(frame[y, x, 0])
    i1 = np.float32(frame[y, x, 1])
    i2 = np.float32(frame[y, x, 2])
    alpha = (i0 * t[0] + i1 * t[1] + i2 * t[2]) * t[9]
    r0 = (i0 - alpha * t[3]) * t[6]
    r1 = (i1 - alpha * t[4]) * t[7]
    r2 = (i2 - alpha * t[5]) * t[8]
    cd_hat = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2) * t[11]
    alpha_hat = (alpha - np.float32(1.0)) * t[10]
    return cd_hat > tau_cd32 or alpha_hat < tau_lo or alpha < min_brightness


@numba.njit(cache=True, nogil=True)
def horprasert_foreground(frame, table, tau_cd, tau_lo, min_brightness, out):  # pragma: no cover - compiled
    """Horprasert's foreground test of every pixel.

    Parameters
    ----------
    frame : (H, W, 3) uint8 or float32
    table : (H, W, 12) float32
        Per pixel ``E / s^2`` (3), ``E`` (3), ``1 / s`` (3), ``1 / sum (E / s)^2``, ``1 / a``, ``1 / b``.
    tau_cd : float, the threshold on ``CD_hat``
    tau_lo : float, the guard on ``alpha_hat`` (minus infinity: off)
    min_brightness : float, the guard on ``alpha`` (minus infinity: off)
    out : (H, W) bool, written: ``CD_hat > tau_cd`` or ``alpha_hat < tau_lo`` or ``alpha < min_brightness``
    """
    h, w = out.shape
    tau_cd32 = np.float32(tau_cd)
    for y in range(h):
        for x in range(w):
            out[y, x] = _foreground(frame, table, y, x, tau_cd32, tau_lo, min_brightness)


@numba.njit(cache=True, nogil=True)
def horprasert_foreground_at(frame, table, tau_cd, tau_lo, min_brightness, where, out):  # pragma: no cover
    """:func:`horprasert_foreground` at the pixels of ``where`` ((H, W) bool) only; ``out`` False elsewhere."""
    h, w = out.shape
    tau_cd32 = np.float32(tau_cd)
    for y in range(h):
        for x in range(w):
            if not where[y, x]:
                out[y, x] = False
                continue
            out[y, x] = _foreground(frame, table, y, x, tau_cd32, tau_lo, min_brightness)


@numba.njit(cache=True, nogil=True, inline="always")
def _border_gain(background, image, border, sat_b, sat_i):  # pragma: no cover - compiled
    """The gain ``m`` of ``image = m background`` over the border (see :func:`gain_window`); 0 without a usable
    pixel."""
    h, w = image.shape
    whole = 2 * border >= h or 2 * border >= w
    ab = 0.0
    aa = 0.0
    for y in range(h):
        inner = (not whole) and border <= y < h - border
        x = 0
        while x < w:
            if inner and x == border:
                x = w - border
                continue
            a = float(background[y, x])
            b = float(image[y, x])
            if np.isfinite(a) and np.isfinite(b) and a < sat_b and b < sat_i:
                ab += a * b
                aa += a * a
            x += 1
    if aa == 0.0:
        return 0.0
    return ab / aa


@numba.njit(cache=True, nogil=True, inline="always")
def _window_bounds(m, lo, hi):  # pragma: no cover - compiled
    """The least ``a`` and the greatest ``b`` with ``lo <= a / m`` and ``b / m <= hi`` in float64, so that
    ``a <= t <= b`` holds exactly where ``lo <= t / m <= hi`` does (division rounds monotonically) without a
    division per pixel."""
    a = lo * m
    for _ in range(64):  # a step or two from the product
        if not a / m >= lo:
            break
        a = np.nextafter(a, -np.inf)
    for _ in range(64):
        if a / m >= lo:
            break
        a = np.nextafter(a, np.inf)
    b = hi * m
    for _ in range(64):
        if not b / m <= hi:
            break
        b = np.nextafter(b, np.inf)
    for _ in range(64):
        if b / m <= hi:
            break
        b = np.nextafter(b, -np.inf)
    return a, b


@numba.njit(cache=True, nogil=True)
def gain_window(background, image, border, sat_b, sat_i, lo, hi, out):  # pragma: no cover - compiled
    """The gain ``m`` of ``image = m background`` over the border, and the window ``lo <= image / m <= hi``.

    Parameters
    ----------
    background, image : (H, W) float or integer
    border : int, pixels of the border frame (the whole image when it covers it)
    sat_b, sat_i : float, the pixels at or above these (per frame) are left out of the gain (infinity: none)
    lo, hi : float, the window
    out : (H, W) bool, written

    Returns
    -------
    m : float (0 when no pixel was usable, ``out`` then untouched)
    """
    h, w = out.shape
    m = _border_gain(background, image, border, sat_b, sat_i)
    if not m > 0.0:
        return m
    a, b = _window_bounds(m, lo, hi)
    for y in range(h):
        for x in range(w):
            t = float(image[y, x])
            out[y, x] = a <= t <= b
    return m


@numba.njit(cache=True, nogil=True)
def window_and_foreground(background, image, border, sat_b, sat_i, lo, hi, frame, table, tau_cd, tau_lo,
                          min_brightness, out, box):  # pragma: no cover - compiled
    """:func:`gain_window` and :func:`horprasert_foreground_at` on its window, combined by AND, in one pass over
    the frame, with the bounding box of the result.

    Parameters
    ----------
    background, image, border, sat_b, sat_i, lo, hi : the thermal camera's, as :func:`gain_window`
    frame, table, tau_cd, tau_lo, min_brightness : the color camera's, as :func:`horprasert_foreground`
    out : (H, W) bool, written: in the thermal window and color foreground
    box : (4,) int64, written: the first and one past the last row, the first and one past the last column of
        ``out``'s pixels (first > last when there are none)

    Returns
    -------
    m : float, the thermal gain (0 when no pixel was usable, or not positive: ``out`` and ``box`` then untouched)
    """
    h, w = out.shape
    m = _border_gain(background, image, border, sat_b, sat_i)
    if not m > 0.0:
        return m
    tau_cd32 = np.float32(tau_cd)
    a, b = _window_bounds(m, lo, hi)
    r0, r1, c0, c1 = h, 0, w, 0
    for y in range(h):
        row = False
        for x in range(w):
            t = float(image[y, x])
            inside = a <= t <= b and _foreground(frame, table, y, x, tau_cd32, tau_lo, min_brightness)
            out[y, x] = inside
            if inside:
                row = True
                if x < c0:
                    c0 = x
                if x >= c1:
                    c1 = x + 1
        if row:
            if y < r0:
                r0 = y
            r1 = y + 1
    box[0], box[1], box[2], box[3] = r0, r1, c0, c1
    return m
