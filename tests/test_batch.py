"""handpose batch (estimation.batch) on a LocalCluster of 2 worker processes: the pose files are handpose track's,
a corrupt input fails alone, a re-run recomputes nothing, a worker killed mid-task loses nothing."""

import json
import os
import shutil
import signal
import threading
import time

import cv2
import distributed
import numpy as np
import pytest

from estimation.batch import BatchInputError, batch_track, content_hash, read_manifest, resolve_inputs
from estimation.cli import main
from estimation.depth import SR305_INTRINSICS, save_intrinsics
from handkin.io import load_poses
from handkin.synth import make_synthetic_sequence

FRAMES = 5
KINDS = ("fold", "fold-turn", "wave")
NAMES = [f"s{k}" for k in range(8)]
CORRUPT = "s5"  # one of its frames is not an .npz file


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    with distributed.Client(cluster) as c:
        yield c
    cluster.close()


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """8 sequence folders of 5 frames at 6 mm; one with a corrupt frame."""
    root = tmp_path_factory.mktemp("sequences")
    folders = []
    for k, name in enumerate(NAMES):
        folders.append(make_synthetic_sequence(KINDS[k % 3], root / name, frames=FRAMES, voxel_size=0.006))
    (root / CORRUPT / "voxels" / "000002.npz").write_bytes(b"not a zip archive")
    return [root / name for name in NAMES]


@pytest.fixture(scope="module")
def reference(sequences, tmp_path_factory):
    """What handpose track writes for each good sequence."""
    out = tmp_path_factory.mktemp("reference")
    for folder in sequences:
        if folder.name != CORRUPT:
            assert main(["track", str(folder), "--out", str(out / f"{folder.name}.npz"), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def first(client, sequences, tmp_path_factory):
    """The first batch over the 8 sequences, into a fresh folder."""
    out = tmp_path_factory.mktemp("batch") / "out"
    seen = []
    summary = batch_track(sequences, out, client=client, progress=lambda r, k, n: seen.append((r.name, k, n)))
    return summary, out, seen


def assert_same_as_track(path, reference):
    """Every array of the pose file the same as handpose track's, but the per-frame timing: flags, counts and
    names equal, floats to 1e-9 (a worker runs BLAS on one thread, which may sum in another order)."""
    with np.load(path) as got, np.load(reference) as want:
        assert sorted(got.files) == sorted(want.files)
        for key in want.files:
            if key == "seconds":
                continue
            if np.issubdtype(want[key].dtype, np.floating):
                np.testing.assert_allclose(got[key], want[key], rtol=1e-7, atol=1e-9, err_msg=f"{path}: {key}")
            else:
                np.testing.assert_array_equal(got[key], want[key], err_msg=f"{path}: {key}")


def pose_files(out):
    return sorted(p.name for p in out.glob("*.npz"))


def test_seven_pose_files_equal_to_track_and_one_reported_failure(first, reference):
    summary, out, seen = first
    assert [r.name for r in summary.records] == NAMES  # in the order given
    assert summary.count("done") == 7 and summary.count("failed") == 1 and not summary.ok
    (failed,) = summary.failed
    assert failed.name == CORRUPT and "000002.npz" in failed.error and "VoxelFileError" in failed.error
    assert pose_files(out) == [f"{n}.npz" for n in NAMES if n != CORRUPT]
    for record in summary.records:
        if record.status == "done":
            assert record.frames == FRAMES and record.flagged == 0 and record.seconds > 0
            assert record.worker.startswith("tcp://")
            assert_same_as_track(out / f"{record.name}.npz", reference / f"{record.name}.npz")
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left
    # progress: each input once, counted up to 8
    assert sorted(name for name, _, _ in seen) == NAMES and [k for _, k, _ in seen] == list(range(1, 9))
    # the summary files say the same
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0] == "input,name,status,frames,flagged,seconds,error,poses,worker" and len(rows) == 9
    data = json.loads((out / "summary.json").read_text())
    assert (data["inputs"], data["done"], data["failed"], data["pending"]) == (8, 7, 1, 0)
    assert [r["status"] for r in data["records"]] == [r.status for r in summary.records]


def test_rerun_recomputes_nothing_and_exits_1_with_the_count(first, client, tmp_path, capsys):
    _, out, _ = first
    again = tmp_path / "again"
    shutil.copytree(out, again)  # the hashes do not depend on where the folder is
    before = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in again.glob("*.npz")}
    code = main(["batch", *map(str, sorted({r.input for r in first[0].records})), "--out", str(again),
                 "--scheduler", client.scheduler.address])
    assert code == 1
    captured = capsys.readouterr()
    assert "1 of 8 inputs failed" in captured.err and CORRUPT in captured.err
    assert "7 skipped, 1 failed" in captured.out
    assert "[8/8] " in captured.err  # progress as plain lines when standard error is not a terminal
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in again.glob("*.npz")} == before
    data = json.loads((again / "summary.json").read_text())
    assert (data["skipped"], data["failed"], data["done"]) == (7, 1, 0)


