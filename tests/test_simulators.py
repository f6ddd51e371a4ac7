"""Forward kinematics by joint name against yourdfpy, MuJoCo and PyBullet, and the simulator loaders.

Each simulator loads the checked-in ``urdf/hand.urdf`` through :mod:`handkin.loaders`; joint angles are set by
URDF name (the four libraries order joints differently) and every link frame, virtual links included, is compared
with Pinocchio's on 100 seeded random configurations within limits. PyBullet computes its kinematics in single
precision, so it gets 1e-6 m (and 5e-6 on rotation matrix entries) where the others get 1e-9.
"""

from __future__ import annotations

import sys

import mujoco
import numpy as np
import pinocchio as pin
import pybullet
import pytest

import handkin
from handkin.loaders import (
    load_mujoco,
    load_pybullet,
    load_yourdfpy,
    mujoco_qpos,
    pybullet_link_placements,
    pybullet_set_configuration,
)

N_CONFIGURATIONS = 100
TOL_DOUBLE = 1e-9  # metres, and for rotation matrix entries
TOL_PYBULLET = 1e-6  # metres: PyBullet works in single precision
# Rotation matrix entries through PyBullet: float32 quaternions composed along chains of up to 6 joints reach
# about 6e-7 on these configurations; 5e-6 is about 40 float32 epsilons.
TOL_PYBULLET_ROTATION = 5e-6


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def configurations(hand):
    rng = np.random.default_rng(20240611)
    return [hand.random_configuration(rng, position_range=0.3) for _ in range(N_CONFIGURATIONS)]


@pytest.fixture(scope="module")
def pinocchio_placements(hand, configurations):
    return [hand.link_placements(q) for q in configurations]


@pytest.fixture
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    yield client
    pybullet.disconnect(physicsClientId=client)


def _max_errors(expected: dict, computed: dict) -> tuple[float, float]:
    """Largest position (metres) and rotation-matrix-entry difference over the links of ``expected``."""
    dp = max(float(np.abs(computed[n][0] - p).max()) for n, (p, _) in expected.items())
    dR = max(float(np.abs(computed[n][1] - R).max()) for n, (_, R) in expected.items())
    return dp, dR


def _urdf_link_names(hand) -> set[str]:
    return {link.name for link in hand.description.links}


def test_yourdfpy_forward_kinematics(hand, configurations, pinocchio_placements):
    robot = load_yourdfpy()
    assert set(robot.actuated_joint_names) == set(hand.joint_names)
    assert robot.actuated_joint_names != list(hand.joint_names)  # file order differs: the map by name matters
    worst = (0.0, 0.0)
    for q, expected in zip(configurations, pinocchio_placements, strict=True):
        robot.update_cfg(hand.joint_angles(q))
        palm = pin.XYZQUATToSE3(q[:7]).homogeneous  # yourdfpy's root is the palm
        computed = {}
        for name in expected:
            T = palm @ robot.get_transform(frame_to=name, frame_from="palm")
            computed[name] = (T[:3, 3], T[:3, :3])
        worst = np.maximum(worst, _max_errors(expected, computed))
    assert worst[0] < TOL_DOUBLE, f"yourdfpy position differs by {worst[0]:.3g} m"
    assert worst[1] < TOL_DOUBLE, f"yourdfpy rotation differs by {worst[1]:.3g}"


def test_mujoco_forward_kinematics_free_palm(hand, configurations, pinocchio_placements):
    model = load_mujoco(free=True)
    data = mujoco.MjData(model)
    assert model.nq == hand.nq and model.nv == hand.nv
    assert {model.body(b).name for b in range(1, model.nbody)} == _urdf_link_names(hand)
    worst = (0.0, 0.0)
    worst_centroid = 0.0
    for q, expected in zip(configurations, pinocchio_placements, strict=True):
        data.qpos[:] = mujoco_qpos(model, hand, q)
        mujoco.mj_kinematics(model, data)
        computed = {n: (data.body(n).xpos.copy(), data.body(n).xmat.reshape(3, 3).copy()) for n in expected}
        worst = np.maximum(worst, _max_errors(expected, computed))
        # The Gaussian centroids are the URDF inertial origins, which MuJoCo keeps as body centres of mass.
        means, _ = hand.segment_frames(q)
        centroids = np.array([data.body(n).xipos for n in hand.segment_names])
        worst_centroid = max(worst_centroid, float(np.abs(centroids - means).max()))
    assert worst[0] < TOL_DOUBLE, f"MuJoCo position differs by {worst[0]:.3g} m"
    assert worst[1] < TOL_DOUBLE, f"MuJoCo rotation differs by {worst[1]:.3g}"
    assert worst_centroid < TOL_DOUBLE, f"MuJoCo centre of mass differs from the centroid by {worst_centroid:.3g} m"


