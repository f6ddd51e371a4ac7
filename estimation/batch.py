"""Many recordings at once: each input folder tracked by ``handpose track`` as one task on Dask distributed.

:func:`batch_track` takes voxel sequence folders and depth image folders (or manifests listing them with their own
options, :func:`read_manifest`), sends one task per input to a Dask cluster (an embedded
:class:`~dask.distributed.LocalCluster` of one single-threaded worker process per core by default, the scheduler
at an address, or the caller's own :class:`~dask.distributed.Client`) and gathers the results as they finish
(:func:`~dask.distributed.as_completed`). Dask does the scheduling, the retries and the fault tolerance; this
module only says what a task is and keeps the books:

- Each task runs the ``track`` command of :mod:`estimation.cli` (its parser and its function, in the worker), so
  the pose file ``OUT/NAME.npz`` is the one ``handpose track`` writes, atomically (:func:`handkin.io.save_poses`).
- Beside it, ``OUT/NAME.npz.json`` records the content hash of the task (:func:`content_hash`: the bytes of the
  files the track reads and of the files its options name, the options and the package version). A later batch
  whose hash is the same (and whose pose file has the size and modification time the record noted) skips the
  input, so an interrupted batch resumes where it stopped; the record is written after the pose file and removed
  before it is replaced, so a record always describes its pose file.
- A worker process that dies mid-task has the task sent to another worker by the scheduler (up to Dask's
  ``distributed.scheduler.allowed-failures`` deaths, 3 by default); a retried task whose earlier attempt had
  finished its files returns them without tracking again. An input that fails (a corrupt frame, no hand) is
  reported with its error; the others go on.
- ``OUT/summary.csv`` and ``OUT/summary.json`` (one row an input: input, name, status, frames, flagged frames,
  seconds, error, pose file, worker) are rewritten atomically after every task and at the end.

A manifest is a file among the inputs: JSON (a list of entries, or ``{"defaults": {...}, "inputs": [...]}``),
CSV (a header row with ``input`` and option columns) or text (one folder a line, ``#`` comments). An entry is a
folder, or an object with ``input`` and any of :data:`ITEM_OPTIONS`; relative paths are read from the manifest's
folder.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
import os
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from handkin.exceptions import HandkinError

__all__ = [
    "ITEM_OPTIONS",
    "STATUSES",
    "SUMMARY_FIELDS",
    "BatchInputError",
    "BatchItem",
    "BatchRecord",
    "BatchSummary",
    "TrackFailedError",
    "batch_track",
    "content_hash",
    "describe",
    "input_files",
    "read_manifest",
    "resolve_inputs",
    "summary_line",
    "write_summary",
]

logger = logging.getLogger(__name__)

#: The options an input may carry (a manifest entry's keys besides ``input``), each a ``handpose track`` option
#: of the same name; ``name`` names the pose file (``OUT/NAME.npz``, the folder's name by default).
ITEM_OPTIONS: tuple[str, ...] = ("init", "intrinsics", "method", "name", "scale", "side", "urdf")
#: A record's status: done in this batch, skipped (done by an earlier one, same hash), failed, or pending.
STATUSES: tuple[str, ...] = ("done", "skipped", "failed", "pending")
#: The columns of ``summary.csv``, in order.
SUMMARY_FIELDS: tuple[str, ...] = ("input", "name", "status", "frames", "flagged", "seconds", "error", "poses",
                                   "worker")
#: Changes when what a task computes from the same inputs changes (then every input is tracked again).
_HASH_VERSION = "handpose-batch 1"
_FILE_OPTIONS = ("intrinsics", "urdf")  # options that name a file, hashed by its bytes
_SIDES = ("right", "left")


class BatchInputError(HandkinError, ValueError):
    """A batch that cannot start: a missing input, a malformed manifest, a bad option, two inputs of one name."""


class TrackFailedError(HandkinError, RuntimeError):
    """The track of one input ran but failed (``handpose track`` exited 1: every frame kept the previous pose)."""


# ---------------------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class BatchItem:
    """One input of a batch: a voxel sequence folder, or a depth image folder when ``intrinsics`` is given.

    Attributes
    ----------
    path : Path
        The folder, resolved.
    name : str
        The pose file's name in the output folder, without ``.npz``.
    init, method, side : str or None
        ``handpose track``'s ``--init`` (first-truth, auto or a pose file), ``--method`` (joint or paper) and
        ``--side`` (right or left); None: its default.
    scale : float or None
        ``--scale``, the hand's size against the adult model's.
    intrinsics, urdf : Path or None
        ``--intrinsics`` (the folder holds depth images) and ``--urdf`` (a hand of one's own), resolved.
    """

    path: Path
    name: str
    init: str | None = None
    method: str | None = None
    side: str | None = None
    scale: float | None = None
    intrinsics: Path | None = None
    urdf: Path | None = None

    def track_argv(self, out: Path) -> list[str]:
        """The ``handpose track`` arguments that track this input into the pose file ``out``, quietly."""
        argv = ["track", str(self.path), "--out", str(out), "--quiet"]
        for key in ("init", "method", "side", "scale", "intrinsics", "urdf"):
            value = getattr(self, key)
            if value is not None:
                argv += [f"--{key}", repr(value) if key == "scale" else str(value)]
        return argv

    def options(self) -> dict:
        """The options that are set, as JSON values."""
        return {k: (str(v) if isinstance(v, Path) else v) for k in ITEM_OPTIONS if k != "name"
                for v in [getattr(self, k)] if v is not None}


def _item(entry: dict, base: Path, where: str) -> BatchItem:
    """A :class:`BatchItem` from a manifest entry or a folder (``{"input": folder}``); paths relative to ``base``."""
    unknown = sorted(set(entry) - {"input", *ITEM_OPTIONS})
    if unknown:
        raise BatchInputError(f"{where}: unknown option {', '.join(map(repr, unknown))}; an input takes input and "
                              f"{', '.join(ITEM_OPTIONS)}")
    entry = {k: v for k, v in entry.items() if v not in (None, "")}  # an empty CSV cell: the default
    if not isinstance(entry.get("input"), str):
        raise BatchInputError(f"{where}: each input needs 'input', the folder to track, as a string")
    path = (base / Path(entry["input"]).expanduser()).resolve()
    if not path.is_dir():
        raise BatchInputError(f"{where}: {entry['input']}: no such folder")
    for key in ("init", "method", "side", "name", *_FILE_OPTIONS):
        if key in entry and not isinstance(entry[key], str):
            raise BatchInputError(f"{where}: {key} must be a string, got {entry[key]!r}")
    name = entry.get("name", path.name)
    if not name or name.startswith(".") or "/" in name or os.sep in name:
        raise BatchInputError(f"{where}: name must be a file name (no folder, not hidden), got {name!r}")
    files = {}
    for key in _FILE_OPTIONS:
        if key in entry:
            files[key] = (base / Path(entry[key]).expanduser()).resolve()
            if not files[key].is_file():
                raise BatchInputError(f"{where}: {key} {entry[key]}: no such file")
    init = entry.get("init")
    if init is not None and init not in ("first-truth", "auto"):
        file = (base / Path(init).expanduser()).resolve()
        if not file.is_file():
            raise BatchInputError(f"{where}: init must be first-truth, auto or a pose file; {init!r} is none of these")
        init = str(file)
    from .cli import METHODS

    if entry.get("method") is not None and entry["method"] not in METHODS:
        raise BatchInputError(f"{where}: method must be one of {', '.join(METHODS)}, got {entry['method']!r}")
    if entry.get("side") is not None and entry["side"] not in _SIDES:
        raise BatchInputError(f"{where}: side must be right or left, got {entry['side']!r}")
    scale = entry.get("scale")
    if scale is not None:
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            scale = math.nan
        if isinstance(entry["scale"], bool) or not (math.isfinite(scale) and scale > 0):
            raise BatchInputError(f"{where}: scale must be a positive number (1 = the adult hand), got "
                                  f"{entry['scale']!r}")
    return BatchItem(path=path, name=name, init=init, method=entry.get("method"), side=entry.get("side"),
                     scale=scale, **files)


def read_manifest(path: str | os.PathLike) -> list[BatchItem]:
    """The inputs a manifest lists, each with its options.

    Parameters
    ----------
    path : path-like
        ``.json``: a list of entries, or an object ``{"defaults": {option: value}, "inputs": [entries]}``; an
        entry is a folder (a string) or an object with ``input`` (the folder) and any of :data:`ITEM_OPTIONS`.
        ``.csv``: a header row with ``input`` and any of :data:`ITEM_OPTIONS`, one input a row (an empty cell:
        the default). Any other file: one folder a line, blank lines and ``#`` comments ignored. Relative paths
        are read from the manifest's folder.

    Raises
    ------
    BatchInputError
        A malformed manifest, an unknown option, a bad value, a folder or a file that does not exist.
    """
    path = Path(path)
    base = path.resolve().parent
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchInputError(f"{path}: cannot read the manifest ({exc})") from exc
    defaults: dict = {}
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BatchInputError(f"{path}: not valid JSON ({exc})") from exc
        if isinstance(data, dict):
            unknown = sorted(set(data) - {"defaults", "inputs"})
            if unknown or not isinstance(data.get("inputs"), list) or not isinstance(data.get("defaults", {}), dict):
                raise BatchInputError(f"{path}: a JSON manifest is a list of inputs or an object with 'inputs' (a "
                                      "list) and optionally 'defaults' (an object of options)")
            defaults, data = data.get("defaults", {}), data["inputs"]
            if "input" in defaults or "name" in defaults:
                raise BatchInputError(f"{path}: 'defaults' holds options, not 'input' or 'name'")
        if not isinstance(data, list):
            raise BatchInputError(f"{path}: a JSON manifest is a list of inputs or an object with 'inputs'")
        entries = [({"input": e} if isinstance(e, str) else e, f"{path}: input {k}") for k, e in enumerate(data)]
        for entry, where in entries:
            if not isinstance(entry, dict):
                raise BatchInputError(f"{where}: an input is a folder (a string) or an object with 'input'")
    elif path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None or "input" not in reader.fieldnames:
            raise BatchInputError(f"{path}: a CSV manifest needs a header row with an 'input' column")
        entries = [(dict(row), f"{path}: line {reader.line_num}") for row in reader]
        for entry, where in entries:
            if None in entry:
                raise BatchInputError(f"{where}: more cells than the header has columns")
    else:
        entries = [({"input": line.strip()}, f"{path}: line {k}") for k, line in enumerate(text.splitlines(), 1)
                   if line.strip() and not line.lstrip().startswith("#")]
    items = [_item({**defaults, **entry}, base, where) for entry, where in entries]
    if not items:
        raise BatchInputError(f"{path}: the manifest lists no input")
    return items


def resolve_inputs(inputs: Iterable[str | os.PathLike | BatchItem]) -> list[BatchItem]:
    """The items of a batch: each input a folder (tracked with the defaults), a manifest file
    (:func:`read_manifest`) or a :class:`BatchItem`; refuses two inputs of one name (their pose files would be
    one file: give them a ``name`` in a manifest)."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    items: list[BatchItem] = []
    for entry in inputs:
        if isinstance(entry, BatchItem):
            items.append(entry)
        elif Path(entry).is_file():
            items += read_manifest(entry)
        else:
            items.append(_item({"input": os.fspath(entry)}, Path.cwd(), "input"))
    if not items:
        raise BatchInputError("no input: give sequence or depth folders, or manifests listing them")
    seen: dict[str, Path] = {}
    for item in items:
        if item.name in seen:
            same = "is given twice" if seen[item.name] == item.path else f"and {seen[item.name]} have one name"
            raise BatchInputError(f"{item.path} {same}: each input needs its own pose file name (a manifest's "
                                  f"'name')")
        seen[item.name] = item.path
    return items


def input_files(item: BatchItem) -> list[Path]:
    """The files a track of ``item`` reads, in a fixed order: a voxel sequence's ``meta.json``, ``truth.npz`` and
    ``voxels/*.npz``, or a depth folder's images (:func:`estimation.depth.list_depth_images`), then the files its
    options name (intrinsics, URDF, start pose)."""
    if item.intrinsics is not None:
        from .depth import list_depth_images

        files = list_depth_images(item.path)
    else:
        files = [p for p in (item.path / "meta.json", item.path / "truth.npz") if p.is_file()]
        files += sorted((item.path / "voxels").glob("*.npz"))
    named = [item.intrinsics, item.urdf, Path(item.init) if item.init not in (None, "first-truth", "auto") else None]
    return files + [p for p in named if p is not None]


def content_hash(item: BatchItem) -> str:
    """SHA-256 (hex) of what a track of ``item`` depends on: every byte of :func:`input_files` (each with its name
    relative to the folder and its size), the options other than file paths, and the package's version.

    The bytes are hashed rather than sizes and times: a sequence of 200 frames at 6 mm is 5 MB, hashed in about
    10 ms, and a copied or touched folder keeps its hash. The folder's own path is not hashed: a dataset moved
    elsewhere is still done.
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        release = version("handkin")
    except PackageNotFoundError:  # a source tree that is not installed
        release = "unknown"
    options = {k: v for k, v in item.options().items() if k not in _FILE_OPTIONS and k != "init"}
    options["init"] = item.init if item.init in (None, "first-truth", "auto") else "file"
    digest = hashlib.sha256()
    digest.update(json.dumps({"version": _HASH_VERSION, "handkin": release, "options": options},
                             sort_keys=True).encode())
    for k, path in enumerate(input_files(item)):
        label = path.relative_to(item.path).as_posix() if path.is_relative_to(item.path) else f"option file {k}"
        with open(path, "rb") as stream:
            data = stream.read()
        digest.update(f"\n{label}\n{len(data)}\n".encode())
        digest.update(data)
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------- records


@dataclass(frozen=True)
class BatchRecord:
    """What became of one input.

    Attributes
    ----------
    input : str
        The folder.
    name : str
        The pose file's name, without ``.npz``.
    status : str
        One of :data:`STATUSES`.
    frames, flagged : int or None
        Frames tracked, and how many of them carry a flag (:data:`estimation.tracker.FLAG_BITS`).
    seconds : float or None
        Wall time of the task on its worker, seconds (for a skipped input, that of the batch that did it).
    error : str
        Why it failed ('' otherwise): the exception's type and message.
    poses : str or None
        The pose file, once written.
    worker : str or None
        The Dask worker that ran the task.
    hash : str
        :func:`content_hash` of the input.
    """

    input: str
    name: str
    status: str
    frames: int | None = None
    flagged: int | None = None
    seconds: float | None = None
    error: str = ""
    poses: str | None = None
    worker: str | None = None
    hash: str = ""


@dataclass(frozen=True)
class BatchSummary:
    """The records of a batch, one an input in the order given, and the folder they went to."""

    out: Path
    records: tuple[BatchRecord, ...] = field(default_factory=tuple)

    def count(self, status: str) -> int:
        """How many inputs have this status."""
        return sum(r.status == status for r in self.records)

    @property
    def failed(self) -> list[BatchRecord]:
        """The records of the inputs that failed."""
        return [r for r in self.records if r.status == "failed"]

    @property
    def ok(self) -> bool:
        """Every input done or skipped."""
        return all(r.status in ("done", "skipped") for r in self.records)

    def as_dict(self) -> dict:
        """The summary as JSON values: the folder, the count of each status, and the records."""
        return {"out": str(self.out), "inputs": len(self.records),
                **{status: self.count(status) for status in STATUSES},
                "records": [asdict(r) for r in self.records]}


def write_summary(summary: BatchSummary) -> tuple[Path, Path]:
    """Write ``summary.csv`` (the columns of :data:`SUMMARY_FIELDS`) and ``summary.json`` (:meth:`BatchSummary.
    as_dict`) into the summary's folder, each atomically; returns their paths."""
    from handkin.io import atomic_write

    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for record in summary.records:
        row = asdict(record)
        if row["seconds"] is not None:
            row["seconds"] = f"{row['seconds']:.3f}"
        writer.writerow(row)
    paths = summary.out / "summary.csv", summary.out / "summary.json"
    atomic_write(paths[0], text.getvalue())
    atomic_write(paths[1], json.dumps(summary.as_dict(), indent=2) + "\n")
    return paths


def _record_path(poses: Path) -> Path:
    return poses.with_name(poses.name + ".json")


def _finished(poses: Path, digest: str) -> dict | None:
    """The record beside ``poses`` if it says that the pose file was made from inputs of this hash (and the pose
    file has the size and modification time it had then), else None."""
    try:
        record = json.loads(_record_path(poses).read_text(encoding="utf-8"))
    except (OSError, ValueError):  # none yet, or not one of ours: the input is tracked (again)
        return None
    if not isinstance(record, dict) or record.get("hash") != digest:
        return None
    try:
        stat = poses.stat()
    except OSError:  # the pose file was removed
        return None
    if [stat.st_size, stat.st_mtime_ns] != record.get("poses_stat"):  # replaced or changed since
        return None
    return record


# ---------------------------------------------------------------------------------------------- the task


@dataclass(frozen=True)
class _Task:
    item: BatchItem
    poses: Path
    hash: str


def _run_task(task: _Task) -> dict:
    """Track one input on a Dask worker with ``handpose track``'s own parser and function; write its record.

    Returns the record's fields, or ``{"error": ..., "worker": ..., "seconds": ...}`` when the input cannot be
    tracked (an error that ``handpose track`` reports in one line, or :class:`TrackFailedError` when it exits 1);
    any other exception is raised to the client.
    """
    from handkin.io import atomic_write, load_poses

    from . import cli

    try:
        from distributed import get_worker

        worker = get_worker().address
    except ValueError:  # run outside a worker (a test calling it directly)
        worker = None
    done = _finished(task.poses, task.hash)
    if done is not None:  # an earlier attempt (on a worker that died before answering) finished it
        return done
    record = _record_path(task.poses)
    record.unlink(missing_ok=True)  # the pose file is about to change: no record may vouch for it meanwhile
    t0 = time.perf_counter()
    args = cli.build_parser().parse_args(task.item.track_argv(task.poses))
    try:
        code = int(args.func(args) or 0)
        if code != 0:
            raise TrackFailedError(f"handpose track exited {code}: every frame kept the previous pose (no usable "
                                   "fit)")
    except (cli.UsageError, HandkinError, ValueError, OSError) as exc:
        # The input's fault (the errors handpose track reports in one line): returned as the input's failure,
        # not raised, so that the worker does not log it as a crash. Anything else is raised to the client.
        task.poses.unlink(missing_ok=True)  # only finished inputs leave a pose file in the folder
        return {"error": _error_text(exc), "worker": worker, "seconds": time.perf_counter() - t0}
    seconds = time.perf_counter() - t0
    track = load_poses(task.poses)
    stat = task.poses.stat()
    flags = track.flags if track.flags is not None else ()
    fields = {"input": str(task.item.path), "name": task.item.name, "hash": task.hash,
              "options": task.item.options(), "frames": int(track.frames),
              "flagged": int(sum(int(f) != 0 for f in flags)), "seconds": seconds, "poses": str(task.poses),
              "poses_stat": [stat.st_size, stat.st_mtime_ns],
              "worker": worker, "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write(record, json.dumps(fields, indent=2) + "\n")
    return fields


def _record(item: BatchItem, digest: str, status: str, fields: dict | None = None, error: str = "") -> BatchRecord:
    fields = fields or {}
    return BatchRecord(input=str(item.path), name=item.name, status=status, frames=fields.get("frames"),
                       flagged=fields.get("flagged"), seconds=fields.get("seconds"), error=error,
                       poses=fields.get("poses"), worker=fields.get("worker"), hash=digest)


def _error_text(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ---------------------------------------------------------------------------------------------- the batch


def batch_track(inputs: Iterable[str | os.PathLike | BatchItem] | str | os.PathLike, out: str | os.PathLike, *,
                client=None, scheduler: str | None = None, workers: int | None = None,
                progress: Callable[[BatchRecord, int, int], None] | None = None) -> BatchSummary:
    """Track many inputs, one Dask task each; returns the summary (also written to ``out/summary.*``).

    Parameters
    ----------
    inputs : folders, manifests (:func:`read_manifest`) or :class:`BatchItem` s
        Voxel sequence folders, or depth folders through a manifest entry with ``intrinsics``.
    out : path-like
        The folder of the pose files (``NAME.npz``), their records (``NAME.npz.json``) and the summary; made if
        missing.
    client : dask.distributed.Client, optional
        A client of one's own (a notebook's, a cluster's); used as it is and left open.
    scheduler : str, optional
        The address of a running Dask scheduler (``tcp://host:8786``); its workers must see the inputs and
        ``out`` at the same paths and have handkin installed.
    workers : int, optional
        Worker processes of the embedded cluster made when neither ``client`` nor ``scheduler`` is given (default:
        the cores, :data:`dask.system.CPU_COUNT`); one thread each.
    progress : callable(record, finished, total), optional
        Called on this process as each input is skipped, done or failed.

    Returns
    -------
    BatchSummary
        One record per input, in the order given; ``ok`` when none failed.

    Raises
    ------
    BatchInputError
        Before any work: a missing folder, a bad manifest or option, two inputs of one name, an ``out`` that is a
        file, ``client`` and ``scheduler`` (or ``workers``) together.
    """
    from distributed import as_completed

    items = resolve_inputs(inputs)
    if client is not None and scheduler is not None:
        raise BatchInputError("give a client or a scheduler address, not both")
    if workers is not None and (client is not None or scheduler is not None):
        raise BatchInputError("workers sets the size of the embedded cluster: leave it out with a client or a "
                              "scheduler (their workers are theirs)")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise BatchInputError(f"workers must be an integer >= 1, got {workers!r}")
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise BatchInputError(f"{out} is a file: the batch writes a folder of pose files")
    inside = [item.path for item in items if out == item.path or out.is_relative_to(item.path)]
    if inside:
        raise BatchInputError(f"the output folder {out} is inside the input {inside[0]}: give another folder")
    records: list[BatchRecord] = []
    tasks: list[tuple[int, _Task]] = []
    for item in items:
        poses = out / f"{item.name}.npz"
        try:
            digest = content_hash(item)
        except (OSError, HandkinError, ValueError) as exc:  # an unreadable input: its failure, not the batch's
            records.append(_record(item, "", "failed", error=_error_text(exc)))
            continue
        done = _finished(poses, digest)
        if done is not None:
            records.append(_record(item, digest, "skipped", done))
        else:
            records.append(_record(item, digest, "pending", {"poses": None}))
            tasks.append((len(records) - 1, _Task(item, poses, digest)))
    own: list = []  # what this call made, closed at the end
    try:
        if tasks and client is None:  # connected before anything is written: a wrong address is bad usage
            client = _client(scheduler, workers, own)
        out.mkdir(parents=True, exist_ok=True)
        total, finished = len(records), 0
        summary = BatchSummary(out, tuple(records))
        write_summary(summary)
        for record in records:
            if record.status != "pending":
                finished += 1
                if progress is not None:
                    progress(record, finished, total)
        token = secrets.token_hex(4)
        futures = {}
        for index, task in tasks:
            # The largest inputs first (priority), so that the last tasks to run are short ones.
            size = sum(p.stat().st_size for p in input_files(task.item))
            future = client.submit(_run_task, task, key=f"handpose-track-{task.item.name}-{token}", pure=False,
                                   priority=size)
            futures[future] = index, task.item
        for future in as_completed(futures):
            index, item = futures[future]
            digest = records[index].hash
            if future.status == "finished":
                fields = future.result()
                error = fields.get("error", "")
                records[index] = _record(item, digest, "failed" if error else "done", fields, error)
            elif future.cancelled():  # by the scheduler or another client
                records[index] = _record(item, digest, "failed", error="CancelledError: the task was cancelled")
            else:  # raised on the worker, or the scheduler gave up (KilledWorker: it died allowed-failures times)
                records[index] = _record(item, digest, "failed", error=_error_text(future.exception()))
            if records[index].error:
                logger.info("%s failed: %s", item.path, records[index].error)
            future.release()
            finished += 1
            summary = replace(summary, records=tuple(records))
            write_summary(summary)
            if progress is not None:
                progress(records[index], finished, total)
    finally:
        for thing in own:
            thing.close()
    return summary


def _client(scheduler: str | None, workers: int | None, own: list):
    """A client of the scheduler at ``scheduler``, or of an embedded cluster of ``workers`` processes (default:
    one per core), each of one thread; what it makes is appended to ``own``, to be closed by the caller."""
    import dask
    from dask.system import CPU_COUNT
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler)
        except (OSError, ValueError) as exc:  # unreachable (Dask's connect timeout, 30 s), or not an address
            raise BatchInputError(f"cannot connect to the Dask scheduler at {scheduler!r}: {exc}") from exc
        own.append(client)
        return client
    # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 (memory handed back to the system early); a
    # track's many small arrays then cost about 40 % more CPU time, so it is left unset.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=workers or CPU_COUNT, threads_per_worker=1, processes=True,
                               dashboard_address=":0")  # any free port
    own.append(cluster)
    client = Client(cluster)
    own.insert(0, client)  # closed before its cluster
    return client


def summary_line(summary: BatchSummary, seconds: float | None = None) -> str:
    """One line: how many inputs were done, skipped and failed, and where the summary is."""
    counts = [f"{summary.count(s)} {s}" for s in ("done", "skipped", "failed", "pending") if summary.count(s)]
    took = f" in {seconds:.1f} s" if seconds is not None else ""
    return f"{len(summary.records)} inputs{took}: {', '.join(counts)}; summary in {summary.out / 'summary.csv'}"


def describe(record: BatchRecord) -> str:
    """A record in a few words: its name and status, with its frames and seconds or its error."""
    if record.status == "failed":
        return f"{record.name}: failed: {record.error}"
    seconds = f", {record.seconds:.1f} s" if record.seconds is not None else ""
    return f"{record.name}: {record.status} ({record.frames} frames, {record.flagged} flagged{seconds})"
