"""Surface bends: a finger's seen surface read at the PIP, whatever the pose says."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, backproject, model_surface_bends, surface_bends
from handkin import HandModel

INTR = SR305_INTRINSICS
FINGERS = ("index", "middle", "ring", "little")


def _fingers_flexed(hand, pip_deg: float, palm_toward_camera: bool = True) -> np.ndarray:
    """The four fingers together, PIP at pip_deg and DIP at 2/3 of it, the hand before the SR305 camera."""
    from estimation.rig import place_before_camera

    q = hand.neutral()
    for f in FINGERS:
        q[hand.joint_index(f"{f}_mcp_abduction")] = 0.0
        q[hand.joint_index(f"{f}_pip_flexion")] = np.radians(pip_deg)
        q[hand.joint_index(f"{f}_dip_flexion")] = np.radians(2.0 * pip_deg / 3.0)
    return place_before_camera(hand, q[None], roll_step=0.0, palm_toward_camera=palm_toward_camera)[0]


@pytest.mark.parametrize("side, palm_toward_camera", [("right", True), ("right", False), ("left", True)])
def test_surface_bends_read_a_rendered_fingers_flexion(side, palm_toward_camera):
    from estimation.rig import render_depth

    hand = HandModel.adult(side=side)
    # measured, palm / back toward the camera: -11.0 to -13.3 / -10.7 to -11.1 at -10, -1.5 to 1.2 / 1.3 to 2.0 at 0,
    # 24.0-25.9 / 24.1-26.4 at 20, 36.3-39.4 / 35.0-36.6 at 30: about 1.2 times the PIP whichever side is seen (the
    # left hand's palm: -9.5 to -13.4, -1.1 to 0.7, 23.7-26.2)
    for pip, low, high in ((-10.0, -17.0, -7.0), (0.0, -4.0, 4.0), (20.0, 20.0, 30.0), (30.0, 31.0, 43.0)):
        q = _fingers_flexed(hand, pip, palm_toward_camera)
        points = backproject(render_depth(hand, q, INTR, noise=0.001, rng=np.random.default_rng(1)), INTR)
        bends = surface_bends(hand, q, points)
        assert all(low < bends[f] < high for f in FINGERS), (pip, bends)
        model = model_surface_bends(hand, q, INTR)  # the same hand noise-free
        assert all(abs(model[f] - bends[f]) < 3.0 for f in FINGERS), (pip, bends, model)


def test_surface_bends_do_not_take_the_poses_flexion(hand):
    from estimation.rig import render_depth

    points = backproject(render_depth(hand, _fingers_flexed(hand, 20.0), INTR, noise=0.001,
                                      rng=np.random.default_rng(1)), INTR)
    # the pose says which points are a finger's and where its PIP is, not how bent it is: measured 20.3-26.6 with
    # the pose's PIPs at 0-40 deg, 24.0-25.9 at the true 20
    for guess in (0.0, 10.0, 30.0, 40.0):
        bends = surface_bends(hand, _fingers_flexed(hand, guess), points)
        assert all(18.0 < bends[f] < 30.0 for f in FINGERS), (guess, bends)
    assert all(np.isnan(v) for v in surface_bends(hand, _fingers_flexed(hand, 0.0), np.zeros((0, 3))).values())
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        surface_bends(hand, hand.neutral(), np.zeros((5, 2)))
    behind = hand.neutral()  # the neutral pose sits on the camera: no image to measure
    assert all(np.isnan(v) for v in model_surface_bends(hand, behind, INTR).values())
