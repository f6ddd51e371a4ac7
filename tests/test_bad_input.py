"""Hostile input: every bad call is refused with a typed error (library) or exit 2 and one line (command line),
before any work is done, and no input file or earlier result is overwritten."""

import dataclasses
import errno
import math
import os
import shutil

import numpy as np
import pytest

import estimation.cli as cli
import handkin
from estimation.cli import main
from handkin import HandModel
from handkin.io import VoxelImage, atomic_write, load_poses, open_sequence, save_voxel_image
from handkin.synth import make_synthetic_sequence
from handkin.voxelize import HAND_VOXEL_SIZES, voxelize


@pytest.fixture(scope="module")
def hand():
    return HandModel()


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A 3-frame fold sequence folder, made once; tests copy it before changing it."""
    seq = tmp_path_factory.mktemp("bad_input") / "fold"
    assert main(["synth", "fold", "--frames", "3", "--out", str(seq), "--quiet"]) == 0
    return seq


def _error(capsys) -> str:
    """The one line of standard error, checked to name no exception class and no temporary file."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0] and "Error:" not in err[0] and ".tmp" not in err[0], err[0]
    return err[0]


@pytest.fixture
def no_tracking(monkeypatch):
    """Fail the test if a command gets as far as tracking or benchmarking."""
    def refuse(*args, **kwargs):
        raise AssertionError("the bad input should have been refused before any work")

    monkeypatch.setattr(cli, "_track_frames", refuse)
    monkeypatch.setattr(cli, "run_benchmark", refuse)


@pytest.fixture
def fake_tracking(monkeypatch):
    """Track by returning the sequence's truth (with per-frame series), recording the method asked for; the
    flags of frame 1 are those of ``calls["flags"]``."""
    calls = {"flags": 0}

    def track(hand, frames, q0, method, *, projection="newton", **options):
        calls.update(method=method, projection=projection, q0=np.array(q0))
        truth = calls["truth"]
        flags = np.zeros(truth.frames, int)
        flags[1] = calls["flags"]
        ones = np.ones(truth.frames)
        return dataclasses.replace(truth, flags=flags, seconds=ones, log_likelihood=-ones,
                                   iterations=np.ones(truth.frames, int), constraint_residual=0 * ones,
                                   converged=np.ones(truth.frames, bool))

    monkeypatch.setattr(cli, "_track_frames", track)
    return calls


# ------------------------------------------------------------------------------------- outputs and inputs


@pytest.mark.parametrize("outputs, said", [
    (["--out", "{tmp}/x", "--csv", "{tmp}/x"], "--out and --csv both name"),
    (["--out", "{tmp}/p.npz", "--csv", "{tmp}/sub/../p.npz"], "--out and --csv both name"),
    (["--out", "{seq}/truth.npz"], "would overwrite the ground truth of the sequence"),
    (["--out", "{tmp}/alias/truth.npz"], "would overwrite the ground truth of the sequence"),
    (["--out", "{tmp}/p.npz", "--csv", "{seq}/meta.json"], "would overwrite the meta.json of the sequence"),
    (["--out", "{seq}/voxels/000001.npz"], "would overwrite frame 1 of the sequence"),
    (["--out", "{seq}/voxels/000007.npz"], "would overwrite a file inside the voxel frames of the sequence"),
    (["--out", "{tmp}/start.npz", "--init", "{tmp}/start.npz"], "would overwrite the --init file"),
])
def test_outputs_that_collide_with_inputs_or_each_other_are_refused(sequence, tmp_path, capsys, no_tracking,
                                                                     outputs, said):
    seq = tmp_path / "fold"
    shutil.copytree(sequence, seq)
    (tmp_path / "alias").symlink_to(seq)  # another name of the same folder
    shutil.copy(seq / "truth.npz", tmp_path / "start.npz")
    (tmp_path / "sub").mkdir()
    before = {p: p.read_bytes() for p in (*seq.rglob("*"), tmp_path / "start.npz") if p.is_file()}
    args = [a.format(tmp=tmp_path, seq=seq) for a in outputs]
    assert main(["track", str(seq), *args]) == 2
    assert said in _error(capsys)
    assert {p: p.read_bytes() for p in before} == before  # nothing overwritten
    assert not (tmp_path / "x").exists() and not (tmp_path / "p.npz").exists()


