"""Retargeting onto robot hands (:mod:`estimation.retarget`): kinematics against Pinocchio and MuJoCo, exact reach,
limits, pinch, the IPOPT reference, the CSV and its MuJoCo replay, and the errors of bad robots and mappings."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pinocchio as pin
import pytest

from estimation.cli import main
from estimation.retarget import (
    MappingError,
    MissingExtraError,
    Retargeter,
    RetargetError,
    UnknownRobotError,
    figures,
    human_keypoints,
    load_robot,
    load_robot_csv,
    save_robot_csv,
)
from estimation.retarget import robots as robots_module
from handkin import URDF_PATH, HandModel
from handkin.io import save_poses
from handkin.sequences import make_sequence
from handkin.stress import fist_pinch_sequence
from handkin.synth import truth_track

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def shadow():
    return load_robot("shadow")


@pytest.fixture(scope="module")
def shadow_retargeter(shadow):
    return Retargeter(shadow)


@pytest.fixture(scope="module")
def hand():
    return HandModel()


def _human_as_robot_mapping(tmp_path) -> str:
    """The project's own hand URDF as a 'robot', its fingertips at the far ends of the distal cylinders."""
    hand = HandModel()
    offsets = {}
    for digit in ("thumb", "index", "middle", "ring", "little"):
        c = hand.description.link(f"{digit}_distal").collisions[0]
        offsets[digit] = (c.origin.xyz + c.origin.rotation[:, 2] * c.length / 2).tolist()
    mapping = {"palm": "palm", "palm_axes": {"fingers": [1, 0, 0], "thumb": [0, 1, 0]},
               "fingertips": {d: f"{d}_distal" for d in offsets}, "tip_offsets": offsets, "scale": 1.0}
    path = tmp_path / "human.json"
    path.write_text(json.dumps(mapping))
    return str(path)


# ------------------------------------------------------------------------------------------ kinematics


def test_casadi_kinematics_match_pinocchio(shadow, shadow_retargeter):
    rng = np.random.default_rng(0)
    R = shadow_retargeter
    for _ in range(5):
        x = rng.uniform(R.lower, R.upper)
        points = shadow.keypoints(R.robot_configuration(x))  # Pinocchio's framesForwardKinematics
        expected = np.array([points[j] - points[i] for i, j in R.pairs])
        np.testing.assert_allclose(R.key_vectors(x), expected, atol=1e-12)


def test_pinocchio_model_of_the_mjcf_matches_mujoco(shadow):
    """The subtree Pinocchio reads puts every fingertip site where MuJoCo puts it (palm frame), joints by name."""
    m = mujoco.MjModel.from_xml_path(str(shadow.path))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    q = rng.uniform(shadow.lower, shadow.upper)
    for name in shadow.joint_names:
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = \
            q[shadow.model.joints[shadow.model.getJointId(name)].idx_q]
    mujoco.mj_kinematics(m, d)
    palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, shadow.mapping.palm)
    R_palm, p_palm = d.xmat[palm].reshape(3, 3), d.xpos[palm]
    ours = shadow.keypoints(q)
    for k, digit in enumerate(shadow.mapping.digits):
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, shadow.mapping.fingertips[digit])
        # 1e-6 m: MuJoCo's saved flat file prints the thumb base's rotation to ~8 digits (0.1 micron off here)
        np.testing.assert_allclose(ours[1 + k], R_palm.T @ (d.site_xpos[site] - p_palm), atol=1e-6)
    for name in shadow.joint_names:  # the limits Pinocchio read are MuJoCo's
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        i = shadow.model.joints[shadow.model.getJointId(name)].idx_q
        np.testing.assert_allclose([shadow.lower[i], shadow.upper[i]], m.jnt_range[jid], atol=1e-12)


def test_human_keypoints_are_the_hands_fingertips():
    hand = HandModel.adult(scale=1.1)
    track = truth_track(hand, make_sequence("fold-turn", hand, 6))
    points = human_keypoints(track, hand)
    for t, q in enumerate(track.q):
        palm = pin.XYZQUATToSE3(q[:7])
        np.testing.assert_allclose(points[t, 1:], (hand.fingertips(q) - palm.translation) @ palm.rotation, atol=1e-12)
    np.testing.assert_array_equal(points[:, 0], 0.0)


