"""Thermal silhouettes: a temperature window with automatic-gain compensation (paper, section 2), and a reader
of the raw sensor counts in FLIR radiometric JPEGs.

Skin lies in a narrow temperature band (the paper: 26-28 C), so a silhouette is the set of pixels whose
temperature falls in a window. Cameras whose automatic gain control cannot be turned off rescale their
intensities from frame to frame; the paper (after Yalcin et al.) models the change as ``I_t = m I_0`` between
the current frame and a reference (background) frame, estimates ``m`` by least squares through the origin over
a border mask (the hand is in the middle), leaving out pixels near saturation in either frame, and divides it
out before thresholding. The intercept is deliberately not fitted: the paper found it adds noise from the
foreground that leaks into the border.

Reading FLIR radiometric JPEGs (no exiftool binary; standard library, NumPy and OpenCV only):

1. Walk the JPEG markers up to start-of-scan. Every APP1 segment (``FF E1``) whose payload starts with
   ``b"FLIR\\0"`` carries one part of the FLIR "FFF" block: payload byte 5 is ``0x01``, byte 6 the part number,
   byte 7 the last part number, and the data start at byte 8. Concatenated in part order they give the FFF block.
2. The FFF block starts with ``b"FFF\\0"``; the big-endian uint32s at 0x14, 0x18 and 0x1C are the format
   version (100-199; otherwise the block is little-endian), the offset of the record directory and the number
   of records. Each 32-byte directory entry holds the record type (uint16 at 0), its offset (uint32 at 0x0C,
   from the start of the block) and length (uint32 at 0x10).
3. Record type 1 (RawData): its first uint16 reads 2 in the record's byte order (that is how the order is
   told), width and height are uint16 at bytes 2 and 4, the image starts at byte 0x20. It is either a PNG
   (16-bit, decoded with :func:`cv2.imdecode`; FLIR writes the samples in the record's byte order, so a
   little-endian record's PNG is byte-swapped after decoding), a TIFF (decoded with :func:`cv2.imdecode`),
   or ``width * height`` uint16 in the record's byte order.
4. Record type 0x20 (CameraInfo), same byte-order rule: float32 emissivity at 0x20, object distance (m) 0x24,
   reflected apparent, atmospheric and IR-window temperatures (K) at 0x28, 0x2C, 0x30, IR-window transmission
   0x34, relative humidity 0x3C, Planck R1, B, F at 0x58, 0x5C, 0x60, atmospheric transmission alpha1, alpha2,
   beta1, beta2, X at 0x70-0x80, Planck O (int32) at 0x308 and R2 (float32) at 0x30C, camera model
   (string[32]) at 0xD4. These are the offsets ExifTool's FLIR module documents.

Counts become temperature with FLIR's Planck model (:class:`PlanckCalibration`): the object's radiance is the
measured one corrected for emissivity, the reflected surroundings and the atmosphere, and
``T = B / ln(R1 / (R2 (raw_obj + O)) + F)``.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from estimation.silhouettes.color import HorprasertModel, SilhouetteError

__all__ = [
    "FlirFormatError",
    "FlirImage",
    "PlanckCalibration",
    "ThermalSilhouette",
    "border_mask",
    "estimate_gain",
    "read_flir_jpeg",
]

logger = logging.getLogger(__name__)

_KELVIN = 273.15


class FlirFormatError(SilhouetteError):
    """A file that is not a FLIR radiometric JPEG, or whose FLIR segments are truncated or unsupported."""


# ---------------------------------------------------------------------- gain compensation
def border_mask(shape: tuple[int, int], width: int | None = None) -> np.ndarray:
    """A frame of ``width`` pixels around an image of ``shape`` (H, W): (H, W) bool, True on the border.

    ``width=None`` takes 10 % of the shorter side (at least one pixel).
    """
    if len(shape) != 2 or min(shape) < 1:
        raise SilhouetteError(f"shape must be (H, W) with positive sizes, got {shape}")
    h, w = int(shape[0]), int(shape[1])
    if width is None:
        width = max(1, int(round(0.1 * min(h, w))))
    if int(width) != width or width < 1:
        raise SilhouetteError(f"border width must be a positive integer number of pixels, got {width}")
    width = int(width)
    mask = np.ones((h, w), dtype=bool)
    if 2 * width < h and 2 * width < w:
        mask[width : h - width, width : w - width] = False
    return mask


def _saturation_of(image: np.ndarray, saturation: float | None) -> float | None:
    if saturation is not None:
        return float(saturation)
    if np.issubdtype(image.dtype, np.integer):
        return float(np.iinfo(image.dtype).max)
    return None


def estimate_gain(
    background,
    current,
    *,
    border_width: int | None = None,
    mask=None,
    saturation: float | None = None,
    saturation_margin: float = 0.02,
) -> float:
    """Gain ``m`` of ``current = m * background`` by least squares through the origin over a border mask.

    ``m = sum(I_0 I_t) / sum(I_0^2)`` over the pixels of the mask that are below
    ``saturation * (1 - saturation_margin)`` in both frames.

    Parameters
    ----------
    background, current : (H, W) array
        Reference frame ``I_0`` and current frame ``I_t``, raw intensities (counts or grey levels).
    border_width : int, optional
        Width in pixels of the border mask (:func:`border_mask`; default 10 % of the shorter side).
    mask : (H, W) bool, optional
        Pixels to use instead of the border (for a hand that is not in the middle).
    saturation : float, optional
        Sensor full scale; defaults to the integer dtype's maximum (255, 65535). ``None`` with float images
        disables the saturation test.
    saturation_margin : float
        Fraction of full scale counted as "near saturation".

    Returns
    -------
    float
        ``m`` (> 0).
    """
    i0 = np.asarray(background)
    it = np.asarray(current)
    if i0.ndim != 2 or i0.shape != it.shape:
        raise SilhouetteError(f"background and current must be (H, W) of the same shape, got {i0.shape}, {it.shape}")
    if not 0.0 <= saturation_margin < 1.0:
        raise SilhouetteError(f"saturation_margin must be in [0, 1), got {saturation_margin}")
    if mask is None:
        use = border_mask(i0.shape, border_width)
    else:
        use = np.asarray(mask, dtype=bool)
        if use.shape != i0.shape:
            raise SilhouetteError(f"mask must be {i0.shape}, got {use.shape}")
    sat = _saturation_of(i0, saturation)
    sat_t = _saturation_of(it, saturation)
    a = i0.astype(np.float64)
    b = it.astype(np.float64)
    use = use & np.isfinite(a) & np.isfinite(b)
    if sat is not None:
        use &= a < sat * (1.0 - saturation_margin)
    if sat_t is not None:
        use &= b < sat_t * (1.0 - saturation_margin)
    a, b = a[use], b[use]
    den = float(np.dot(a, a))
    if a.size == 0 or den == 0.0:
        raise SilhouetteError("no usable (unsaturated, non-zero) pixels in the gain mask")
    m = float(np.dot(a, b)) / den
    if not m > 0:
        raise SilhouetteError(f"estimated gain {m} is not positive: do the two frames show the same scene?")
    return m


# ---------------------------------------------------------------------- the silhouette
class ThermalSilhouette:
    """Silhouette by a temperature window, with optional automatic-gain compensation against a reference.

    Parameters
    ----------
    window : (float, float)
        ``(lo, hi)`` inclusive, in the units ``to_celsius`` returns (degrees C by default): the paper's skin
        window is 26-28 C.
    to_celsius : callable, optional
        Maps a (H, W) float array of (gain-compensated) intensities to temperature, e.g.
        :meth:`PlanckCalibration.counts_to_celsius` for raw FLIR counts. ``None``: the image already is
        in degrees (identity).
    compensate_gain : bool
        Estimate and divide out the gain against the frame given to :meth:`fit`.
    border_width, saturation, saturation_margin
        Passed to :func:`estimate_gain`.

    Attributes
    ----------
    background_ : (H, W) float64
        The reference frame ``I_0`` (after :meth:`fit`).
    """

    def __init__(
        self,
        *,
        window: tuple[float, float] = (26.0, 28.0),
        to_celsius: Callable[[np.ndarray], np.ndarray] | None = None,
        compensate_gain: bool = True,
        border_width: int | None = None,
        saturation: float | None = None,
        saturation_margin: float = 0.02,
    ):
        lo, hi = (float(v) for v in window)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise SilhouetteError(f"window must be (lo, hi) with lo < hi, got {window}")
        if to_celsius is not None and not callable(to_celsius):
            raise SilhouetteError(f"to_celsius must be callable or None, got {type(to_celsius).__name__}")
        self.window = (lo, hi)
        self.to_celsius = to_celsius
        self.compensate_gain = bool(compensate_gain)
        self.border_width = border_width
        self.saturation = saturation
        self.saturation_margin = float(saturation_margin)

    def fit(self, background) -> ThermalSilhouette:
        """Keep ``background`` (H, W) as the gain reference ``I_0``."""
        bg = np.asarray(background)
        if bg.ndim != 2:
            raise SilhouetteError(f"background must be an (H, W) thermal image, got shape {bg.shape}")
        self.background_ = bg
        return self

    def estimate_gain(self, current) -> float:
        """``m`` of ``current = m * background_`` (see :func:`estimate_gain`)."""
        if not hasattr(self, "background_"):
            raise SilhouetteError("no reference frame: call fit(background) before estimating the gain")
        return estimate_gain(
            self.background_,
            current,
            border_width=self.border_width,
            saturation=self.saturation,
            saturation_margin=self.saturation_margin,
        )

    @staticmethod
    def compensate(current, m: float) -> np.ndarray:
        """Undo a gain: ``current / m`` as float64 (H, W)."""
        if not m > 0:
            raise SilhouetteError(f"gain m must be positive, got {m}")
        return np.asarray(current, dtype=np.float64) / m

    def temperature(self, image) -> np.ndarray:
        """Gain-compensated (when fitted and enabled) temperature of an (H, W) image, float64."""
        img = np.asarray(image)
        if img.ndim != 2:
            raise SilhouetteError(f"image must be an (H, W) thermal image, got shape {img.shape}")
        if self.compensate_gain and hasattr(self, "background_"):
            img = self.compensate(img, self.estimate_gain(img))
        else:
            img = img.astype(np.float64)
        temp = img if self.to_celsius is None else np.asarray(self.to_celsius(img), dtype=np.float64)
        if temp.shape != img.shape:
            raise SilhouetteError(f"to_celsius must keep the image shape {img.shape}, returned {temp.shape}")
        return temp

    def _kernel_args(self, img: np.ndarray) -> tuple | None:
        """The compiled gain's arguments after the image (border, the two saturation levels), or None when the
        compiled form does not apply (a ``to_celsius``, no gain compensation, no reference of the image's
        shape)."""
        if not (self.to_celsius is None and self.compensate_gain and hasattr(self, "background_")
                and img.ndim == 2 and img.shape == self.background_.shape):
            return None
        sat_b = _saturation_of(self.background_, self.saturation)
        sat_i = _saturation_of(img, self.saturation)
        keep = 1.0 - self.saturation_margin
        width = self.border_width
        if width is None:
            width = max(1, int(round(0.1 * min(img.shape))))
        return (int(width), np.inf if sat_b is None else sat_b * keep, np.inf if sat_i is None else sat_i * keep)

    def segment(self, image) -> np.ndarray:
        """Silhouette of an (H, W) thermal image: pixels with ``lo <= T <= hi``, (H, W) bool.

        Without ``to_celsius``, the gain and the window in one compiled pass each (:mod:`._kernels`); the same
        pixels as the window on :meth:`temperature`, but where the gain's last bit (its sum's order) moves a
        pixel across an edge of the window."""
        lo, hi = self.window
        img = np.asarray(image)
        args = self._kernel_args(img)
        if args is not None:
            from ._kernels import gain_window

            out = np.zeros(img.shape, dtype=bool)
            m = gain_window(self.background_, img, *args, lo, hi, out)
            if m > 0:
                return out
            # no usable pixel or a non-positive gain: the checked path below says which
        temp = self.temperature(image)
        return (temp >= lo) & (temp <= hi)

    def segment_with(self, image, color: HorprasertModel, frame) -> tuple[np.ndarray, np.ndarray]:
        """This window's silhouette of ``image`` AND ``color``'s foreground of ``frame`` (the camera's color image,
        co-registered), with the result's bounding box.

        The same mask as ``self.segment(image) & color.segment(frame, where=...)``: with the compiled gain, one
        compiled pass over both images (:func:`._kernels.window_and_foreground`) that tests the color model only
        inside the window; otherwise those two calls.

        Returns
        -------
        mask : (H, W) bool
        box : (4,) int64, the mask's first and one past its last row, first and one past its last column (first
            > last when it is empty)
        """
        img = np.asarray(image)
        args = self._kernel_args(img)
        if args is not None:
            from ._kernels import window_and_foreground

            rgb, table, tau_cd, lo_alpha, dark = color._kernel_args(frame)
            if rgb.shape[:2] == img.shape:
                out = np.empty(img.shape, dtype=bool)
                box = np.empty(4, dtype=np.int64)
                lo, hi = self.window
                if window_and_foreground(self.background_, img, *args, lo, hi, rgb, table, tau_cd, lo_alpha, dark,
                                         out, box) > 0:
                    return out, box
        mask = self.segment(img)
        mask &= color.segment(frame, where=mask)
        return mask, _box_of(mask)


def _box_of(mask: np.ndarray) -> np.ndarray:
    """(4,) int64: first and one past the last row, first and one past the last column of ``mask``'s pixels."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return np.array([mask.shape[0], 0, mask.shape[1], 0], dtype=np.int64)
    cols = np.flatnonzero(mask.any(axis=0))
    return np.array([rows[0], rows[-1] + 1, cols[0], cols[-1] + 1], dtype=np.int64)