def test_outputs_that_cannot_be_written_are_refused_before_the_work(sequence, tmp_path, capsys, no_tracking):
    folder, file = tmp_path / "folder", tmp_path / "file"
    folder.mkdir()
    file.write_text("not a folder")
    poses = sequence / "truth.npz"
    for command, said in (
        (["track", str(sequence), "--out", str(folder)], f"--out {folder} is a folder: give the name of a file"),
        (["track", str(sequence), "--out", str(tmp_path / "p.npz"), "--csv", str(folder)], "--csv"),
        (["track", str(sequence), "--out", str(tmp_path / "p.npz"), "--csv", str(file / "x.csv")],
         f"cannot make a folder there, {file} is a file"),
        (["urdf", "--out", str(folder)], "is a folder: give the name of a file"),
        (["bench", "--json", str(folder)], "is a folder: give the name of a file"),
        (["plot", str(poses), "--out", str(file)], "is a file: give a folder"),
        (["synth", "fold", "--frames", "3", "--out", str(file)], "is a file: give a folder"),
        (["demo", "--out", str(file)], "is a file: give a folder"),
    ):
        assert main(command) == 2, command
        assert said in _error(capsys), command
    assert file.read_text() == "not a folder" and not any(folder.iterdir()) and not (tmp_path / "p.npz").exists()


def test_outputs_over_depth_images_are_refused(tmp_path, capsys, monkeypatch):
    import cv2

    import estimation.depth
    from estimation.depth import SR305_INTRINSICS, save_intrinsics

    def refuse(*args, **kwargs):
        raise AssertionError("the bad output should have been refused before any work")

    monkeypatch.setattr(estimation.depth, "track_depth_sequence", refuse)
    monkeypatch.setattr(estimation.depth, "fit_finger_lengths", refuse)
    folder = tmp_path / "depth"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), np.zeros((4, 4), np.uint16))
    intrinsics = tmp_path / "intrinsics.json"
    save_intrinsics(intrinsics, SR305_INTRINSICS)
    before = (folder / "0.png").read_bytes()
    for command in (["track", str(folder), "--intrinsics", str(intrinsics)],
                    ["urdf", "--fit-fingers", str(folder), "--intrinsics", str(intrinsics)]):
        assert main([*command, "--out", str(folder / "0.png")]) == 2
        assert f"would overwrite the depth image {folder / '0.png'}" in _error(capsys)
    assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--out", str(tmp_path / "p.npz"),
                 "--csv", str(intrinsics)]) == 2
    assert "would overwrite the --intrinsics file" in _error(capsys)
    assert (folder / "0.png").read_bytes() == before


def test_plot_does_not_write_its_figures_into_an_input_folder(sequence, tmp_path, capsys):
    assert main(["plot", str(sequence / "truth.npz"), "--voxels", str(sequence), "--out", str(sequence)]) == 2
    assert "is the --voxels folder" in _error(capsys)
    assert not list(sequence.glob("*.png"))


def test_missing_output_folders_are_made(sequence, tmp_path, fake_tracking):
    fake_tracking["truth"] = open_sequence(sequence).truth
    out, csv = tmp_path / "new" / "deeper" / "p.npz", tmp_path / "other" / "p.csv"
    assert main(["track", str(sequence), "--out", str(out), "--csv", str(csv), "--quiet"]) == 0
    assert load_poses(out).frames == 3 and csv.read_text().startswith("frame,")


