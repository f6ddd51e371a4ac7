"""Run every benchmark (``make bench``) and write what each prints to ``docs/benchmarks-latest.md``.

The jobs are the commands behind the tables of ``docs/benchmarks.md`` (``handpose bench`` at 6 mm and 2.5 mm, its
stress variants, ``handpose demo``) and every ``bench/bench_*.py`` script (those not listed in :data:`JOBS` run
with their defaults). Each runs in its own process; its standard output is captured and written, with the date,
the machine (platform, CPU model, cores, Python) and the commit (``git rev-parse --short HEAD``, ``-dirty`` when
tracked files have uncommitted changes), to one generated Markdown file, atomically. The hand-written
``docs/benchmarks.md`` is never touched: the generated file stands beside it.

Run: ``.venv/bin/python bench/run_all.py [--quick] [--only NAME ...] [--list] [--out FILE]``. ``--quick`` runs a
small version of every job (a few frames, a few repeats): it checks the plumbing, its figures mean nothing.
Exit code 0 when every job succeeded, 1 otherwise (the failures' standard error is written too).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCH = Path(__file__).resolve().parent
#: Where the generated report goes by default.
DEFAULT_OUT = ROOT / "docs" / "benchmarks-latest.md"
#: Stands for a temporary folder in a job's command (``handpose demo --out``).
TMP = "{tmp}"


@dataclass(frozen=True)
class Job:
    """One benchmark: a ``handpose`` command or a script of ``bench/``, with its arguments."""

    name: str
    title: str
    command: tuple[str, ...]  # "handpose", ... or "bench/NAME.py", ...
    quick: tuple[str, ...] | None = None  # with --quick, the arguments that replace command[1:]

    def words(self, quick: bool) -> list[str]:
        """The program (``handpose`` or the script) and its arguments."""
        if quick and self.quick is not None:
            return [self.command[0], *self.quick]
        return list(self.command)

    def shown(self, quick: bool) -> str:
        """The command as a user would type it."""
        words = self.words(quick)
        words = ["DIR" if w == TMP else w for w in words]
        return shlex.join(words if words[0] == "handpose" else ["python", *words])


#: The benchmarks, in the order of ``docs/benchmarks.md``.
JOBS: tuple[Job, ...] = (
    Job("table1", "Table 1 at 6 mm, both methods", ("handpose", "bench", "--method", "both"),
        ("bench", "--method", "both", "--sequences", "fold", "--frames", "5")),
    Job("table1-2.5mm", "Table 1 at 2.5 mm, the default",
        ("handpose", "bench", "--method", "joint", "--voxel-size", "0.0025"),
        ("bench", "--method", "joint", "--voxel-size", "0.0025", "--sequences", "fold", "--frames", "3")),
    Job("stress", "Stress variants, 6 mm, the default",
        ("handpose", "bench", "--method", "joint", "--sequences", "wave", "--stress"),
        ("bench", "--method", "joint", "--sequences", "wave", "--stress", "--frames", "8")),
    Job("tracking", "Speed per stage", ("bench/bench_tracking.py", "--frames", "100", "--paper-frames", "20"),
        ("--frames", "3", "--paper-frames", "1")),
    Job("carving", "Shape-from-silhouette", ("bench/bench_carving.py",), ("--repeats", "2")),
    Job("calibration", "Calibrating hands that are not the model", ("bench/bench_calibration.py",), ("--quick",)),
    Job("pipeline", "The multi-camera pipeline", ("bench/bench_pipeline.py",),
        ("--frames", "3", "--voxel-sizes", "0.006", "--sequences", "wave")),
    Job("demo", "The demo", ("handpose", "demo", "--out", TMP), ("demo", "--out", TMP, "--frames", "2")),
    Job("depth", "Depth on rendered hands", ("bench/bench_depth.py", "--views", "on"),
        ("--views", "on", "--sequences", "wave", "--facings", "palm", "--step", "100")),
    Job("retarget", "Retargeting onto the Shadow and Adroit hands", ("bench/bench_retarget.py", "--jit"),
        ("--frames", "20", "--repeats", "1", "--sequences", "fist-pinch")),
    Job("batch", "Batch tracking on Dask", ("bench/bench_batch.py",), ("--sequences", "2", "--frames", "3")),
    Job("limits", "Joint limits: batched kinematics, workspace, tracking with narrowed PIPs",
        ("bench/bench_limits.py",), ("--samples", "2000", "--loop", "100", "--frames", "4", "--paper-frames", "2")),
)


def all_jobs() -> list[Job]:
    """:data:`JOBS` and, after them, any ``bench/bench_*.py`` they do not run, with its defaults."""
    jobs = list(JOBS)
    listed = {job.command[0] for job in jobs}
    for script in sorted(BENCH.glob("bench_*.py")):
        command = f"bench/{script.name}"
        if command not in listed:
            jobs.append(Job(script.stem.removeprefix("bench_"), script.stem, (command,)))
    return jobs


def _handpose() -> list[str]:
    script = Path(sys.executable).parent / "handpose"  # the console script of this interpreter's environment
    return [str(script)] if script.is_file() else [sys.executable, "-m", "estimation.cli"]


def run_job(job: Job, quick: bool) -> dict:
    """Run one job in its own process; returns its command, exit code, seconds, standard output and error."""
    words = job.words(quick)
    with tempfile.TemporaryDirectory(prefix="handkin-bench-") as tmp:
        words = [str(Path(tmp) / "out") if w == TMP else w for w in words]
        argv = _handpose() + words[1:] if words[0] == "handpose" else [sys.executable, str(ROOT / words[0]), *words[1:]]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        t0 = time.perf_counter()
        done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
        seconds = time.perf_counter() - t0
    return {"job": job, "shown": job.shown(quick), "returncode": done.returncode, "seconds": seconds,
            "stdout": done.stdout, "stderr": done.stderr}


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    except OSError:
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def commit(exclude: Path | None = None) -> str:
    """``git rev-parse --short HEAD``, ``-dirty`` when tracked files (other than ``exclude``) have changes."""
    head = _git("rev-parse", "--short", "HEAD")
    if head is None:
        return "unknown (not a git checkout)"
    pathspec = ["--", "."]
    if exclude is not None and exclude.resolve().is_relative_to(ROOT):
        pathspec.append(f":(exclude){exclude.resolve().relative_to(ROOT).as_posix()}")
    changes = _git("status", "--porcelain", "--untracked-files=no", *pathspec)
    return head + ("-dirty" if changes else "")


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), else what :mod:`platform` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> str:
    return (f"{platform.platform()}; {cpu_model()}, {os.cpu_count()} cores; "
            f"Python {platform.python_version()} ({platform.python_implementation()})")


def report(results: list[dict], *, argv: list[str], started: datetime.datetime, revision: str,
           quick: bool) -> str:
    """The generated Markdown page."""
    lines = [
        "# Benchmarks: latest run",
        "",
        f"Generated by `{shlex.join(['python', 'bench/run_all.py', *argv])}`; do not edit by hand. The reference "
        "figures, with the commit each was taken at, are in [benchmarks.md](benchmarks.md).",
        "",
        f"- date: {started:%Y-%m-%d %H:%M} UTC",
        f"- commit: {revision}",
        f"- machine: {machine()}",
        f"- jobs: {', '.join(r['job'].name for r in results)}; "
        f"{sum(r['seconds'] for r in results):.0f} s in all",
    ]
    if quick:
        lines.append("- **quick run**: each job on a few frames or repeats, to check that it runs; these figures are "
                     "not measurements to quote.")
    failed = [r["job"].name for r in results if r["returncode"] != 0]
    if failed:
        lines.append(f"- **failed**: {', '.join(failed)}")
    for r in results:
        status = "ok" if r["returncode"] == 0 else f"exit code {r['returncode']}"
        lines += ["", f"## {r['job'].name}: {r['job'].title}", "", f"`{r['shown']}`: {r['seconds']:.1f} s, {status}",
                  "", "```text", r["stdout"].rstrip("\n") or "(no output)", "```"]
        if r["returncode"] != 0:
            tail = r["stderr"].rstrip("\n").splitlines()[-30:]
            lines += ["", "Standard error (last lines):", "", "```text", *tail, "```"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    jobs = all_jobs()
    names = [job.name for job in jobs]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small version of every job (checks the plumbing)")
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=names,
                        help=f"run only these jobs ({', '.join(names)})")
    parser.add_argument("--list", action="store_true", help="print the jobs and their commands, run nothing")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the generated page (default %(default)s)")
    args = parser.parse_args(argv)
    if args.only:
        jobs = [job for job in jobs if job.name in args.only]
    if args.list:
        for job in jobs:
            print(f"{job.name:14s} {job.shown(args.quick)}")
        return 0
    if not args.out.parent.is_dir():
        parser.error(f"--out: folder {str(args.out.parent)!r} does not exist")

    from handkin.io import atomic_write

    started = datetime.datetime.now(datetime.timezone.utc)
    revision = commit(exclude=args.out)
    results = []
    for job in jobs:
        print(f"== {job.name}: {job.shown(args.quick)}", flush=True)
        result = run_job(job, args.quick)
        print(result["stdout"], end="", flush=True)
        if result["returncode"] != 0:
            print(result["stderr"], end="", file=sys.stderr, flush=True)
            print(f"== {job.name} failed (exit code {result['returncode']})", file=sys.stderr, flush=True)
        results.append(result)
    atomic_write(args.out, report(results, argv=argv, started=started, revision=revision, quick=args.quick))
    print(f"wrote {args.out}")
    return 0 if all(r["returncode"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