# ---------------------------------------------------------------------- FLIR radiometric JPEGs
@dataclass(frozen=True)
class PlanckCalibration:
    """FLIR's radiometric model: camera Planck constants plus the object and atmosphere parameters.

    Temperatures in degrees C, distance in metres, humidity as a fraction.
    """

    R1: float
    B: float
    F: float
    O: float
    R2: float
    emissivity: float = 1.0
    reflected_c: float = 20.0
    atmosphere_c: float = 20.0
    distance_m: float = 1.0
    humidity: float = 0.5
    window_c: float = 20.0
    window_transmission: float = 1.0
    alpha1: float = 0.006569
    alpha2: float = 0.01262
    beta1: float = -0.002276
    beta2: float = -0.00667
    x: float = 1.9

    def __post_init__(self):
        if not (self.R1 > 0 and self.R2 > 0 and self.B > 0):
            raise FlirFormatError(f"Planck R1, R2 and B must be positive, got {self.R1}, {self.R2}, {self.B}")
        if not 0.0 < self.emissivity <= 1.0:
            raise FlirFormatError(f"emissivity must be in (0, 1], got {self.emissivity}")
        if not 0.0 < self.window_transmission <= 1.0:
            raise FlirFormatError(f"window transmission must be in (0, 1], got {self.window_transmission}")

    def _raw_of(self, celsius) -> np.ndarray:
        """Counts a black body at ``celsius`` produces (Planck's law in FLIR's form)."""
        kelvin = np.asarray(celsius, dtype=np.float64) + _KELVIN
        return self.R1 / (self.R2 * (np.exp(self.B / kelvin) - self.F)) - self.O

    def transmission(self) -> float:
        """Atmospheric transmission over half the object distance (FLIR splits the path at the IR window)."""
        t = self.atmosphere_c
        h2o = self.humidity * math.exp(1.5587 + 0.06939 * t - 0.00027816 * t**2 + 0.00000068455 * t**3)
        d = math.sqrt(self.distance_m / 2.0)
        return self.x * math.exp(-d * (self.alpha1 + self.beta1 * math.sqrt(h2o))) + (1.0 - self.x) * math.exp(
            -d * (self.alpha2 + self.beta2 * math.sqrt(h2o))
        )

    def _terms(self) -> tuple[float, float]:
        """``raw_obj = gain * raw - offset``."""
        e, irt, tau = self.emissivity, self.window_transmission, self.transmission()
        refl = self._raw_of(self.reflected_c)
        atm = self._raw_of(self.atmosphere_c)
        win = self._raw_of(self.window_c)
        offset = (
            (1.0 - e) / e * refl
            + (1.0 - tau) / e / tau * atm
            + (1.0 - irt) / e / tau / irt * win
            + (1.0 - tau) / e / tau / irt / tau * atm
        )
        gain = 1.0 / (e * tau * irt * tau)
        return gain, float(offset)

    def counts_to_celsius(self, raw) -> np.ndarray:
        """Raw sensor counts (any shape) -> object temperature, degrees C (float64; NaN where undefined)."""
        gain, offset = self._terms()
        obj = gain * np.asarray(raw, dtype=np.float64) - offset
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.B / np.log(self.R1 / (self.R2 * (obj + self.O)) + self.F) - _KELVIN

    def celsius_to_counts(self, celsius) -> np.ndarray:
        """Inverse of :meth:`counts_to_celsius`: object temperature (degrees C) -> raw counts (float64)."""
        gain, offset = self._terms()
        return (self._raw_of(celsius) + offset) / gain


