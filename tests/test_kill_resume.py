"""kill -9 at random moments of ``agents.train``, ``transfusor train`` and the stress test (issue 26).

Each entry point runs as users run it, a subprocess of its documented command, and is killed with
SIGKILL after a few seeded random delays. After every kill the previous results must still be
readable (every JSON parses, every weights file loads, the CSV logs are whole and agree with the
resume state) and the run must go on to completion: ``--resume`` where there is a state to resume
from, a plain rerun where the kill came before the first one.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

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


def _csv_rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows and all(rows), f"{path}: empty or holds a blank line"
    width = len(rows[0])
    assert all(len(row) == width for row in rows), f"{path}: a row was cut short"
    return rows


# --- python -m agents.train -------------------------------------------------------------------------

AGENTS = [
    sys.executable,
    "-m",
    "transfusor_agents.train",
    "--env",
    "highway-fast-v0",
    "--eval-freq",
    "30",
    "--eval-episodes",
    "1",
    "--checkpoint-freq",
    "10",
    "--no-progress",
]


def check_agents_run_readable(out: Path) -> int:
    """Everything a killed agents.train left is readable; the steps its resume state holds (0: none)."""
    from safetensors.numpy import load_file

    done = 0
    resume = out / "resume"
    if (resume / "state.json").exists():
        state = json.loads((resume / "state.json").read_text())
        done = int(state["num_timesteps"])
        load_file(resume / "state.safetensors")
        if (resume / "replay_buffer.npz").exists():
            with np.load(resume / "replay_buffer.npz", allow_pickle=False) as buffer:
                assert "position" in buffer.files
    for name in ("training_episodes.csv", "evaluations.csv"):
        if (out / name).exists():
            rows = _csv_rows(out / name)
            steps = [int(row[0]) for row in rows[1:]]
            assert steps == sorted(steps), f"{name}: timesteps go back ({steps})"
    if (out / "best.json").exists():
        json.loads((out / "best.json").read_text())
        load_file(out / "best_policy.safetensors")
    if (out / "policy.json").exists():
        json.loads((out / "policy.json").read_text())
        weights = load_file(out / "policy.safetensors")
        assert all(np.isfinite(w).all() for w in weights.values())
    return done


def test_agents_train_killed_anywhere_stays_readable_and_resumes(tmp_path):
    whole = timed([*AGENTS, "--timesteps", "60", "--out", str(tmp_path / "A")], tmp_path)
    assert check_agents_run_readable(tmp_path / "A") == 60
    # A fresh run killed: what it wrote is readable, and it resumes (or, killed before its first
    # resume state, starts afresh) to completion.
    out = tmp_path / "B"
    fresh = [*AGENTS, "--timesteps", "60", "--out", str(out)]
    for delay in delays(1, whole):
        run_killed(fresh, tmp_path, delay)
        check_agents_run_readable(out)
    finished = run([*fresh, "--resume"] if (out / "resume" / "state.json").exists() else fresh, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_agents_run_readable(out) == 60
    # A finished run extended and killed keeps its policy readable, then resumes to the new target.
    longer = [*AGENTS, "--timesteps", "90", "--resume", "--out", str(tmp_path / "A")]
    for delay in delays(2, whole):
        run_killed(longer, tmp_path, delay)
        assert check_agents_run_readable(tmp_path / "A") >= 60 and (tmp_path / "A" / "policy.json").is_file()
    finished = run(longer, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_agents_run_readable(tmp_path / "A") == 90


# --- transfusor train -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lane_changes(tmp_path_factory) -> Path:
    """``transfusor synth --recordings 1`` then ``transfusor extract``: about 126 lane changes."""
    folder = tmp_path_factory.mktemp("data")
    for argv in (
        ["synth", "--out", "REC", "--recordings", "1"],
        ["extract", "--highd", "REC", "--out", "lc.npz"],
    ):
        done = run([str(BIN / "transfusor"), *argv], folder)
        assert done.returncode == 0, done.stderr
    return folder / "lc.npz"


def check_transfusor_run_readable(out: Path) -> int:
    """The checkpoint a killed ``transfusor train`` left loads and agrees with its state; its epoch."""
    from transfusor_env.generation.checkpoint_files import load_numpy_checkpoint
    from transfusor_env.generation.sampler import TrajectorySampler

    config = json.loads((out / "config.json").read_text())
    state = json.loads((out / "training_state.json").read_text())
    # config.json and training_state.json (and model.safetensors) are renamed into place one after
    # the other: a kill between two renames must not leave a group of two epochs.
    mixed = f"config.json is epoch {config['training']['epochs']}, training_state.json epoch {state['epoch']}"
    try:
        checkpoint = load_numpy_checkpoint(out)
    except ValueError as error:
        raise AssertionError(f"the checkpoint a kill left does not load ({mixed}): {error}") from None
    assert state["epoch"] == config["training"]["epochs"], (
        f"the checkpoint and its training state disagree: {mixed}"
    )
    positions = TrajectorySampler(checkpoint).sample("car-left-normal", n=2, seed=0, steps=2)
    assert np.isfinite(positions).all()
    rows = _csv_rows(out / "loss.csv")
    epochs = [int(row[0]) for row in rows[1:]]
    assert epochs == list(range(1, len(epochs) + 1)), f"loss.csv epochs {epochs}"
    assert len(epochs) >= state["epoch"], "loss.csv lacks epochs the checkpoint has"
    return int(state["epoch"])


def test_transfusor_train_killed_anywhere_stays_readable_and_resumes(lane_changes, tmp_path):
    from tiny_models import TINY

    from transfusor_env.generation.train import TrainOptions, train

    out = tmp_path / "TR"
    # A tiny model (as the tests train them), one epoch; `transfusor train --resume` keeps its options
    # (a checkpoint every epoch: most kills fall between a checkpoint's files or inside one).
    options = TrainOptions(epochs=1, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
    train(lane_changes, out, options, progress=False, command="test")
    command = [
        str(BIN / "transfusor"),
        "train",
        "--data",
        str(lane_changes),
        "--out",
        str(out),
        "--resume",
        "--no-progress",
        "--epochs",
    ]
    whole = timed([*command, "40"], tmp_path)
    epochs = [check_transfusor_run_readable(out)]
    assert epochs == [40]
    for delay in delays(2, whole):
        run_killed([*command, "80"], tmp_path, delay)
        epochs.append(check_transfusor_run_readable(out))
    assert epochs == sorted(epochs), f"a kill lost epochs already checkpointed: {epochs}"
    finished = run([*command, "80"], tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_transfusor_run_readable(out) == 80


# --- python -m agents.stress_test -------------------------------------------------------------------

STRESS = [
    sys.executable,
    "-m",
    "transfusor_agents.stress_test",
    "--policy",
    "idm",
    "--labels",
    "car-left-normal",
    "--gaps",
    "20",
    "--relative-speeds",
    "-5",
    "--workers",
    "1",
    "--no-progress",
]


def readable_stress_tests(out: Path) -> list[dict]:
    """Every stress test document in ``out`` and in the copies moved aside beside it; each must parse."""
    documents = []
    for folder in [out, *sorted(out.parent.glob(f"{out.name}.replaced-*"))]:
        path = folder / "stress_test.json"
        if path.exists():
            document = json.loads(path.read_text())
            assert "policies" in document and "idm" in document["policies"], path
            for name in document["policies"]:
                json.loads((folder / name / "stress_test.json").read_text())
            documents.append(document)
    return documents


def _supports_resume() -> bool:
    import inspect

    from transfusor_agents import stress_test

    return '"--resume"' in inspect.getsource(stress_test.main)


def test_stress_test_killed_anywhere_keeps_the_previous_results_and_reruns(tmp_path):
    out = tmp_path / "S"
    whole = timed([*STRESS, "--episodes", "1", "--out", str(out)], tmp_path)
    assert readable_stress_tests(out)
    # The stress test keeps no resume state (a --resume is used if it gets one): a rerun goes on.
    again = [*STRESS, "--episodes", "2", "--out", str(out), *(["--resume"] if _supports_resume() else [])]
    for delay in delays(2, 1.5 * whole):
        run_killed(again, tmp_path, delay)
        documents = readable_stress_tests(out)
        assert documents, "a kill left no readable stress test: the previous results are lost"
    finished = run(again, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert readable_stress_tests(out)[0]["grid"]["episodes_per_cell"] == 2
