"""Detection: the screened start-pose candidates, the palm's facing."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.depth import (
    SR305_INTRINSICS,
    DepthView,
    depth_to_voxels,
    initial_pose_from_depth,
    palm_faces_camera,
    segment_hand,
)

INTR = SR305_INTRINSICS


def test_initialisation_screens_candidates_without_losing_the_pose(hand):
    """``initial_pose_from_depth`` fits only its 3 best candidates (after 5 iterations each) to the end: on a
    rendered frame it finds the pose as well as fitting every candidate to the end."""
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    truth = place_before_camera(hand, make_sequence("fold", hand)[60:61], roll_step=0.0)[0]
    raw = render_depth(hand, truth, INTR, noise=0.001, rng=np.random.default_rng(0))
    seg = segment_hand(raw, INTR)
    image = depth_to_voxels(raw, INTR, segmentation=seg)
    view = DepthView.from_segmentation(seg, INTR)
    mu_true, _ = hand.segment_frames(truth)
    off = {}
    for keep in (3, None):
        q = initial_pose_from_depth(hand, image, seg, view=view, keep=keep)
        off[keep] = 1e3 * np.linalg.norm(hand.segment_frames(q)[0] - mu_true, axis=1).max()
    print(f"\ninitialisation, worst segment off the truth: screened {off[3]:.1f} mm, all fitted {off[None]:.1f} mm")
    assert off[3] < 15.0 and off[None] < 15.0
    for bad in ({"keep": 0}, {"screen_iter": 0}, {"keep": 2.5}):
        with pytest.raises(ValueError, match="keep|screen_iter"):
            initial_pose_from_depth(hand, image, seg, **bad)


def test_palm_faces_camera(hand):
    toward = hand.configuration(position=(0.0, 0.0, 0.5))  # the back of the hand (+z) away from the camera
    flipped = hand.configuration(position=(0.0, 0.0, 0.5), rotation=np.diag([1.0, -1.0, -1.0]))
    assert palm_faces_camera(hand, toward) and not palm_faces_camera(hand, flipped)
