"""The handpose command line: commands, JSON schema, one-line errors and exit codes."""

import json
from pathlib import Path

import numpy as np
import pytest

from estimation.cli import main
from handkin import HandModel
from handkin.io import load_poses, open_sequence
from handkin.urdf import read_urdf


def test_urdf_command_writes_a_loadable_left_hand(tmp_path):
    out = tmp_path / "left.urdf"
    assert main(["urdf", "--side", "left", "--scale", "1.1", "--out", str(out), "--quiet"]) == 0
    hand = HandModel(out)
    assert hand.nv == 27 and read_urdf(out).name == "handkin_left_hand"


def test_urdf_bad_scale_is_one_line_exit_2(tmp_path, capsys):
    assert main(["urdf", "--scale", "-1", "--out", str(tmp_path / "x.urdf")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scale" in err[0] and "Traceback" not in err[0]


def test_synth_then_track_then_csv(tmp_path, capsys):
    seq = tmp_path / "wave"
    assert main(["synth", "wave", "--frames", "20", "--out", str(seq), "--quiet"]) == 0
    s = open_sequence(seq)
    assert len(s) == 20 and s.truth is not None
    poses, csv = tmp_path / "poses.npz", tmp_path / "poses.csv"
    assert main(["track", str(seq), "--out", str(poses), "--csv", str(csv)]) == 0
    track = load_poses(poses)
    assert track.q.shape == (20, 28)
    assert np.abs(track.positions - s.truth.positions).max() < 0.01
    assert csv.read_text().splitlines()[0].startswith("frame,x,y,z,qx,qy,qz,qw,")
    assert "rms error [deg]" in capsys.readouterr().out


def test_track_missing_folder_and_bad_init(tmp_path, capsys):
    assert main(["track", str(tmp_path / "nope"), "--out", str(tmp_path / "p.npz")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    seq = tmp_path / "fold"
    main(["synth", "fold", "--frames", "3", "--out", str(seq), "--quiet"])
    assert main(["track", str(seq), "--out", str(tmp_path / "p.npz"), "--init", "bogus"]) == 2
    assert "--init" in capsys.readouterr().err
    # a pose file as the start: it must be of the hand being tracked
    assert main(["track", str(seq), "--out", str(tmp_path / "p.npz"), "--quiet"]) == 0
    assert main(["track", str(seq), "--out", str(tmp_path / "q.npz"), "--init", str(tmp_path / "p.npz"),
                 "--quiet"]) == 0
    assert np.allclose(load_poses(tmp_path / "q.npz").q[0], load_poses(tmp_path / "p.npz").q[0], atol=0.05)
    for option, said in ((["--side", "left"], "right hand"), (["--scale", "0.9"], "scale 1")):
        capsys.readouterr()
        assert main(["track", str(seq), "--out", str(tmp_path / "r.npz"), "--init", str(tmp_path / "p.npz"),
                     *option, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert said in err and "--init" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r.npz").exists()


def test_track_and_plot_with_a_hand_of_ones_own(tmp_path, capsys):
    """``handpose urdf --digit-lengths`` writes a hand of other proportions; ``track --urdf`` tracks with it and
    ``plot --urdf`` draws it, each checking that a pose file given to it was made with that hand."""
    from handkin import HandDimensions

    own = tmp_path / "own.urdf"
    assert main(["urdf", "--digit-lengths", "ring=0.9", "little=0.85", "--out", str(own), "--quiet"]) == 0
    made = HandModel.from_dimensions(HandDimensions.adult().with_digit_lengths({"ring": 0.9, "little": 0.85}))
    assert read_urdf(own) == made.description
    seq = tmp_path / "fold"
    assert main(["synth", "fold", "--frames", "3", "--out", str(seq), "--quiet"]) == 0
    poses = tmp_path / "own.npz"
    assert main(["track", str(seq), "--urdf", str(own), "--out", str(poses), "--quiet"]) == 0
    made.check_track(load_poses(poses))  # the centroids are the own hand's
    assert main(["track", str(seq), "--urdf", str(own), "--init", str(poses), "--out", str(tmp_path / "again.npz"),
                 "--quiet"]) == 0
    figures = tmp_path / "figures"
    assert main(["plot", str(poses), "--urdf", str(own), "--out", str(figures), "--quiet"]) == 0
    assert (figures / "joint_angles.png").is_file()
    # each refuses a pose file of another hand, in one line that says what to give
    capsys.readouterr()
    assert main(["plot", str(poses), "--out", str(figures), "--quiet"]) == 2
    assert "another hand model" in (err := _one_line_error(capsys)) and "--urdf" in err, err
    assert main(["track", str(seq), "--init", str(poses), "--out", str(tmp_path / "adult.npz"), "--quiet"]) == 2
    assert "--urdf" in _one_line_error(capsys)
    assert main(["track", str(seq), "--out", str(tmp_path / "adult.npz"), "--quiet"]) == 0
    assert main(["plot", str(tmp_path / "adult.npz"), "--urdf", str(own), "--out", str(figures), "--quiet"]) == 2
    assert "not made with this hand" in _one_line_error(capsys)
    for bad, said in ((["urdf", "--digit-lengths", "ring"], "DIGIT=FACTOR"),
                      (["urdf", "--digit-lengths", "pinky=0.9"], "unknown digit 'pinky'"),
                      (["urdf", "--digit-lengths", "ring=-1"], "positive"),
                      (["track", str(seq), "--urdf", str(own), "--side", "left", "--out", str(tmp_path / "x.npz")],
                       "leave out --side and --scale"),
                      (["track", str(seq), "--urdf", str(tmp_path / "none.urdf"), "--out", str(tmp_path / "x.npz")],
                       "no such URDF file"),
                      (["plot", str(poses), "--urdf", str(own), "--scale", "1", "--out", str(figures)],
                       "leave out --side and --scale")):
        assert main(bad) == 2, bad
        assert said in _one_line_error(capsys), bad
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("method", ["joint", "both"])
def test_bench_json_schema(tmp_path, method):
    out = tmp_path / "bench.json"
    assert main(["bench", "--sequences", "wave", "--frames", "8", "--method", method, "--json", str(out),
                 "--quiet"]) == 0
    data = json.loads(out.read_text())
    keys = {"rms_deg", "rms_cm", "mean_deg", "std_deg", "max_deg", "mean_cm", "std_cm", "max_cm",
            "rms_geodesic_deg", "rms_distance_mm", "frames", "frames_per_second"}
    assert keys <= set(data["sequences"]["wave"])
    assert data["sequences"]["wave"]["frames"] == 8
    if method == "both":
        assert keys <= set(data["paper"]["wave"])
    assert data["settings"]["voxel_size"] == 0.006


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("tracked")
    seq = root / "fold"
    assert main(["synth", "fold", "--frames", "8", "--out", str(seq), "--quiet"]) == 0
    poses = root / "poses.npz"
    assert main(["track", str(seq), "--out", str(poses), "--quiet"]) == 0
    return seq, poses


def test_plot_writes_the_figures(tracked, tmp_path):
    seq, poses = tracked
    out = tmp_path / "figs"
    assert main(["plot", str(poses), "--truth", str(seq / "truth.npz"), "--voxels", str(seq), "--out", str(out),
                 "--quiet"]) == 0
    assert {p.name for p in out.glob("*.png")} >= {"fig3.png", "fig6_progression.png", "fig7_errors.png"}


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def test_plot_bad_inputs_are_one_line_and_non_zero(tracked, tmp_path, capsys):
    seq, poses = tracked
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a pose file")
    assert main(["plot", str(bad), "--out", str(tmp_path / "o")]) != 0
    assert "bad.npz" in _one_line_error(capsys)
    other = tmp_path / "other"
    main(["synth", "fold", "--frames", "5", "--out", str(other), "--quiet"])
    assert main(["plot", str(poses), "--truth", str(other / "truth.npz"), "--out", str(tmp_path / "o")]) != 0
    assert "frames" in _one_line_error(capsys)
    assert main(["plot", str(poses), "--voxels", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) != 0
    assert "missing" in _one_line_error(capsys)


def test_track_with_automatic_initialisation(tracked, tmp_path):
    seq, _ = tracked
    out = tmp_path / "auto.npz"
    assert main(["track", str(seq), "--out", str(out), "--init", "auto", "--quiet"]) == 0
    track, truth = load_poses(out), open_sequence(seq).truth
    assert np.linalg.norm(track.positions[-1] - truth.positions[-1], axis=1).max() < 0.01


DEPTH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sr305_hand_depth"


def test_track_depth_folder_needs_intrinsics(tmp_path, capsys):
    folder = tmp_path / "depth"
    folder.mkdir()
    import cv2

    cv2.imwrite(str(folder / "0.png"), np.zeros((4, 4), np.uint16))
    assert main(["track", str(folder), "--out", str(tmp_path / "p.npz")]) == 2
    assert "--intrinsics" in _one_line_error(capsys)
    bad = tmp_path / "intrinsics.json"
    bad.write_text("{not json")
    assert main(["track", str(folder), "--intrinsics", str(bad), "--init", "auto",
                 "--out", str(tmp_path / "p.npz")]) == 2
    _one_line_error(capsys)


@pytest.mark.skipif(not DEPTH.is_dir(), reason=f"real depth data not found at {DEPTH}")
def test_track_real_depth_from_the_command_line(tmp_path, capsys):
    import shutil

    folder = tmp_path / "open"
    folder.mkdir()
    for name in ("110.png", "130.png"):
        shutil.copy(DEPTH / "20210326-230536" / name, folder / name)
    out = tmp_path / "depth.npz"
    assert main(["track", str(folder), "--intrinsics", str(DEPTH / "readme.txt"), "--init", "auto",
                 "--out", str(out)]) == 0
    track = load_poses(out)
    assert track.q.shape == (2, 28)
    # the fit's segments that the hand's pixels do not back are named: here the thumb's and index's tips, which
    # reach past this subject's (measured: thumb_distal 20 and 0 pixels, index_distal 14 and 0 in these frames)
    assert "segments backed by fewer than 20" in capsys.readouterr().out
    support = track.extras["support"]
    assert support.shape == (2, 16) and support[:, HandModel().segment_index("palm")].min() > 1000


@pytest.fixture(scope="module")
def rendered_depth(tmp_path_factory):
    """Two rendered depth frames of an open hand 0.5 m before an SR305-like camera, an empty third frame, the
    intrinsics as JSON and the true poses."""
    import cv2

    from estimation.depth import SR305_INTRINSICS, save_intrinsics
    from estimation.rig import place_before_camera, write_depth_sequence

    hand = HandModel()
    intrinsics = SR305_INTRINSICS
    root = tmp_path_factory.mktemp("rendered_depth")
    truth = place_before_camera(hand, [hand.neutral(), hand.neutral()], roll_step=10.0)
    write_depth_sequence(hand, truth, intrinsics, root / "depth")
    cv2.imwrite(str(root / "depth" / "2.png"), np.zeros((480, 640), np.uint16))
    save_intrinsics(root / "intrinsics.json", intrinsics)
    return root / "depth", root / "intrinsics.json", truth


def test_urdf_fits_the_fingers_to_depth_images(rendered_depth, tmp_path, capsys):
    """``handpose urdf --fit-fingers DEPTH_DIR``: the fingers' length factor whose fits best cover the hand's pixels
    (``estimation.depth.fit_finger_lengths``), written as the URDF; its scores on standard error."""
    from handkin import HandDimensions

    folder, intrinsics, _ = rendered_depth  # the adult hand, open
    out = tmp_path / "fitted.urdf"
    assert main(["urdf", "--fit-fingers", str(folder), "--intrinsics", str(intrinsics), "--factors", "0.8", "1.0",
                 "--digit-lengths", "thumb=0.9", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("median IoU") == 2 and "best fit: fingers 1 times" in captured.err, captured.err
    assert "thumb=0.9" in captured.out and "index=1" in captured.out
    expected = HandDimensions.adult().with_digit_lengths({"thumb": 0.9, "index": 1.0})
    assert read_urdf(out) == HandModel.from_dimensions(expected).description
    for bad, said in ((["--fit-fingers", str(folder)], "needs --intrinsics"),
                      (["--fit-fingers", str(folder), "--intrinsics", str(intrinsics), "--digit-lengths", "ring=0.9"],
                       "leave ring out of --digit-lengths"),
                      (["--intrinsics", str(intrinsics)], "go with --fit-fingers"),
                      (["--factors", "0.9"], "go with --fit-fingers"),
                      (["--fit-fingers", str(folder), "--intrinsics", str(intrinsics), "--factors", "-1"],
                       "factors must be positive")):
        assert main(["urdf", *bad, "--out", str(tmp_path / "bad.urdf")]) == 2, bad
        assert said in _one_line_error(capsys), bad
    assert not (tmp_path / "bad.urdf").exists()


def test_track_depth_in_a_box_flags_the_frame_without_a_hand(rendered_depth, tmp_path, capsys):
    folder, intrinsics, truth = rendered_depth
    out = tmp_path / "p.npz"
    box = ["-0.3", "-0.3", "0.3", "0.3", "0.3", "0.7"]  # around the hand, 0.5 m away
    for redetect in ("always", "on-failure"):
        assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--init", "auto", "--box", *box,
                     "--redetect", redetect, "--out", str(out)]) == 0
        assert "frames [2] had no usable hand" in capsys.readouterr().out
        track = load_poses(out)
        assert track.q.shape == (3, 28)
        assert np.linalg.norm(track.q[:2, :3] - truth[:, :3], axis=1).max() < 0.02  # palm within 2 cm
        assert track.flags[2] & 16 and not track.flags[0] & 16  # the empty frame kept the previous pose
    far = ["-0.3", "-0.3", "1.0", "0.3", "0.3", "1.5"]  # nothing lies there
    assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--init", "auto", "--box", *far,
                 "--out", str(tmp_path / "far.npz"), "--quiet"]) == 2
    assert "no frame holds a usable hand" in _one_line_error(capsys)
    assert not (tmp_path / "far.npz").exists()


def test_box_needs_intrinsics_and_ordered_corners(rendered_depth, tmp_path, capsys):
    folder, intrinsics, _ = rendered_depth
    voxels = tmp_path / "fold"
    main(["synth", "fold", "--frames", "2", "--out", str(voxels), "--quiet"])
    assert main(["track", str(voxels), "--box", "0", "0", "0", "1", "1", "1", "--out", str(tmp_path / "p.npz")]) == 2
    assert "--intrinsics" in _one_line_error(capsys)
    assert main(["track", str(voxels), "--redetect", "on-failure", "--out", str(tmp_path / "p.npz")]) == 2
    assert "--intrinsics" in _one_line_error(capsys)
    assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--init", "auto",
                 "--box", "0", "0", "0.7", "1", "1", "0.3", "--out", str(tmp_path / "p.npz")]) == 2
    assert "each min below its max" in _one_line_error(capsys)


def test_plot_depth_draws_the_model_over_every_frame(rendered_depth, tmp_path, capsys):
    from handkin.io import save_poses
    from handkin.synth import truth_track

    folder, intrinsics, truth = rendered_depth
    hand = HandModel()
    poses = tmp_path / "truth.npz"
    save_poses(poses, truth_track(hand, np.vstack([truth, truth[-1:]])))  # a pose for each of the 3 images
    out = tmp_path / "figures"
    assert main(["plot", str(poses), "--depth", str(folder), "--intrinsics", str(intrinsics), "--out", str(out),
                 "--quiet"]) == 0
    assert sorted(p.name for p in (out / "frames").glob("*.png")) == [f"frame_000{k}.png" for k in range(3)]
    assert {"fig3.png", "fig6_progression.png", "joint_angles.png"} <= {p.name for p in out.glob("*.png")}
    two = tmp_path / "two.npz"
    save_poses(two, truth_track(hand, truth))
    assert main(["plot", str(two), "--depth", str(folder), "--intrinsics", str(intrinsics),
                 "--out", str(out)]) == 2
    assert "3 depth images" in _one_line_error(capsys)
    assert main(["plot", str(poses), "--depth", str(folder), "--out", str(out)]) == 2
    assert "--intrinsics" in _one_line_error(capsys)
    assert main(["plot", str(poses), "--depth", str(folder), "--intrinsics", str(intrinsics),
                 "--voxels", str(folder), "--out", str(out)]) == 2
    assert "not both" in _one_line_error(capsys)


def test_track_depth_of_a_left_hand(tmp_path, capsys):
    """``--side left`` (and ``--scale``, as for ``handpose urdf``) picks the hand model: a rendered left hand, 10%
    smaller than the adult model, is tracked with its own model, and plotted with it (read back from the file)."""
    from estimation.depth import SR305_INTRINSICS, load_depth_sequence, save_intrinsics, surface_distance
    from estimation.rig import place_before_camera, write_depth_sequence
    from handkin.sequences import make_sequence

    left = HandModel.adult(side="left", scale=0.9)
    truth = place_before_camera(left, make_sequence("wave", left)[0:40:20], roll_step=10.0)
    write_depth_sequence(left, truth, SR305_INTRINSICS, tmp_path / "depth")
    save_intrinsics(tmp_path / "intrinsics.json", SR305_INTRINSICS)
    surfaces = load_depth_sequence(tmp_path / "depth", SR305_INTRINSICS, fill_back=0.0)
    off = {}
    for side in ("left", "right"):
        out = tmp_path / f"{side}.npz"
        assert main(["track", str(tmp_path / "depth"), "--intrinsics", str(tmp_path / "intrinsics.json"),
                     "--init", "auto", "--side", side, "--scale", "0.9", "--out", str(out), "--quiet"]) == 0
        model = left if side == "left" else HandModel.adult(scale=0.9)
        off[side] = max(1e3 * surface_distance(model, q, s.points).mean()
                        for q, s in zip(load_poses(out).q, surfaces, strict=True))
    print(f"\nleft hand, worst mean surface distance, mm: left model {off['left']:.1f}, right {off['right']:.1f}")
    assert off["left"] < 3.5 and off["right"] > 2 * off["left"]  # measured 2.3 and 9.1 mm
    track = load_poses(tmp_path / "left.npz")
    assert np.linalg.norm(track.q[:, :3] - truth[:, :3], axis=1).max() < 0.01  # palm within 1 cm
    # plot reads the hand back from the pose file, and refuses another one
    figures = tmp_path / "figures"
    plot = ["plot", str(tmp_path / "left.npz"), "--depth", str(tmp_path / "depth"), "--intrinsics",
            str(tmp_path / "intrinsics.json"), "--out", str(figures), "--quiet"]
    assert main(plot) == 0
    assert len(list((figures / "frames").glob("*.png"))) == 2
    assert (figures / "silhouettes.png").is_file()  # the model's image over the hand's pixels
    assert (figures / "surface_bends.png").is_file()  # the surfaces' bends against the model's
    assert main(plot + ["--side", "left", "--scale", "0.9"]) == 0
    assert main(plot + ["--side", "right"]) == 2
    assert "made with a left hand (scale 0.9), not a right one" in _one_line_error(capsys)
    assert main(plot + ["--scale", "1"]) == 2
    assert "scale 0.9 (left), not 1" in _one_line_error(capsys)


def test_track_point_weight_errors(rendered_depth, tmp_path, capsys):
    folder, intrinsics, _ = rendered_depth
    for weight in ("-1", "nan"):
        assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--point-weight", weight,
                     "--out", str(tmp_path / "x.npz")]) == 2
        assert "--point-weight must be a number >= 0" in _one_line_error(capsys)
    assert main(["track", str(folder), "--point-weight", "1", "--out", str(tmp_path / "x.npz")]) == 2
    assert "--point-weight is for depth images" in _one_line_error(capsys)
    assert not (tmp_path / "x.npz").exists()


def test_track_scale_must_be_positive(rendered_depth, tmp_path, capsys):
    folder, intrinsics, _ = rendered_depth
    for scale in ("0", "-1", "nan"):
        assert main(["track", str(folder), "--intrinsics", str(intrinsics), "--scale", scale,
                     "--out", str(tmp_path / "x.npz")]) == 2
        assert "--scale must be a positive number" in _one_line_error(capsys)
    assert not (tmp_path / "x.npz").exists()
