"""The URDF: Lambda vs analytic second moments, write -> read, the checked-in file, mirror, scale, names, limits."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

import handkin
from handkin.dimensions import FINGERS, HandDimensions
from handkin.urdf import build_description, read_urdf, urdf_string, write_urdf

SEED = 11
M = np.diag([1.0, -1.0, 1.0])  # the mirror of the palm's x-z plane


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def dims() -> HandDimensions:
    return HandDimensions.adult()


def _cylinder_second_moments(radius: float, length: float, axis: np.ndarray) -> np.ndarray:
    """(3, 3) second moment (covariance) of a uniform solid cylinder about its centre: L^2/12 along the axis,
    r^2/4 across it."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return length**2 / 12 * np.outer(a, a) + radius**2 / 4 * (np.eye(3) - np.outer(a, a))


def _union_second_moments(cylinders) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and covariance (3, 3) of a union of disjoint uniform cylinders (radius, length, centre, axis),
    by the parallel-axis theorem: masses are proportional to volumes."""
    volumes = np.array([math.pi * r * r * L for r, L, _, _ in cylinders])
    centres = np.array([c for _, _, c, _ in cylinders])
    centroid = volumes @ centres / volumes.sum()
    cov = np.zeros((3, 3))
    for v, (r, L, c, a) in zip(volumes, cylinders, strict=True):
        d = c - centroid
        cov += v * (_cylinder_second_moments(r, L, a) + np.outer(d, d))
    return centroid, cov / volumes.sum()


# ------------------------------------------------------------------------------------------ Lambda


def test_finger_and_thumb_lambda_is_that_of_a_cylinder(hand, dims):
    for s, seg in enumerate(hand.segment_names[1:], start=1):
        L, r = dims.lengths[seg], dims.radii[seg]
        expected = [L * L / 12, r * r / 4, r * r / 4]  # the component frame's x is along the bone
        np.testing.assert_allclose(hand.component_variances[s], expected, rtol=1e-12, err_msg=seg)


def test_palm_lambda_from_its_five_cylinders(hand, dims):
    """The palm from the dimensions alone: a carpal cylinder across the heel (along y, centred at x = r) and four
    metacarpal rays along x from x = 2 r to the MCP joints, at y = 3r, r, -r, -3r (r = breadth / 8)."""
    r = dims.hand_breadth / 8
    cylinders = [(r, dims.hand_breadth, np.array([r, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))]
    for k, f in enumerate(FINGERS):
        end = dims.carpal_length + dims.lengths[f"{f}_metacarpal"]
        cylinders.append((r, end - 2 * r, np.array([(2 * r + end) / 2, (3 - 2 * k) * r, 0.0]), np.array([1, 0, 0.0])))
    centroid, cov = _union_second_moments(cylinders)

    inertial = hand.description.link("palm").inertial
    np.testing.assert_allclose(inertial.origin.xyz, centroid, rtol=0, atol=1e-15)
    lam = hand.component_variances[0]
    R = inertial.origin.rotation
    np.testing.assert_allclose(R @ np.diag(lam) @ R.T, cov, rtol=0, atol=1e-12 * np.trace(cov))
    np.testing.assert_allclose(np.sort(lam), np.linalg.eigvalsh(cov), rtol=1e-10)
    # The same from the URDF's own collision solids (what DESIGN.md says Lambda is).
    from_file = [(c.radius, c.length, c.origin.xyz, c.origin.rotation[:, 2])
                 for c in read_urdf(handkin.URDF_PATH).link("palm").collisions]
    assert len(from_file) == 5
    np.testing.assert_allclose(_union_second_moments(from_file)[1], cov, rtol=0, atol=1e-12 * np.trace(cov))


def test_mass_is_density_times_volume(hand, dims):
    for seg in hand.segment_names[1:]:
        volume = math.pi * dims.radii[seg] ** 2 * dims.lengths[seg]
        assert hand.description.link(seg).inertial.mass == pytest.approx(handkin.urdf.TISSUE_DENSITY * volume,
                                                                        rel=1e-12)


# ------------------------------------------------------------------------------------------ files


def test_generator_reproduces_the_checked_in_urdf(tmp_path):
    out = write_urdf(build_description(), tmp_path / "hand.urdf")
    assert out.read_bytes() == handkin.URDF_PATH.read_bytes(), (
        "urdf/hand.urdf is stale: regenerate it with handkin.urdf.write_urdf(build_description(), 'urdf/hand.urdf')"
    )


@pytest.mark.parametrize(("side", "scale"), [("right", 1.0), ("left", 1.0), ("right", 0.8), ("left", 1.3)])
def test_write_read_gives_the_same_model(tmp_path, side, scale):
    description = build_description(HandDimensions.adult(side=side, scale=scale))
    path = write_urdf(description, tmp_path / f"{side}.urdf")
    back = read_urdf(path)
    assert back == description
    assert urdf_string(back) == path.read_text()  # and the same bytes again
    a, b = handkin.HandModel(description=description), handkin.HandModel(path)
    q = a.random_configuration(np.random.default_rng(SEED))
    for (pa, Ra), (pb, Rb) in zip(a.link_placements(q).values(), b.link_placements(q).values(), strict=True):
        np.testing.assert_allclose(pb, pa, atol=1e-15)
        np.testing.assert_allclose(Rb, Ra, atol=1e-15)
    np.testing.assert_allclose(b.component_variances, a.component_variances, rtol=1e-14)


def test_checked_in_file_reads_as_the_default_description():
    assert read_urdf(handkin.URDF_PATH) == build_description()


def test_equality_notices_a_change():
    a = build_description()
    b = build_description(HandDimensions.adult(scale=1.0 + 1e-9))
    assert a != b


def test_write_is_atomic_and_leaves_no_temporary(tmp_path):
    write_urdf(build_description(), tmp_path / "sub" / "hand.urdf")
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["hand.urdf"]


@pytest.mark.parametrize(("text", "message"), [
    ('<robot name="h"><link name="palm"/></robot>', "missing <inertial>"),
    ('<robot name="h"><link name="palm"><inertial><mass value="abc"/></inertial></link></robot>', "not 1 numbers"),
    ('<robot name="h"><link name="palm"><inertial><mass value="1"/></inertial></link></robot>', "missing <inertia>"),
    ('<robot name="h"></robot>', "no <link> elements"),
    ('<robot name="h"><link name="a"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" '
     'iyz="0" izz="1"/></inertial></link><joint name="j" type="prismatic"/></robot>', "expected 'revolute'"),
])
def test_read_rejects_a_malformed_urdf(tmp_path, text, message):
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(handkin.URDFError, match=message) as info:
        read_urdf(path)
    assert "bad.urdf" in str(info.value)


# ------------------------------------------------------------------------------------------ mirror and scale


def test_left_hand_is_the_mirror_of_the_right():
    right = handkin.HandModel.from_dimensions(HandDimensions.adult(side="right"))
    left = handkin.HandModel.from_dimensions(HandDimensions.adult(side="left"))
    assert left.description.name == "handkin_left_hand"
    np.testing.assert_allclose(left.component_variances, right.component_variances, rtol=1e-12)
    np.testing.assert_array_equal(left.joint_lower, right.joint_lower)
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        q = right.random_configuration(rng)
        palm = pin.XYZQUATToSE3(q[:7])
        q_left = q.copy()  # the mirror image of the palm pose, the same joint angles
        q_left[:7] = pin.SE3ToXYZQUAT(pin.SE3(M @ palm.rotation @ M, M @ palm.translation))
        p_r, R_r = right.segment_frames(q)
        p_l, R_l = left.segment_frames(q_left)
        np.testing.assert_allclose(p_l, p_r @ M, atol=1e-14)
        np.testing.assert_allclose(R_l, M @ R_r @ M, atol=1e-14)
        np.testing.assert_allclose(left.fingertips(q_left), right.fingertips(q) @ M, atol=1e-14)
        links_r, links_l = right.link_placements(q), left.link_placements(q_left)
        for name, (p, _) in links_r.items():
            np.testing.assert_allclose(links_l[name][0], M @ p, atol=1e-14)
    # The thumb is on the radial side: +y for the right hand, -y for the left.
    assert right.fingertips(right.neutral())[0, 1] > 0 > left.fingertips(left.neutral())[0, 1]


def test_adult_hand_model_of_a_side_and_size():
    default = handkin.HandModel.adult()
    assert default.description == read_urdf(handkin.URDF_PATH)  # the checked-in file
    left = handkin.HandModel.adult(side="left", scale=0.9)
    built = handkin.HandModel.from_dimensions(HandDimensions.adult(side="left", scale=0.9))
    assert left.description == built.description and left.description.name == "handkin_left_hand"
    q = default.neutral()
    np.testing.assert_allclose(left.fingertips(q)[:, 0], 0.9 * default.fingertips(q)[:, 0], atol=1e-12)
    for bad in ({"side": "both"}, {"scale": 0.0}, {"scale": float("nan")}):
        with pytest.raises(handkin.DimensionError):
            handkin.HandModel.adult(**bad)


def _poses_of(hand, qs, refine=None):
    """A pose file's content made with ``hand``; ``refine``: a voxel track's per-frame size refinement."""
    from handkin.io import PoseTrack

    frames = [hand.segment_frames(q) for q in qs]
    positions = np.array([p for p, _ in frames])
    extras = {}
    if refine is not None:
        positions = qs[:, None, :3] + refine[:, None, None] * (positions - qs[:, None, :3])
        extras["scale"] = refine
    return PoseTrack(q=qs, joint_names=hand.joint_names, segment_names=hand.segment_names, positions=positions,
                     rotations=np.array([r for _, r in frames]), extras=extras)


def test_hand_read_back_from_a_pose_file():
    """``HandModel.for_track``: the side and size a pose file was made with, from its q and centroids alone."""
    rng = np.random.default_rng(SEED)
    qs = np.array([handkin.HandModel().random_configuration(rng) for _ in range(7)])
    for side, scale in (("right", 1.0), ("left", 1.0), ("left", 0.9), ("right", 1.15)):
        made = handkin.HandModel.adult(side=side, scale=scale)
        found = handkin.HandModel.for_track(_poses_of(made, qs))
        assert found.description == made.description, (side, scale)
        assert handkin.HandModel.for_track(_poses_of(made, qs), side=side, scale=scale).description == made.description
    # a voxel track that refined the size per frame: the hand is the one it started from
    made = handkin.HandModel.adult(side="left", scale=0.9)
    refined = _poses_of(made, qs, refine=np.linspace(0.95, 1.08, len(qs)))
    assert handkin.HandModel.for_track(refined).description == made.description
    with pytest.raises(handkin.HandMismatchError, match="made with a left hand .scale 0.9., not a right one"):
        handkin.HandModel.for_track(refined, side="right")
    with pytest.raises(handkin.HandMismatchError, match="scale 0.9 .left., not 1"):
        handkin.HandModel.for_track(refined, scale=1.0)
    # not an adult hand: the ring finger 5 mm longer than the adult's
    dims = HandDimensions.adult()
    lengths = {**dims.lengths, "ring_proximal": dims.lengths["ring_proximal"] + 0.005}
    other = handkin.HandModel.from_dimensions(HandDimensions(dims.hand_length, dims.hand_breadth, lengths, dims.radii))
    with pytest.raises(handkin.HandMismatchError, match="another hand model"):
        handkin.HandModel.for_track(_poses_of(other, qs))


def test_digit_lengths_change_only_the_digits_phalanges():
    base = HandDimensions.adult()
    dims = base.with_digit_lengths({"ring": 0.9, "middle": 0.8, "thumb": 1.1})
    for name, length in base.lengths.items():
        digit, part = name.rsplit("_", 1)
        factor = {"ring": 0.9, "middle": 0.8, "thumb": 1.1}.get(digit, 1.0) if part != "metacarpal" else 1.0
        assert math.isclose(dims.lengths[name], factor * length), name
    assert dims.radii == base.radii and dims.hand_breadth == base.hand_breadth
    assert math.isclose(dims.carpal_length, base.carpal_length)  # the palm under the middle finger stays
    assert dims.hand_length < base.hand_length
    hand, adult = handkin.HandModel.from_dimensions(dims), handkin.HandModel()
    q = adult.neutral()
    tips, adult_tips = hand.fingertips(q), adult.fingertips(q)
    palm = hand.segment_index("palm")
    assert np.allclose(hand.segment_frames(q)[0][palm], adult.segment_frames(q)[0][palm])
    moved = np.linalg.norm(tips - adult_tips, axis=1)  # thumb, index, middle, ring, little
    assert moved[1] < 1e-12 and moved[4] < 1e-12 and min(moved[0], moved[2], moved[3]) > 0.005
    for bad, said in (({"pinky": 0.9}, "unknown digit 'pinky'"), ({"ring": 0.0}, "ring's length factor"),
                      ({"ring": float("nan")}, "ring's length factor")):
        with pytest.raises(handkin.DimensionError, match=said):
            base.with_digit_lengths(bad)


def test_a_hand_of_ones_own_checks_its_pose_files():
    """``HandModel.check_track``: the exact hand's files pass, with or without a voxel track's size refinement;
    the adult hand's do not, nor those of another model."""
    rng = np.random.default_rng(SEED)
    qs = np.array([handkin.HandModel().random_configuration(rng) for _ in range(5)])
    own = handkin.HandModel.from_dimensions(HandDimensions.adult().with_digit_lengths({"little": 0.85}))
    own.check_track(_poses_of(own, qs))
    own.check_track(_poses_of(own, qs, refine=np.linspace(0.95, 1.05, len(qs))))
    with pytest.raises(handkin.HandMismatchError, match="not made with this hand: .* up to [0-9.]+ mm"):
        own.check_track(_poses_of(handkin.HandModel(), qs))
    with pytest.raises(handkin.HandMismatchError, match="another hand model"):  # nor is it an adult hand
        handkin.HandModel.for_track(_poses_of(own, qs))
    renamed = _poses_of(own, qs)
    object.__setattr__(renamed, "joint_names", tuple(f"x_{n}" for n in own.joint_names))
    with pytest.raises(handkin.HandMismatchError, match="joint names"):
        own.check_track(renamed)