@dataclass(frozen=True, eq=False)
class FlirImage:
    """The thermal content of a FLIR radiometric JPEG.

    Attributes
    ----------
    raw : (H, W) uint16
        Sensor counts.
    calibration : PlanckCalibration
    camera_model : str
    raw_format : str
        ``"PNG"``, ``"TIFF"`` or ``"RAW"``: how the counts were stored.
    byte_order : str
        ``"<"`` or ``">"``: the RawData record's byte order.
    """

    raw: np.ndarray
    calibration: PlanckCalibration
    camera_model: str
    raw_format: str
    byte_order: str

    def celsius(self) -> np.ndarray:
        """Object temperature per pixel, (H, W) float64, degrees C."""
        return self.calibration.counts_to_celsius(self.raw)


def _jpeg_flir_payload(data: bytes, path) -> bytes:
    if data[:2] != b"\xff\xd8":
        raise FlirFormatError(f"{path} is not a JPEG (no SOI marker)")
    parts: dict[int, bytes] = {}
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise FlirFormatError(f"{path}: corrupt JPEG marker at byte {pos}")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        if marker in (0xDA, 0xD9):  # start of scan / end of image: no more metadata
            break
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        payload = data[pos + 4 : pos + 2 + length]
        if marker == 0xE1 and payload[:5] == b"FLIR\x00" and len(payload) >= 8:
            parts[payload[6]] = payload[8:]
        pos += 2 + length
    if not parts:
        raise FlirFormatError(f"{path} has no FLIR APP1 segment: not a FLIR radiometric JPEG")
    missing = sorted(set(range(max(parts) + 1)) - set(parts))
    if missing:
        raise FlirFormatError(f"{path}: FLIR APP1 parts {missing} are missing")
    return b"".join(parts[i] for i in sorted(parts))


