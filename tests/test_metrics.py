"""Tests of :mod:`estimation.metrics`: error kernels, summaries, lost frames and the Table 1 print."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimation import metrics
from estimation.metrics import (
    PAPER_TABLE1,
    Accuracy,
    euler_zyx,
    evaluate,
    evaluate_tracks,
    format_comparison,
    format_table1,
    geodesic_angle,
    wrap_degrees,
)
from handkin.io import PoseTrack

T, S = 7, 16
ATOL = 1e-9

JSON_KEYS = {
    "rms_deg",
    "rms_cm",
    "mean_deg",
    "std_deg",
    "max_deg",
    "mean_cm",
    "std_cm",
    "max_cm",
    "rms_geodesic_deg",
    "rms_distance_mm",
    "frames",
    "frames_per_second",
    "min_deg",
    "min_cm",
    "lost_frames",
}


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def from_euler(theta: np.ndarray) -> np.ndarray:
    """R = Rz Ry Rx for theta (..., 3) = (theta_x, theta_y, theta_z) radians."""
    flat = theta.reshape(-1, 3)
    out = np.array([rot_z(z) @ rot_y(y) @ rot_x(x) for x, y, z in flat])
    return out.reshape(theta.shape[:-1] + (3, 3))


def random_pose(rng: np.random.Generator, max_pitch_deg: float = 60.0):
    """Positions (T, S, 3) metres, Euler angles (T, S, 3) rad away from gimbal lock, rotations (T, S, 3, 3)."""
    positions = rng.normal(scale=0.05, size=(T, S, 3))
    theta = rng.uniform(-np.pi, np.pi, size=(T, S, 3))
    theta[..., 1] = np.radians(rng.uniform(-max_pitch_deg, max_pitch_deg, size=(T, S)))
    return positions, theta, from_euler(theta)


# ----------------------------------------------------------------------------------------------------------
# kernels
# ----------------------------------------------------------------------------------------------------------


def test_wrap_degrees():
    got = wrap_degrees([180.0, -180.0, 190.0, -190.0, 540.0, 0.0, 359.5, -359.5, 179.9])
    np.testing.assert_allclose(got, [180, 180, -170, 170, 180, 0, -0.5, 0.5, 179.9], atol=1e-12)


def test_euler_zyx_inverts_eq1_and_matches_scipy():
    rng = np.random.default_rng(10)
    _, theta, rotations = random_pose(rng, max_pitch_deg=89.0)
    np.testing.assert_allclose(euler_zyx(rotations), theta, atol=1e-12)
    scipy_angles = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_euler("ZYX")[:, ::-1]
    np.testing.assert_allclose(euler_zyx(rotations).reshape(-1, 3), scipy_angles, atol=1e-12)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_euler_zyx_at_gimbal_lock_reproduces_the_matrix(pitch):
    r = rot_z(0.4) @ rot_y(pitch) @ rot_x(-1.1)
    theta = euler_zyx(r)
    assert theta[2] == 0.0
    np.testing.assert_allclose(theta[1], pitch, atol=1e-12)
    np.testing.assert_allclose(from_euler(theta), r, atol=1e-12)


def test_geodesic_angle_matches_arccos_formula():
    rng = np.random.default_rng(11)
    a = Rotation.random(200, random_state=rng).as_matrix()
    b = Rotation.random(200, random_state=rng).as_matrix()
    ref = np.arccos(np.clip((np.trace(np.swapaxes(a, 1, 2) @ b, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(geodesic_angle(a, b), ref, atol=1e-7)
    axis = rng.normal(size=(200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    for angle in (1e-9, 0.3, np.pi - 1e-9):
        got = geodesic_angle(a, a @ Rotation.from_rotvec(angle * axis).as_matrix())
        np.testing.assert_allclose(got, angle, rtol=1e-6, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# evaluate
# ----------------------------------------------------------------------------------------------------------


def test_identical_inputs_give_zero_errors():
    rng = np.random.default_rng(12)
    positions, _, rotations = random_pose(rng)
    acc = evaluate(positions, rotations, positions.copy(), rotations.copy())
    for key, value in acc.as_dict().items():
        if key == "frames":
            assert value == T
        elif key == "frames_per_second":
            assert value is None
        else:
            assert value == pytest.approx(0.0, abs=ATOL), key
    assert not acc.lost.any()
    for errors in (acc.frame_distance_mm, acc.frame_geodesic_deg, acc.frame_euler_deg):
        for curve in (errors.max, errors.mean, errors.min, errors.rms):
            assert curve.shape == (T,)
            np.testing.assert_allclose(curve, 0.0, atol=ATOL)


def test_rotation_offset_about_z():
    rng = np.random.default_rng(13)
    positions, theta, rotations = random_pose(rng)
    offset = rot_z(np.radians(10.0))
    acc = evaluate(positions, offset @ rotations, positions, rotations)  # world z: theta_z += 10 deg
    np.testing.assert_allclose(acc.geodesic_deg, 10.0, atol=ATOL)
    expected = np.zeros((T, S, 3))
    expected[..., 2] = 10.0
    np.testing.assert_allclose(acc.euler_error_deg, expected, atol=ATOL)
    assert acc.rms_geodesic_deg == pytest.approx(10.0, abs=ATOL)
    assert acc.max_deg == pytest.approx(10.0, abs=ATOL)
    assert acc.min_deg == pytest.approx(0.0, abs=ATOL)
    assert acc.mean_deg == pytest.approx(10.0 / 3.0, abs=ATOL)
    assert acc.rms_deg == pytest.approx(10.0 / math.sqrt(3.0), abs=ATOL)
    assert acc.std_deg == pytest.approx(math.sqrt(200.0) / 3.0, abs=ATOL)
    assert acc.rms_cm == 0.0 and acc.lost_frames == 0
    np.testing.assert_allclose(acc.frame_geodesic_deg.max, 10.0, atol=ATOL)
    np.testing.assert_allclose(acc.frame_euler_deg.mean, 10.0 / 3.0, atol=ATOL)

    # a body-frame offset has the same geodesic angle
    body = evaluate(positions, rotations @ offset, positions, rotations)
    np.testing.assert_allclose(body.geodesic_deg, 10.0, atol=ATOL)
    # and 40 deg is lost at the default 30 deg threshold
    assert evaluate(positions, rot_z(np.radians(40.0)) @ rotations, positions, rotations).lost_frames == T


def test_euler_errors_wrap_at_180():
    theta_true = np.zeros((1, 1, 3))
    theta_true[..., 2] = np.radians(175.0)
    theta_est = theta_true.copy()
    theta_est[..., 2] = np.radians(-175.0)
    p = np.zeros((1, 1, 3))
    acc = evaluate(p, from_euler(theta_est), p, from_euler(theta_true))
    np.testing.assert_allclose(acc.euler_error_deg[0, 0], [0.0, 0.0, 10.0], atol=ATOL)
    assert acc.max_deg == pytest.approx(10.0, abs=ATOL)
    assert acc.rms_geodesic_deg == pytest.approx(10.0, abs=ATOL)
    # a half turn: +180, never -180
    half = evaluate(p, from_euler(np.array([[[0.0, 0.0, np.pi]]])), p, np.eye(3)[None, None])
    np.testing.assert_allclose(half.euler_error_deg[0, 0, 2], 180.0, atol=1e-6)
    np.testing.assert_allclose(half.geodesic_deg, 180.0, atol=1e-6)


def test_translation_offset():
    rng = np.random.default_rng(14)
    positions, _, rotations = random_pose(rng)
    offset = np.array([0.003, -0.004, 0.0])  # 3, -4, 0 mm: distance 5 mm
    acc = evaluate(positions + offset, rotations, positions, rotations, frames_per_second=25.0)
    np.testing.assert_allclose(acc.distance_m, 0.005, atol=1e-12)
    np.testing.assert_allclose(acc.position_error_m, np.broadcast_to(offset, (T, S, 3)), atol=1e-12)
    assert acc.rms_distance_mm == pytest.approx(5.0, abs=1e-9)
    assert acc.max_cm == pytest.approx(0.4, abs=1e-9)
    assert acc.min_cm == pytest.approx(0.0, abs=1e-9)
    assert acc.mean_cm == pytest.approx(0.7 / 3.0, abs=1e-9)
    assert acc.rms_cm == pytest.approx(math.sqrt(0.25 / 3.0), abs=1e-9)
    assert acc.std_cm == pytest.approx(math.sqrt(0.25 / 3.0 - (0.7 / 3.0) ** 2), abs=1e-9)
    assert acc.rms_deg == pytest.approx(0.0, abs=ATOL)
    assert acc.lost_frames == 0 and acc.frames_per_second == 25.0
    np.testing.assert_allclose(acc.frame_distance_mm.rms, 5.0, atol=1e-9)
    assert evaluate(positions + offset, rotations, positions, rotations, lost_mm=4.0).lost_frames == T


def test_per_frame_curves_and_lost_frames():
    rng = np.random.default_rng(15)
    positions, _, rotations = random_pose(rng)
    est = positions.copy()
    est[2, 0, 0] += 0.020  # 20 mm off: frame 2 lost
    acc = evaluate(est, rotations, positions, rotations)
    assert acc.lost_frames == 1 and acc.lost.tolist() == [i == 2 for i in range(T)]
    curves = acc.frame_distance_mm
    assert curves.max[2] == pytest.approx(20.0, abs=1e-9)
    assert curves.mean[2] == pytest.approx(20.0 / S, abs=1e-9)
    assert curves.rms[2] == pytest.approx(20.0 / math.sqrt(S), abs=1e-9)
    assert curves.min[2] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(np.delete(curves.max, 2), 0.0, atol=1e-12)


def test_as_dict_keys_and_json():
    rng = np.random.default_rng(16)
    positions, _, rotations = random_pose(rng)
    noisy = positions + rng.normal(scale=0.002, size=positions.shape)
    d = evaluate(noisy, rotations, positions, rotations, frames_per_second=np.float32(9.5)).as_dict()
    assert set(d) == JSON_KEYS
    assert json.loads(json.dumps(d)) == d
    assert type(d["frames"]) is int and type(d["lost_frames"]) is int and type(d["rms_cm"]) is float
    assert d["frames_per_second"] == 9.5


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"est_positions": np.zeros((T, S))}, r"est_positions must be \(T, S, 3\) float metres"),
        ({"true_positions": np.zeros((T - 1, S, 3))}, r"true_positions has 6 frames and 16 components"),
        ({"est_rotations": np.zeros((T, S, 3))}, r"est_rotations must be \(T, S, 3, 3\) float"),
        ({"true_rotations": np.tile(np.eye(3), (T, S - 1, 1, 1))}, r"true_rotations has 7 frames and 15 comp"),
        ({"est_positions": np.zeros((0, S, 3))}, "T, S >= 1"),
        ({"est_positions": np.full((T, S, 3), np.nan)}, "est_positions must be finite"),
        ({"est_positions": np.zeros((T, S, 3), dtype=complex)}, "dtype complex"),
        ({"est_rotations": np.zeros((T, S, 3, 3))}, "est_rotations must hold rotation matrices"),
        ({"true_rotations": -np.tile(np.eye(3), (T, S, 1, 1))}, "det"),
    ],
)
def test_bad_inputs_raise_value_error(change, match):
    args = {
        "est_positions": np.zeros((T, S, 3)),
        "est_rotations": np.tile(np.eye(3), (T, S, 1, 1)),
        "true_positions": np.zeros((T, S, 3)),
        "true_rotations": np.tile(np.eye(3), (T, S, 1, 1)),
    } | change
    with pytest.raises(ValueError, match=match):
        evaluate(**args)


@pytest.mark.parametrize(("key", "value"), [("frames_per_second", -1.0), ("lost_mm", 0.0), ("lost_deg", np.nan)])
def test_bad_options_raise_value_error(key, value):
    p, r = np.zeros((1, 1, 3)), np.eye(3)[None, None]
    with pytest.raises(ValueError, match=key):
        evaluate(p, r, p, r, **{key: value})


def test_evaluate_tracks_matches_segments_by_name():
    rng = np.random.default_rng(17)
    positions, _, rotations = random_pose(rng)
    names = [f"seg{i}" for i in range(S)]
    truth = PoseTrack(np.zeros((T, 7)), ["root"], names, positions, rotations)
    est_positions = positions + rng.normal(scale=0.003, size=positions.shape)
    order = rng.permutation(S)
    estimate = PoseTrack(
        np.zeros((T, 7)),
        ["root"],
        [names[i] for i in order],
        est_positions[:, order],
        rotations[:, order],
        seconds=np.full(T, 0.25),
    )
    acc = evaluate_tracks(estimate, truth)
    ref = evaluate(est_positions, rotations, positions, rotations)
    assert acc.rms_distance_mm == pytest.approx(ref.rms_distance_mm, abs=1e-12)
    np.testing.assert_allclose(acc.distance_m, ref.distance_m, atol=1e-15)
    assert acc.frames_per_second == pytest.approx(4.0)
    other = PoseTrack(np.zeros((T, 7)), ["root"], names[:-1] + ["thumb"], positions, rotations)
    with pytest.raises(ValueError, match=r"only in estimate \['thumb'\]"):
        evaluate_tracks(other, truth)


# ----------------------------------------------------------------------------------------------------------
# tables
# ----------------------------------------------------------------------------------------------------------


def _accuracy(seed: int, mm: float = 3.0) -> Accuracy:
    rng = np.random.default_rng(seed)
    positions, _, rotations = random_pose(rng)
    noise = Rotation.from_rotvec(rng.normal(scale=0.05, size=(T * S, 3))).as_matrix().reshape(T, S, 3, 3)
    est = positions + rng.normal(scale=mm * 1e-3, size=positions.shape)
    return evaluate(est, noise @ rotations, positions, rotations, frames_per_second=11.0)


def test_format_table1_holds_the_paper_figures_and_ours():
    results = {"fold": _accuracy(1), "fold-turn": _accuracy(2), "wave": _accuracy(3), "custom": _accuracy(4)}
    text = format_table1(results)
    for heading in ("Fold-Only", "Fold-and-Turn", "Wave", "custom", "ours", "paper"):
        assert heading in text
    for row in ("(min,max) abs error [deg]", "mean abs error ± std [cm]", "rms error [cm]", "rms geodesic [deg]"):
        assert row in text
    for figure in ("(0.021, 61.1)", "29.9 ± 15.6", "21.2", "(2.59e-05, 1.1924)", "0.3319 ± 0.2665", "0.425"):
        assert figure in text
    for figure in ("(0.129, 91.7)", "31.7 ± 16", "0.4441", "(0.0284, 75.9)", "20.9 ± 11.9", "0.47755"):
        assert figure in text
    wave = results["wave"]
    assert f"{wave.rms_deg:.4g}" in text and f"{wave.mean_cm:.4g} ± {wave.std_cm:.4g}" in text
    assert f"{wave.rms_geodesic_deg:.4g}" in text and f"{wave.lost_frames}/{T}" in text
    lines = text.splitlines()
    assert len(lines) == 1 + 3 + 10
    assert "paper" not in format_table1({"fold": results["fold"]}, paper=None, title="")
    with pytest.raises(ValueError, match="at least one"):
        format_table1({})


def test_format_comparison_one_line_per_method_and_sequence():
    rows = {
        "default": {"fold": _accuracy(5), "wave": _accuracy(6)},
        "paper settings": {"fold": _accuracy(7, mm=8.0)},
    }
    text = format_comparison(rows, paper=PAPER_TABLE1)
    lines = text.splitlines()
    assert lines[0].split() == ["method", "sequence", "rms_deg", "rms_cm", "rms_geo_deg", "rms_mm", "max_deg"] + [
        "lost",
        "fps",
    ]
    assert len(lines) == 1 + 3 + 2
    assert any(line.startswith("paper settings  fold") for line in lines)
    assert any(line.startswith("published") and "0.47755" in line for line in lines)
    assert f"{rows['default']['wave'].rms_distance_mm:.4g}" in text
    with pytest.raises(TypeError, match="Accuracy"):
        format_comparison({"x": {"fold": 1.0}})


def test_paper_table_and_all():
    assert set(PAPER_TABLE1) == {"fold", "fold-turn", "wave"}
    assert PAPER_TABLE1["wave"]["rms_cm"] == 0.47755 and PAPER_TABLE1["fold-turn"]["max_deg"] == 91.7
    assert metrics.__all__ == sorted(metrics.__all__)
