"""``python -m agents.train`` killed at random moments: every file it left is readable (JSON parses,
weights load, the CSV logs are whole) and ``--resume`` completes the run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from kill_runs import csv_rows, delays, run, run_killed, timed
from tiny_models import agents_train_argv

pytestmark = pytest.mark.slow

AGENTS = [sys.executable, "-m", "transfusor_agents.train"]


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
            rows = csv_rows(out / name)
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
    whole = timed([*AGENTS, *agents_train_argv(tmp_path / "A", timesteps=60)], tmp_path)
    assert check_agents_run_readable(tmp_path / "A") == 60
    # A fresh run killed: what it wrote is readable, and it resumes (or, killed before its first
    # resume state, starts afresh) to completion.
    out = tmp_path / "B"
    fresh = [*AGENTS, *agents_train_argv(out, timesteps=60)]
    for delay in delays(1, whole):
        run_killed(fresh, tmp_path, delay)
        check_agents_run_readable(out)
    finished = run([*fresh, "--resume"] if (out / "resume" / "state.json").exists() else fresh, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_agents_run_readable(out) == 60
    # Re-launched once more (a job scheduler's retry): nothing to train, nothing rewritten, exit 0.
    policy = (out / "policy.safetensors").read_bytes()
    again = run([*fresh, "--resume"], tmp_path)
    assert again.returncode == 0 and "nothing to train" in again.stderr, again.stderr[-2000:]
    assert (out / "policy.safetensors").read_bytes() == policy
    # A finished run extended and killed keeps its policy readable, then resumes to the new target.
    longer = [*AGENTS, *agents_train_argv(tmp_path / "A", "--resume", timesteps=90)]
    for delay in delays(2, whole):
        run_killed(longer, tmp_path, delay)
        assert check_agents_run_readable(tmp_path / "A") >= 60 and (tmp_path / "A" / "policy.json").is_file()
    finished = run(longer, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_agents_run_readable(tmp_path / "A") == 90
