"""estimation.export: the CSV joint trajectory (round trip, header, replay in MuJoCo and PyBullet) and BVH.

The CSV is replayed the way a simulator user would: MuJoCo ``qpos`` and PyBullet joint states are set from the
file's columns by joint name, and the simulators' fingertips (each distal link frame plus its segment length
along x) are compared with handkin's forward kinematics: MuJoCo to 1e-9 m, PyBullet (single precision) to
1e-6 m. The BVH is read back with bvhio; forward kinematics over its parsed offsets and channel rotations must
give handkin's joint centres and fingertips to 1e-6 m.
"""

from __future__ import annotations

import csv
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import handkin
from estimation.export import (
    BVH_UNITS_PER_METRE,
    CSV_POSE_COLUMNS,
    bvh_joint_names,
    csv_header,
    read_csv,
    write_bvh,
    write_csv,
)
from handkin.io import PoseTrack
from handkin.sequences import make_sequence

TIPS = ("thumb_distal", "index_distal", "middle_distal", "ring_distal", "little_distal")
TOL_MUJOCO = 1e-9  # metres
TOL_PYBULLET = 1e-6  # metres: PyBullet works in single precision
TOL_BVH = 1e-6  # metres: 6 decimals of centimetres and degrees, bvhio in single precision


@pytest.fixture(scope="module")
def hand() -> handkin.HandModel:
    return handkin.HandModel()


@pytest.fixture(scope="module")
def qs(hand) -> np.ndarray:
    """The wave sequence, random poses within the limits, and a pose at the joint limits (MCP flexion 90 deg)."""
    rng = np.random.default_rng(3)
    at_limits = hand.configuration(position=(0.1, -0.2, 0.3), rotation=np.diag([1.0, -1.0, -1.0]))
    idx = [hand.joint_index(n) for n in hand.joint_names]
    at_limits[idx] = hand.joint_upper
    return np.vstack([make_sequence("wave", hand, 12), [hand.random_configuration(rng) for _ in range(12)],
                      at_limits[None]])


def _distal_tips(hand, placements) -> np.ndarray:
    return np.array([placements[n][0] + placements[n][1][:, 0] * hand.description.link(n).collisions[0].length
                     for n in TIPS])


# --------------------------------------------------------------------------------------------- CSV


def test_csv_header_is_the_urdf_file_order(hand, tmp_path):
    path = write_csv(tmp_path / "t.csv", hand, hand.neutral())
    header = path.read_text().splitlines()[0].split(",")
    file_order = [j.get("name") for j in ET.parse(handkin.URDF_PATH).getroot().iter("joint")]
    assert header == ["frame", "x", "y", "z", "qx", "qy", "qz", "qw"] + file_order
    assert tuple(header) == csv_header(hand) and tuple(header[:8]) == CSV_POSE_COLUMNS


