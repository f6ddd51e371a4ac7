"""Joint limits as data: the published default, a URDF of one's own limits read alike by Pinocchio, yourdfpy and
MuJoCo (by joint name), and one clear error for each kind of bad limit or limits file (the CLI's exit 2)."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

import handkin
from estimation.cli import main
from handkin.exceptions import HandkinError, InvalidLimitsError
from handkin.limits import JOINT_NAMES, PUBLISHED_LIMITS_DEG, SOURCES, JointLimits, allowed_range
from handkin.loaders import load_mujoco, load_yourdfpy
from handkin.urdf import build_description, read_urdf, urdf_string, write_urdf

OWN_DEG = {"index_pip_flexion": (0.0, 40.0), "thumb_cmc_rotation": (-12.5, 7.25), "little_mcp_abduction": (-5.0, 5.0),
           "ring_dip_flexion": (30.0, 30.5)}  # a nearly fused DIP


def test_published_limits_are_the_shipped_urdfs_and_name_their_sources():
    limits = JointLimits.published()
    assert tuple(limits) == JOINT_NAMES and len(limits) == 21
    assert urdf_string(build_description(limits=limits)) == handkin.URDF_PATH.read_text()
    hand = handkin.HandModel()
    for name, (lo, hi) in PUBLISHED_LIMITS_DEG.items():
        k = hand.joint_names.index(name)
        assert math.isclose(math.degrees(hand.joint_lower[k]), lo, abs_tol=1e-7)
        assert math.isclose(math.degrees(hand.joint_upper[k]), hi, abs_tol=1e-7)
    assert hand.limits == limits
    assert "Cobos" in limits.sources["thumb_cmc_flexion"] and "Lin" in limits.sources["middle_pip_flexion"]
    assert all("Chang and Pollard" in limits.sources[n] for n in ("thumb_cmc_abduction", "thumb_cmc_rotation"))
    assert all(any(s in limits.sources[n] for s in SOURCES.values()) for n in JOINT_NAMES)


def test_with_limits_changes_only_the_named_joints():
    hand = handkin.HandModel()
    own = hand.with_limits(OWN_DEG, degrees=True)
    for name, lo, hi in zip(hand.joint_names, own.joint_lower, own.joint_upper, strict=True):
        expected = np.radians(OWN_DEG[name]) if name in OWN_DEG else hand.limits[name]
        np.testing.assert_allclose([lo, hi], expected, rtol=0, atol=1e-9)
    # the geometry is the hand's: same frames at the same q
    q = hand.configuration(joints={"index_pip_flexion": 0.3, "ring_dip_flexion": math.radians(30.0)})
    np.testing.assert_allclose(own.segment_frames(q)[0], hand.segment_frames(q)[0], rtol=0, atol=1e-12)
    with pytest.raises(handkin.JointLimitError, match="index_pip_flexion"):
        own.configuration(joints={"index_pip_flexion": math.radians(60.0)})
    # radians by default; a whole JointLimits replaces every joint
    again = own.with_limits(JointLimits.published())
    assert again.limits == JointLimits.published()
    assert own.with_limits({"index_pip_flexion": (0.0, 0.5)}).limits["index_pip_flexion"] == pytest.approx((0, 0.5))


@pytest.mark.parametrize("side", ["right", "left"])
def test_custom_limits_round_trip_through_pinocchio_yourdfpy_and_mujoco(tmp_path, side):
    limits = JointLimits.published().updated(OWN_DEG, degrees=True)
    dims = handkin.HandDimensions.adult(side=side)
    path = write_urdf(build_description(dims, limits=limits), tmp_path / "own.urdf")
    expected = {n: np.array(v) for n, v in limits.items()}

    assert JointLimits.of(read_urdf(path)) == limits
    hand = handkin.HandModel(path)
    pin_limits = {n: (hand.joint_lower[k], hand.joint_upper[k]) for k, n in enumerate(hand.joint_names)}
    robot = load_yourdfpy(path)
    yourdfpy_limits = {n: (j.limit.lower, j.limit.upper) for n, j in robot.joint_map.items()}
    model = load_mujoco(path)  # the file's <mujoco><compiler fusestatic="false"/></mujoco> keeps every link
    mujoco_limits = {}
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            assert model.jnt_limited[j]
            mujoco_limits[name] = tuple(model.jnt_range[j])
    for reader in (pin_limits, yourdfpy_limits, mujoco_limits):
        assert set(reader) == set(JOINT_NAMES)
        for name in JOINT_NAMES:
            np.testing.assert_allclose(reader[name], expected[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize(("changes", "joint", "says"), [
    ({"index_pip": (0.0, 40.0)}, "index_pip", "unknown joint 'index_pip'"),
    ({"index_pip_flexion": (50.0, 40.0)}, "index_pip_flexion", "lower limit 50 deg is above the upper limit 40"),
    ({"thumb_ip_flexion": (-10.0, 185.0)}, "thumb_ip_flexion", "leave (-180, 180) deg"),
    ({"middle_mcp_abduction": (-95.0, 10.0)}, "middle_mcp_abduction", "leave (-90, 90) deg"),
    ({"thumb_cmc_abduction": (0.0, 90.0)}, "thumb_cmc_abduction", "middle angle of a multi-axis chain"),
    ({"ring_dip_flexion": (30.0, 30.0)}, "ring_dip_flexion", "lower and upper limit are both 30 deg"),
    ({"ring_dip_flexion": (30.0, 30.0 + 1e-8)}, "ring_dip_flexion", "1.7e-10 rad apart; give a range of at least"),
    ({"ring_pip_flexion": (0.0, float("nan"))}, "ring_pip_flexion", "must be finite"),
    ({"ring_pip_flexion": (0.0,)}, "ring_pip_flexion", "expected [lower, upper]"),
])
def test_bad_limits_raise_one_error_naming_the_joint(changes, joint, says):
    with pytest.raises(InvalidLimitsError) as info:
        handkin.HandModel().with_limits(changes, degrees=True)
    assert info.value.joint == joint and joint in str(info.value) and says in str(info.value)
    assert isinstance(info.value, HandkinError) and isinstance(info.value, ValueError)


def test_allowed_ranges_follow_the_angle_read_back():
    """A limit may reach as far as HandModel.from_frames can read the angle back: the chains' middle angles
    (asin) to +-90 deg, the others (atan2) to +-180; the model's chains say which joint is a middle angle."""
    hand = handkin.HandModel()
    middles = set()
    for _, _, chain, *_ in hand.chains:
        if len(chain) == 3:
            middles.add(chain[1])
        elif len(chain) == 2:
            middles.add(chain[0])  # padded in front with the third axis: the first joint is the middle angle
    for name in JOINT_NAMES:
        bound = math.pi / 2 if name in middles else math.pi
        assert allowed_range(name) == (-bound, bound), name
    # and within them the angles do read back: a limit near the bound is usable
    wide = hand.with_limits({"index_mcp_abduction": (-85.0, 85.0), "index_pip_flexion": (-170.0, 170.0)},
                            degrees=True)
    q = wide.configuration(joints={"index_mcp_abduction": math.radians(80), "index_pip_flexion": math.radians(165)})
    back = wide.from_frames(*wide.segment_frames(q))
    assert wide.joint_angles(back)["index_mcp_abduction"] == pytest.approx(math.radians(80), abs=1e-9)
    assert wide.joint_angles(back)["index_pip_flexion"] == pytest.approx(math.radians(165), abs=1e-9)


