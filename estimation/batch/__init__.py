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

from .items import ITEM_OPTIONS, BatchInputError, BatchItem, content_hash, input_files, read_manifest, resolve_inputs
from .records import STATUSES, SUMMARY_FIELDS, BatchRecord, BatchSummary, describe, summary_line, write_summary
from .run import TrackFailedError, batch_track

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