# ------------------------------------------------------------------------------------------ the solver


def test_a_reachable_pose_is_retargeted_to_it(shadow):
    """Key vectors of a robot configuration, as the target at scale 1, are reached to 1e-6 m (without the
    smoothness term, which by design pulls each frame toward the one before)."""
    R = Retargeter(shadow, smoothness=0.0)
    rng = np.random.default_rng(2)
    for _ in range(3):
        x_true = rng.uniform(R.lower, R.upper)
        target = R.key_vectors(x_true)
        x = R.solve(np.repeat(target[None], 5, axis=0))
        assert np.abs(R.key_vectors(x[0]) - target).max() < 1e-6
        assert np.abs(R.key_vectors(x[-1]) - target).max() < 1e-6


def test_a_human_hand_urdf_as_the_robot_follows_the_human(tmp_path, hand):
    """A URDF robot with a mapping file: the hand's own URDF follows the hand's wave, its key vectors a
    millimetre off on average (the smoothness term lags the fastest joints; the thumb's five joints have more
    freedom than its tip's three coordinates, and wander off the human's angles)."""
    robot = load_robot(URDF_PATH, _human_as_robot_mapping(tmp_path))
    R = Retargeter(robot)
    track = truth_track(hand, make_sequence("wave", hand, 200))
    result = R.retarget(track, hand)
    assert result.scale == 1.0 and result.q.shape == (200, 21)
    reached = np.array([R.key_vectors(x) for x in R.free_values(result.q)])
    error = np.linalg.norm(reached - result.targets, axis=2)
    assert error.mean() < 1e-3 and error.max() < 1e-2
    assert figures(R, result, human_keypoints(track, hand)).direction_error_deg < 1.0


def test_limits_hold_on_random_poses(shadow_retargeter, hand):
    rng = np.random.default_rng(3)
    qs = np.array([hand.random_configuration(rng) for _ in range(20)])
    result = shadow_retargeter.retarget(truth_track(hand, qs), hand)
    robot = shadow_retargeter.robot
    assert np.all(result.q >= robot.lower - 1e-12) and np.all(result.q <= robot.upper + 1e-12)
    for joint, (driver, ratio) in robot.mapping.coupled.items():  # coupled joints follow their drivers
        names = list(result.joint_names)
        np.testing.assert_allclose(result.q[:, names.index(joint)], ratio * result.q[:, names.index(driver)])


def test_gauss_newton_matches_ipopt(shadow_retargeter, hand):
    """The fixed Gauss-Newton steps reach IPOPT's optimum of the same objective (to 1e-3 of its cost)."""
    R = shadow_retargeter
    track = truth_track(hand, fist_pinch_sequence(hand, 60))
    result = R.retarget(track, hand)
    x = R.free_values(result.q)
    for t in (10, 30, 50):
        ipopt = R.solve_ipopt(result.targets[t], result.weights[t], x[t - 1])
        ours = R.cost(x[t], x[t - 1], result.targets[t], result.weights[t])
        best = R.cost(ipopt, x[t - 1], result.targets[t], result.weights[t])
        assert ours <= best * (1 + 1e-3) + 1e-12


def test_pinch_is_kept_on_the_fist_pinch_motion(shadow_retargeter, hand):
    track = truth_track(hand, fist_pinch_sequence(hand, 100))
    result = shadow_retargeter.retarget(track, hand)
    f = figures(shadow_retargeter, result, human_keypoints(track, hand))
    assert f.pinch_frames > 10 and f.pinch_kept == 1.0
    assert f.limit_violations == 0 and f.direction_error_deg < 5.0


def test_adroit_retargets(hand):
    robot = load_robot("adroit")
    track = truth_track(hand, make_sequence("fold", hand, 10))
    result = Retargeter(robot).retarget(track, hand)
    assert result.joint_names == robot.joint_names and np.all(np.isfinite(result.q))
    assert np.all(result.q >= robot.lower - 1e-12) and np.all(result.q <= robot.upper + 1e-12)