def test_touched_input_is_skipped_changed_options_are_not(first, client, sequences, reference, tmp_path):
    _, out, _ = first
    again = tmp_path / "again"
    shutil.copytree(out, again)
    good = [f for f in sequences if f.name != CORRUPT]
    os.utime(good[0] / "voxels" / "000000.npz")  # same bytes, new time: still done
    (again / f"{good[1].name}.npz").unlink()  # a pose file gone: tracked again
    manifest = tmp_path / "inputs.json"
    manifest.write_text(json.dumps({"inputs": [str(f) for f in good[:-1]]
                                    + [{"input": str(good[-1]), "scale": 1.02}]}))
    summary = batch_track([manifest], again, client=client)
    assert [r.status for r in summary.records] == ["skipped", "done"] + ["skipped"] * 4 + ["done"]
    assert summary.ok
    assert_same_as_track(again / f"{good[1].name}.npz", reference / f"{good[1].name}.npz")
    changed = load_poses(again / f"{good[-1].name}.npz")
    assert changed.frames == FRAMES and not np.array_equal(changed.q, load_poses(reference / f"{good[-1].name}.npz").q)


def test_depth_folder_without_a_hand_fails_alone(client, sequences, reference, tmp_path):
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(2):
        cv2.imwrite(str(blank / f"{k}.png"), np.zeros((SR305_INTRINSICS.height, SR305_INTRINSICS.width), np.uint16))
    save_intrinsics(tmp_path / "camera.json", SR305_INTRINSICS)
    manifest = tmp_path / "inputs.csv"
    manifest.write_text(f"input,intrinsics,name\nblank,camera.json,\n{sequences[0]},,first\n")
    summary = batch_track(manifest, tmp_path / "out", client=client)
    assert [r.status for r in summary.records] == ["failed", "done"]
    assert "no frame holds a usable hand" in summary.records[0].error
    assert pose_files(tmp_path / "out") == ["first.npz"]
    assert_same_as_track(tmp_path / "out" / "first.npz", reference / f"{sequences[0].name}.npz")


