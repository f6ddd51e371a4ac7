"""The depth package's errors: one root, :class:`DepthError` (a ``ValueError``), for depth input that cannot be used.

A bad intrinsics file raises :class:`IntrinsicsError`; a folder without depth images or an unreadable image
raises :class:`DepthError`. A frame that cannot be used (no valid pixel, no hand, hand outside the user's box)
raises :class:`DepthFrameError`; :func:`~estimation.depth.load_depth_sequence` and
:func:`~estimation.depth.track_depth_sequence` catch it per frame, log a warning and flag the frame (``None``
image, the previous pose kept) instead of stopping the sequence.
"""

from __future__ import annotations

import os

__all__ = [
    "DepthError",
    "DepthFrameError",
    "IntrinsicsError",
]


class DepthError(ValueError):
    """Depth input that cannot be used: a bad intrinsics file, an unreadable image, an empty folder."""


class IntrinsicsError(DepthError):
    """An intrinsics file that is missing, malformed or holds impossible values."""


class DepthFrameError(DepthError):
    """One frame without a usable hand: no valid depth pixel, no blob large enough, or the hand outside the box.

    Sequence functions catch it per frame and flag the frame instead of stopping.

    Attributes
    ----------
    reason : str
        "no-valid-pixels", "no-hand" or "outside-box".
    path : str or None
        The frame's file, when known.
    """

    def __init__(self, message: str, *, reason: str, path: str | os.PathLike | None = None):
        self.reason = reason
        self.path = None if path is None else str(path)
        super().__init__(f"{path}: {message}" if path is not None else message)
