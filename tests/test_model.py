"""HandModel: configurations and limits, segment frames and Gaussians, Jacobians, maximal coordinates, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import handkin
from handkin.urdf import build_description, urdf_string

SEED = 7
FD_STEP = 1e-6  # tangent-space step of the central differences
FD_TOL = 1e-7  # metres (positions) and radians (rotations) per unit of v

FINGERS = ("index", "middle", "ring", "little")
JOINT_NAMES = {"thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion",
               "thumb_ip_flexion"} | {f"{f}_{j}" for f in FINGERS
                                      for j in ("mcp_flexion", "mcp_abduction", "pip_flexion", "dip_flexion")}


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def configurations(hand):
    rng = np.random.default_rng(SEED)
    return [hand.random_configuration(rng) for _ in range(100)]


# ------------------------------------------------------------------------------------------ sizes and names


def test_sizes_and_names(hand):
    assert (hand.nq, hand.nv) == (28, 27)
    assert len(hand.segment_names) == 16 and hand.segment_names[0] == "palm"
    assert set(hand.joint_names) == JOINT_NAMES and len(hand.joint_names) == 21
    assert sorted(hand.joint_index(n) for n in hand.joint_names) == list(range(7, 28))
    assert sorted(hand.velocity_index(n) for n in hand.joint_names) == list(range(6, 27))


def test_joint_specs_count_69_equations(hand):
    kinds = [s.type for s in hand.joint_specs]
    assert kinds.count(handkin.JointType.BALL) == 1
    assert kinds.count(handkin.JointType.HARDY_SPICER) == 4
    assert kinds.count(handkin.JointType.REVOLUTE) == 10
    assert sum(s.type.n_equations for s in hand.joint_specs) == 69
    assert sum(s.type.dof for s in hand.joint_specs) + 6 == hand.nv


# ------------------------------------------------------------------------------------------ configurations


def test_neutral(hand):
    q = hand.neutral()
    np.testing.assert_array_equal(q[:7], [0, 0, 0, 0, 0, 0, 1])  # quaternion (x, y, z, w)
    assert all(v == 0.0 for v in hand.joint_angles(q).values())
    assert hand.within_limits(q)


def test_configuration_by_name(hand):
    R = pin.utils.rpyToMatrix(0.1, -0.2, 0.3)
    q = hand.configuration(position=(0.1, 0.2, 0.3), rotation=R, joints={"index_pip_flexion": 0.5})
    np.testing.assert_allclose(q[:3], [0.1, 0.2, 0.3], atol=0)
    np.testing.assert_allclose(pin.XYZQUATToSE3(q[:7]).rotation, R, atol=1e-14)  # via a quaternion: a few ulps
    angles = hand.joint_angles(q)
    assert angles.pop("index_pip_flexion") == 0.5
    assert all(v == 0.0 for v in angles.values())


def test_limits_match_the_urdf(hand):
    by_name = {j.name: (j.lower, j.upper) for j in hand.description.joints}
    for n, lo, hi in zip(hand.joint_names, hand.joint_lower, hand.joint_upper, strict=True):
        assert (lo, hi) == pytest.approx(by_name[n], abs=1e-15)
        assert (hand.lower[hand.joint_index(n)], hand.upper[hand.joint_index(n)]) == (lo, hi)
    assert np.all(np.isinf(hand.lower[:3])) and np.all(np.isinf(hand.upper[:3]))


def test_random_configurations_are_within_limits(hand, configurations):
    for q in configurations:
        assert hand.within_limits(q, tol=0.0)
        assert np.linalg.norm(q[3:7]) == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.abs(q[:3]) <= 0.1)
    angles = np.array([list(hand.joint_angles(q).values()) for q in configurations])
    span = (angles.max(axis=0) - angles.min(axis=0)) / (hand.joint_upper - hand.joint_lower)
    assert np.all(span > 0.8), "100 uniform samples should cover most of every joint's range"


def test_random_configuration_is_seeded_and_keeps_its_margin(hand):
    a = hand.random_configuration(np.random.default_rng(3))
    b = hand.random_configuration(np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(4)
    margin = 0.2
    for _ in range(50):
        angles = np.array(list(hand.joint_angles(hand.random_configuration(rng, margin=margin)).values()))
        assert np.all(angles >= hand.joint_lower + margin) and np.all(angles <= hand.joint_upper - margin)


def test_check_limits_and_clip(hand):
    name = "index_pip_flexion"
    lo, hi = hand.joint_lower[hand.joint_names.index(name)], hand.joint_upper[hand.joint_names.index(name)]
    q = hand.neutral()
    q[hand.joint_index(name)] = hi + 0.1  # configuration() refuses it
    assert not hand.within_limits(q)
    with pytest.raises(handkin.JointLimitError, match=name) as info:
        hand.check_limits(q)
    assert (info.value.joint, info.value.lower, info.value.upper) == (name, lo, hi)
    assert info.value.value == pytest.approx(hi + 0.1)
    clipped = hand.clip_to_limits(q)
    assert clipped[hand.joint_index(name)] == hi and hand.within_limits(clipped)


def test_integrate_and_difference_round_trip(hand, configurations):
    rng = np.random.default_rng(SEED)
    for q in configurations[:20]:
        v = rng.normal(scale=0.3, size=hand.nv)
        q1 = hand.integrate(q, v)
        np.testing.assert_allclose(hand.difference(q, q1), v, atol=1e-12)


# ------------------------------------------------------------------------------------------ frames and Gaussians


def test_segment_frames_shapes_and_rotations(hand, configurations):
    for q in configurations[:10]:
        positions, rotations = hand.segment_frames(q)
        assert positions.shape == (16, 3) and rotations.shape == (16, 3, 3)
        np.testing.assert_allclose(np.einsum("sji,sjk->sik", rotations, rotations), np.broadcast_to(np.eye(3),
                                   (16, 3, 3)), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)


def test_component_frames_are_the_inertial_frames(hand, configurations):
    q = configurations[0]
    links = hand.link_placements(q)
    positions, rotations = hand.segment_frames(q)
    for s, seg in enumerate(hand.segment_names):
        p, R = links[seg]
        o = hand.description.link(seg).inertial.origin
        np.testing.assert_allclose(positions[s], p + R @ o.xyz, atol=1e-14)
        np.testing.assert_allclose(rotations[s], R @ o.rotation, atol=1e-14)


def test_gaussians_are_R_Lambda_RT(hand, configurations):
    for q in configurations[:10]:
        means, covariances = hand.gaussians(q)
        positions, rotations = hand.segment_frames(q)
        assert means.shape == (16, 3) and covariances.shape == (16, 3, 3)
        np.testing.assert_array_equal(means, positions)
        for s in range(16):
            R, lam = rotations[s], hand.component_variances[s]
            np.testing.assert_allclose(covariances[s], R @ np.diag(lam) @ R.T, rtol=0, atol=1e-16)
            np.testing.assert_allclose(np.linalg.eigvalsh(covariances[s]), np.sort(lam), rtol=1e-9)
    assert np.all(hand.component_variances > 0)


def test_fingertips(hand, configurations):
    tips = hand.fingertips(hand.neutral())
    assert tips.shape == (5, 3)
    # At q = 0 the middle finger is straight along the palm's x axis and, by construction of the carpal
    # length, its tip is hand_length from the wrist; it lies on the middle ray, y = palm radius, with the
    # finger's axis the MCP's dorsal offset above the palm's mid-plane.
    dims = handkin.HandDimensions.adult()
    np.testing.assert_allclose(tips[2], [dims.hand_length, dims.palm_radius, dims.mcp_dorsal_offset], atol=1e-12)
    for q in configurations[:10]:
        positions, rotations = hand.segment_frames(q)
        tips = hand.fingertips(q)
        for k, seg in enumerate(("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")):
            s = hand.segment_index(seg)
            length = hand.description.link(seg).collisions[0].length
            assert np.linalg.norm(tips[k] - positions[s]) == pytest.approx(length / 2, abs=1e-12)


# ------------------------------------------------------------------------------------------ Jacobians


def test_jacobians_match_finite_differences(hand, configurations):
    worst = 0.0
    for q in configurations[:5]:
        J = hand.jacobians(q)
        assert J.shape == (16, 6, hand.nv)
        for k in range(hand.nv):
            dv = np.zeros(hand.nv)
            dv[k] = FD_STEP
            p_plus, R_plus = hand.segment_frames(hand.integrate(q, dv))
            p_minus, R_minus = hand.segment_frames(hand.integrate(q, -dv))
            linear = (p_plus - p_minus) / (2 * FD_STEP)
            angular = np.array([pin.log3(a @ b.T) for a, b in zip(R_plus, R_minus, strict=True)]) / (2 * FD_STEP)
            worst = max(worst, float(np.abs(linear - J[:, :3, k]).max()), float(np.abs(angular - J[:, 3:, k]).max()))
    assert worst < FD_TOL, f"Jacobian differs from central differences by {worst:.3g}"


def test_frames_and_jacobians_agree_with_the_separate_calls(hand, configurations):
    q = configurations[1]
    mu, R, J = hand.frames_and_jacobians(q)
    mu2, R2 = hand.segment_frames(q)
    np.testing.assert_array_equal(mu, mu2)
    np.testing.assert_array_equal(R, R2)
    np.testing.assert_array_equal(J, hand.jacobians(q))


# ------------------------------------------------------------------------------------------ maximal coordinates


def test_maximal_round_trip(hand, configurations):
    worst = 0.0
    for q in configurations:
        x = hand.to_maximal(q)
        assert x.shape == (16, 6)
        back = hand.from_maximal(x)
        worst = max(worst, float(np.abs(hand.difference(q, back)).max()))
        np.testing.assert_allclose(hand.from_maximal(x.reshape(-1)), back, atol=0)
    assert worst < 1e-9, f"from_maximal(to_maximal(q)) differs from q by {worst:.3g}"


# ------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    ("q", "message"),
    [
        (np.zeros(27), r"shape \(28,\), got \(27,\)"),
        (np.zeros((1, 28)), r"shape \(28,\), got \(1, 28\)"),
        ("not a vector", "array of 28 floats"),
        (np.r_[np.zeros(6), 1.0, np.full(21, np.nan)], r"finite, got NaN or inf at indices \[7,"),
        (np.r_[np.zeros(6), 1.0, np.inf, np.zeros(20)], r"finite.*\[7\]"),
        (np.r_[np.zeros(6), 2.0, np.zeros(21)], "unit quaternion"),
    ],
)
@pytest.mark.parametrize("method", ["segment_frames", "gaussians", "jacobians", "fingertips", "to_maximal",
                                    "joint_angles", "check_limits", "link_placements"])
def test_bad_q_is_a_configuration_error(hand, q, message, method):
    with pytest.raises(handkin.ConfigurationError, match=message):
        getattr(hand, method)(q)


def test_bad_tangent_vector(hand):
    with pytest.raises(handkin.ConfigurationError, match=r"shape \(27,\)"):
        hand.integrate(hand.neutral(), np.zeros(26))
    with pytest.raises(handkin.ConfigurationError, match="NaN"):
        hand.integrate(hand.neutral(), np.full(27, np.nan))


def test_bad_maximal_coordinates(hand):
    with pytest.raises(handkin.ConfigurationError, match=r"96 finite floats \(\(16, 6\)\)"):
        hand.from_maximal(np.zeros((15, 6)))
    with pytest.raises(handkin.ConfigurationError, match="96 finite floats"):
        hand.from_maximal(np.full((16, 6), np.nan))


@pytest.mark.parametrize("call", [
    lambda h: h.joint_index("index_mcp_twist"),
    lambda h: h.velocity_index("wrist"),
    lambda h: h.configuration(joints={"pinky_pip_flexion": 0.1}),
    lambda h: h.segment_index("index_metacarpal"),
])
def test_unknown_names(hand, call):
    with pytest.raises(handkin.UnknownJointError, match="expected one of") as info:
        call(hand)
    assert isinstance(info.value, KeyError)  # also catchable as the built-in error
    assert info.value.name in str(info.value) and len(info.value.known) in (16, 21)


def test_missing_and_malformed_urdf(tmp_path):
    with pytest.raises(handkin.URDFError, match="no such URDF file"):
        handkin.HandModel(tmp_path / "absent.urdf")
    broken = tmp_path / "broken.urdf"
    broken.write_text('<robot name="hand"><link name="palm">')
    with pytest.raises(handkin.URDFError, match="not valid XML"):
        handkin.HandModel(broken)
    not_robot = tmp_path / "not_robot.urdf"
    not_robot.write_text("<sdf/>")
    with pytest.raises(handkin.URDFError, match="expected <robot>"):
        handkin.HandModel(not_robot)
    # A well-formed URDF that lacks a segment of the hand.
    text = urdf_string(build_description()).replace('"little_distal"', '"pinky_distal"')
    renamed = tmp_path / "renamed.urdf"
    renamed.write_text(text)
    with pytest.raises(handkin.URDFError, match="little_distal"):
        handkin.HandModel(renamed)


@pytest.mark.parametrize("scale", [0.0, -1.1, float("nan"), float("inf")])
def test_bad_scale(scale):
    with pytest.raises(handkin.DimensionError, match="scale must be a positive finite number"):
        handkin.HandDimensions.adult(scale=scale)
    with pytest.raises(handkin.DimensionError, match="scale must be a positive finite number"):
        handkin.HandDimensions.adult().scaled(scale)


def test_bad_side():
    with pytest.raises(handkin.DimensionError, match="'right' or 'left'"):
        handkin.HandDimensions.adult(side="middle")


def test_placed_solids_are_the_urdf_collision_cylinders(hand):
    """``placed_solids`` at a pose puts each cylinder where the URDF's collision origin, in its link's frame, is;
    a hand ``s`` times the size (about the palm origin) puts them ``s`` times as far and as large."""
    q = hand.random_configuration(np.random.default_rng(7))
    seg, radius, half, centre, axis = hand.placed_solids(*hand.segment_frames(q))
    links = hand.link_placements(q)
    expected = [(links[name][0] + links[name][1] @ c.origin.xyz, links[name][1] @ c.origin.rotation[:, 2],
                 c.radius, c.length) for name in hand.segment_names for c in hand.description.link(name).collisions]
    np.testing.assert_allclose(centre, [e[0] for e in expected], atol=1e-12)
    np.testing.assert_allclose(axis, [e[1] for e in expected], atol=1e-12)
    np.testing.assert_allclose(radius, [e[2] for e in expected], atol=1e-15)
    np.testing.assert_allclose(2 * half, [e[3] for e in expected], atol=1e-15)
    big = hand.scaled(1.2)
    mu, R = hand.segment_frames(q)
    _, r2, h2, c2, _ = hand.placed_solids(q[:3] + 1.2 * (mu - q[:3]), R, 1.2)
    np.testing.assert_allclose(c2, big.placed_solids(*big.segment_frames(q))[3], atol=1e-8)  # URDF: 1e-9 m
    np.testing.assert_allclose(r2, 1.2 * radius, rtol=1e-12)
    assert len(seg) == 20 and set(seg) == set(range(16))