def test_scaled_hand_scales_every_position():
    scale = 1.1
    base = handkin.HandModel()
    big = handkin.HandModel.from_dimensions(HandDimensions.adult(scale=scale))
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        q = base.random_configuration(rng)
        q_big = q.copy()
        q_big[:3] *= scale
        p, R = base.segment_frames(q)
        p_big, R_big = big.segment_frames(q_big)
        np.testing.assert_allclose(p_big, scale * p, atol=1e-14)
        np.testing.assert_allclose(R_big, R, atol=1e-14)
        for name, (pl, _) in base.link_placements(q).items():
            np.testing.assert_allclose(big.link_placements(q_big)[name][0], scale * pl, atol=1e-14)
    np.testing.assert_allclose(big.component_variances, scale**2 * base.component_variances, rtol=1e-12)
    for a, b in zip(base.description.links, big.description.links, strict=True):
        if a.collisions:  # the 1 g virtual links keep their mass
            assert b.inertial.mass == pytest.approx(scale**3 * a.inertial.mass, rel=1e-12)


# ------------------------------------------------------------------------------------------ contents


def test_every_link_has_a_positive_mass_and_a_physical_inertia():
    for link in read_urdf(handkin.URDF_PATH).links:
        assert link.inertial.mass > 0, link.name
        I = link.inertial.inertia
        np.testing.assert_allclose(I, I.T, atol=0)
        eig = np.linalg.eigvalsh(I)
        assert eig.min() > 0, link.name
        assert eig[0] + eig[1] >= eig[2] * (1 - 1e-12), f"{link.name}: principal moments break the triangle rule"