# ------------------------------------------------------------------------------------------ CSV and MuJoCo


def test_csv_replays_in_mujoco(tmp_path, shadow_retargeter, hand):
    """The CLI's CSV: columns are the robot's joint names; MuJoCo steps through every frame by name, the joints
    within their ranges and the coupling tendons of J0 and J1 within theirs."""
    poses = tmp_path / "poses.npz"
    save_poses(poses, truth_track(hand, fist_pinch_sequence(hand, 40)))
    out = tmp_path / "shadow.csv"
    assert main(["retarget", str(poses), "--robot", "shadow", "--out", str(out), "-q"]) == 0
    names, q = load_robot_csv(out)
    robot = shadow_retargeter.robot
    assert names == robot.joint_names and q.shape == (40, len(names))
    m = mujoco.MjModel.from_xml_path(str(robot.path))
    d = mujoco.MjData(m)
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    assert min(joints) >= 0
    couplings = [i for i in range(m.ntendon) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_TENDON, i).endswith("J1c")]
    assert len(couplings) == 4
    for row in q:
        for jid, value in zip(joints, row, strict=True):
            lo, hi = m.jnt_range[jid]
            assert lo - 1e-9 <= value <= hi + 1e-9
            d.qpos[m.jnt_qposadr[jid]] = value
        mujoco.mj_forward(m, d)
        for i in couplings:
            assert m.tendon_range[i, 0] - 1e-9 <= d.ten_length[i] <= m.tendon_range[i, 1] + 1e-9
        mujoco.mj_step(m, d)
        assert np.all(np.isfinite(d.qpos))
    assert not any(w.number for w in d.warning)


def test_csv_round_trip(tmp_path):
    q = np.random.default_rng(4).normal(size=(5, 3))
    save_robot_csv(tmp_path / "r.csv", ("a", "b", "c"), q)
    names, back = load_robot_csv(tmp_path / "r.csv")
    assert names == ("a", "b", "c")
    np.testing.assert_array_equal(back, q)


# ------------------------------------------------------------------------------------------ errors