def test_atomic_write_errors_name_the_destination_not_the_temporary_file(tmp_path, monkeypatch):
    with pytest.raises(IsADirectoryError) as info:
        atomic_write(tmp_path, "x")
    assert info.value.filename == str(tmp_path)

    def replace(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link", str(src), None, str(dst))

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError) as info:
        atomic_write(tmp_path / "x.csv", "data")
    assert info.value.filename == str(tmp_path / "x.csv") and ".tmp" not in str(info.value)
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone too


def test_an_os_error_is_one_line_and_exit_2(monkeypatch, capsys):
    def fail(args):
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", "results/x")

    monkeypatch.setattr(cli, "cmd_demo", fail)
    assert main(["demo"]) == 2
    assert _error(capsys) == "handpose demo: error: results/x: is a folder, not a file"


# ------------------------------------------------------------------------------------- frames and start poses


def test_a_degenerate_frame_is_found_before_tracking_and_named(sequence, tmp_path, capsys, no_tracking):
    seq = tmp_path / "fold"
    shutil.copytree(sequence, seq)
    last = seq / "voxels" / "000002.npz"
    save_voxel_image(last, VoxelImage(points=np.zeros((20, 3)), voxel_size=0.006))  # 20 voxels at one point
    assert main(["track", str(seq), "--out", str(tmp_path / "p.npz")]) == 2
    err = _error(capsys)
    assert str(last) in err and "degenerate" in err, err
    assert not (tmp_path / "p.npz").exists()


def test_a_bad_start_pose_file_is_named(sequence, tmp_path, capsys, no_tracking):
    truth = dict(np.load(sequence / "truth.npz"))
    narrow, zero = tmp_path / "narrow.npz", tmp_path / "zero.npz"
    np.savez(narrow, **{**truth, "q": truth["q"][:, :20]})
    q = truth["q"].copy()
    q[:, 3:7] = 0.0
    np.savez(zero, **{**truth, "q": q})
    for path, said in ((narrow, "q must have shape (28,)"), (zero, "unit quaternion")):
        assert main(["track", str(sequence), "--out", str(tmp_path / "p.npz"), "--init", str(path)]) == 2
        err = _error(capsys)
        assert f"--init {path}" in err and said in err, err
        assert main(["plot", str(path), "--out", str(tmp_path / "figures")]) == 2
        assert str(path) in (err := _error(capsys)) and said in err, err


# ------------------------------------------------------------------------------------- flags


def test_a_voxel_track_reports_its_flagged_frames_by_name(sequence, tmp_path, capsys, fake_tracking):
    from estimation.tracker import FLAG_BITS

    fake_tracking["truth"] = open_sequence(sequence).truth
    assert main(["track", str(sequence), "--out", str(tmp_path / "p.npz")]) == 0
    assert "flagged" not in capsys.readouterr().out
    for name, bit in FLAG_BITS.items():  # every flag, a new one too, is named from FLAG_BITS
        fake_tracking["flags"] = bit | FLAG_BITS["not-converged"]
        assert main(["track", str(sequence), "--out", str(tmp_path / "p.npz")]) == 0
        out = capsys.readouterr().out
        assert "1 of 3 frames flagged" in out and f"{name} in frame 1" in out, out


# ------------------------------------------------------------------------------------- voxel sizes


@pytest.mark.parametrize("size", ["1e-6", "2e-4", "0.0009", "0.021", "1.0"])
def test_voxel_sizes_that_cannot_describe_a_hand_are_refused(tmp_path, capsys, no_tracking, size):
    for command in (["synth", "fold", "--frames", "3", "--out", str(tmp_path / "s")],
                    ["bench", "--frames", "3", "--sequences", "fold"]):
        assert main([*command, "--voxel-size", size]) == 2
        assert "--voxel-size must be between 1 mm and 20 mm (0.001 to 0.02 m)" in _error(capsys)
    assert not (tmp_path / "s").exists()


def test_depth_voxel_size_is_bounded_too(tmp_path, capsys):
    import cv2

    folder = tmp_path / "depth"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), np.zeros((4, 4), np.uint16))
    intrinsics = tmp_path / "intrinsics.json"
    intrinsics.write_text("{}")
    assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--voxel-size", "0.5",
                 "--out", str(tmp_path / "p.npz")]) == 2
    assert "between 1 mm and 20 mm" in _error(capsys)


