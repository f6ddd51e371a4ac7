"""The URDF: Lambda vs analytic second moments, write -> read, the checked-in file, mirror, scale, names, limits."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy

import handkin
from handkin.dimensions import FINGERS, HandDimensions
from handkin.urdf import (
    LENGTH_PRECISION,
    SIGNIFICANT_DIGITS,
    Cylinder,
    HandDescription,
    Inertial,
    Link,
    Origin,
    build_description,
    read_urdf,
    urdf_string,
    write_urdf,
)

SEED = 11
M = np.diag([1.0, -1.0, 1.0])  # the mirror of the palm's x-z plane
# A file keeps masses and inertias to 9 significant digits: what is derived from them (Lambda, masses) agrees
# with the closed form to about 1e-8 relative.
RTOL_FILE = 1e-7
# Two files agree when lengths, angles, axes, limits and colours differ by at most 1e-8 (ten times the file's
# 1e-9 precision, so that a value rounded the other way on another machine passes) and masses and inertias by
# 1e-7 relative (of the mass; of the largest entry of the tensor). A tenth of a millimetre is 10^4 times more.
TOL = 1e-8
STALE = ("urdf/hand.urdf is stale: regenerate it with "
         "handkin.urdf.write_urdf(build_description(), 'urdf/hand.urdf')")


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
        np.testing.assert_allclose(hand.component_variances[s], expected, rtol=RTOL_FILE, err_msg=seg)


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
    np.testing.assert_allclose(inertial.origin.xyz, centroid, rtol=0, atol=LENGTH_PRECISION)
    lam = hand.component_variances[0]
    R = inertial.origin.rotation
    np.testing.assert_allclose(R @ np.diag(lam) @ R.T, cov, rtol=0, atol=RTOL_FILE * np.trace(cov))
    np.testing.assert_allclose(np.sort(lam), np.linalg.eigvalsh(cov), rtol=RTOL_FILE)
    # The same from the URDF's own collision solids (what docs/design.md says Lambda is).
    from_file = [(c.radius, c.length, c.origin.xyz, c.origin.rotation[:, 2])
                 for c in read_urdf(handkin.URDF_PATH).link("palm").collisions]
    assert len(from_file) == 5
    np.testing.assert_allclose(_union_second_moments(from_file)[1], cov, rtol=0, atol=RTOL_FILE * np.trace(cov))


def test_mass_is_density_times_volume(hand, dims):
    for seg in hand.segment_names[1:]:
        volume = math.pi * dims.radii[seg] ** 2 * dims.lengths[seg]
        assert hand.description.link(seg).inertial.mass == pytest.approx(handkin.urdf.TISSUE_DENSITY * volume,
                                                                        rel=10 ** (1 - SIGNIFICANT_DIGITS))


# ------------------------------------------------------------------------------------------ files


_INERTIAL_ATTRIBUTES = {"value", "ixx", "ixy", "ixz", "iyy", "iyz", "izz"}  # <mass value>, <inertia>


def _close(a, b, relative_to: float | None = None) -> bool:
    """Within TOL, or within 10 TOL relative to ``relative_to`` (a mass, an inertia tensor's largest entry)."""
    a, b = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
    tol = TOL if relative_to is None else 10 * TOL * relative_to
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol))


def _meaning(path: Path) -> dict[str, tuple[object, float | None]]:
    """Every quantity of a URDF as yourdfpy reads it, by name: ``{"joint j origin": (4x4 array, None), "link l
    mass": (m, m), ...}``; the second item is the scale of a relative comparison (None: absolute)."""
    robot = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False).robot
    out: dict[str, tuple[object, float | None]] = {"robot name": (robot.name, None)}
    for k, link in enumerate(robot.links):
        where = f"link {link.name}"
        out[f"{where} position"] = (k, None)
        i = link.inertial
        out[f"{where} mass"] = (i.mass, abs(i.mass))
        out[f"{where} inertial origin"] = (i.origin, None)
        out[f"{where} inertia"] = (i.inertia, float(np.abs(i.inertia).max()))
        for kind, elements in (("visual", link.visuals), ("collision", link.collisions)):
            out[f"{where} {kind}s"] = (len(elements), None)
            for n, e in enumerate(elements):
                here = f"{where} {kind} {n} ({e.name})"
                out[f"{here} origin"] = (e.origin, None)
                cylinder = e.geometry.cylinder
                out[f"{here} cylinder"] = ([cylinder.radius, cylinder.length] if cylinder else "not a cylinder", None)
                if kind == "visual":
                    out[f"{here} material"] = (e.material.name, None)
                    out[f"{here} colour"] = (e.material.color.rgba, None)
    for k, j in enumerate(robot.joints):
        where = f"joint {j.name}"
        out[f"{where} position"] = (k, None)
        out[f"{where} type, parent, child"] = ((j.type, j.parent, j.child), None)
        out[f"{where} origin"] = (j.origin, None)
        out[f"{where} axis"] = (j.axis, None)
        out[f"{where} limit"] = ([j.limit.lower, j.limit.upper, j.limit.effort, j.limit.velocity], None)
    return out