def test_an_unknown_robot_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(UnknownRobotError, match="unknown robot 'allegro'.*shadow, adroit"):
        load_robot("allegro")
    poses = tmp_path / "poses.npz"
    hand = HandModel()
    save_poses(poses, truth_track(hand, make_sequence("fold", hand, 3)))
    assert main(["retarget", str(poses), "--robot", "allegro", "--out", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown robot 'allegro'" in err[0]


def test_a_mapping_naming_a_missing_link_is_one_clear_error(tmp_path, capsys):
    mapping = json.loads(open(_human_as_robot_mapping(tmp_path)).read())
    mapping["fingertips"]["index"] = "index_nail"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(mapping))
    with pytest.raises(MappingError, match="'index_nail' is not a link or site") as info:
        load_robot(URDF_PATH, path)
    assert info.value.name == "index_nail"
    poses = tmp_path / "poses.npz"
    hand = HandModel()
    save_poses(poses, truth_track(hand, make_sequence("fold", hand, 3)))
    code = main(["retarget", str(poses), "--robot", str(URDF_PATH), "--mapping", str(path), "--out",
                 str(tmp_path / "r.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "index_nail" in err[0]


def test_a_missing_gymnasium_robotics_names_the_extra(monkeypatch):
    monkeypatch.setattr(robots_module.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(MissingExtraError, match=r"pip install handkin\[robots\]"):
        load_robot("shadow")


# ------------------------------------------------------------------------------------------ a small robot of one's own

_TWO_FINGERS = """<robot name="two_fingers">
  <link name="palm"/>
  <link name="thumb_base"/><link name="thumb_tip"/><link name="index_base"/><link name="index_tip"/>
  <joint name="thumb_yaw" type="revolute"><parent link="palm"/><child link="thumb_base"/>
    <origin xyz="0.02 0.03 0" rpy="0 0 0.8"/><axis xyz="0 0 1"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <joint name="thumb_bend" type="revolute"><parent link="thumb_base"/><child link="thumb_tip"/>
    <origin xyz="0.04 0 0"/><axis xyz="0 1 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="index_bend" type="revolute"><parent link="palm"/><child link="index_base"/>
    <origin xyz="0.09 0.02 0"/><axis xyz="0 1 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="index_tip_bend" type="revolute"><parent link="index_base"/><child link="index_tip"/>
    <origin xyz="0.05 0 0"/><axis xyz="0 1 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/>
  </joint>
</robot>
"""


@pytest.fixture()
def two_fingers(tmp_path):
    (tmp_path / "two.urdf").write_text(_TWO_FINGERS)
    mapping = {"palm": "palm", "palm_axes": {"fingers": [1, 0, 0], "thumb": [0, 1, 0]},
               "fingertips": {"thumb": "thumb_tip", "index": "index_tip"},
               "tip_offsets": {"thumb": [0.03, 0, 0], "index": [0.03, 0, 0]},
               "missing": ["middle", "ring", "little"], "coupled": {"index_tip_bend": {"joint": "index_bend",
                                                                                         "ratio": 0.5}}}
    (tmp_path / "two.json").write_text(json.dumps(mapping))
    return load_robot(tmp_path / "two.urdf", tmp_path / "two.json")


def test_a_robot_without_some_digits(two_fingers, hand):
    """Digits the robot has none of drop out: palm to thumb and index, thumb to index; the coupled joint follows."""
    R = Retargeter(two_fingers)
    assert two_fingers.mapping.digits == ("thumb", "index") and R.pairs == ((0, 1), (0, 2), (1, 2))
    assert set(R.free_joints) == {"thumb_yaw", "thumb_bend", "index_bend"}
    result = R.retarget(truth_track(hand, fist_pinch_sequence(hand, 30)), hand)
    names = list(result.joint_names)
    np.testing.assert_allclose(result.q[:, names.index("index_tip_bend")], 0.5 * result.q[:, names.index("index_bend")])
    assert np.all(result.q >= two_fingers.lower - 1e-12) and np.all(result.q <= two_fingers.upper + 1e-12)


def test_jit_without_a_compiler_is_refused(two_fingers, monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(RetargetError, match="gcc"):
        Retargeter(two_fingers, jit=True)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit=True needs gcc on PATH")
def test_the_compiled_solver_gives_the_same_angles(two_fingers, hand):
    """Compiled and interpreted evaluate the same expressions; the compiler may contract or reorder float
    operations, so the angles agree to far below a joint's resolution, not to the last bit."""
    track = truth_track(hand, make_sequence("fold", hand, 12))
    plain = Retargeter(two_fingers).retarget(track, hand)
    compiled = Retargeter(two_fingers, jit=True).retarget(track, hand)
    np.testing.assert_allclose(compiled.q, plain.q, atol=1e-7)


def test_a_track_with_a_refined_size_has_its_tips_scaled(hand):
    """A voxel track that estimated the size stores the frames of the hand that size (``extras["scale"]``)."""
    big = HandModel.adult(scale=1.1)
    qs = make_sequence("wave", hand, 5)
    stored = truth_track(big, qs)
    track = type(stored)(q=stored.q, joint_names=stored.joint_names, segment_names=stored.segment_names,
                         positions=stored.positions, rotations=stored.rotations, extras={"scale": np.full(5, 1.1)})
    np.testing.assert_allclose(human_keypoints(track, hand), human_keypoints(stored, big), atol=1e-9)


@pytest.mark.parametrize("change, message", [
    ({"missing": ["middle", "ring"]}, "'little' must be either in fingertips or in missing"),
    ({"palm_axes": {"fingers": [1, 0, 0], "thumb": [2, 0, 0]}}, "must not be along palm_axes.fingers"),
    ({"wrist": "palm"}, "unknown key 'wrist'"),
    ({"coupled": {"index_tip_bend": {"joint": "no_such_joint", "ratio": 1.0}}}, "joint 'no_such_joint'"),
])
def test_a_bad_mapping_says_what_is_wrong(tmp_path, two_fingers, change, message):
    mapping = json.loads((two_fingers.path.parent / "two.json").read_text()) | change
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(mapping))
    with pytest.raises(MappingError, match=message):
        load_robot(two_fingers.path, path)
