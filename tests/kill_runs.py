"""kill -9 at random moments of an entry point run as users run it (issue 26): the helpers.

Each entry point runs as a subprocess of its documented command and is killed with SIGKILL after
a few seeded random delays. After every kill the previous results must still be readable and the
run must go on to completion: ``--resume`` where there is a state to resume from, a plain rerun
where the kill came before the first one.
"""

from __future__ import annotations

import contextlib
import csv
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent


RANDOM = random.Random(26)  # the kill delays: fixed, so that a failure reproduces (roughly: timing varies)


def _environment() -> dict:
    return {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "OMP_NUM_THREADS": "1"}


def run(argv: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    """A command to completion; its output kept for the assertion messages."""
    return subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=_environment())


def run_killed(argv: list[str], cwd: Path, delay: float) -> bool:
    """Start a command and SIGKILL it after ``delay`` seconds; whether it was still running then.

    The main process is killed as a user's ``kill -9 PID`` kills it; what it started (a process
    pool's workers) is cleaned up afterwards with its process group.
    """
    process = subprocess.Popen(
        argv,
        cwd=cwd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=_environment(),
        start_new_session=True,
    )
    try:
        process.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        return True
    finally:
        time.sleep(0.2)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)


def delays(n: int, whole: float) -> list[float]:
    """``n`` seeded kill delays between a quarter of ``whole`` (a full run's seconds) and nearly all of it.

    Scaled by a run measured on this machine, so that on a loaded one the kills still fall
    during the work, not all during the imports.
    """
    return [round(RANDOM.uniform(0.25, 0.95) * whole, 2) for _ in range(n)]


def timed(argv: list[str], cwd: Path) -> float:
    """Run a command to completion (it must succeed); its wall time in seconds."""
    started = time.perf_counter()
    done = run(argv, cwd)
    assert done.returncode == 0, done.stderr[-2000:]
    return time.perf_counter() - started


def csv_rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows and all(rows), f"{path}: empty or holds a blank line"
    width = len(rows[0])
    assert all(len(row) == width for row in rows), f"{path}: a row was cut short"
    return rows