def test_library_voxel_size_bounds(hand, tmp_path):
    lower, upper = HAND_VOXEL_SIZES
    for size in (lower / 2, upper * 2):
        with pytest.raises(handkin.VoxelSizeError, match="between 1 mm and 20 mm") as info:
            voxelize(hand, hand.neutral(), size)
        assert (info.value.value, info.value.lower, info.value.upper) == (size, lower, upper)
        with pytest.raises(handkin.VoxelSizeError):
            make_synthetic_sequence("fold", tmp_path / "s", frames=2, voxel_size=size, hand=hand)
    assert not (tmp_path / "s").exists()
    assert voxelize(hand, hand.neutral(), upper).n_points >= 16  # the bounds themselves are allowed


# ------------------------------------------------------------------------------------- synth --overwrite


def test_synth_replaces_a_sequence_only_with_overwrite(tmp_path, capsys):
    seq = tmp_path / "fold"
    assert main(["synth", "fold", "--frames", "3", "--out", str(seq), "--quiet"]) == 0
    assert main(["synth", "fold", "--frames", "2", "--out", str(seq), "--quiet"]) == 2
    assert "give --overwrite to replace it" in _error(capsys)
    (seq / "meta.json").unlink()  # an interrupted run: frames, no meta.json
    assert main(["synth", "fold", "--frames", "2", "--out", str(seq), "--quiet"]) == 2
    assert "--overwrite" in _error(capsys)
    assert main(["synth", "wave", "--frames", "2", "--out", str(seq), "--overwrite", "--quiet"]) == 0
    again = open_sequence(seq)
    assert len(again) == 2 and again.name == "wave"


# ------------------------------------------------------------------------------------- options that do nothing


@pytest.mark.parametrize("command, said", [
    (["track", "{seq}", "--voxel-size", "0.004"], "--voxel-size is for depth images"),
    (["track", "{seq}", "--redetect", "always"], "--redetect is for depth images"),
    (["track", "{seq}", "--box", "0", "0", "0", "1", "1", "1"], "--intrinsics"),
    (["track", "{seq}", "--projection", "ipopt"], "--projection goes with --method paper"),
    (["track", "{seq}", "--method", "joint", "--projection", "newton"], "--projection goes with --method paper"),
    (["bench", "--method", "joint", "--projection", "ipopt"], "--projection goes with --method paper or both"),
    (["plot", "{seq}/truth.npz", "--voxel-size", "0.004"], "--voxel-size goes with --depth"),
    (["track", "{depth}", "--intrinsics", "{intrinsics}", "--method", "paper"], "--method is for voxel sequences"),
    (["track", "{depth}", "--intrinsics", "{intrinsics}", "--projection", "newton"],
     "--projection is for voxel sequences"),
    (["track", "{depth}", "--intrinsics", "{intrinsics}", "--init", "first-truth"], "--init auto"),
])
def test_options_that_do_nothing_are_refused(sequence, tmp_path, capsys, no_tracking, command, said):
    depth = tmp_path / "depth"
    depth.mkdir()
    (tmp_path / "intrinsics.json").write_text("{}")
    args = [a.format(seq=sequence, depth=depth, intrinsics=tmp_path / "intrinsics.json") for a in command]
    assert main([*args, "--json" if args[0] == "bench" else "--out", str(tmp_path / "out")]) == 2
    assert said in _error(capsys)
    assert not (tmp_path / "out").exists()


def test_method_and_projection_go_through_when_they_apply(sequence, tmp_path, fake_tracking):
    truth = open_sequence(sequence).truth
    fake_tracking["truth"] = truth
    out = str(tmp_path / "p.npz")
    assert main(["track", str(sequence), "--out", out, "--quiet"]) == 0
    assert (fake_tracking["method"], fake_tracking["projection"]) == ("joint", "newton")
    np.testing.assert_array_equal(fake_tracking["q0"], truth.q[0])  # --init first-truth, the default
    assert main(["track", str(sequence), "--method", "paper", "--projection", "ipopt", "--out", out, "--quiet"]) == 0
    assert (fake_tracking["method"], fake_tracking["projection"]) == ("paper", "ipopt")


