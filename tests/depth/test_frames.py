"""Depth images as the tracker's observations, and the one tracking loop they go through with voxel folders.

Rendered frames (``estimation.rig``: the capsule hand seen by an SR305-like camera) stand in for a camera; a
RealSense device or recording is played by a stand-in of ``pyrealsense2`` with the same calls.
"""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from estimation.depth import (
    SR305_INTRINSICS,
    DepthError,
    RealSenseSource,
    folder_observations,
    list_depth_images,
    read_depth_image,
    realsense_frames,
    stream_depth,
    track_depth_sequence,
)
from estimation.tracker import FLAG_BITS, Observation

INTR = SR305_INTRINSICS


@pytest.fixture(scope="module")
def rendered(hand, tmp_path_factory):
    """Four consecutive rendered frames of the wave (every 2nd, turning 2 deg a frame) and one without a hand."""
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence

    folder = tmp_path_factory.mktemp("rendered")
    truth = place_before_camera(hand, make_sequence("wave", hand)[40:48:2], roll_step=2.0)
    write_depth_sequence(hand, truth, INTR, folder, noise=0.001)
    return folder, truth


def test_folder_observations_one_per_file(rendered, tmp_path):
    folder, truth = rendered
    observations = list(folder_observations(folder, INTR))
    assert len(observations) == len(truth)
    for obs, path in zip(observations, list_depth_images(folder), strict=True):
        assert isinstance(obs, Observation) and obs.image is not None and obs.image.n_points > 100
        assert obs.view is not None and obs.data is not None and obs.name == str(path)
    empty = tmp_path / "empty"
    empty.mkdir()
    blank = np.zeros((INTR.height, INTR.width), np.uint16)
    import cv2

    cv2.imwrite(str(empty / "0.png"), blank)
    (obs,) = folder_observations(empty, INTR)
    assert obs.image is None  # no valid pixel: no hand, not an error
    cv2.imwrite(str(empty / "1.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(DepthError, match="1.png"):
        list(folder_observations(empty, INTR))


def test_stream_gives_the_folder_poses(hand, rendered):
    """Depth images one at a time (as a camera gives them) through :func:`stream_depth` give the poses the folder
    call gives on the same frames; each comes as soon as it is fitted."""
    folder, truth = rendered
    track, _, _ = track_depth_sequence(folder, INTR, hand=hand, redetect="on-failure")
    arrays = (read_depth_image(p) for p in list_depth_images(folder))
    got = []
    for frame in stream_depth(arrays, INTR, hand=hand, redetect="on-failure", progress=got.append):
        assert got[-1] == frame.index  # yielded right after it was fitted
        np.testing.assert_allclose(frame.q, track.q[frame.index], atol=1e-9)
        np.testing.assert_array_equal(frame.extras["support"], track.extras["support"][frame.index])
    assert got == list(range(len(truth)))


def test_voxel_and_depth_tracks_share_the_loop_and_the_pose_file(hand, rendered, tmp_path):
    """A voxel folder and a depth folder go through the same loop: pose files with the same fields, the same flag
    table, the same failure handling (a frame without a hand keeps the previous pose, flagged no-hand)."""
    import cv2

    from estimation.cli import main
    from handkin.io import load_poses

    folder, truth = rendered
    depth = tmp_path / "depth"
    depth.mkdir()
    for k, path in enumerate(list_depth_images(folder)):
        cv2.imwrite(str(depth / f"{k}.png"), read_depth_image(path))
    cv2.imwrite(str(depth / f"{len(truth)}.png"), np.zeros((INTR.height, INTR.width), np.uint16))  # no hand
    intrinsics = tmp_path / "intrinsics.json"
    from estimation.depth import save_intrinsics

    save_intrinsics(intrinsics, INTR)
    assert main(["track", str(depth), "--intrinsics", str(intrinsics), "--redetect", "on-failure",
                 "--out", str(tmp_path / "depth.npz"), "--quiet"]) == 0
    assert main(["synth", "wave", "--frames", "4", "--out", str(tmp_path / "voxels"), "--quiet"]) == 0
    assert main(["track", str(tmp_path / "voxels"), "--out", str(tmp_path / "voxels.npz"), "--quiet"]) == 0
    a, b = load_poses(tmp_path / "depth.npz"), load_poses(tmp_path / "voxels.npz")
    fields = ("q", "positions", "rotations", "log_likelihood", "iterations", "constraint_residual", "seconds",
              "flags", "converged")
    for name in fields:
        assert getattr(a, name) is not None and getattr(b, name) is not None, name
        assert len(getattr(a, name)) == a.frames and len(getattr(b, name)) == b.frames
    assert "explained" in a.extras and "explained" in b.extras
    assert a.extras["support"].shape == (a.frames, 16)
    no_hand = FLAG_BITS["no-hand"] | FLAG_BITS["kept-previous"]
    assert a.flags[-1] & no_hand == no_hand and not np.any(a.flags[:-1] & FLAG_BITS["no-hand"])
    np.testing.assert_array_equal(a.q[-1], a.q[-2])
    assert np.all(a.extras["support"][-1] == 0) and a.extras["explained"][-1] == 0.0


class _FakeRealSense:
    """A stand-in for ``pyrealsense2`` with the calls :class:`RealSenseSource` makes: a pipeline playing the given
    depth images as a recording (or a camera), then reporting no more frames."""

    def __init__(self, images, intrinsics):
        self.images, self.intr, self.started = list(images), intrinsics, []
        rs = self
        self.stream = types.SimpleNamespace(depth="depth")
        self.format = types.SimpleNamespace(z16="z16")
        self.distortion = types.SimpleNamespace(none=0, brown_conrady=1, modified_brown_conrady=2,
                                                inverse_brown_conrady=3)

        class Config:
            def __init__(self):
                self.calls = []

            def __getattr__(self, name):
                return lambda *a, **k: self.calls.append((name, a, k))

        class Pipeline:
            def start(self, config):
                rs.started.append(config.calls)
                self.left = list(rs.images)
                return rs._profile()

            def try_wait_for_frames(self, timeout):
                if not self.left:
                    return False, None
                data = self.left.pop(0)
                frame = types.SimpleNamespace(get_data=lambda: data)
                return True, types.SimpleNamespace(get_depth_frame=lambda: frame)

            def stop(self):
                rs.stopped = True

        self.config, self.pipeline = Config, Pipeline

    def _profile(self):
        i = self.intr
        intr = types.SimpleNamespace(fx=i.fx, fy=i.fy, ppx=i.cx, ppy=i.cy, width=i.width, height=i.height,
                                     coeffs=[0.0] * 5, model=self.distortion.brown_conrady)
        video = types.SimpleNamespace(get_intrinsics=lambda: intr)
        stream = types.SimpleNamespace(as_video_stream_profile=lambda: video)
        playback = types.SimpleNamespace(set_real_time=lambda flag: None)
        sensor = types.SimpleNamespace(get_depth_scale=lambda: i.depth_scale)
        device = types.SimpleNamespace(as_playback=lambda: playback, first_depth_sensor=lambda: sensor)
        return types.SimpleNamespace(get_device=lambda: device, get_stream=lambda kind: stream)


def test_realsense_recording_through_the_stream(hand, rendered, tmp_path, monkeypatch):
    """A ``.bag`` recording played through the RealSense source (here a stand-in of pyrealsense2) is tracked as it
    plays, with the stream's own intrinsics, to the poses of the same frames from a folder."""
    folder, truth = rendered
    images = [read_depth_image(p) for p in list_depth_images(folder)]
    fake = _FakeRealSense(images, INTR)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    bag = tmp_path / "hand.bag"
    bag.write_bytes(b"")
    intrinsics, frames = realsense_frames(bag=bag)
    assert intrinsics == INTR
    poses = list(stream_depth(frames, intrinsics, hand=hand, redetect="on-failure"))
    assert len(poses) == len(truth) and fake.stopped
    assert ("enable_device_from_file", (str(bag),), {"repeat_playback": False}) in fake.started[0]
    track, _, _ = track_depth_sequence(folder, INTR, hand=hand, redetect="on-failure")
    np.testing.assert_allclose(np.array([p.q for p in poses]), track.q, atol=1e-9)
    with pytest.raises(DepthError, match="no such RealSense recording"):
        RealSenseSource(bag=tmp_path / "missing.bag")


def test_realsense_without_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as if not installed
    with pytest.raises(ImportError, match=r"handkin\[realsense\]"):
        RealSenseSource().open()


def test_observations_made_ahead_in_a_thread_are_those_made_in_line(rendered):
    """The thread that makes observations ahead of the tracker gives the same ones, in order; an error there is
    raised at the consumer, at its frame; closing the stream early stops the thread."""
    import threading

    from estimation.depth import depth_observations

    folder, _ = rendered
    depths = [read_depth_image(p) for p in list_depth_images(folder)]
    inline = list(depth_observations(depths, INTR, ahead=0))
    ahead = list(depth_observations(depths, INTR, ahead=2))
    whole = list(depth_observations(depths, INTR, ahead=0, near_previous=False))  # each image searched whole
    assert len(ahead) == len(inline) == len(whole) == len(depths)
    for a, b, c in zip(ahead, inline, whole, strict=True):
        np.testing.assert_array_equal(a.image.points, b.image.points)
        np.testing.assert_array_equal(a.data.mask, b.data.mask)
        np.testing.assert_array_equal(c.data.mask, b.data.mask)
        np.testing.assert_array_equal(c.image.points, b.image.points)

    def broken():
        yield depths[0]
        yield np.zeros((10, 10), np.uint16)  # not the intrinsics' size

    made = depth_observations(broken(), INTR, ahead=2)
    assert next(made).image is not None
    with pytest.raises(DepthError, match="intrinsics"):
        next(made)
    stream = depth_observations(iter(depths * 5), INTR, ahead=1)
    next(stream)
    stream.close()  # the observations' thread, and the images' thread it takes from, stop
    assert not any(t.name in ("depth-observations", "depth-images") and t.is_alive() for t in threading.enumerate())
    taken = []

    def source():  # the images are taken from their source in a thread of their own, ahead of the observations
        for depth in depths:
            taken.append(threading.current_thread().name)
            yield depth

    assert len(list(depth_observations(source(), INTR, ahead=2))) == len(depths)
    assert set(taken) == {"depth-images"}
    with pytest.raises(ValueError, match="ahead"):
        list(depth_observations(depths, INTR, ahead=-1))


def test_the_fit_takes_an_even_stride_through_the_voxels(rendered):
    """At most ``max_fit_voxels`` of the frame's voxels, every k-th of them; None keeps them all."""
    from estimation.depth import depth_observation

    folder, _ = rendered
    depth = read_depth_image(list_depth_images(folder)[0])
    whole = depth_observation(depth, INTR, max_fit_voxels=None).image
    assert whole.n_points > 2000
    cap = whole.n_points // 3
    strided = depth_observation(depth, INTR, max_fit_voxels=cap).image
    stride = -(-whole.n_points // cap)
    np.testing.assert_array_equal(strided.points, whole.points[::stride])
    assert strided.n_points <= cap and strided.voxel_size == whole.voxel_size
    with pytest.raises(ValueError, match="max_fit_voxels"):
        depth_observation(depth, INTR, max_fit_voxels=3)
