"""An exported trajectory replays the hand that was tracked.

``handpose track --csv X.csv`` writes the joint trajectory and, beside it, ``X.urdf``: the hand at the size the
tracker settled on. Replayed in MuJoCo and PyBullet on that URDF, by joint name from the CSV alone, every
segment's centroid (the simulator's centre of mass of the link) lands where the pose file's ``positions`` have
it. PyBullet works in single precision, hence 1e-6 m for both.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pybullet
import pytest

from estimation.cli import main
from estimation.export import read_csv, track_size, tracked_hand, write_csv, write_trajectory
from estimation.tracker import Tracker
from handkin import HandModel
from handkin.io import load_poses, open_sequence
from handkin.loaders import load_mujoco, load_pybullet, mujoco_qpos, pybullet_set_configuration
from handkin.synth import make_synthetic_sequence

TOL = 1e-6  # metres


def _mujoco_centroids(urdf, hand, qs) -> np.ndarray:
    model = load_mujoco(urdf)
    data = mujoco.MjData(model)
    bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in hand.segment_names]
    out = []
    for q in qs:
        data.qpos[:] = mujoco_qpos(model, hand, q)
        mujoco.mj_kinematics(model, data)
        out.append(data.xipos[bodies].copy())
    return np.array(out)


def _pybullet_centroids(urdf, hand, qs) -> np.ndarray:
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = load_pybullet(client, urdf)
        index = {pybullet.getJointInfo(body, i, physicsClientId=client)[12].decode(): i
                 for i in range(pybullet.getNumJoints(body, physicsClientId=client))}
        out = []
        for q in qs:
            pybullet_set_configuration(client, body, hand, q)
            frame = [np.array(pybullet.getBasePositionAndOrientation(body, physicsClientId=client)[0])
                     if name == "palm" else
                     np.array(pybullet.getLinkState(body, index[name], computeForwardKinematics=True,
                                                    physicsClientId=client)[0])
                     for name in hand.segment_names]
            out.append(frame)
        return np.array(out)
    finally:
        pybullet.disconnect(physicsClientId=client)


@pytest.fixture(scope="module")
def larger(tmp_path_factory):
    """Six frames of the fold made with a hand 8 % larger than the model."""
    folder = tmp_path_factory.mktemp("larger") / "fold"
    return make_synthetic_sequence("fold", folder, frames=6, hand=HandModel.adult(scale=1.08))


@pytest.mark.parametrize("options", [[], ["--fix-scale"]], ids=["size-estimated", "size-fixed"])
def test_csv_replays_on_its_urdf_in_mujoco_and_pybullet(larger, tmp_path, options, capsys):
    out, csv = tmp_path / "poses.npz", tmp_path / "poses.csv"
    assert main(["track", str(larger), "--out", str(out), "--csv", str(csv), *options]) == 0
    assert f"for the hand in {tmp_path / 'poses.urdf'}" in capsys.readouterr().out
    track = load_poses(out)
    size = track_size(track)
    if options:
        assert size == 1.0
    else:
        assert 1.06 < size < 1.10  # the hand is 1.08 times the model
    own = HandModel(tmp_path / "poses.urdf")  # the CSV's hand, from the file beside it
    qs = read_csv(csv, own)
    np.testing.assert_allclose(_mujoco_centroids(tmp_path / "poses.urdf", own, qs), track.positions, atol=TOL, rtol=0)
    np.testing.assert_allclose(_pybullet_centroids(tmp_path / "poses.urdf", own, qs), track.positions, atol=TOL,
                               rtol=0)


def test_the_adult_urdf_does_not_replay_a_track_of_another_size(larger, tmp_path):
    """The check the URDF beside the CSV exists for: the adult hand's centroids miss the track's by millimetres."""
    hand = HandModel()
    track = Tracker(hand).track(list(open_sequence(larger)), open_sequence(larger).truth.q[0])
    adult = np.array([hand.segment_frames(q)[0] for q in track.q])
    assert np.abs(adult - track.positions).max() > 1e-3
    own = tracked_hand(hand, track)
    replayed = np.array([own.segment_frames(q)[0] for q in track.q])
    np.testing.assert_allclose(replayed, track.positions, atol=1e-8, rtol=0)  # URDF numbers: 1e-9 m
    with pytest.raises(ValueError, match="write_trajectory"):
        write_csv(tmp_path / "x.csv", hand, track)
    csv, urdf = write_trajectory(tmp_path / "x.csv", hand, track)
    assert urdf == tmp_path / "x.urdf" and urdf.is_file() and csv.is_file()
