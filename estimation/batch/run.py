"""One Dask task an input: the task that runs ``handpose track`` in a worker, and :func:`batch_track`."""

from __future__ import annotations

import json
import logging
import os
import secrets
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from handkin.exceptions import HandkinError

from .items import BatchInputError, BatchItem, content_hash, input_files, resolve_inputs
from .records import BatchRecord, BatchSummary, _finished, _record_path, write_summary

logger = logging.getLogger(__name__)

class TrackFailedError(HandkinError, RuntimeError):
    """The track of one input ran but failed (``handpose track`` exited 1: every frame kept the previous pose)."""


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

    from .. import cli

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
    tasks: list[tuple[int, _Task, int]] = []  # record index, task, bytes of input
    for item in items:
        poses = out / f"{item.name}.npz"
        try:
            files = input_files(item)
            digest = content_hash(item, files)
            size = sum(p.stat().st_size for p in files)
        except (OSError, HandkinError, ValueError) as exc:  # an unreadable input: its failure, not the batch's
            records.append(_record(item, "", "failed", error=_error_text(exc)))
            continue
        done = _finished(poses, digest)
        if done is not None:
            records.append(_record(item, digest, "skipped", done))
        else:
            records.append(_record(item, digest, "pending", {"poses": None}))
            tasks.append((len(records) - 1, _Task(item, poses, digest), size))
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
        for index, task, size in tasks:
            # The largest inputs first (priority), so that the last tasks to run are short ones.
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