def test_manifests_and_bad_usage(sequences, tmp_path, capsys):
    (tmp_path / "pose.npz").write_bytes(b"")
    (tmp_path / "list.txt").write_text(f"# two of them\n{sequences[0]}\n\n{sequences[1]}\n")
    assert [i.path for i in read_manifest(tmp_path / "list.txt")] == sequences[:2]
    (tmp_path / "m.json").write_text(json.dumps({"defaults": {"side": "left", "init": "pose.npz"},
                                                 "inputs": [str(sequences[0]), {"input": str(sequences[1]),
                                                                                "side": "right", "name": "b"}]}))
    a, b = read_manifest(tmp_path / "m.json")
    assert (a.side, b.side, b.name, a.init) == ("left", "right", "b", str(tmp_path / "pose.npz"))
    assert "--side" in a.track_argv(tmp_path / "x.npz") and content_hash(a) != content_hash(b)
    bad = {"unknown option 'sides'": {"input": str(sequences[0]), "sides": "left"},
           "scale must be a positive number": {"input": str(sequences[0]), "scale": -1},
           "no such folder": {"input": "nowhere"},
           "intrinsics": {"input": str(sequences[0]), "intrinsics": "missing.json"},
           "method must be one of": {"input": str(sequences[0]), "method": "fast"}}
    for said, entry in bad.items():
        (tmp_path / "bad.json").write_text(json.dumps([entry]))
        with pytest.raises(BatchInputError, match=said):
            read_manifest(tmp_path / "bad.json")
    with pytest.raises(BatchInputError, match="own pose file name"):
        resolve_inputs([sequences[0], sequences[0]])
    # the command: bad usage is exit 2 in one line, before any cluster starts
    for argv in (["batch", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")],
                 ["batch", str(sequences[0]), "--out", str(tmp_path / "list.txt")],
                 ["batch", str(sequences[0]), "--out", str(sequences[0] / "out")],
                 ["batch", str(sequences[0]), "--out", str(tmp_path / "o"), "--workers", "2", "--scheduler",
                  "tcp://127.0.0.1:1"],
                 ["batch", str(sequences[0]), "--out", str(tmp_path / "o"), "--scheduler", "nowhere://"]):
        capsys.readouterr()
        assert main(argv) == 2, argv
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_worker_killed_mid_task_loses_nothing(client, sequences, reference, tmp_path):
    good = [f for f in sequences if f.name != CORRUPT]
    out = tmp_path / "out"
    pids = client.run(os.getpid)  # worker address -> process id
    killed = {}

    def executing(dask_worker):  # the keys a worker is running now (one thread: at most one)
        return [task.key for task in dask_worker.state.executing]

    def kill_a_busy_worker(record, finished, total):
        if killed:
            return
        # the worker that finished this input starts the next one: killed just after it starts, well before its end
        before = {key for keys in client.run(executing).values() for key in keys}
        deadline = time.monotonic() + 10
        while not (started := {w: keys for w, keys in client.run(executing).items() if set(keys) - before}):
            assert time.monotonic() < deadline, "no task started after the first one finished"
            time.sleep(0.005)
        address, (key,) = next(iter(started.items()))
        os.kill(pids[address], signal.SIGKILL)
        killed.update(address=address, key=key)

    writes: dict[str, set] = {}  # pose file -> the (inode, mtime) it was seen with: one per write
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            for entry in os.scandir(out) if out.is_dir() else ():
                if entry.name.endswith(".npz"):
                    try:
                        st = entry.stat()
                    except FileNotFoundError:
                        continue
                    writes.setdefault(entry.name, set()).add((st.st_ino, st.st_mtime_ns))
            time.sleep(0.002)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        summary = batch_track(good, out, client=client, progress=kill_a_busy_worker)
    finally:
        stop.set()
        watcher.join()
    assert killed and pids[killed["address"]] not in client.run(os.getpid).values()  # that process is gone
    # the scheduler sent the task that was running there to a worker again, and it finished
    states = [entry[3] for entry in client.story(killed["key"]) if entry[0] == "scheduler"]  # each one's new state
    assert states.count("processing") == 2 and "memory" in states[states.index("processing") + 1:]
    assert states[states.index("processing") + 1] == "released"  # the first run: lost with its worker
    (retried,) = [r for r in summary.records if killed["key"].startswith(f"handpose-track-{r.name}-")]
    assert retried.status == "done" and retried.worker != killed["address"]
    assert summary.ok and summary.count("done") == 7
    assert pose_files(out) == sorted(f"{f.name}.npz" for f in good)
    assert {name: len(seen) for name, seen in writes.items()} == {f"{f.name}.npz": 1 for f in good}  # once each
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    for folder in good:
        assert load_poses(out / f"{folder.name}.npz").frames == FRAMES
        assert_same_as_track(out / f"{folder.name}.npz", reference / f"{folder.name}.npz")
    client.wait_for_workers(2, timeout=60)  # the nanny restarts the killed worker


def test_embedded_cluster_of_the_command(sequences, reference, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(sequences[0]), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""  # --quiet
    assert pose_files(out) == [f"{sequences[0].name}.npz"]
    assert_same_as_track(out / f"{sequences[0].name}.npz", reference / f"{sequences[0].name}.npz")