def _meaning_differences(ours: Path, theirs: Path) -> list[str]:
    """What differs between two URDFs as yourdfpy reads them: joint origins, axes and limits, link inertials,
    visual and collision geometry, colours; numbers compared to TOL."""
    a, b = _meaning(ours), _meaning(theirs)
    out = [f"{key}: only in {ours.name if key in a else theirs.name}" for key in sorted(set(a) ^ set(b))]
    for key in (k for k in a if k in b):
        (x, scale), (y, _) = a[key], b[key]
        if isinstance(x, (str, tuple, int)) or isinstance(y, (str, tuple, int)):
            if x != y:
                out.append(f"{key}: {x!r} against {y!r}")
        elif not _close(x, y, scale):
            out.append(f"{key}: differs by {np.abs(np.asarray(x, float) - np.asarray(y, float)).max():.3g}")
    return out


_ATTRIBUTE = re.compile(r'(\w+)="([^"]*)"')


def _numbers(value: str) -> list[float] | None:
    try:
        return [float(v) for v in value.split()] or None
    except ValueError:
        return None


def _text_differences(ours: str, theirs: str) -> list[str]:
    """Where two URDF texts differ, line by line, once every number is compared to TOL (masses and inertias
    relative to the largest of their line) instead of by its digits: the text with each numeric attribute's value
    replaced by ``#`` must be the same (elements, names, order, comments, layout), and each number close."""
    a, b = ours.splitlines(), theirs.splitlines()
    out = [] if len(a) == len(b) else [f"{len(a)} lines against {len(b)}"]
    for n, (la, lb) in enumerate(zip(a, b, strict=False), start=1):  # a missing line is reported above
        skeleton = [_ATTRIBUTE.sub(lambda m: f'{m[1]}="#"' if _numbers(m[2]) else m[0], line) for line in (la, lb)]
        if skeleton[0] != skeleton[1]:
            out.append(f"line {n}: {la.strip()} against {lb.strip()}")
            continue
        raw = [{m[1]: m[2] for m in _ATTRIBUTE.finditer(line) if _numbers(m[2])} for line in (la, lb)]
        inertial = [abs(v) for d in raw for key, text in d.items() if key in _INERTIAL_ATTRIBUTES
                    for v in _numbers(text)]
        for key, text in raw[0].items():
            scale = max(inertial) if key in _INERTIAL_ATTRIBUTES else None
            if not _close(_numbers(text), _numbers(raw[1][key]), scale):
                out.append(f'line {n}: {key}="{text}" against "{raw[1][key]}"')
    return out


def _differences(ours: Path, theirs: Path) -> list[str]:
    return _meaning_differences(ours, theirs) + _text_differences(ours.read_text(), theirs.read_text())


def test_generator_reproduces_the_checked_in_urdf(tmp_path):
    """The checked-in file is what the generator writes, to the file's precision: it means the same (yourdfpy's
    reading of it) and reads the same (its text, numbers compared to TOL), so that it passes on any CPU or BLAS
    build, whose last bits differ."""
    out = write_urdf(build_description(), tmp_path / "hand.urdf")
    differences = _differences(out, handkin.URDF_PATH)
    assert not differences, STALE + ":\n  " + "\n  ".join(differences[:20])
    assert read_urdf(handkin.URDF_PATH) == build_description()