def test_names_are_those_of_the_design():
    d = read_urdf(handkin.URDF_PATH)
    segments = {"palm", "thumb_metacarpal", "thumb_proximal", "thumb_distal"} | {
        f"{f}_{s}" for f in FINGERS for s in ("proximal", "middle", "distal")}
    virtual = {"thumb_cmc_virtual1", "thumb_cmc_virtual2"} | {f"{f}_mcp_virtual" for f in FINGERS}
    assert {link.name for link in d.links} == segments | virtual
    assert set(handkin.SEGMENT_NAMES) == segments
    joints = {"thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_cmc_rotation", "thumb_mcp_flexion",
              "thumb_ip_flexion"} | {f"{f}_{j}" for f in FINGERS
                                     for j in ("mcp_flexion", "mcp_abduction", "pip_flexion", "dip_flexion")}
    assert {j.name for j in d.joints} == joints
    assert d.links[0].name == "palm" and d.name == "handkin_right_hand"
    children = [j.child for j in d.joints]
    assert len(children) == len(set(children)) == len(d.links) - 1  # a tree rooted at the palm
    for j in d.joints:
        np.testing.assert_allclose(np.linalg.norm(j.axis), 1.0, atol=1e-15)


def test_limits_cover_the_papers_bending_range():
    """The paper's synthetic sequences bend the finger joints from -9 to 60 degrees."""
    limits = {j.name: (math.degrees(j.lower), math.degrees(j.upper)) for j in read_urdf(handkin.URDF_PATH).joints}
    flexion = [f"{f}_{j}" for f in FINGERS for j in ("mcp_flexion", "pip_flexion", "dip_flexion")]
    for name in flexion + ["thumb_mcp_flexion", "thumb_ip_flexion"]:
        lo, hi = limits[name]
        assert lo <= -9.0 and hi >= 60.0, f"{name} limits [{lo:.1f}, {hi:.1f}] deg do not include [-9, 60]"
    for name, (lo, hi) in limits.items():
        assert -180.0 < lo < 0.0 < hi < 180.0, name
