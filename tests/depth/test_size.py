"""A depth track of the adult hand estimates the hand's overall size (estimation.depth.track_depth_sequence,
size="auto"), and a hand given is held at its size."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.calibration.hands import depth_frames
from estimation.depth import (
    SIZE_FRAMES,
    SR305_INTRINSICS,
    depth_ecm,
    depth_observation,
    stream_depth,
    track_depth_sequence,
)
from handkin import HandDimensions, HandModel
from handkin.sequences import make_sequence

INTR = SR305_INTRINSICS


@pytest.fixture(scope="module")
def small_hand_frames():
    """Depth images of a hand 0.85 times the adult's size through the first frames of the wave."""
    small = HandModel.adult(scale=0.85)
    images, placed = depth_frames(small, make_sequence("wave", small, 40)[:SIZE_FRAMES + 1], INTR)
    return small, images, placed


def test_the_size_is_estimated(small_hand_frames):
    small, images, placed = small_hand_frames
    observations = [depth_observation(d, INTR) for d in images]
    track, _, _ = track_depth_sequence(None, INTR, observations=observations, redetect="on-failure")
    scale = track.extras["scale"]
    assert np.ptp(scale) == 0 and abs(scale[0] - 0.85) < 0.02, scale[0]
    sized = HandModel.adult().scaled(float(scale[0]))
    estimated = np.mean([np.linalg.norm(sized.fingertips(q) - small.fingertips(t), axis=1).mean()
                         for q, t in zip(track.q, placed, strict=True)])
    held, _, _ = track_depth_sequence(None, INTR, observations=observations, redetect="on-failure", size="fixed")
    assert "scale" not in held.extras
    adult = HandModel.adult()
    at_adult = np.mean([np.linalg.norm(adult.fingertips(q) - small.fingertips(t), axis=1).mean()
                        for q, t in zip(held.q, placed, strict=True)])
    assert estimated < 0.6 * at_adult, (estimated, at_adult)
    frames = list(stream_depth(images, INTR, redetect="on-failure"))
    assert len(frames) == len(images) and all(f.scale == pytest.approx(scale[0], abs=1e-9) for f in frames)


def test_a_given_hand_keeps_its_size(small_hand_frames):
    _, images, _ = small_hand_frames
    observations = [depth_observation(d, INTR) for d in images[:2]]
    track, _, _ = track_depth_sequence(None, INTR, hand=HandModel(), observations=observations,
                                       redetect="on-failure")
    assert "scale" not in track.extras
    with pytest.raises(ValueError, match="dimensions"):
        track_depth_sequence(None, INTR, hand=HandModel(), observations=observations, size="estimate")
    with pytest.raises(ValueError, match="size"):
        track_depth_sequence(None, INTR, observations=observations, size="sometimes")
    est, _, _ = track_depth_sequence(None, INTR, hand=HandModel(), observations=observations, size="estimate",
                                     dimensions=HandDimensions.adult(), redetect="on-failure")
    assert "scale" in est.extras


def test_an_ecm_given_is_of_one_hand(small_hand_frames):
    """An ECM is built for one hand: with one given, the size is not estimated ("auto" keeps it, and "estimate" is
    refused before any frame is read)."""
    _, images, _ = small_hand_frames
    ecm = depth_ecm(HandModel())
    with pytest.raises(ValueError, match="leave out ecm"):
        next(stream_depth(images, INTR, ecm=ecm, size="estimate"))
    first = next(stream_depth(images, INTR, ecm=ecm))
    assert first.scale == 1.0
