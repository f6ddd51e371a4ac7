"""Tracking: the CI-sized wave run, initialisation, failed frames."""

import numpy as np
import pytest

from estimation.ecm import ECM, FitResult
from estimation.metrics import evaluate
from estimation.tracker import FLAG_BITS, MIN_EXPLAINED, Tracker, auto_initial_pose, explained_fraction
from handkin import HandModel
from handkin.io import VoxelImage
from handkin.rotations import geodesic_angle
from handkin.sequences import make_sequence
from handkin.voxelize import voxelize


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def wave(hand):
    qs = make_sequence("wave", hand, 200)[:20]
    return qs, [voxelize(hand, q, 0.006) for q in qs]


def _accuracy(hand, track, qs):
    truth = [hand.segment_frames(q) for q in qs]
    return evaluate(track.positions, track.rotations, np.array([t[0] for t in truth]),
                    np.array([t[1] for t in truth]))


def test_default_tracker_beats_the_paper_widely_on_a_short_wave(hand, wave):
    """Fails if the default tracker falls back toward the paper's level (16-21 deg, 4.3-4.8 mm RMS)."""
    qs, images = wave
    track = Tracker(hand).track(images, qs[0])
    acc = _accuracy(hand, track, qs)
    assert acc.rms_deg < 4.0 and acc.rms_geodesic_deg < 5.0
    assert acc.rms_distance_mm < 1.2
    assert acc.lost_frames == 0
    for q in track.q:
        hand.check_limits(q)
    assert track.q.shape == (20, hand.nq) and track.seconds.shape == (20,)
    assert np.all(track.constraint_residual < 1e-8)


def test_paper_tracker_matches_table_1_on_a_short_wave(hand, wave):
    qs, images = wave
    track = Tracker(hand, ECM(hand, method="paper")).track(images, qs[0])
    acc = _accuracy(hand, track, qs)
    assert acc.rms_deg < 21.3 and acc.rms_cm < 0.48  # the paper's Table 1, worst column
    assert np.all(track.constraint_residual < 1e-8)


def test_auto_initialisation_finds_the_hand(hand):
    q_true = make_sequence("fold", hand, 200)[0]
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # palm turned 90 degrees
    q_true = hand.configuration(position=(0.1, -0.05, 0.2), rotation=R,
                                joints={n: q_true[hand.joint_index(n)] for n in hand.joint_names})
    image = voxelize(hand, q_true, 0.006)
    q = auto_initial_pose(hand, image.points)
    mu, Rs = hand.segment_frames(q)
    mt, Rt = hand.segment_frames(q_true)
    assert np.degrees(geodesic_angle(Rs[0], Rt[0])) < 10
    assert np.linalg.norm(mu[0] - mt[0]) < 0.01


def test_failed_frame_keeps_the_previous_pose(hand, wave, monkeypatch):
    qs, images = wave
    tracker = Tracker(hand)
    real_fit = tracker.ecm.fit

    def flaky(image, q0, **kw):  # every fit of the third frame fails, the first pass's and the size refit's
        res = real_fit(image, q0, **kw)
        if image is images[2]:
            return FitResult(res.q * np.nan, res.means, res.covariances, res.weights, np.array([np.nan]), 0, False,
                             np.nan, {"nan-likelihood"}, res.timings)
        return res

    monkeypatch.setattr(tracker.ecm, "fit", flaky)
    track = tracker.track(images[:5], qs[0])
    assert track.flags[2] & FLAG_BITS["kept-previous"]
    assert not np.any(track.flags[[0, 1, 3, 4]] & FLAG_BITS["kept-previous"])
    np.testing.assert_array_equal(track.q[2], track.q[1])
    assert np.all(np.isfinite(track.q))


def test_a_start_outside_the_hands_limits_is_clipped_into_them(hand, wave, monkeypatch):
    """A hand of narrowed limits given a start pose beyond them (the adult's first true pose) whose first fit
    fails keeps a pose of its own hand, not the start as given."""
    qs, images = wave
    narrow = hand.with_limits({"index_mcp_flexion": (-0.05, 0.05)})
    q0 = qs[0].copy()
    q0[narrow.joint_index("index_mcp_flexion")] = 0.6
    tracker = Tracker(narrow, size="fixed")
    real_fit = tracker.ecm.fit

    def failing(image, q_start, **kw):
        res = real_fit(image, q_start, **kw)
        return FitResult(res.q * np.nan, res.means, res.covariances, res.weights, np.array([np.nan]), 0, False,
                         np.nan, {"nan-likelihood"}, res.timings)

    monkeypatch.setattr(tracker.ecm, "fit", failing)
    track = tracker.track(images[:2], q0)
    assert all(narrow.within_limits(q) for q in track.q)
    assert track.q[0][narrow.joint_index("index_mcp_flexion")] == pytest.approx(0.05)


def test_constant_velocity_prediction_tracks(hand, wave):
    qs, images = wave
    track = Tracker(hand, predict="constant-velocity").track(images, qs[0])
    assert _accuracy(hand, track, qs).rms_distance_mm < 1.5


