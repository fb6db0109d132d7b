"""Property-based fuzzing of ``agents.train --resume`` on tampered resume states: exit 2 naming
the file, or a sane policy."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from fuzzing import SMALL, apply_tampering, tampered_state
from hypothesis import event, given, settings
from hypothesis import strategies as st
from tiny_models import agents_train_argv

import transfusor_env  # noqa: F401  (registers the environments)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def agents_run(tmp_path_factory):
    """RUN: a finished 30-step agents.train run (resume state, CSVs, best policy)."""
    from transfusor_agents import train as agents_train

    out = tmp_path_factory.mktemp("agents") / "RUN"
    argv = agents_train_argv(out)
    assert agents_train.main(argv) == 0
    return out


AGENTS_STATE_KEYS = [
    "num_timesteps",
    "n_updates",
    "episode_num",
    "n_calls",
    "param_groups",
    "seed",
    "algo",
    "env_id",
    "timesteps",
    "wall_time_s",
    "hyperparameters",
    "n_envs",
]


@settings(SMALL, max_examples=12)
@given(change=tampered_state(AGENTS_STATE_KEYS), seed=st.integers(0, 2))
def test_agents_train_resume_states_give_a_named_error_or_resume(
    agents_run, change, seed, tmp_path_factory, capsys
):
    """``python -m agents.train --resume`` on a tampered state: exit 2 naming the file, or a sane policy."""
    from safetensors.numpy import load_file

    from transfusor_agents import train as agents_train

    run = tmp_path_factory.mktemp("resume") / "RUN"
    shutil.copytree(agents_run, run)
    resume = run / "resume"
    files = [resume / "state.safetensors", resume / "replay_buffer.npz", resume / "state.json"]
    apply_tampering(*change, resume / "state.json", files, seed)
    before = (run / "policy.safetensors").read_bytes()
    argv = agents_train_argv(run, "--resume", timesteps=32)
    capsys.readouterr()
    rc = agents_train.main(argv)
    err = capsys.readouterr().err
    if rc == 2:
        event(f"{change[0]}: named error")
        assert "Traceback" not in err and any(
            name in err for name in ("state.json", "state.safetensors", "replay_buffer.npz", str(resume))
        ), err
        assert (run / "policy.safetensors").read_bytes() == before, "a refused resume rewrote the policy"
        return
    event(f"{change[0]}: resumed")
    assert rc == 0, (change, rc, err)
    weights = load_file(run / "policy.safetensors")
    assert all(np.isfinite(w).all() and np.abs(w).max() < 1e6 for w in weights.values())