def _jitter(d: HandDescription, rng: np.random.Generator, eps: float) -> HandDescription:
    """``d`` with floating-point noise of about ``eps`` (metres, radians; relative for masses and inertias) on
    every number, as another CPU or BLAS build leaves in the last bits (and a little more)."""

    def noise(shape=()):
        return eps * rng.standard_normal(shape)

    def origin(o: Origin) -> Origin:
        return Origin(o.xyz + noise(3), o.rpy + noise(3))

    def inertial(i: Inertial) -> Inertial:
        wobble = noise((3, 3)) * np.abs(i.inertia).max()
        return Inertial(i.mass * (1 + noise()), origin(i.origin), i.inertia + 0.5 * (wobble + wobble.T))

    links = tuple(Link(k.name, inertial(k.inertial), tuple(Cylinder(c.radius + noise(), c.length + noise(),
                                                                     origin(c.origin)) for c in k.collisions),
                       k.color) for k in d.links)
    joints = tuple(dataclasses.replace(j, origin=origin(j.origin), axis=j.axis + noise(3), lower=j.lower + noise(),
                                       upper=j.upper + noise()) for j in d.joints)
    return HandDescription(d.name, links, joints)


def _block(lines: list[str], start: str) -> range:
    """Line numbers (from 1) of the element whose opening line starts with ``start``, to its closing line."""
    first = next(n for n, line in enumerate(lines) if line.strip().startswith(start))
    indent = lines[first][: len(lines[first]) - len(lines[first].lstrip())]
    last = next(n for n in range(first + 1, len(lines)) if lines[n].startswith(indent + "</"))
    return range(first + 1, last + 2)


def test_the_regeneration_check_ignores_noise_and_sees_a_tenth_of_a_millimetre(tmp_path):
    """The comparison of the test above passes on noise far larger than a machine's last bits (which puts some
    values on the other side of a rounding boundary), and fails when one bone is 0.1 mm longer: it names the
    bone's link and the joint at its end."""
    rng = np.random.default_rng(SEED)
    noisy = write_urdf(_jitter(build_description(), rng, 2e-10), tmp_path / "noisy.urdf")
    assert noisy.read_text() != handkin.URDF_PATH.read_text()  # some numbers do round the other way
    assert _differences(noisy, handkin.URDF_PATH) == []

    dims = HandDimensions.adult()
    longer = dataclasses.replace(dims, lengths={**dims.lengths, "ring_middle": dims.lengths["ring_middle"] + 1e-4})
    changed = write_urdf(build_description(longer), tmp_path / "changed.urdf")
    meaning = _meaning_differences(changed, handkin.URDF_PATH)
    assert {" ".join(d.split()[:2]) for d in meaning} == {"link ring_middle", "joint ring_dip_flexion"}, meaning
    assert any(d.startswith("link ring_middle mass") for d in meaning)
    assert any(d.startswith("link ring_middle collision 0 (ring_middle_0) cylinder") for d in meaning)
    text = _text_differences(changed.read_text(), handkin.URDF_PATH.read_text())
    lines = handkin.URDF_PATH.read_text().splitlines()
    where = set(_block(lines, '<link name="ring_middle">')) | set(_block(lines, '<joint name="ring_dip_flexion"'))
    assert text and {int(d.split()[1].rstrip(":")) for d in text} <= where, text
    assert any("length=" in d for d in text) and any("izz=" in d for d in text)
    assert read_urdf(changed) != read_urdf(handkin.URDF_PATH)


_NUMBER = re.compile(r'="([^"a-z_]*)"')


