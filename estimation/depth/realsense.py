"""Live depth from Intel RealSense cameras and their ``.bag`` recordings, through ``pyrealsense2``.

An optional source (the ``realsense`` extra: ``pip install 'handkin[realsense]'``). :func:`realsense_frames` opens a
camera (the first, or one by serial number) or plays a ``.bag`` file, and yields its depth images as the
tracker's depth path takes them, with the stream's :class:`~estimation.depth.Intrinsics`; feed them to
:func:`estimation.depth.depth_observations` and :meth:`estimation.tracker.Tracker.stream`. A recording is played
frame by frame, not in real time, so that no frame is dropped.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .exceptions import DepthError
from .intrinsics import Intrinsics

__all__ = ["RealSenseSource", "realsense_frames"]

log = logging.getLogger(__name__)

#: How long to wait for a frame before deciding that a recording has ended (milliseconds).
_WAIT_MS = 5000


def _pyrealsense2():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise ImportError("RealSense input needs pyrealsense2: pip install 'handkin[realsense]' (or pyrealsense2)"
                          ) from exc
    return rs


def _intrinsics(rs, profile, depth_scale: float) -> Intrinsics:
    """The :class:`Intrinsics` of a depth stream profile."""
    i = profile.as_video_stream_profile().get_intrinsics()
    coeffs = tuple(float(c) for c in i.coeffs)
    if not any(coeffs):
        distortion = None
    elif i.model in (rs.distortion.brown_conrady, rs.distortion.modified_brown_conrady):
        distortion = coeffs[:5]  # k1 k2 p1 p2 k3, OpenCV's order
    else:
        raise DepthError(f"the depth stream's distortion model {i.model} has no OpenCV equivalent here; "
                         "expected none or Brown-Conrady")
    return Intrinsics(fx=float(i.fx), fy=float(i.fy), cx=float(i.ppx), cy=float(i.ppy), width=int(i.width),
                      height=int(i.height), depth_scale=float(depth_scale), distortion=distortion)


class RealSenseSource:
    """A RealSense depth stream, live or from a ``.bag`` recording; iterate it for depth images.

    Parameters
    ----------
    bag : path-like, optional
        A recording to play (frame by frame); default a live camera.
    serial : str, optional
        The live camera's serial number; default the first camera found.
    width, height, fps : int, optional
        The live depth stream's mode (default the camera's own).
    max_frames : int, optional
        Stop after this many frames (a live camera streams until the iteration stops).

    Attributes
    ----------
    intrinsics : Intrinsics
        Of the depth stream, known once the source is open (:meth:`open`, or entering it as a context).
    """

    def __init__(self, *, bag: str | os.PathLike | None = None, serial: str | None = None,
                 width: int | None = None, height: int | None = None, fps: int | None = None,
                 max_frames: int | None = None):
        if bag is not None and serial is not None:
            raise ValueError("give a bag recording or a camera's serial number, not both")
        if bag is not None and not Path(bag).is_file():
            raise DepthError(f"{bag}: no such RealSense recording")
        if max_frames is not None and int(max_frames) < 1:
            raise ValueError(f"max_frames must be a positive number of frames, got {max_frames!r}")
        self.bag, self.serial = (None if bag is None else Path(bag)), serial
        self.mode = (width, height, fps)
        self.max_frames = None if max_frames is None else int(max_frames)
        self.intrinsics: Intrinsics | None = None
        self._pipeline = None

    def open(self) -> RealSenseSource:
        rs = _pyrealsense2()
        config = rs.config()
        if self.bag is not None:
            config.enable_device_from_file(str(self.bag), repeat_playback=False)
        elif self.serial is not None:
            config.enable_device(self.serial)
        width, height, fps = self.mode
        if any(v is not None for v in self.mode):
            config.enable_stream(rs.stream.depth, width or 0, height or 0, rs.format.z16, fps or 0)
        else:
            config.enable_stream(rs.stream.depth)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:  # pyrealsense2 reports a missing camera or a bad file this way
            where = self.bag if self.bag is not None else f"camera {self.serial or '(first found)'}"
            raise DepthError(f"{where}: RealSense could not start the depth stream ({exc})") from None
        device = profile.get_device()
        if self.bag is not None:
            device.as_playback().set_real_time(False)  # every frame, at the tracker's pace
        scale = device.first_depth_sensor().get_depth_scale()
        self.intrinsics = _intrinsics(rs, profile.get_stream(rs.stream.depth), scale)
        self._pipeline = pipeline
        log.info("RealSense depth %dx%d, %.6g m a unit, from %s", self.intrinsics.width, self.intrinsics.height,
                 scale, self.bag or self.serial or "the first camera")
        return self

    def close(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None

    def __enter__(self) -> RealSenseSource:
        return self.open() if self._pipeline is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self) -> Iterator[np.ndarray]:
        """Depth images (H, W) uint16 in the stream's units, until the recording ends or ``max_frames``."""
        if self._pipeline is None:
            self.open()
        n = 0
        while self.max_frames is None or n < self.max_frames:
            ok, frames = self._pipeline.try_wait_for_frames(_WAIT_MS)
            if not ok:
                if self.bag is None:
                    raise DepthError(f"camera {self.serial or '(first found)'}: no depth frame in {_WAIT_MS} ms")
                return  # the recording has ended
            depth = frames.get_depth_frame()
            if not depth:
                continue
            n += 1
            yield np.asanyarray(depth.get_data()).copy()


def realsense_frames(**options) -> tuple[Intrinsics, Iterator[np.ndarray]]:
    """Open a RealSense source (:class:`RealSenseSource` options) and return its intrinsics and its depth images;
    the stream stops when the iterator is exhausted or closed."""
    source = RealSenseSource(**options).open()

    def frames():
        try:
            yield from source
        finally:
            source.close()

    return source.intrinsics, frames()
