"""Calibration of the hand's proportions (estimation.calibration): the surface model against the rendered hand's,
the distances' gradients, recovery of a rendered hand's proportions, unconstrained parameters, and the command on
the real SR305 open palm."""

from __future__ import annotations

import numpy as np
import pytest
from depth._sr305 import OPEN, needs_sr305

from estimation.calibration import (
    PARAMETER_NAMES,
    HandSurfaceModel,
    Parameters,
    calibrate_voxels,
    calibration_poses,
    depth_frames,
    fit_calibration,
    parameter_vector,
    random_hand,
    rendered_voxels,
    surface_points,
)
from estimation.calibration.fit import surface_distances
from estimation.calibration.parameters import dimensions_from
from estimation.calibration.surface import Primitives
from estimation.render import HandSurface
from handkin import HandDimensions, HandModel

LENGTHS = slice(0, 21)  # the 19 lengths, palm width and carpal length


@pytest.mark.parametrize("side", ["right", "left"])
def test_surface_model_matches_the_rendered_hand(side):
    """CasADi's forward kinematics of the capsules against Pinocchio's placement of HandSurface, at other
    proportions than the adult's; the palm ellipsoid from the closed-form moments against HandSurface's 1 mm
    lattice estimate."""
    rng = np.random.default_rng(3)
    model = HandSurfaceModel(side)
    adult = HandDimensions.adult(side=side)
    theta = parameter_vector(adult) * rng.uniform(0.85, 1.15, len(PARAMETER_NAMES))
    hand = HandModel.from_dimensions(dimensions_from(adult, theta))
    q = hand.random_configuration(rng)
    x, R0 = model.pose_of(hand, q)
    prims = model.primitives(theta, x, R0)
    placed = HandSurface(hand).placed(hand, q)
    np.testing.assert_allclose(prims.a, placed["cap_a"], atol=1e-9)
    np.testing.assert_allclose(prims.b, placed["cap_b"], atol=1e-9)
    np.testing.assert_allclose(prims.r, placed["cap_r"], atol=1e-12)
    np.testing.assert_allclose(prims.centre, placed["ell_centre"], atol=5e-4)
    # the same axes up to order and sign, with their semi-axes
    match = np.abs(prims.axes.T @ placed["ell_axes"])
    order = match.argmax(axis=1)
    assert np.all(match.max(axis=1) > 0.999)
    np.testing.assert_allclose(prims.semi, placed["ell_semi"][order], atol=5e-4)
    back = model.configuration(hand, x, R0)
    np.testing.assert_allclose(hand.segment_frames(back)[0], hand.segment_frames(q)[0], atol=1e-12)


def test_distance_gradients_against_finite_differences():
    rng = np.random.default_rng(4)
    model = HandSurfaceModel("right")
    hand = HandModel.adult()
    theta = parameter_vector(HandDimensions.adult())
    q = hand.configuration(joints={"index_pip_flexion": 0.6})
    x, R0 = model.pose_of(hand, q)
    v = np.asarray(model.function(theta, x, R0)).ravel()
    prims = Primitives.from_vector(v)
    pts = HandSurface(hand).placed(hand, q)["outline"].reshape(-1, 3)[::40] + rng.normal(0, 0.003, (1, 3))
    d, k, grad = surface_distances(prims, pts, gradient=True)
    h = 1e-7
    for i in rng.choice(len(pts), 40, replace=False):
        kk = k[i]
        base = 7 * kk if kk < 15 else 105
        width = 7 if kk < 15 else 15
        for j in range(width):
            vp, vm = v.copy(), v.copy()
            vp[base + j] += h
            vm[base + j] -= h
            dp = surface_distances(Primitives.from_vector(vp), pts[i:i + 1])[0][0]
            dm = surface_distances(Primitives.from_vector(vm), pts[i:i + 1])[0][0]
            assert abs((dp - dm) / (2 * h) - grad[i, j]) < 1e-4, (kk, j)


def test_capsule_ends_jacobian_against_finite_differences():
    """The points fit_calibration(silhouettes=...) holds inside the silhouettes, each capsule's far ends and axis
    middle: their Jacobian in the pose and the proportions (the capsules' through CasADi, the ends' chain rule
    here) against central differences."""
    from estimation.calibration.fit import capsule_ends

    model = HandSurfaceModel("right")
    hand = HandModel.adult()
    theta = parameter_vector(random_hand(2))
    q = hand.configuration(joints={"index_pip_flexion": 0.6, "thumb_mcp_flexion": 0.4})
    x, R0 = model.pose_of(hand, q)
    v, dv_dx, dv_dt = (np.asarray(a) for a in model.jacobian_function(theta, x, R0))
    ends, d_ends = capsule_ends(Primitives.from_vector(v), np.hstack([dv_dx, dv_dt]))
    assert ends.shape == (45, 3) and d_ends.shape == (45, 3, 27 + len(theta))
    h = 1e-6
    for k in (0, 7, 20, 27 + 3, 27 + 10, 27 + 30):
        xp, xm, tp, tm = x.copy(), x.copy(), theta.copy(), theta.copy()
        if k < 27:
            xp[k] += h
            xm[k] -= h
        else:
            tp[k - 27] += h
            tm[k - 27] -= h
        numeric = (capsule_ends(model.primitives(tp, xp, R0)) - capsule_ends(model.primitives(tm, xm, R0))) / (2 * h)
        np.testing.assert_allclose(d_ends[:, :, k], numeric, atol=1e-6)