@pytest.mark.parametrize("dims", [
    HandDimensions.adult(), HandDimensions.adult(side="left"), HandDimensions.adult(scale=0.8),
    HandDimensions.adult(side="left", scale=1.3), HandDimensions.adult().with_digit_lengths({"little": 0.85}),
], ids=["right", "left", "small", "large-left", "own-proportions"])
def test_written_numbers_are_rounded_and_inertias_stay_physical(tmp_path, dims):
    """Every hand goes through the same writer: no number carries more than 9 decimals of metres or radians (or
    9 significant digits), none is noise such as -5.4e-17 or -0, and the rounded inertias are positive definite
    with the triangle inequality that MuJoCo and PyBullet check."""
    path = write_urdf(build_description(dims), tmp_path / "hand.urdf")
    text = path.read_text()
    numbers = [v for m in _NUMBER.finditer(text) for v in m[1].split()]
    assert len(numbers) > 500
    for v in numbers:
        mantissa, _, exponent = v.partition("e")
        digits = mantissa.lstrip("-").replace(".", "").lstrip("0")
        decimals = len(mantissa.partition(".")[2]) - int(exponent or 0)
        assert v != "-0" and (decimals <= 9 or len(digits) <= SIGNIFICANT_DIGITS), v
        assert float(v) == 0.0 or abs(float(v)) >= 1e-10, v
    for link in read_urdf(path).links:
        eig = np.linalg.eigvalsh(link.inertial.inertia)
        assert eig.min() > 0, link.name
        assert eig[0] + eig[1] >= eig[2], f"{link.name}: principal moments break the triangle rule"
    import pybullet

    from handkin.loaders import load_mujoco, load_pybullet

    model = load_mujoco(path)  # MuJoCo's compiler refuses inertias that are not physical
    assert model.nbody == len(read_urdf(path).links) + 1 and np.all(model.body_mass[1:] > 0)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = load_pybullet(client, path)
        assert pybullet.getNumJoints(body, physicsClientId=client) == 21
    finally:
        pybullet.disconnect(physicsClientId=client)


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
    np.testing.assert_allclose(b.component_variances, a.component_variances, rtol=RTOL_FILE)


def test_equality_notices_a_change_of_a_micrometre():
    """Descriptions are equal to the file's precision, not to the last bit: a micrometre is a difference."""
    a = build_description()
    dims = HandDimensions.adult()
    assert a != build_description(dataclasses.replace(dims, hand_breadth=dims.hand_breadth + 1e-6))
    assert a != build_description(HandDimensions.adult(scale=1.0 + 1e-5))
    assert a == build_description(HandDimensions.adult(scale=1.0 + 1e-15))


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
        np.testing.assert_allclose(p_l, p_r @ M, atol=TOL)  # both rounded as written, each on its own
        np.testing.assert_allclose(R_l, M @ R_r @ M, atol=TOL)
        np.testing.assert_allclose(left.fingertips(q_left), right.fingertips(q) @ M, atol=TOL)
        links_r, links_l = right.link_placements(q), left.link_placements(q_left)
        for name, (p, _) in links_r.items():
            np.testing.assert_allclose(links_l[name][0], M @ p, atol=TOL)
    # The thumb is on the radial side: +y for the right hand, -y for the left.
    assert right.fingertips(right.neutral())[0, 1] > 0 > left.fingertips(left.neutral())[0, 1]


def test_adult_hand_model_of_a_side_and_size():
    default = handkin.HandModel.adult()
    assert default.description == read_urdf(handkin.URDF_PATH)  # the checked-in file
    left = handkin.HandModel.adult(side="left", scale=0.9)
    built = handkin.HandModel.from_dimensions(HandDimensions.adult(side="left", scale=0.9))
    assert left.description == built.description and left.description.name == "handkin_left_hand"
    q = default.neutral()
    np.testing.assert_allclose(left.fingertips(q)[:, 0], 0.9 * default.fingertips(q)[:, 0], atol=TOL)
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
    assert moved[1] < TOL and moved[4] < TOL and min(moved[0], moved[2], moved[3]) > 0.005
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
        np.testing.assert_allclose(p_big, scale * p, atol=TOL)  # base: the file's numbers; big: built
        np.testing.assert_allclose(R_big, R, atol=TOL)
        for name, (pl, _) in base.link_placements(q).items():
            np.testing.assert_allclose(big.link_placements(q_big)[name][0], scale * pl, atol=TOL)
    np.testing.assert_allclose(big.component_variances, scale**2 * base.component_variances, rtol=RTOL_FILE)
    for a, b in zip(base.description.links, big.description.links, strict=True):
        if a.collisions:  # the 1 g virtual links keep their mass
            assert b.inertial.mass == pytest.approx(scale**3 * a.inertial.mass, rel=10 ** (1 - SIGNIFICANT_DIGITS))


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


def test_a_written_hand_reads_back_at_its_scale(tmp_path):
    """The file keeps lengths to 1e-9 m, so the size of a hand read back from one is its scale to 7 digits."""
    from handkin.synth import hand_scale

    for scale in (0.9, 1.234567):
        path = write_urdf(build_description(HandDimensions.adult(scale=scale)), tmp_path / f"{scale}.urdf")
        assert hand_scale(handkin.HandModel(path)) == scale