# ------------------------------------------------------------------------------------- HandModel.configuration


def test_configuration_refuses_angles_outside_the_limits_unless_clipped(hand):
    name = "index_pip_flexion"
    k = hand.joint_names.index(name)
    lo, hi = hand.joint_lower[k], hand.joint_upper[k]
    with pytest.raises(handkin.JointLimitError) as info:
        hand.configuration(joints={name: 10.0})
    assert (info.value.joint, info.value.value, info.value.lower, info.value.upper) == (name, 10.0, lo, hi)
    message = str(info.value)
    assert name in message and "10 rad (573 deg)" in message and f"{math.degrees(hi):.4g}] deg" in message
    assert "clip=True" in message
    q = hand.configuration(joints={name: 10.0, "index_dip_flexion": -5.0}, clip=True)
    assert q[hand.joint_index(name)] == hi
    assert q[hand.joint_index("index_dip_flexion")] == hand.joint_lower[hand.joint_names.index("index_dip_flexion")]
    assert hand.configuration(joints={name: hi})[hand.joint_index(name)] == hi  # the limit itself is allowed


@pytest.mark.parametrize("kwargs, error, said", [
    ({"joints": {"index_pip_flexion": float("nan")}}, handkin.ConfigurationError, "finite number of radians"),
    ({"joints": {"index_pip_flexion": "bent"}}, handkin.ConfigurationError, "a number of radians"),
    ({"joints": {"pinky_pip_flexion": 0.1}}, handkin.UnknownJointError, "unknown name 'pinky_pip_flexion'"),
    ({"joints": [("index_pip_flexion", 0.1)]}, handkin.ConfigurationError, "dict of joint name"),
    ({"rotation": np.zeros((3, 3))}, handkin.ConfigurationError, "proper rotation matrix"),
    ({"rotation": np.diag([1.0, 1.0, -1.0])}, handkin.ConfigurationError, "det R = -1"),
    ({"rotation": 2 * np.eye(3)}, handkin.ConfigurationError, "proper rotation matrix"),
    ({"rotation": np.full((3, 3), np.nan)}, handkin.ConfigurationError, "rotation must be finite"),
    ({"rotation": np.eye(2)}, handkin.ConfigurationError, "(3, 3) rotation matrix or a (4,) quaternion"),
    ({"rotation": np.zeros(4)}, handkin.ConfigurationError, "quaternion must be non-zero"),
    ({"rotation": [0.0, 0.0, np.inf, 1.0]}, handkin.ConfigurationError, "rotation must be finite"),
    ({"position": (0.0, np.nan, 0.0)}, handkin.ConfigurationError, "position must be finite"),
    ({"position": (0.0, 0.0)}, handkin.ConfigurationError, "position must be (3,) float metres"),
])
def test_configuration_refuses_bad_input(hand, kwargs, error, said):
    with pytest.raises(error) as info:
        hand.configuration(**kwargs)
    assert said in str(info.value)


def test_configuration_of_a_rotation_and_a_quaternion(hand):
    from handkin.rotations import euler_to_matrix

    R = euler_to_matrix(np.array([0.3, -0.2, 1.0]))
    q = hand.configuration(position=(0.1, 0.2, 0.3), rotation=R)
    _, frames = hand.segment_frames(q)
    np.testing.assert_allclose(frames[hand.segment_index("palm")] @ np.linalg.inv(hand.segment_frames(
        hand.neutral())[1][0]), R, atol=1e-12)
    scaled = hand.configuration(rotation=3.0 * q[3:7])  # any non-zero quaternion, normalised
    np.testing.assert_allclose(scaled[3:7], q[3:7], atol=1e-15)
    hand.validate(scaled)