def test_the_size_is_one_per_track_and_near_the_hands(hand):
    """A voxel track estimates one size for the hand, from its first frames: the model's own hand reads within
    1 % of 1 and a hand 10 % smaller within 1 % of 0.9; with size='fixed' it stays at the model's."""
    qs = make_sequence("wave", hand, 200)[:30]
    for true_size in (1.0, 0.9):
        own = hand if true_size == 1.0 else HandModel.adult(scale=true_size)
        images = [voxelize(own, q, 0.006) for q in qs]
        track = Tracker(hand).track(images, qs[0])
        scale = track.extras["scale"]
        assert np.ptp(scale) == 0.0
        assert abs(scale[0] / true_size - 1.0) < 0.01, scale[0]
    fixed = Tracker(hand, size="fixed").track(images[:3], qs[0])
    assert "scale" not in fixed.extras


def test_a_hand_moved_beyond_reach_is_recovered_or_flagged(hand):
    """Voxels 10 cm along the palm normal from the start pose: the first fit explains none of them; the tracker
    re-detects the hand and follows it. Without re-detection the frames are flagged poor-fit, not passed off."""
    qs = make_sequence("fold", hand, 200)[:4]
    shift = np.array([0.0, 0.0, 0.1])
    images = [VoxelImage(voxelize(hand, q, 0.006).points + shift, 0.006) for q in qs]
    track = Tracker(hand).track(images, qs[0])
    truth = np.array([hand.segment_frames(q)[0] for q in qs]) + shift
    assert np.linalg.norm(track.positions - truth, axis=2).max() < 0.005
    assert track.flags[0] & FLAG_BITS["re-detected"]
    assert not np.any(track.flags & FLAG_BITS["poor-fit"])
    assert np.all(track.extras["explained"] > 0.95)
    lost = Tracker(hand, redetect="never").track(images, qs[0])
    assert np.all(lost.flags & FLAG_BITS["poor-fit"])
    assert np.all(lost.extras["explained"] < MIN_EXPLAINED)


def test_explained_fraction(hand):
    q = hand.neutral()
    image = voxelize(hand, q, 0.006)
    assert explained_fraction(hand, q, image) == 1.0
    far = VoxelImage(image.points + [0.0, 0.0, 0.05], 0.006)
    assert explained_fraction(hand, q, far) < 0.1
    half = VoxelImage(np.vstack([image.points, image.points + [0.0, 0.0, 0.2]]), 0.006)
    assert abs(explained_fraction(hand, q, half) - 0.5) < 0.02


def test_stream_yields_the_poses_track_returns(hand, wave):
    """Frames one at a time, as from a live camera: the same poses as the whole-sequence call, each frame once;
    while the size is estimated the first frames come together once it is settled."""
    qs, images = wave
    tracker = Tracker(hand, size_frames=4)
    seen = []
    streamed = []
    for frame in tracker.stream(iter(images[:8]), qs[0], progress=seen.append):
        streamed.append(frame)
        if frame.index == 0:
            assert len(seen) == 4  # yielded once the 4 frames of the size estimate were fitted
    assert [f.index for f in streamed] == list(range(8))
    track = tracker.track(images[:8], qs[0])
    np.testing.assert_allclose(np.array([f.q for f in streamed]), track.q, atol=1e-12)
    np.testing.assert_array_equal(tracker.pose_track(streamed).flags, track.flags)
    fixed = Tracker(hand, size="fixed")
    stream = fixed.stream(iter(images[:3]), qs[0], progress=seen.append)
    seen.clear()
    assert next(stream).index == 0 and seen == [0]  # without a size to settle, each frame as soon as it is fitted


def test_frames_without_a_hand_keep_the_neighbouring_pose(hand, wave):
    """An observation without voxels (a depth frame with no hand in it) keeps the previous pose, flagged no-hand;
    before the first hand, the first hand's pose."""
    from estimation.tracker import Observation

    qs, images = wave
    frames = [Observation(None), images[0], images[1], Observation(None), images[2]]
    track = Tracker(hand).track(frames, qs[0])
    no_hand = FLAG_BITS["no-hand"] | FLAG_BITS["kept-previous"]
    assert [int(f & no_hand) for f in track.flags] == [no_hand, 0, 0, no_hand, 0]
    np.testing.assert_array_equal(track.q[0], track.q[1])
    np.testing.assert_array_equal(track.q[3], track.q[2])
    assert track.extras["explained"][0] == 0.0 and track.extras["explained"][1] > 0.95
    with pytest.raises(ValueError, match="usable hand"):
        Tracker(hand).track([Observation(None)] * 2, qs[0])


def test_a_fit_that_jumps_off_the_data_keeps_the_previous_pose(hand, wave, monkeypatch):
    """A fit that leaves the hand while the voxels stay (here every fit of the fourth frame lands 30 cm away, as a
    palm fitted to a wall behind the hand would) is a lost frame: the previous pose, which explains the frame
    better, is kept and the frame flagged, not passed off as a motion."""
    import dataclasses

    qs, images = wave
    tracker = Tracker(hand, size="fixed")
    real_fit = tracker.ecm.fit

    def jumpy(image, q0, **kw):
        res = real_fit(image, q0, **kw)
        if image is images[3]:
            far = res.q.copy()
            far[2] += 0.3
            return dataclasses.replace(res, q=far)
        return res

    monkeypatch.setattr(tracker.ecm, "fit", jumpy)
    track = tracker.track(images[:6], qs[0])
    assert track.flags[3] & FLAG_BITS["kept-previous"] and track.flags[3] & FLAG_BITS["poor-fit"]
    np.testing.assert_array_equal(track.q[3], track.q[2])
    assert not np.any(track.flags[[0, 1, 2, 4, 5]] & (FLAG_BITS["kept-previous"] | FLAG_BITS["poor-fit"]))
    assert _accuracy(hand, track, qs[:6]).lost_frames == 0
