"""Tracking depth folders: rendered frames against ground truth, finger lengths, real SR305 frames.

The real frames live beside the repository in ``../shared/data/sr305_hand_depth`` and are never copied
into it; those tests skip when the folder is absent. Run with ``pytest -s`` to see the measured figures."""

from __future__ import annotations

import numpy as np
import pytest
from _sr305 import BENT, OPEN, SR305, needs_sr305

from estimation.depth import (
    SR305_INTRINSICS,
    DepthError,
    fit_finger_lengths,
    load_depth_sequence,
    load_intrinsics,
    model_surface_bends,
    palm_roll,
    silhouette_agreement,
    surface_bends,
    surface_distance,
    track_depth_sequence,
    visible_points,
)
from handkin import HandModel

INTR = SR305_INTRINSICS
FINGERS = ("index", "middle", "ring", "little")


def test_synthetic_depth_tracking_against_ground_truth(hand, tmp_path):
    """The depth path end to end on rendered frames with known poses: the wave as one SR305-like camera sees it
    (capsules and an ellipsoid palm, not the model's cylinders; 1 mm noise), palm toward the camera, turning 10 deg
    a frame, every 10th frame of the sequence while the digits curl toward the camera. ``bench/bench_depth.py``
    gives the whole table."""
    from estimation.metrics import evaluate_tracks
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("wave", hand)[70:130:10], roll_step=10.0)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    track, _, flags = track_depth_sequence(tmp_path, INTR, hand=hand)
    acc = evaluate_tracks(track, truth_track(hand, truth))
    support = track.extras["support"]  # the hand's pixels backing each segment of the fit
    print(f"\nsynthetic depth, wave: {acc.rms_geodesic_deg:.2f} deg geodesic, {acc.rms_distance_mm:.2f} mm, "
          f"{acc.lost_frames} of {len(truth)} lost; least support per segment {support.min(axis=0).tolist()}")
    assert support.shape == (len(truth), 16) and support.dtype.kind == "i"
    assert support.min() >= 20  # measured at least 61 pixels a segment: the palm faces the camera
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert acc.lost_frames == 0
    assert acc.rms_distance_mm < 5.0  # measured 1.6 mm (2.9 with the constant 16 mm fill, no view)
    assert acc.rms_geodesic_deg < 8.0  # measured 5.1 deg (4.4 with the MCP joints half as far toward the back)


def test_unseen_segments_are_the_ones_to_distrust(hand, tmp_path):
    """The back of a folded hand toward the camera hides the fingertips: the track says so (``extras["support"]``),
    and the segments it says no data back are those far from the truth (``bench/bench_depth.py --views on`` gives
    the whole table)."""
    from estimation.depth import MIN_SUPPORT
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("fold", hand)[80:130:10], roll_step=10.0,
                                palm_toward_camera=False)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    track, _, _ = track_depth_sequence(tmp_path, INTR, hand=hand)
    off = 1e3 * np.linalg.norm(track.positions - truth_track(hand, truth).positions, axis=2)
    unseen = track.extras["support"] < MIN_SUPPORT
    rms = np.sqrt(np.mean(off[unseen] ** 2)), np.sqrt(np.mean(off[~unseen] ** 2))
    print(f"\nback of a folded hand: {unseen.sum()} unseen segment-frames of {unseen.size}, RMS {rms[0]:.1f} mm "
          f"against {rms[1]:.1f} for the seen ones; {np.sum(unseen & (off > 10))} of the {np.sum(off > 10)} over "
          "10 mm off")
    distal = [hand.segment_index(f"{f}_distal") for f in ("index", "middle", "ring", "little")]
    assert unseen[:, distal].mean() > 0.75  # the fingertips curled under (measured: all 20)
    assert rms[0] > 1.5 * rms[1]  # measured 16.5 against 8.4 mm
    assert np.sum(unseen & (off > 10)) >= 0.4 * np.sum(off > 10)  # measured 15 of 28


@pytest.mark.parametrize("true_factor, best", [(0.85, 0.8), (1.0, 1.0)])
def test_fit_finger_lengths_tells_a_short_fingered_hand(tmp_path, true_factor, best):
    """``fit_finger_lengths`` on rendered hands whose fingers are 0.85 times or exactly the model's: of 0.8 and 1,
    the nearer factor scores higher (the model's image against the hand's pixels)."""
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin import HandDimensions
    from handkin.sequences import make_sequence

    shown = HandModel.from_dimensions(HandDimensions.adult().with_digit_lengths(
        dict.fromkeys(("index", "middle", "ring", "little"), true_factor)))
    truth = place_before_camera(shown, make_sequence("wave", shown)[0:200:70], roll_step=40.0)
    write_depth_sequence(shown, truth, INTR, tmp_path, noise=0.001)
    seen = []
    found, scores = fit_finger_lengths(tmp_path, INTR, factors=(0.8, 1.0), progress=lambda k, s: seen.append(k))
    print(f"\nfingers {true_factor} times the model's: median IoU {scores}")
    assert found == best and seen == [0.8, 1.0] and set(scores) == {0.8, 1.0}
    with pytest.raises(DepthError, match="factors must be positive"):
        fit_finger_lengths(tmp_path, INTR, factors=())
    with pytest.raises(DepthError, match="factors must be positive"):
        fit_finger_lengths(tmp_path, INTR, factors=(0.9, -1.0))