def test_silhouette_rows_cost_only_what_lies_beyond_the_mask():
    """A depth frame's hand mask in the fit, the hand's every length 12 % longer than the rendered one's: one row
    per digit tip, never negative, positive for the tips that reach beyond the mask, and those inside it neither
    cost nor pull (zero Jacobian rows). The SR305 command test below shows what it does to a fit."""
    from estimation.calibration.fit import _problem, _surface_model, _views
    from estimation.calibration.sequence import _depth_camera
    from estimation.depth import SR305_INTRINSICS, depth_observation, visible_points

    dims = random_hand(2)
    hand = HandModel.from_dimensions(dims)
    images, placed = depth_frames(hand, calibration_poses(hand, frames=8)[4:5], SR305_INTRINSICS)
    obs = depth_observation(images[0], SR305_INTRINSICS)
    points = [visible_points(obs.data, SR305_INTRINSICS, 300)]
    params = Parameters.about(dims)
    theta = params.prior * np.where([n.startswith("radius:") for n in params.names], 1.0, 1.12)
    views = _views([([_depth_camera(SR305_INTRINSICS)], [obs.data.mask])], np.array([0.0015]), 1)
    problem, X, R0s, _, _ = _problem(_surface_model("right"), HandModel.from_dimensions(params.dimensions(theta)),
                                     placed, points, np.array([0.0015]), [np.zeros(len(points[0]))], params, views)
    r, J = problem._residuals(theta, X, R0s, 0, True)
    beyond = r[len(points[0]):]
    print(beyond)
    assert beyond.shape == (5,) and np.all(beyond >= 0) and np.sum(beyond > 0.5) >= 2
    assert np.all(J[len(points[0]):][beyond == 0] == 0)


def test_surface_points_straddle_the_surface():
    """The two layers' centres, moved by their offsets, lie on the rendered surface on average (6 mm voxels)."""
    hand = HandModel.from_dimensions(random_hand(2))
    q = calibration_poses(hand)[6]
    (image,) = rendered_voxels(hand, q[None], 0.006)
    points, offsets = surface_points(image.points, image.voxel_size)
    model = HandSurfaceModel("right")
    x, R0 = model.pose_of(hand, q)
    d, _ = surface_distances(model.primitives(parameter_vector(random_hand(2)), x, R0), points)
    inner = offsets > 0
    assert abs(np.mean(d[inner] + offsets[inner])) < 0.0008 and abs(np.mean(d[~inner] + offsets[~inner])) < 0.0008
    assert np.mean(d[inner]) < 0 < np.mean(d[~inner])


def test_calibration_recovers_a_rendered_hand():
    """A hand of random proportions (seed 1, 0.93 times the adult's size with each length within 15 %), 20 frames
    of 6 mm voxels of its rendered solid: the 21 lengths within 2.5 mm RMS, less than half the adult's error."""
    dims = random_hand(1)
    hand = HandModel.from_dimensions(dims)
    qs = calibration_poses(hand)
    result = calibrate_voxels(rendered_voxels(hand, qs, 0.006), q0=qs[0])
    truth = parameter_vector(dims)[LENGTHS]
    err = np.sqrt(np.mean((parameter_vector(result.dimensions)[LENGTHS] - truth) ** 2))
    adult = np.sqrt(np.mean((parameter_vector(HandDimensions.adult())[LENGTHS] - truth) ** 2))
    assert err < 0.0025 and err < 0.5 * adult, (err, adult)
    assert result.rms < result.start_rms
    assert "palm_width" not in result.unconstrained
    assert result.table().count("\n") == len(PARAMETER_NAMES) + 1


def test_an_unseen_finger_is_unconstrained():
    """With the little finger cut out of every frame's voxels, its lengths are reported unconstrained and kept at
    the prior, while the middle finger's are told."""
    dims = random_hand(1)
    hand = HandModel.from_dimensions(dims)
    qs = calibration_poses(hand, frames=8)
    surf = HandSurface(hand)
    points, offsets = [], []
    for q, image in zip(qs, rendered_voxels(hand, qs, 0.006), strict=True):
        p, o = surface_points(image.points, image.voxel_size)
        placed = surf.placed(hand, q)
        little = [hand.segment_index(f"little_{s}") for s in ("proximal", "middle", "distal")]
        near = np.zeros(len(p), bool)
        for c in np.flatnonzero(np.isin(surf.segments[:surf.n_capsules], little)):
            a, b = placed["cap_a"][c], placed["cap_b"][c]
            t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            near |= np.linalg.norm(p - a - t[:, None] * (b - a), axis=1) < placed["cap_r"][c] + 0.015
        points.append(p[~near])
        offsets.append(o[~near])
    params = Parameters.about(HandDimensions.adult().scaled(0.93))
    result = fit_calibration(points, qs, params, noise=0.006 / np.sqrt(12), offsets=offsets)
    for s in ("middle", "distal"):
        est = result.estimate(f"little_{s}")
        assert not est.constrained and est.value == est.prior
    assert result.estimate("middle_proximal").constrained