def test_csv_round_trip(hand, qs, tmp_path):
    path = tmp_path / "wave.csv"
    assert write_csv(path, hand, qs) == path
    rows = list(csv.DictReader(path.open()))
    assert [int(r["frame"]) for r in rows] == list(range(len(qs)))
    for row, q in zip(rows, qs, strict=True):  # by name, radians, palm pose of the link frame
        assert float(row["index_pip_flexion"]) == q[hand.joint_index("index_pip_flexion")]
        assert [float(row[c]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")] == q[:7].tolist()
    back = read_csv(path, hand)
    assert back.shape == qs.shape
    np.testing.assert_allclose(back, qs, rtol=0, atol=1e-12)


def test_csv_from_a_track_maps_joints_by_name(hand, qs, tmp_path):
    frames = [hand.segment_frames(q) for q in qs]
    order = list(reversed(hand.joint_names))
    shuffled = qs.copy()
    for k, name in enumerate(order):  # a track whose joint columns follow its own joint_names
        shuffled[:, 7 + k] = qs[:, hand.joint_index(name)]
    track = PoseTrack(shuffled, order, hand.segment_names, np.array([p for p, _ in frames]),
                      np.array([r for _, r in frames]))
    write_csv(tmp_path / "a.csv", hand, track)
    write_csv(tmp_path / "b.csv", hand, qs)
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


@pytest.mark.parametrize("column", ["frame", "qw", "thumb_cmc_rotation", "little_dip_flexion"])
def test_csv_missing_column_is_named(hand, qs, tmp_path, column):
    path = write_csv(tmp_path / "t.csv", hand, qs[:3])
    rows = list(csv.reader(path.open()))
    k = rows[0].index(column)
    with (tmp_path / "bad.csv").open("w", newline="") as stream:
        csv.writer(stream).writerows([r[:k] + r[k + 1:] for r in rows])
    with pytest.raises(ValueError, match=f"missing column '{column}'"):
        read_csv(tmp_path / "bad.csv", hand)


def test_csv_bad_files(hand, qs, tmp_path):
    path = write_csv(tmp_path / "t.csv", hand, qs[:3])
    text = path.read_text()
    lines = text.splitlines()
    cases = {
        "unexpected column 'time'": lines[0] + ",time\n" + "\n".join(line + ",0" for line in lines[1:]),
        "duplicate column 'x'": lines[0].replace(",y,", ",x,") + "\n" + "\n".join(lines[1:]),
        "line 3, column 'x': expected a finite number, got 'abc'":
            "\n".join(lines[:2] + [lines[2].replace(lines[2].split(",")[1], "abc", 1)] + lines[3:]),
        "line 2: 28 fields, expected 29": "\n".join([lines[0], lines[1].rsplit(",", 1)[0]] + lines[2:]),
        "empty file": "",
        "no frames after the header": lines[0] + "\n",
    }
    for message, content in cases.items():
        bad = tmp_path / "bad.csv"
        bad.write_text(content)
        with pytest.raises(ValueError, match=message):
            read_csv(bad, hand)
    fields = lines[1].split(",")
    fields[7] = "2.0"  # qw: not a unit quaternion
    bad.write_text("\n".join([lines[0], ",".join(fields)]))
    with pytest.raises(handkin.ConfigurationError, match="line 2"):
        read_csv(bad, hand)


def test_write_csv_bad_input(hand, tmp_path):
    with pytest.raises(handkin.ConfigurationError, match=r"\(T, 28\)"):
        write_csv(tmp_path / "t.csv", hand, np.zeros((3, 27)))
    q = hand.neutral()
    q[3:7] = [0.0, 0.0, 0.0, 2.0]
    with pytest.raises(handkin.ConfigurationError, match="frame 1"):
        write_csv(tmp_path / "t.csv", hand, [hand.neutral(), q])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_csv(tmp_path / "missing" / "t.csv", hand, hand.neutral())
    assert not list(tmp_path.iterdir())


def test_csv_replays_in_mujoco(hand, qs, tmp_path):
    mujoco = pytest.importorskip("mujoco")
    from handkin.loaders import load_mujoco

    path = write_csv(tmp_path / "t.csv", hand, qs)
    model = load_mujoco()
    data = mujoco.MjData(model)
    free = next(j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
    worst = 0.0
    for row, q in zip(csv.DictReader(path.open()), qs, strict=True):
        qpos = np.array(model.qpos0)
        a = model.jnt_qposadr[free]
        qpos[a: a + 7] = [float(row[c]) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        for name in csv_header(hand)[len(CSV_POSE_COLUMNS):]:
            qpos[model.jnt_qposadr[model.joint(name).id]] = float(row[name])
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        placements = {n: (data.body(n).xpos.copy(), data.body(n).xmat.reshape(3, 3).copy()) for n in TIPS}
        worst = max(worst, float(np.abs(_distal_tips(hand, placements) - hand.fingertips(q)).max()))
        for link, (p, R) in hand.link_placements(q).items():
            np.testing.assert_allclose(data.body(link).xpos, p, rtol=0, atol=TOL_MUJOCO)
            np.testing.assert_allclose(data.body(link).xmat.reshape(3, 3), R, rtol=0, atol=TOL_MUJOCO)
    assert worst < TOL_MUJOCO


def test_csv_replays_in_pybullet(hand, qs, tmp_path):
    pybullet = pytest.importorskip("pybullet")
    from handkin.loaders import load_pybullet, pybullet_link_placements, pybullet_set_configuration

    path = write_csv(tmp_path / "t.csv", hand, qs)
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = load_pybullet(client)
        for q_csv, q in zip(read_csv(path, hand), qs, strict=True):
            pybullet_set_configuration(client, body, hand, q_csv)
            tips = _distal_tips(hand, pybullet_link_placements(client, body))
            np.testing.assert_allclose(tips, hand.fingertips(q), rtol=0, atol=TOL_PYBULLET)
    finally:
        pybullet.disconnect(physicsClientId=client)


# --------------------------------------------------------------------------------------------- BVH


def _bvh_forward_kinematics(root, frame: int) -> tuple[dict, dict]:
    """World (4, 4) of every BVH joint and world End Site positions, BVH units, from bvhio's parsed data."""
    import glm

    poses, tips = {}, {}

    def visit(joint, world):
        key = joint.Keyframes[frame]
        local = np.eye(4)
        local[:3, :3] = np.array(glm.mat3_cast(key.Rotation), dtype=float)
        local[:3, 3] = np.array(key.Position, dtype=float)
        poses[joint.Name] = world = world @ local
        if not joint.Children:
            tips[joint.Name] = world[:3, :3] @ np.array(joint.EndSite, dtype=float) + world[:3, 3]
        for child in joint.Children:
            visit(child, world)

    visit(root, np.eye(4))
    return poses, tips


@pytest.mark.parametrize("side", ["right", "left"])
def test_bvh_reads_back(side, qs, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    hand = handkin.HandModel.from_dimensions(handkin.HandDimensions.adult(side=side))
    path = write_bvh(tmp_path / "t.bvh", hand, qs, fps=25.0)
    bvh = bvhio.readAsBvh(str(path))
    layout = bvh.Root.layout()
    names = [j.Name for j, _, _ in layout]
    assert names == list(bvh_joint_names(hand))
    assert sorted(names) == sorted(hand.segment_names) and names[0] == "palm"
    assert bvh.FrameCount == len(qs) and bvh.FrameTime == pytest.approx(1 / 25.0, abs=1e-9)
    channels = {j.Name: j.Channels for j, _, _ in layout}
    assert channels["palm"] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"]
    assert channels["thumb_metacarpal"] == ["Zrotation", "Yrotation", "Xrotation"]
    for f in ("index", "middle", "ring", "little"):
        assert channels[f"{f}_proximal"] == ["Zrotation", "Yrotation"]
        assert channels[f"{f}_middle"] == channels[f"{f}_distal"] == ["Yrotation"]
    assert channels["thumb_proximal"] == channels["thumb_distal"] == ["Yrotation"]
    leaves = {j.Name for j, _, _ in layout if not j.Children}
    assert leaves == set(TIPS)
    # offsets in centimetres: the index middle phalanx sits one proximal phalanx length along x
    index_middle = next(j for j, _, _ in layout if j.Name == "index_middle")
    length = hand.description.link("index_proximal").collisions[0].length
    np.testing.assert_allclose(np.array(index_middle.Offset), [length * BVH_UNITS_PER_METRE, 0, 0], atol=1e-5)

    for t, q in enumerate(qs):
        poses, tips = _bvh_forward_kinematics(bvh.Root, t)
        computed = np.array([tips[n] for n in TIPS]) / BVH_UNITS_PER_METRE
        np.testing.assert_allclose(computed, hand.fingertips(q), rtol=0, atol=TOL_BVH)
        placements = hand.link_placements(q)
        for name in names:  # BVH joint frames are the URDF link frames
            np.testing.assert_allclose(poses[name][:3, 3] / BVH_UNITS_PER_METRE, placements[name][0], atol=TOL_BVH)
            np.testing.assert_allclose(poses[name][:3, :3], placements[name][1], atol=5 * TOL_BVH)


def test_bvh_hierarchy_world_positions(hand, qs, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    path = write_bvh(tmp_path / "t.bvh", hand, qs)
    root = bvhio.readAsHierarchy(str(path))
    for t in (0, 6, len(qs) - 1):
        root.loadPose(t)
        placements = hand.link_placements(qs[t])
        for joint, _, _ in root.layout():
            np.testing.assert_allclose(np.array(joint.PositionWorld, dtype=float) / BVH_UNITS_PER_METRE,
                                       placements[joint.Name][0], rtol=0, atol=TOL_BVH)


def test_bvh_channels_are_the_joint_angles(hand, tmp_path):
    q = hand.configuration(joints={"index_mcp_abduction": 0.1, "index_mcp_flexion": 0.5, "index_pip_flexion": 1.2})
    text = write_bvh(tmp_path / "t.bvh", hand, q).read_text().splitlines()
    values = [float(v) for v in text[-1].split()]
    names = bvh_joint_names(hand)
    counts = {"palm": 6, "thumb_metacarpal": 3}
    start = sum(counts.get(n, 2 if n.endswith("_proximal") and n != "thumb_proximal" else 1)
                for n in names[: names.index("index_proximal")])
    spread = np.degrees(hand.description.joints[5].origin.rpy[2])  # index_mcp_abduction's rest rotation
    np.testing.assert_allclose(values[start: start + 4], [np.degrees(0.1) + spread, np.degrees(0.5),
                                                          np.degrees(1.2), 0.0], atol=1e-6)
    assert text[text.index("MOTION") + 1] == "Frames: 1"


def test_write_bvh_bad_input(hand, tmp_path):
    with pytest.raises(ValueError, match="fps"):
        write_bvh(tmp_path / "t.bvh", hand, hand.neutral(), fps=0.0)
    with pytest.raises(handkin.ConfigurationError):
        write_bvh(tmp_path / "t.bvh", hand, np.zeros((2, 28)))
    with pytest.raises(FileNotFoundError):
        write_bvh(tmp_path / "no" / "t.bvh", hand, hand.neutral())
