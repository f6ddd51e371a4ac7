"""The model's image: the image of its solids, and its agreement with the hand's pixels."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.depth import SR305_INTRINSICS, model_silhouette, segment_hand, silhouette_agreement
from handkin.rotations import orthonormal_complement

INTR = SR305_INTRINSICS


def test_model_silhouette_is_the_image_of_the_solids(hand):
    """Points filling the model's cylinders all land in its drawn image, and they cover it (convex hulls of the end
    circles are the exact image of a cylinder in a pinhole camera)."""
    from estimation.rig import place_before_camera
    from handkin.sequences import make_sequence

    rng = np.random.default_rng(3)
    q = place_before_camera(hand, make_sequence("fold", hand)[90:91], distance=0.45)[0]
    image = model_silhouette(hand, q, INTR)
    mu, R = hand.segment_frames(q)
    hits = np.zeros_like(image)
    for solid in hand.solids:
        n = 20000
        axis = R[solid.segment] @ solid.axis
        u, v = orthonormal_complement(axis).T
        r, phi = solid.radius * np.sqrt(rng.random(n)), 2 * np.pi * rng.random(n)
        t = (rng.random(n) - 0.5) * solid.length
        p = (mu[solid.segment] + R[solid.segment] @ solid.centre + t[:, None] * axis
             + (r * np.cos(phi))[:, None] * u + (r * np.sin(phi))[:, None] * v)
        uv = np.round(p[:, :2] / p[:, 2:] * [INTR.fx, INTR.fy] + [INTR.cx, INTR.cy]).astype(int)
        hits[uv[:, 1], uv[:, 0]] = True
    assert image[hits].mean() > 0.999  # every point of the solids inside the drawn image
    assert hits[image].mean() > 0.97  # and the image covered by them (a pixel of the rim may get no sample)
    assert not model_silhouette(hand, hand.neutral(), INTR).any()  # the neutral pose sits on the camera: left out


def test_silhouette_agreement_of_the_true_pose_and_an_offset_one(hand):
    from estimation.rig import place_before_camera, render_depth
    from handkin.sequences import make_sequence

    qs = place_before_camera(hand, make_sequence("wave", hand)[0:200:50], roll_step=10.0)
    for q in qs:
        seg = segment_hand(render_depth(hand, q, INTR, noise=0.001, rng=np.random.default_rng(0)), INTR)
        true = silhouette_agreement(hand, q, seg, INTR)
        moved = q.copy()
        moved[0] += 0.01
        off = silhouette_agreement(hand, moved, seg, INTR)
        # the rendered hand is capsules 5% thinner than the model's cylinders and an ellipsoid palm: measured 0.85
        # for the true pose, 0.55-0.64 a centimetre off
        assert true.iou > 0.8 and off.iou < true.iou - 0.15
        parts = (true.overlap, true.model_only, true.data_only)
        assert not any((a & b).any() for i, a in enumerate(parts) for b in parts[i + 1:])  # disjoint
        union = sum(int(a.sum()) for a in parts)
        assert true.iou == pytest.approx(true.overlap.sum() / union)
        assert off.model_only.sum() > true.model_only.sum()