def _record_order(rec: bytes) -> str:
    (first,) = struct.unpack(">H", rec[:2])
    return "<" if first >= 0x100 else ">"


def _decode_raw(rec: bytes, path) -> tuple[np.ndarray, str, str]:
    if len(rec) < 0x20:
        raise FlirFormatError(f"{path}: RawData record is truncated ({len(rec)} bytes)")
    order = _record_order(rec)
    width, height = struct.unpack(order + "HH", rec[2:6])
    blob = rec[0x20:]
    if blob[:8] == b"\x89PNG\r\n\x1a\n" or blob[:4] in (b"II*\x00", b"MM\x00*"):
        kind = "PNG" if blob[:4] == b"\x89PNG" else "TIFF"
        img = cv2.imdecode(np.frombuffer(blob, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2:
            raise FlirFormatError(f"{path}: cannot decode the embedded {kind} thermal image")
        img = img.astype(np.uint16, copy=False)
        if kind == "PNG" and order == "<":
            img = img.byteswap()  # PNG is big-endian; FLIR stored little-endian samples in it
    elif len(blob) >= 2 * width * height > 0:
        img = np.frombuffer(blob[: 2 * width * height], dtype=np.dtype(order + "u2")).reshape(height, width)
        kind = "RAW"
    else:
        raise FlirFormatError(f"{path}: unrecognised RawData ({len(blob)} bytes for {width} x {height})")
    if img.shape != (height, width):
        raise FlirFormatError(f"{path}: thermal image is {img.shape}, the record says {height} x {width}")
    return np.ascontiguousarray(img, dtype=np.uint16), kind, order


def _decode_camera_info(rec: bytes, path) -> tuple[PlanckCalibration, str]:
    if len(rec) < 0x310:
        raise FlirFormatError(f"{path}: CameraInfo record is truncated ({len(rec)} bytes, need 784)")
    order = _record_order(rec)

    def f32(off: int) -> float:
        return struct.unpack(order + "f", rec[off : off + 4])[0]

    humidity = f32(0x3C)
    humidity = humidity / 100.0 if humidity > 2.0 else humidity
    cal = PlanckCalibration(
        R1=f32(0x58),
        B=f32(0x5C),
        F=f32(0x60),
        O=float(struct.unpack(order + "i", rec[0x308:0x30C])[0]),
        R2=f32(0x30C),
        emissivity=f32(0x20),
        distance_m=f32(0x24),
        reflected_c=f32(0x28) - _KELVIN,
        atmosphere_c=f32(0x2C) - _KELVIN,
        window_c=f32(0x30) - _KELVIN,
        window_transmission=f32(0x34),
        humidity=humidity,
        alpha1=f32(0x70),
        alpha2=f32(0x74),
        beta1=f32(0x78),
        beta2=f32(0x7C),
        x=f32(0x80),
    )
    model = rec[0xD4:0xF4].split(b"\x00", 1)[0].decode("latin-1")
    return cal, model


def read_flir_jpeg(path) -> FlirImage:
    """Read the raw thermal counts and the radiometric calibration of a FLIR radiometric JPEG.

    See the module docstring for the layout that is parsed.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    FlirImage
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FlirFormatError(f"cannot read {path}: {exc}") from exc
    fff = _jpeg_flir_payload(data, path)
    if len(fff) < 0x40 or fff[:4] not in (b"FFF\x00", b"AFF\x00"):
        raise FlirFormatError(f"{path}: the FLIR segment does not start with an FFF header")
    order = ">"
    (version,) = struct.unpack(">I", fff[0x14:0x18])
    if not 100 <= version < 200:
        order = "<"
        (version,) = struct.unpack("<I", fff[0x14:0x18])
        if not 100 <= version < 200:
            raise FlirFormatError(f"{path}: unsupported FFF version")
    dir_off, n_rec = struct.unpack(order + "II", fff[0x18:0x20])
    if dir_off + 32 * n_rec > len(fff):
        raise FlirFormatError(f"{path}: truncated FFF record directory")
    raw = cal = None
    model, kind, byte_order = "", "", ""
    for i in range(n_rec):
        entry = fff[dir_off + 32 * i : dir_off + 32 * (i + 1)]
        (rtype,) = struct.unpack(order + "H", entry[:2])
        off, length = struct.unpack(order + "II", entry[0x0C:0x14])
        if rtype == 0:
            continue
        if off + length > len(fff):
            raise FlirFormatError(f"{path}: FFF record {i} (type {rtype:#x}) runs past the end of the block")
        rec = fff[off : off + length]
        if rtype == 0x01:
            raw, kind, byte_order = _decode_raw(rec, path)
        elif rtype == 0x20:
            cal, model = _decode_camera_info(rec, path)
    if raw is None:
        raise FlirFormatError(f"{path}: no RawData record (the JPEG is not radiometric)")
    if cal is None:
        raise FlirFormatError(f"{path}: no CameraInfo record (no Planck constants)")
    logger.debug("%s: %s %dx%d raw (%s, %s)", path.name, model, raw.shape[1], raw.shape[0], kind, byte_order)
    return FlirImage(raw=raw, calibration=cal, camera_model=model, raw_format=kind, byte_order=byte_order)
