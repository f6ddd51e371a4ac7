"""A hand in front of a wall: the depth tracker never puts the palm on the wall.

The rendered hand (capsules and an ellipsoid palm, 0.85 of the model's size, not its shape) is 0.4 m before the
camera and a flat wall 0.5 m behind it fills every pixel the hand does not. The segmentation must keep the hand and
the tracker must not follow a fit that leaves it: a fit that lands on the wall while the data stay is a lost frame,
kept at the previous pose and flagged, never passed off as a motion."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, depth_ecm, stream_depth
from estimation.render import HandSurface, render_depth
from estimation.rig import place_before_camera
from handkin import HandModel
from handkin.sequences import make_sequence

INTR = SR305_INTRINSICS
WALL = 0.9  # metres from the camera: 0.5 m behind the hand


@pytest.fixture(scope="module")
def before_wall():
    """Six frames of the wave (every third, a video's motion), a hand of 0.85 the model's size, the wall behind."""
    small = HandModel.adult(scale=0.85)
    truth = place_before_camera(small, make_sequence("wave", small)[60:78:3], distance=0.4)
    surface = HandSurface(small)
    rng = np.random.default_rng(0)
    frames = []
    for q in truth:
        depth = render_depth(small, q, INTR, surface=surface, noise=0.001, rng=rng).copy()
        depth[depth == 0] = round(WALL / INTR.depth_scale)
        frames.append(depth)
    return small, truth, frames


def _palm_offsets(track, truth) -> np.ndarray:
    return np.linalg.norm(np.array([f.q[:3] for f in track]) - truth[:, :3], axis=1)


@pytest.mark.parametrize("redetect", ["on-failure", "always"])
def test_the_palm_stays_on_the_hand_before_a_wall(hand, before_wall, redetect):
    small, truth, frames = before_wall
    track = list(stream_depth(frames, INTR, hand=hand, redetect=redetect))
    offsets = _palm_offsets(track, truth)
    print(f"\nbefore a wall ({redetect}): palm origin {1000 * offsets.max():.1f} mm from the truth at most; "
          f"flags {[sorted(f.flags) for f in track]}")
    assert len(track) == len(truth)
    assert offsets.max() < 0.03  # the 0.85-size hand's palm, tracked by the adult model; the wall is 0.5 m away
    assert not any(f.flags & {"kept-previous", "no-hand"} for f in track)


def test_a_fit_that_lands_on_the_wall_keeps_the_previous_pose(hand, before_wall):
    """Every fit of the fourth frame is moved 0.5 m back, onto the wall, as a fit that slid off the hand would be:
    the frame keeps the third frame's pose and says so, and the next frame tracks on from there."""
    small, truth, frames = before_wall
    ecm = depth_ecm(hand)
    real_fit = ecm.fit
    seen = []

    def onto_the_wall(image, q0, **kw):
        res = real_fit(image, q0, **kw)
        if not any(image is s for s in seen):
            seen.append(image)
        if len(seen) == 4 and image is seen[3]:
            far = res.q.copy()
            far[2] += WALL - 0.4
            return dataclasses.replace(res, q=far)
        return res

    ecm.fit = onto_the_wall
    track = list(stream_depth(frames, INTR, hand=hand, ecm=ecm, redetect="on-failure"))
    assert len(seen) == len(frames)
    assert "kept-previous" in track[3].flags, track[3].flags
    np.testing.assert_array_equal(track[3].q, track[2].q)
    assert all(f.q[2] < 0.5 for f in track)
    offsets = _palm_offsets(track, truth)
    assert offsets[[0, 1, 2, 4, 5]].max() < 0.03
    assert not any("kept-previous" in track[k].flags for k in (0, 1, 2, 4, 5))
