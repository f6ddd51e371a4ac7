"""``handpose batch INPUTS... --out DIR``: many recordings tracked at once on Dask (:mod:`estimation.batch`).

Exit codes: 0 every input done (or done by an earlier batch); 1 some failed (their count and errors on standard
error, every one in ``DIR/summary.csv``); 2 bad usage, found before any work (a missing folder, a bad manifest).
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path


def register(sub, common) -> None:
    """Add ``batch`` to the ``handpose`` subparsers."""
    s = sub.add_parser(
        "batch", parents=[common], help="track many sequence or depth folders at once, on Dask",
        description="Track each input as one task of handpose track on Dask distributed: an embedded cluster of "
                    "one worker process per core, or a running cluster (--scheduler). Finished inputs (same files, "
                    "same options) are skipped, so a batch that was stopped resumes; DIR/summary.csv and "
                    "DIR/summary.json say what became of each input.")
    s.add_argument("inputs", nargs="+", type=Path, metavar="INPUT",
                   help="a voxel sequence folder, or a manifest (.json, .csv, or one folder a line) listing folders "
                        "with their options (init, intrinsics for depth folders, method, name, scale, side, urdf)")
    s.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the folder of the pose files (NAME.npz), their records (NAME.npz.json) and the summary")
    s.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler (e.g. tcp://host:8786; see the README); default: an embedded "
                        "cluster on this machine")
    s.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the embedded cluster (default: one per core)")
    s.set_defaults(func=cmd_batch)


def cmd_batch(args) -> int:
    from estimation.batch import BatchInputError, batch_track, describe, summary_line
    from estimation.cli import UsageError

    if args.workers is not None and args.scheduler is not None:
        raise UsageError("--workers sets the size of the embedded cluster: leave it out with --scheduler")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    bars = []  # the progress bar on a terminal, made when the first input is counted (and the total known)

    def progress(record, finished: int, total: int) -> None:
        if args.quiet:
            return
        if not sys.stderr.isatty():
            print(f"[{finished}/{total}] {describe(record)}", file=sys.stderr, flush=True)
            return
        if not bars:
            from tqdm import tqdm

            bars.append(tqdm(total=total, desc="batch", unit="input", file=sys.stderr))
        if record.status == "failed":
            bars[0].write(f"{record.input}: {record.error}", file=sys.stderr)
        bars[0].set_postfix_str(f"{record.name} {record.status}", refresh=False)
        bars[0].update(1)

    if args.verbose == 0:  # distributed logs a cluster's start and stop at INFO (set when it is imported)
        import distributed  # noqa: F401

        logging.getLogger("distributed").setLevel(logging.ERROR if args.quiet else logging.WARNING)
    t0 = time.perf_counter()
    try:
        summary = batch_track(args.inputs, args.out, scheduler=args.scheduler, workers=args.workers,
                              progress=progress)
    except BatchInputError as exc:
        raise UsageError(str(exc)) from None
    finally:
        for bar in bars:
            bar.close()
    if not args.quiet:
        print(summary_line(summary, time.perf_counter() - t0))
    failed = summary.failed
    if failed:
        print(f"handpose batch: {len(failed)} of {len(summary.records)} inputs failed (see "
              f"{summary.out / 'summary.csv'}):", file=sys.stderr)
        for record in failed:
            print(f"  {record.input}: {record.error}", file=sys.stderr)
        return 1
    return 0