def test_limits_files_in_json_and_toml(tmp_path):
    (tmp_path / "own.json").write_text(json.dumps({n: list(v) for n, v in OWN_DEG.items()}))
    (tmp_path / "own.toml").write_text("".join(f"{n} = [{lo}, {hi}]\n" for n, (lo, hi) in OWN_DEG.items()))
    expected = JointLimits.published().updated(OWN_DEG, degrees=True)
    for name in ("own.json", "own.toml"):
        limits = JointLimits.load(tmp_path / name)
        assert limits == expected
        assert limits.sources["index_pip_flexion"] == str(tmp_path / name)
        assert limits.sources["index_dip_flexion"] == JointLimits.published().sources["index_dip_flexion"]


BAD_FILES = [
    ("missing.json", None, "no such limits file"),
    ("broken.json", '{"index_pip_flexion": [0, 40]', "not valid JSON"),
    ("broken.toml", "index_pip_flexion = [0, 40", "not valid TOML"),
    ("list.json", "[[0, 40]]", "expected a table of joint = [lower, upper]"),
    ("empty.toml", "", "expected a table of joint = [lower, upper]"),
    ("three.json", '{"index_pip_flexion": [0, 40, 50]}', "joint 'index_pip_flexion': expected [lower, upper]"),
    ("words.toml", 'index_pip_flexion = ["zero", "forty"]', "joint 'index_pip_flexion': limits must be two numbers"),
    ("unknown.toml", "index_knuckle = [0, 40]", "unknown joint 'index_knuckle'"),
    ("reversed.json", '{"index_pip_flexion": [40, 0]}', "joint 'index_pip_flexion': lower limit 40 deg is above"),
    ("beyond.toml", "index_dip_flexion = [-20, 200]", "joint 'index_dip_flexion': limits [-20, 200] deg leave"),
]