def test_video_tracking_redetects_only_on_failure(hand, tmp_path, caplog):
    """``redetect="on-failure"`` on consecutive frames (every 2nd of the fold-turn while the fingers curl, turning
    2 deg a frame): fits from the previous pose are kept, and the track is as good as re-detecting every frame."""
    import logging

    from estimation.metrics import evaluate_tracks
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence
    from handkin.synth import truth_track

    truth = place_before_camera(hand, make_sequence("fold-turn", hand)[20:60:2], roll_step=2.0)
    write_depth_sequence(hand, truth, INTR, tmp_path, noise=0.001)
    with caplog.at_level(logging.INFO, logger="estimation.tracker"):
        track, _, flags = track_depth_sequence(tmp_path, INTR, hand=hand, redetect="on-failure")
    redetected = sum("was lost" in r.getMessage() for r in caplog.records)  # re-detection tried
    assert sum("re-detected" in f for f in flags) <= redetected  # and kept where it fits better
    acc = evaluate_tracks(track, truth_track(hand, truth))
    print(f"\nvideo tracking, fold-turn: {acc.rms_geodesic_deg:.2f} deg geodesic, {acc.rms_distance_mm:.2f} mm, "
          f"{acc.lost_frames} of {len(truth)} lost, {redetected} re-detected")
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert redetected < len(truth) // 2
    assert acc.lost_frames <= 1
    assert acc.rms_geodesic_deg < 10.0
    with pytest.raises(ValueError, match="redetect must be"):
        track_depth_sequence(tmp_path, INTR, hand=hand, redetect="sometimes")
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="surface_refine"):
            track_depth_sequence(tmp_path, INTR, hand=hand, surface_refine=bad)


@pytest.fixture(scope="module")
def real_tracks(hand):
    """Both SR305 sequences tracked once, whole (about 40 s), with the bare surface points of every frame: the
    points' distance to the model (mm), the model's image against the hand's pixels (IoU) and each finger's surface
    bend, seen and the model's (about 10 s more)."""
    out = {}
    intr = load_intrinsics(SR305 / "readme.txt")
    for folder in (OPEN, BENT):
        track, _, flags = track_depth_sequence(folder, intr, hand=hand)
        pairs = load_depth_sequence(folder, intr, fill_back=0.0, with_segmentation=True)
        dists = np.array([1e3 * surface_distance(hand, q, s.points).mean() for q, (s, _) in zip(track.q, pairs,
                                                                                               strict=True)])
        ious = np.array([silhouette_agreement(hand, q, seg, intr).iou for q, (_, seg) in zip(track.q, pairs,
                                                                                            strict=True)])
        flexion = np.degrees([[[hand.joint_angles(q)[f"{f}_{j}_flexion"] for j in ("pip", "dip")] for f in FINGERS]
                              for q in track.q])  # (frames, 4 fingers, PIP/DIP)
        bends = []  # per frame and finger: the real surface's bend and the model's at the fit (surface_bends)
        for q, (_, seg) in zip(track.q, pairs, strict=True):
            seen = surface_bends(hand, q, visible_points(seg, intr))
            model = model_surface_bends(hand, q, intr)
            bends.append([[seen[f], model[f]] for f in FINGERS])
        out[folder.name] = track, flags, dists, flexion, ious, np.array(bends)  # bends (frames, 4, seen/model)
    return out


@needs_sr305
def test_real_open_palm_fingers_extended_and_spread(hand, real_tracks):
    track, flags, dists, flexion, ious, _ = real_tracks[OPEN.name]
    extended = np.all(np.abs(flexion) <= 15.0, axis=2)
    spread = []
    for q in track.q:
        _, R = hand.segment_frames(q)
        index, little = (R[hand.segment_index(f"{f}_proximal")][:, 0] for f in ("index", "little"))
        spread.append(np.degrees(np.arccos(np.clip(index @ little, -1, 1))))
    print("\nopen palm: surface distance mm", dists.round(1), "\n  PIP/DIP deg", flexion.round(0).tolist(),
          "\n  finger-frames within 15 deg %.0f%%" % (100 * extended.mean()), "index-little spread deg",
          np.round(spread, 0), "\n  model's image against the hand's pixels, IoU", ious.round(2))
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    assert dists.max() < 4.5  # measured 2.0-3.5 mm (2.1-3.5 with the MCP offset at 2/3, 2.3-3.7 before SURFACE_REFINE)
    # measured 0.78-0.81, 0.61 in frame 0, where the sensor lost much of the fingers; the rendered hand's true pose
    # scores 0.85 (test_silhouette_agreement_of_the_true_pose_and_an_offset_one), a centimetre off 0.55-0.64
    assert ious.min() > 0.55 and np.median(ious) > 0.72
    # measured 26 of 32. Out: the ring of frames 0-2 (PIP/DIP 29/21, 24/16, 31/19), whose surfaces bend 27, 19
    # and 18 deg, a PIP of about 15-22 (test_real_surfaces_bend_as_the_fits_say); the index and middle of frame 2
    # and the ring of frame 4 (PIP 16-18, their surfaces 10-13). 31 of 32 with the MCP joints at 2/3 of a palm
    # radius toward the back of the hand, which read every other finger straighter than its surface
    # (HandDimensions.mcp_dorsal_offset)
    assert extended.sum() >= 25
    assert np.abs(flexion).max() <= 35.0  # measured 31
    assert min(spread) >= 15.0  # measured 20-33 deg; the model's rest spread is 30, fingers together about 0


