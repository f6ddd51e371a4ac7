"""Smoke test: every ``examples/*.py`` runs to completion and prints something.

Parametrised over the glob, so examples added later are covered without touching this file. Each script runs
as its own process with this interpreter, from the repository root, with a 120 s timeout and a non-interactive
Matplotlib backend. A script that needs data which may be absent (``../shared/data``) must say so on stdout and
exit 0, not fail.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
TIMEOUT = 120.0  # seconds per script


def test_there_are_examples():
    assert {"load_in_pinocchio.py", "load_in_mujoco.py", "sweep_joint_limits.py"} <= {p.name for p in EXAMPLES}


def _env() -> dict:
    return dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(script: Path, tmp_path):
    # In a folder of its own: what an example writes by default (a figure under results/) stays out of the tree.
    try:
        result = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=_env(), capture_output=True,
                                text=True, timeout=TIMEOUT, check=False)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{script.name} did not finish within {TIMEOUT:.0f} s")
    assert result.returncode == 0, (
        f"{script.name} exited with {result.returncode}\n--- stdout (tail)\n{result.stdout[-2000:]}\n"
        f"--- stderr (tail)\n{result.stderr[-4000:]}"
    )
    assert result.stdout.strip(), f"{script.name} printed nothing on stdout"


def test_track_real_depth_refuses_a_missing_urdf(tmp_path):
    """``examples/track_real_depth.py --urdf`` tracks with a hand of one's own; a file that is not there is one
    line on stderr and exit 2, before any data is read."""
    result = subprocess.run([sys.executable, str(ROOT / "examples" / "track_real_depth.py"), "--urdf",
                             str(tmp_path / "none.urdf")], cwd=ROOT, env=_env(), capture_output=True, text=True,
                            timeout=TIMEOUT, check=False)
    assert result.returncode == 2 and "no such URDF file" in result.stderr, result.stderr