@pytest.mark.parametrize(("name", "text", "says"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_limits_files_are_one_error_each(tmp_path, capsys, name, text, says):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    with pytest.raises(InvalidLimitsError, match=None) as info:
        JointLimits.load(path)
    assert says in str(info.value) and str(path) in str(info.value)
    out = tmp_path / "own.urdf"
    assert main(["urdf", "--limits", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handpose urdf: error: --limits: ") and says in err[0], err
    assert not out.exists()


def test_handpose_urdf_limits_writes_them(tmp_path, capsys):
    limits = tmp_path / "stiff.toml"
    limits.write_text("index_pip_flexion = [0, 40]\n")
    out = tmp_path / "stiff.urdf"
    assert main(["urdf", "--side", "left", "--limits", str(limits), "--out", str(out)]) == 0
    assert "index_pip_flexion" in capsys.readouterr().out
    written = JointLimits.of(read_urdf(out))
    assert written == JointLimits.published().updated({"index_pip_flexion": (0.0, 40.0)}, degrees=True)
    assert read_urdf(out) == build_description(handkin.HandDimensions.adult(side="left"), limits=written)
    # the output may not replace the limits file it reads
    assert main(["urdf", "--limits", str(limits), "--out", str(limits)]) == 2
    assert "would overwrite the --limits file" in capsys.readouterr().err


def test_handpose_bench_urdf_tracks_beside_the_published_limits(tmp_path, capsys):
    limits = tmp_path / "pip.json"
    limits.write_text(json.dumps({f"{f}_pip_flexion": [-10, 30] for f in handkin.FINGERS}))
    urdf = tmp_path / "pip.urdf"
    assert main(["urdf", "--limits", str(limits), "--out", str(urdf), "--quiet"]) == 0
    out = tmp_path / "bench.json"
    assert main(["bench", "--urdf", str(urdf), "--sequences", "wave", "--frames", "8", "--method", "joint",
                 "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "joint, published limits" in printed and "joint, pip.urdf" in printed
    result = json.loads(out.read_text())
    assert result["changed_limits_deg"] == {f"{f}_pip_flexion": [-10.0, 30.0] for f in handkin.FINGERS}
    runs = result["runs"]
    assert set(runs) == {"published limits", "pip.urdf"}
    # wave bends the PIPs to 60 deg: the hand held at 30 tracks it worse than the one at the published limits
    assert runs["pip.urdf"]["sequences"]["wave"]["rms_deg"] > runs["published limits"]["sequences"]["wave"]["rms_deg"]
    assert set(runs["pip.urdf"]["kept_previous"]) == {"joint/wave"}


def test_handpose_bench_urdf_refuses_a_missing_file(tmp_path, capsys):
    assert main(["bench", "--urdf", str(tmp_path / "none.urdf"), "--frames", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--urdf" in err[0] and "no such URDF file" in err[0], err
