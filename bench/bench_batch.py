"""Throughput of ``handpose batch`` with 1 and 2 worker processes against ``handpose track`` run in a loop.

The same synthetic sequences (default 8 of 40 frames at 6 mm: fold, fold-turn and wave in turn) are tracked three
ways, each a whole command in its own process, timed from start to exit: ``handpose track`` once per sequence,
one after the other (what a user does by hand); ``handpose batch --workers 1``; ``handpose batch --workers 2``.
The batch figures include the embedded Dask cluster's start and stop. The load average (``os.getloadavg``) is
printed beside the figures, because other processes on the machine share its cores; so is the CPU time of each run
(its processes' and their workers' user and system time), which depends less on them. The batch's pose files are
checked against the loop's (every array but the per-frame ``seconds``).

Run: ``.venv/bin/python bench/bench_batch.py [--sequences 8] [--frames 40] [--workers 1 2] [--repeats 1]``.
Prints figures; asserts nothing (speed is measured here, never in a unit test).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from handkin.synth import make_synthetic_sequence

KINDS = ("fold", "fold-turn", "wave")


def handpose() -> list[str]:
    """The ``handpose`` console script of this interpreter's environment (or ``python -m estimation.cli``)."""
    script = Path(sys.executable).parent / "handpose"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "estimation.cli"]


def children_cpu() -> float:
    """CPU seconds (user + system) of every child process ended so far, and of theirs (Dask's workers)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(argvs: list[list[str]]) -> tuple[float, float]:
    """Run commands one after the other, each to its end; their wall time and CPU time, seconds. A failing
    command stops the benchmark."""
    t0, c0 = time.perf_counter(), children_cpu()
    for argv in argvs:
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0, children_cpu() - c0


def same_poses(a: Path, b: Path) -> bool:
    with np.load(a) as x, np.load(b) as y:
        return sorted(x.files) == sorted(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files
                                                          if k != "seconds")


def load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, default=8, help="how many sequences (default 8)")
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence (default 40)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="batch sizes to time (default 1 2)")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each, interleaved; the median is shown")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="handkin-bench-batch-") as tmp:
        root = Path(tmp)
        folders = [make_synthetic_sequence(KINDS[k % len(KINDS)], root / f"seq{k}", frames=args.frames,
                                           voxel_size=0.006) for k in range(args.sequences)]
        frames = args.sequences * args.frames
        print(f"{args.sequences} sequences of {args.frames} frames at 6 mm ({frames} frames); {os.cpu_count()} cores; "
              f"load average before: {load()}")
        times: dict[str, list[tuple[float, float]]] = {"loop": [], **{f"batch {n}": [] for n in args.workers}}
        for repeat in range(args.repeats):
            loop_out = root / f"loop{repeat}"
            loop_out.mkdir()
            times["loop"].append(timed([[*handpose(), "track", str(f), "--out", str(loop_out / f"{f.name}.npz"),
                                         "--quiet"] for f in folders]))
            for n in args.workers:
                out = root / f"batch{n}-{repeat}"  # a fresh folder: nothing to skip
                times[f"batch {n}"].append(timed([[*handpose(), "batch", *map(str, folders), "--out", str(out),
                                                   "--workers", str(n), "--quiet"]]))
                same = all(same_poses(out / f"{f.name}.npz", loop_out / f"{f.name}.npz") for f in folders)
                if not same:
                    print(f"batch {n}: pose files differ from handpose track's", file=sys.stderr)
                    return 1
        loop = statistics.median(wall for wall, _ in times["loop"])
        print(f"{'run':34s} {'seconds':>8s} {'seq/min':>8s} {'frames/s':>9s} {'vs loop':>8s} {'CPU s':>7s}")
        for label, values in times.items():
            seconds, cpu = statistics.median(w for w, _ in values), statistics.median(c for _, c in values)
            name = ("handpose track, in a loop" if label == "loop"
                    else f"handpose batch --workers {label.split()[1]}")
            print(f"{name:34s} {seconds:8.1f} {60 * args.sequences / seconds:8.1f} {frames / seconds:9.1f} "
                  f"{loop / seconds:7.2f}x {cpu:7.1f}")
        print(f"pose files of the batches equal to handpose track's (but the per-frame seconds): yes; "
              f"load average after: {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
