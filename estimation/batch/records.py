"""The books of a batch: one record an input, the summary files, and the lines that describe them."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

#: A record's status: done in this batch, skipped (done by an earlier one, same hash), failed, or pending.
STATUSES: tuple[str, ...] = ("done", "skipped", "failed", "pending")
#: The columns of ``summary.csv``, in order.
SUMMARY_FIELDS: tuple[str, ...] = ("input", "name", "status", "frames", "flagged", "seconds", "error", "poses",
                                   "worker")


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