@needs_sr305
def test_real_fingers_are_shorter_than_the_models(real_tracks):
    """The subject's fingertips end 1-2 cm short of the adult model's: fingers 0.85 times as long cover the hand's
    pixels better (``fit_finger_lengths``, which picks 0.85 over 0.75-1.15; one factor here, the adult hand's
    score from the fixture's track)."""
    adult = float(np.median(real_tracks[OPEN.name][4]))
    _, scores = fit_finger_lengths(OPEN, load_intrinsics(SR305 / "readme.txt"), factors=(0.85,))
    print(f"\nopen palm, median IoU: fingers 0.85 times the adult's {scores[0.85]:.3f}, the adult's {adult:.3f}")
    assert scores[0.85] > adult + 0.01  # measured 0.808 against 0.785


@needs_sr305
def test_real_open_palm_roll_turns_smoothly(hand, real_tracks):
    track = real_tracks[OPEN.name][0]
    rolls = np.array([palm_roll(hand, q) for q in track.q])
    steps = (np.diff(rolls) + 180) % 360 - 180
    print("\nopen palm: roll", rolls.round(0), "steps", steps.round(0))
    # the hand turns clockwise in the image, about 330 deg over the 8 frames (20 raw frames apart): every step
    # turns the same way, none by more than a quarter turn (measured 5-71 deg)
    assert np.all(steps > 0) and np.all(steps < 90)
    assert 270 < steps.sum() < 400


@needs_sr305
def test_real_bent_fingers_pip_flexed(real_tracks):
    _, flags, dists, flexion, ious, _ = real_tracks[BENT.name]
    pip = flexion[:, :, 0]
    print("\nbent fingers PIP deg", pip.round(0).tolist(), "surface distance mm", dists.round(1), "IoU",
          ious.round(2))
    assert not any(f & {"kept-previous", "no-hand"} for f in flags), flags
    # flexed: well outside the 15 deg the open palm is held to (measured median 36 deg over all 11 frames, open
    # palm 2; 28.5 with the MCP joints at 2/3 of a palm radius toward the back of the hand, 39 before the chord fill
    # and the camera's view, which the rendered ground truth both favours)
    assert np.median(pip) > 25.0
    assert np.all(pip.max(axis=1) > 30.0)  # in every frame at least one finger is clearly flexed (measured 42-110)
    assert dists.max() < 4.5  # measured 2.4-3.0 mm
    assert ious.min() > 0.65  # measured 0.74-0.84


@needs_sr305
def test_real_surfaces_bend_as_the_fits_say(real_tracks):
    """The fits' flexion against what the real surfaces show without the model's say (surface_bends): a check the
    tests above, which read the fitted angles, cannot make."""
    open_bends, bent_bends = (real_tracks[folder.name][5] for folder in (OPEN, BENT))
    print("\nopen palm surface bends deg, seen / model at the fit:\n", np.round(open_bends, 0).tolist(),
          "\nbent fingers:\n", np.round(bent_bends, 0).tolist())
    seen, model = open_bends[..., 0], open_bends[..., 1]
    assert np.isfinite(seen).all() and np.isfinite(model).all()
    # the open palm's surfaces are nearly straight (measured median 4 deg; a straight rendered finger reads -2 to 2,
    # one at PIP 20 reads 24-26), the ring's the most bent of them: 27, 19, 18 deg in frames 0-2, about 1.2 times a
    # PIP of 15-22, at or past the 15 deg the fitted angles are held to
    assert np.median(seen) < 10.0
    ring = FINGERS.index("ring")
    others = np.delete(seen, ring, axis=1)
    assert seen[:3, ring].min() > np.percentile(others, 90)
    # the fits bend the open-palm fingers as their surfaces do: measured -0.8 deg on average, RMS 7.0, median 3.5
    # (the measure is good to about 6 deg a finger-frame), the ring of frames 0-2 over-bent by 8-19. With the MCP
    # joints at 2/3 of a palm radius toward the back of the hand -8 on average, RMS 11, median 9.6, the fingers at
    # the PIP's -10 deg limit by 10-25 (HandDimensions.mcp_dorsal_offset)
    gap = model - seen
    assert abs(gap.mean()) < 4.0 and np.sqrt(np.mean(gap**2)) < 10.0 and np.median(np.abs(gap)) < 6.0
    # the bent sequence's surfaces confirm the flexed PIPs without the model: measured median 32.5 deg
    assert np.nanmedian(bent_bends[..., 0]) > 20.0