def test_mujoco_forward_kinematics_welded_palm(hand, configurations):
    """MuJoCo's plain URDF import welds the palm at the identity: compare with the palm there."""
    model = mujoco.MjModel.from_xml_path(str(handkin.URDF_PATH))
    assert model.nq == 21
    data = mujoco.MjData(model)
    worst = (0.0, 0.0)
    for q in configurations[:20]:
        q0 = hand.configuration(joints=hand.joint_angles(q))
        data.qpos[:] = mujoco_qpos(model, hand, q0)
        mujoco.mj_kinematics(model, data)
        expected = hand.link_placements(q0)
        computed = {n: (data.body(n).xpos.copy(), data.body(n).xmat.reshape(3, 3).copy()) for n in expected}
        worst = np.maximum(worst, _max_errors(expected, computed))
    assert worst[0] < TOL_DOUBLE and worst[1] < TOL_DOUBLE, f"MuJoCo (welded) differs by {worst}"


def test_mujoco_qpos_refuses_a_moved_palm_on_a_welded_model(hand, configurations):
    model = load_mujoco(free=False)
    with pytest.raises(handkin.ConfigurationError, match="welds the palm"):
        mujoco_qpos(model, hand, configurations[0])


def test_pybullet_forward_kinematics(hand, configurations, pinocchio_placements, bullet):
    body = load_pybullet(bullet)
    assert pybullet.getNumJoints(body, physicsClientId=bullet) == len(hand.joint_names)
    worst = (0.0, 0.0)
    for q, expected in zip(configurations, pinocchio_placements, strict=True):
        pybullet_set_configuration(bullet, body, hand, q)
        computed = pybullet_link_placements(bullet, body)
        assert set(computed) == set(expected)
        worst = np.maximum(worst, _max_errors(expected, computed))
    assert worst[0] < TOL_PYBULLET, f"PyBullet position differs by {worst[0]:.3g} m"
    assert worst[1] < TOL_PYBULLET_ROTATION, f"PyBullet rotation differs by {worst[1]:.3g}"


def test_pybullet_uses_the_file_inertials(hand, bullet):
    body = load_pybullet(bullet)
    palm = hand.description.link("palm").inertial
    mass, _, diagonal, local_position = pybullet.getDynamicsInfo(body, -1, physicsClientId=bullet)[:4]
    np.testing.assert_allclose(mass, palm.mass, rtol=1e-12)
    np.testing.assert_allclose(local_position, palm.origin.xyz, atol=1e-12)
    np.testing.assert_allclose(diagonal, np.diag(palm.inertia), rtol=1e-9)


@pytest.mark.parametrize("module", ["mujoco", "pybullet", "yourdfpy"])
def test_a_missing_simulator_names_the_extra(monkeypatch, module, bullet):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    load = {"mujoco": load_mujoco, "pybullet": lambda: load_pybullet(bullet), "yourdfpy": load_yourdfpy}[module]
    with pytest.raises(ImportError, match=r"pip install handkin\[test\]"):
        load()


@pytest.mark.parametrize("loader", ["mujoco", "mujoco-welded", "pybullet", "yourdfpy"])
@pytest.mark.parametrize("content", [None, '<robot name="x"><link name="a"'])
def test_loaders_reject_a_missing_or_malformed_file(tmp_path, loader, content, bullet):
    path = tmp_path / "hand.urdf"
    if content is not None:
        path.write_text(content)
    load = {
        "mujoco": lambda: load_mujoco(path),
        "mujoco-welded": lambda: load_mujoco(path, free=False),
        "pybullet": lambda: load_pybullet(bullet, path),
        "yourdfpy": lambda: load_yourdfpy(path),
    }[loader]
    with pytest.raises(handkin.URDFError, match="hand.urdf"):
        load()