@needs_sr305
def test_calibrate_command_on_the_sr305_open_palm(tmp_path):
    """handpose calibrate on the real open palm writes a URDF whose tracks cover the hand's pixels better (median IoU)
    than the adult hand's and than the hand ``--fit-fingers`` picks (``fit_finger_lengths``: the best of the adult's
    track and those with the four fingers 0.8 and 0.9 times as long, a 0.1 grid), and whose four fingertips reach
    past the hand's pixels less than a third as far as the adult's (the mean distance, pixels, from each fingertip's
    image to the nearest hand pixel: 2.2 against 10.8 here; the hand's mask holds the fit's capsule ends,
    ``calibrate_depth(silhouette=True)``). Every other frame of the folder on all sides; ``--fit-fingers``'s default
    0.05 grid over 0.75-1.15 takes about 100 s on these 4 frames and picks 0.85, below the calibrated hand too
    (docs/benchmarks.md, "The thumb")."""
    import shutil

    import cv2

    from estimation.cli import main
    from estimation.depth import (
        SR305_INTRINSICS,
        fit_finger_lengths,
        folder_observations,
        list_depth_images,
        save_intrinsics,
        silhouette_agreement,
        track_depth_sequence,
    )

    folder = tmp_path / "open"
    folder.mkdir()
    for path in list_depth_images(OPEN)[::2]:
        shutil.copy(path, folder / path.name)
    intrinsics = tmp_path / "sr305.json"
    save_intrinsics(intrinsics, SR305_INTRINSICS)
    out = tmp_path / "own.urdf"
    assert main(["calibrate", str(folder), "--intrinsics", str(intrinsics), "--out", str(out), "-q"]) == 0
    _, longer = fit_finger_lengths(folder, SR305_INTRINSICS, factors=(0.8, 0.9))
    observations = list(folder_observations(folder, SR305_INTRINSICS))
    scores = {}
    for name, hand in (("own", HandModel(out)), ("adult", HandModel.adult())):
        track, _, _ = track_depth_sequence(folder, SR305_INTRINSICS, hand=hand, observations=observations)
        ious, past = [], []
        for q, obs in zip(track.q, observations, strict=True):
            if obs.data is None:
                continue
            ious.append(silhouette_agreement(hand, q, obs.data, SR305_INTRINSICS).iou)
            tips = hand.fingertips(q)[1:]  # the four fingers
            u = np.rint(SR305_INTRINSICS.fx * tips[:, 0] / tips[:, 2] + SR305_INTRINSICS.cx).astype(int)
            v = np.rint(SR305_INTRINSICS.fy * tips[:, 1] / tips[:, 2] + SR305_INTRINSICS.cy).astype(int)
            mask = np.asarray(obs.data.mask, bool)
            outside = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
            past += list(outside[np.clip(v, 0, mask.shape[0] - 1), np.clip(u, 0, mask.shape[1] - 1)])
        scores[name] = (float(np.median(ious)), float(np.mean(past)))
    fit_fingers = max(scores["adult"][0], *longer.values())  # fit_finger_lengths' score of factor 1.0 is the adult's
    assert scores["own"][0] > fit_fingers, (scores, longer)
    assert scores["own"][1] < 0.3 * scores["adult"][1], scores


def test_calibrate_command_on_a_voxel_sequence(tmp_path, capsys):
    """handpose calibrate on a voxel sequence folder writes a URDF that loads, of a hand nearer the truth than the
    adult's, and prints the per-parameter table; a folder that is not a sequence is a usage error."""
    from estimation.cli import main
    from handkin.io import write_sequence
    from handkin.synth import truth_track
    from handkin.urdf import read_urdf

    dims = random_hand(1)
    hand = HandModel.from_dimensions(dims)
    qs = calibration_poses(hand, frames=12)
    folder = tmp_path / "calibration"
    write_sequence(folder, rendered_voxels(hand, qs, 0.006),
                   {"name": "calibration", "voxel_size": 0.006, "hand_scale": 1.0, "source": "rendered solid"},
                   truth=truth_track(hand, qs))
    out = tmp_path / "own.urdf"
    assert main(["calibrate", str(folder), "--init", "first-truth", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "palm_width" in printed and "unconstrained" in printed  # the table, and its summary line
    own = HandModel(out)
    truth = hand.fingertips(hand.neutral())
    assert (np.abs(own.fingertips(own.neutral()) - truth).max()
            < np.abs(HandModel.adult().fingertips(hand.neutral()) - truth).max())
    assert read_urdf(out).link("index_distal").collisions
    assert main(["calibrate", str(tmp_path), "--out", str(tmp_path / "x.urdf")]) == 2
