"""Tests of :mod:`handkin.io`: round trips, malformed files, atomic writes, sequence folders."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from handkin import io as hio
from handkin.exceptions import VoxelFileError
from handkin.io import (
    PoseTrack,
    SequenceWriter,
    VoxelImage,
    load_poses,
    load_voxel_image,
    open_sequence,
    save_poses,
    save_voxel_image,
    write_sequence,
)

SEGMENTS = ["palm"] + [f"seg{i:02d}" for i in range(1, 16)]
JOINTS = ["root_joint"] + [f"joint{i:02d}" for i in range(21)]


def random_rotations(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random proper rotation matrices, shape + (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=shape + (3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1.0
    return q


def make_image(rng: np.random.Generator, n: int = 50, grid: bool = False) -> VoxelImage:
    points = rng.uniform(-0.1, 0.1, size=(n, 3))
    if not grid:
        return VoxelImage(points, 0.006)
    occupancy = rng.random((4, 5, 6)) > 0.5
    return VoxelImage(points, 0.006, occupancy, np.array([-0.1, -0.2, 0.3]))


def make_track(rng: np.random.Generator, frames: int = 5, result: bool = False) -> PoseTrack:
    extra = {}
    if result:
        extra = dict(
            log_likelihood=rng.normal(size=frames),
            iterations=rng.integers(1, 30, size=frames),
            constraint_residual=rng.random(frames) * 1e-6,
            seconds=rng.random(frames),
            flags=rng.integers(0, 4, size=frames),
            converged=rng.random(frames) > 0.3,
            extras={"step_norm": rng.random((frames, 2))},
        )
    return PoseTrack(
        q=rng.normal(size=(frames, 28)),
        joint_names=JOINTS,
        segment_names=SEGMENTS,
        positions=rng.normal(scale=0.05, size=(frames, 16, 3)),
        rotations=random_rotations(rng, (frames, 16)),
        **extra,
    )


def meta(**changes) -> dict:
    out = {"name": "fold", "voxel_size": 0.006, "hand_scale": 1.0, "source": {"generator": "test", "seed": 0}}
    out.update(changes)
    return out


def track_arrays(track: PoseTrack) -> dict[str, np.ndarray]:
    out = {
        "q": track.q,
        "joint_names": np.array(track.joint_names),
        "segment_names": np.array(track.segment_names),
        "positions": track.positions,
        "rotations": track.rotations,
    }
    for key in ("log_likelihood", "iterations", "constraint_residual", "seconds", "flags", "converged"):
        if getattr(track, key) is not None:
            out[key] = getattr(track, key)
    return out


# ----------------------------------------------------------------------------------------------------------
# voxel images
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("grid", [False, True])
def test_voxel_image_round_trip(tmp_path, grid):
    rng = np.random.default_rng(0)
    image = make_image(rng, grid=grid)
    path = tmp_path / "image.npz"
    save_voxel_image(path, image)
    back = load_voxel_image(path)
    np.testing.assert_array_equal(back.points, image.points)
    assert back.points.dtype == np.float64
    assert back.voxel_size == image.voxel_size
    assert len(back) == back.n_points == 50
    if grid:
        np.testing.assert_array_equal(back.grid, image.grid)
        np.testing.assert_array_equal(back.origin, image.origin)
        assert back.grid.dtype == np.bool_
    else:
        assert back.grid is None and back.origin is None
    assert sorted(os.listdir(tmp_path)) == ["image.npz"]


def test_voxel_image_copies_and_freezes():
    points = np.zeros((2, 3))
    image = VoxelImage(points, 0.01)
    points[0, 0] = 1.0
    assert image.points[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        image.points[0, 0] = 2.0
    assert VoxelImage([[0, 0, 1]], 1).points.dtype == np.float64


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            dict(points=np.zeros((10, 2)), voxel_size=0.01),
            r"points must be \(N, 3\) float metres, got \(10, 2\)",
        ),
        (dict(points=np.zeros((0, 3)), voxel_size=0.01), "empty point set"),
        (dict(points=np.full((2, 3), np.nan), voxel_size=0.01), "points must be finite"),
        (dict(points=np.array([["a", "b", "c"]]), voxel_size=0.01), "dtype"),
        (dict(points=np.zeros((2, 3)), voxel_size=0.0), "voxel_size must be positive"),
        (dict(points=np.zeros((2, 3)), voxel_size=-1.0), "voxel_size"),
        (dict(points=np.zeros((2, 3)), voxel_size=np.inf), "voxel_size"),
        (dict(points=np.zeros((2, 3)), voxel_size=0.1, grid=np.zeros((2, 2, 2), bool)), "together"),
        (dict(points=np.zeros((2, 3)), voxel_size=0.1, grid=np.zeros((2, 2)), origin=np.zeros(3)), "grid"),
        (
            dict(points=np.zeros((2, 3)), voxel_size=0.1, grid=np.zeros((2, 2, 2), bool), origin=[0, 0]),
            "origin",
        ),
    ],
)
def test_voxel_image_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VoxelImage(**kwargs)


def _good_image_arrays() -> dict[str, np.ndarray]:
    return {"points": np.zeros((10, 3)), "voxel_size": np.float64(0.006)}


@pytest.mark.parametrize(
    ("change", "key", "match"),
    [
        ({"points": None}, "points", "missing key"),
        ({"voxel_size": None}, "voxel_size", "missing key"),
        ({"points": np.zeros((10, 2))}, "points", r"must be \(N, 3\) float metres, got \(10, 2\)"),
        ({"points": np.zeros((0, 3))}, "points", "empty point set"),
        ({"points": np.array([[0.0, np.nan, 0.0]])}, "points", "finite"),
        ({"points": np.array([[0.0, np.inf, 0.0]])}, "points", "finite"),
        ({"points": np.ones((3, 3), dtype=bool)}, "points", "dtype bool"),
        ({"voxel_size": np.float64(0.0)}, "voxel_size", "positive"),
        ({"voxel_size": np.float64(-0.006)}, "voxel_size", "positive"),
        ({"voxel_size": np.float64(np.nan)}, "voxel_size", "positive"),
        ({"voxel_size": np.array([0.006, 0.006])}, "voxel_size", "shape"),
        ({"grid": np.zeros((2, 2, 2), bool)}, "origin", "missing key"),
        ({"grid": np.zeros((2, 2, 2)), "origin": np.zeros(3)}, "grid", "bool"),
        ({"grid": np.zeros((2, 2, 2), bool), "origin": np.zeros(2)}, "origin", r"\(3,\)"),
    ],
)
def test_load_voxel_image_rejects_malformed_files(tmp_path, change, key, match):
    arrays = _good_image_arrays() | change
    (tmp_path / "voxels").mkdir()
    path = tmp_path / "voxels" / "000003.npz"
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    with pytest.raises(VoxelFileError, match=match) as info:
        load_voxel_image(path)
    message = str(info.value)
    assert "voxels/000003.npz" in message and repr(key) in message


def test_load_voxel_image_message_format(tmp_path):
    path = tmp_path / "000003.npz"
    np.savez(path, points=np.zeros((10, 2)), voxel_size=0.006)
    with pytest.raises(VoxelFileError) as info:
        load_voxel_image(path)
    assert str(info.value) == f"{path}: key 'points' must be (N, 3) float metres, got (10, 2)"


def test_load_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(VoxelFileError, match="missing file"):
        load_voxel_image(tmp_path / "nope.npz")
    with pytest.raises(VoxelFileError, match="missing file"):
        load_voxel_image(tmp_path)  # a folder
    text = tmp_path / "text.npz"
    text.write_text("not an archive")
    with pytest.raises(VoxelFileError, match=r"text\.npz: not an \.npz"):
        load_voxel_image(text)
    npy = tmp_path / "plain.npy"
    np.save(npy, np.zeros((3, 3)))
    with pytest.raises(VoxelFileError, match=r"plain\.npy: not an \.npz"):
        load_poses(npy)
    truncated = tmp_path / "truncated.npz"
    save_voxel_image(truncated, VoxelImage(np.zeros((3, 3)), 0.1))
    truncated.write_bytes(truncated.read_bytes()[:-30])
    with pytest.raises(VoxelFileError, match="truncated.npz"):
        load_voxel_image(truncated)


def test_load_never_unpickles(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, points=np.array([object()], dtype=object), voxel_size=0.006)
    with pytest.raises(VoxelFileError, match=r"pickled\.npz: key 'points' cannot be read"):
        load_voxel_image(path)


def test_save_needs_an_existing_folder(tmp_path):
    with pytest.raises(VoxelFileError, match="does not exist"):
        save_voxel_image(tmp_path / "missing" / "x.npz", VoxelImage(np.zeros((1, 3)), 0.1))
    with pytest.raises(TypeError, match="VoxelImage"):
        save_voxel_image(tmp_path / "x.npz", np.zeros((1, 3)))


# ----------------------------------------------------------------------------------------------------------
# atomic writes
# ----------------------------------------------------------------------------------------------------------


def _failing_savez(stream, **arrays):
    stream.write(b"PK\x03\x04 half an archive")
    raise RuntimeError("disk full")


def test_failed_write_leaves_no_file_and_no_temp_file(tmp_path, monkeypatch):
    monkeypatch.setattr(np, "savez", _failing_savez)
    with pytest.raises(RuntimeError, match="disk full"):
        save_voxel_image(tmp_path / "image.npz", VoxelImage(np.zeros((4, 3)), 0.01))
    with pytest.raises(RuntimeError, match="disk full"):
        save_poses(tmp_path / "poses.npz", make_track(np.random.default_rng(1)))
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "image.npz"
    old = VoxelImage(np.ones((4, 3)), 0.01)
    save_voxel_image(path, old)
    monkeypatch.setattr(np, "savez", _failing_savez)
    with pytest.raises(RuntimeError):
        save_voxel_image(path, VoxelImage(np.zeros((7, 3)), 0.02))
    monkeypatch.undo()
    np.testing.assert_array_equal(load_voxel_image(path).points, old.points)
    assert os.listdir(tmp_path) == ["image.npz"]


def test_interrupted_sequence_has_no_meta(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    images = [make_image(rng) for _ in range(3)]

    def frames():
        yield images[0]
        yield images[1]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_sequence(tmp_path / "seq", frames(), meta())
    assert not (tmp_path / "seq" / "meta.json").exists()
    with pytest.raises(VoxelFileError, match="meta.json: missing file"):
        open_sequence(tmp_path / "seq")


# ----------------------------------------------------------------------------------------------------------
# pose files
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("result", [False, True])
def test_pose_round_trip(tmp_path, result):
    rng = np.random.default_rng(3)
    track = make_track(rng, frames=6, result=result)
    path = tmp_path / "poses.npz"
    save_poses(path, track)
    back = load_poses(path)
    assert back.frames == len(back) == 6
    assert back.joint_names == tuple(JOINTS) and back.segment_names == tuple(SEGMENTS)
    for key, value in track_arrays(track).items():
        np.testing.assert_array_equal(getattr(back, key), value, err_msg=key)
        if key not in ("joint_names", "segment_names"):
            assert getattr(back, key).dtype == value.dtype, key
    if result:
        np.testing.assert_array_equal(back.extras["step_norm"], track.extras["step_norm"])
        assert back.converged.dtype == np.bool_ and back.iterations.dtype == np.int64
    else:
        assert back.log_likelihood is None and back.seconds is None and back.converged is None
        assert back.extras == {}
    assert back.segment_index("palm") == 0


def test_pose_track_rejects_bad_arguments():
    rng = np.random.default_rng(4)
    good = make_track(rng, frames=3, result=True)
    fields = {
        "q": good.q,
        "joint_names": good.joint_names,
        "segment_names": good.segment_names,
        "positions": good.positions,
        "rotations": good.rotations,
    }
    with pytest.raises(ValueError, match=r"positions must be \(T, S, 3\) = \(3, 16, 3\)"):
        PoseTrack(**fields | {"positions": good.positions[:, :15]})
    with pytest.raises(ValueError, match=r"seconds must be \(T,\) = \(3,\) float, got \(2,\)"):
        PoseTrack(**fields, seconds=[0.1, 0.2])
    with pytest.raises(ValueError, match="rotation matrices"):
        PoseTrack(**fields | {"rotations": good.rotations * 2.0})
    with pytest.raises(ValueError, match="duplicates"):
        PoseTrack(**fields | {"segment_names": ["palm"] * 16})
    with pytest.raises(ValueError, match="iterations"):
        PoseTrack(**fields, iterations=[1.5, 2.0, 3.0])
    with pytest.raises(ValueError, match="name 'seconds'"):
        PoseTrack(**fields, extras={"seconds": np.zeros(3)})
    with pytest.raises(ValueError, match=r"extra must be a \(T, ...\)"):
        PoseTrack(**fields, extras={"extra": np.zeros(4)})
    with pytest.raises(ValueError, match="q must be finite"):
        PoseTrack(**fields | {"q": np.full_like(good.q, np.nan)})


@pytest.mark.parametrize(
    ("change", "key", "match"),
    [
        ({"q": None}, "q", "missing key"),
        ({"segment_names": None}, "segment_names", "missing key"),
        ({"rotations": None}, "rotations", "missing key"),
        ({"q": np.zeros(5)}, "q", r"\(T, nq\)"),
        (
            {"positions": np.zeros((5, 16, 2))},
            "positions",
            r"\(T, S, 3\) = \(5, 16, 3\) float metres, got \(5, 16, 2\)",
        ),
        ({"positions": np.zeros((4, 16, 3))}, "positions", r"\(5, 16, 3\)"),
        ({"rotations": np.zeros((5, 16, 3, 3))}, "rotations", "rotation matrices"),
        ({"segment_names": np.array(SEGMENTS[:15])}, "positions", r"\(5, 15, 3\)"),
        ({"joint_names": np.arange(3)}, "joint_names", "str"),
        ({"log_likelihood": np.zeros(4)}, "log_likelihood", r"\(T,\) = \(5,\)"),
        ({"seconds": np.full(5, np.inf)}, "seconds", "finite"),
        ({"iterations": np.zeros(5)}, "iterations", "int"),
        ({"converged": np.zeros(5, dtype=int)}, "converged", "bool"),
        ({"flags": np.zeros(6, dtype=int)}, "flags", r"\(5,\)"),
        ({"residual_per_joint": np.zeros((3, 4))}, "residual_per_joint", r"\(T, ...\) = \(5, ...\)"),
    ],
)
def test_load_poses_rejects_malformed_files(tmp_path, change, key, match):
    arrays = track_arrays(make_track(np.random.default_rng(5), frames=5)) | change
    path = tmp_path / "truth.npz"
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    with pytest.raises(VoxelFileError, match=match) as info:
        load_poses(path)
    assert "truth.npz" in str(info.value) and repr(key) in str(info.value)


# ----------------------------------------------------------------------------------------------------------
# sequence folders
# ----------------------------------------------------------------------------------------------------------


def test_sequence_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    images = [make_image(rng, n=10 + i, grid=i == 1) for i in range(4)]
    truth = make_track(rng, frames=4)
    seq = write_sequence(tmp_path / "fold", images, meta(extra={"note": np.float64(1.5)}), truth=truth)
    assert sorted(os.listdir(tmp_path / "fold")) == ["meta.json", "truth.npz", "voxels"]
    assert sorted(os.listdir(tmp_path / "fold" / "voxels")) == [f"{i:06d}.npz" for i in range(4)]
    seq = open_sequence(tmp_path / "fold")
    assert len(seq) == 4 and seq.name == "fold" and seq.voxel_size == 0.006
    assert seq.meta["frames"] == 4 and seq.meta["hand_scale"] == 1.0 and seq.meta["extra"] == {"note": 1.5}
    for image, back in zip(images, seq, strict=True):
        np.testing.assert_array_equal(back.points, image.points)
    np.testing.assert_array_equal(seq[-1].points, images[3].points)
    np.testing.assert_array_equal(seq[1].grid, images[1].grid)
    assert seq.has_truth
    np.testing.assert_array_equal(seq.truth.positions, truth.positions)
    assert seq.truth is seq.truth  # read once
    with pytest.raises(IndexError, match="out of range"):
        seq[4]
    with pytest.raises(TypeError, match="int"):
        seq[1.0]
    assert "fold" in repr(seq)


def test_sequence_without_truth(tmp_path):
    rng = np.random.default_rng(7)
    with SequenceWriter(tmp_path / "s", meta(frames=2)) as writer:
        writer.write_frame(1, make_image(rng))
        writer.write_frame(0, make_image(rng))
    seq = open_sequence(tmp_path / "s")
    assert len(seq) == 2 and seq.truth is None and not seq.has_truth


def test_sequence_writer_checks(tmp_path):
    rng = np.random.default_rng(8)
    with pytest.raises(VoxelFileError, match="missing key 'hand_scale'"):
        SequenceWriter(tmp_path / "a", {"name": "x", "voxel_size": 0.006, "source": "test"})
    with pytest.raises(VoxelFileError, match="'voxel_size' must be a positive"):
        SequenceWriter(tmp_path / "a", meta(voxel_size=-1))
    with pytest.raises(VoxelFileError, match="JSON"):
        SequenceWriter(tmp_path / "a", meta(extra=object()))
    writer = SequenceWriter(tmp_path / "a", meta())
    writer.write_frame(0, make_image(rng))
    with pytest.raises(ValueError, match="twice"):
        writer.write_frame(0, make_image(rng))
    with pytest.raises(ValueError, match="voxel_size"):
        writer.write_frame(1, VoxelImage(np.zeros((2, 3)), 0.01))
    writer.write_frame(2, make_image(rng))
    with pytest.raises(ValueError, match=r"missing \[1\]"):
        writer.close()
    writer.write_frame(1, make_image(rng))
    writer.write_truth(make_track(rng, frames=2))
    with pytest.raises(ValueError, match="truth has 2 frames"):
        writer.close()
    writer.write_truth(make_track(rng, frames=3))
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.write_frame(3, make_image(rng))
    assert len(open_sequence(tmp_path / "a")) == 3
    with pytest.raises(FileExistsError, match="overwrite"):
        SequenceWriter(tmp_path / "a", meta())
    write_sequence(tmp_path / "a", [make_image(rng)], meta(), overwrite=True)
    seq = open_sequence(tmp_path / "a")
    assert len(seq) == 1 and seq.truth is None


def test_open_sequence_errors(tmp_path):
    rng = np.random.default_rng(9)
    with pytest.raises(VoxelFileError, match="missing sequence folder"):
        open_sequence(tmp_path / "none")
    root = tmp_path / "seq"
    write_sequence(root, [make_image(rng) for _ in range(5)], meta(), truth=make_track(rng, frames=5))

    np.savez(root / "voxels" / "000003.npz", points=np.zeros((10, 2)), voxel_size=0.006)
    seq = open_sequence(root)
    with pytest.raises(VoxelFileError, match=r"voxels/000003\.npz: key 'points' must be \(N, 3\)"):
        list(seq)
    np.savez(root / "voxels" / "000003.npz", points=np.zeros((10, 3)), voxel_size=0.005)
    with pytest.raises(VoxelFileError, match=r"000003\.npz: key 'voxel_size' = 0.005 differs"):
        seq[3]

    (root / "voxels" / "000004.npz").unlink()
    with pytest.raises(VoxelFileError, match=r"meta\.json: key 'frames' = 5 does not match.*000004\.npz"):
        open_sequence(root)
    save_voxel_image(root / "voxels" / "000004.npz", make_image(rng))

    save_poses(root / "truth.npz", make_track(rng, frames=4))
    with pytest.raises(VoxelFileError, match=r"truth\.npz: key 'q' has 4 frames"):
        _ = open_sequence(root).truth

    good = json.loads((root / "meta.json").read_text())
    for broken, match in [
        ("{not json", "not readable JSON"),
        ("[1, 2]", "JSON object"),
        (json.dumps({k: v for k, v in good.items() if k != "name"}), "missing key 'name'"),
        (json.dumps(good | {"frames": 0}), "key 'frames' must be an int >= 1"),
    ]:
        (root / "meta.json").write_text(broken)
        with pytest.raises(VoxelFileError, match=match) as info:
            open_sequence(root)
        assert "meta.json" in str(info.value)


def test_module_has_sorted_all():
    assert hio.__all__ == sorted(hio.__all__)
    assert all(hasattr(hio, name) for name in hio.__all__)
