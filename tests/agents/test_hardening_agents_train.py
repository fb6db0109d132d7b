"""agents.train and agents.train_egos against careless and hostile use (issue 26).

Every run here is tiny (highway-fast-v0, 30-60 steps, one evaluation episode). One run is trained
with the documented command, as a subprocess, and copied for each test that tampers with it; the
entry points are run the way users run them, as ``python -m ...`` subprocesses.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tiny_models import AGENTS_TRAIN_ENV as ENV
from tiny_models import agents_train_argv as argv

from transfusor_agents import policy_io
from transfusor_agents import resume as resume_module
from transfusor_agents import train as agents_train
from transfusor_agents.train import (
    BEST_JSON,
    EVALUATIONS,
    REPLAY_BUFFER,
    RESUME,
    STATE_JSON,
    STATE_WEIGHTS,
    TRAINING_EPISODES,
    parse_policy_kwargs,
)
from transfusor_agents.train_egos import SETUPS
from transfusor_agents.train_egos import main as train_egos_main
from transfusor_agents.train_options import TrainOptions
from transfusor_env.files import run_folder_lock

ROOT = Path(__file__).resolve().parents[2]


def run_module(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``python -m module args`` as a user runs it, from a folder outside the checkout."""
    environment = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    }
    return subprocess.run(
        [sys.executable, "-m", module, *args], cwd=cwd, env=environment, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder, by relative path."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """The issue's RUN, trained by the documented command as a subprocess."""
    scratch = tmp_path_factory.mktemp("scratch")
    result = run_module("transfusor_agents.train", *argv(scratch / "RUN"), cwd=scratch)
    assert result.returncode == 0, result.stderr
    assert "policy written to" in result.stdout and "Traceback" not in result.stderr
    return scratch / "RUN"


@pytest.fixture
def run(finished_run, tmp_path) -> Path:
    """A copy of the finished run to tamper with."""
    return Path(shutil.copytree(finished_run, tmp_path / "RUN"))


# --- 1: --overwrite validates first, then moves the old run aside whole -----------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra, message",
    [
        (
            ["--env-config", '{"transfusor": {"share": 2}}'],
            r'config\["transfusor"\]\["share"\] must be in \[0, 1\]',
        ),
        (["--env-config", '{"observation": {"type": "Nope"}}'], r"--env-config: .*Unknown observation type"),
        (["--seed", "-1"], r"--seed\) must be an integer in 0\.\.2147483647, got -1"),
    ],
)
def test_overwrite_with_a_bad_argument_keeps_the_old_run(run, capsys, extra, message):
    before = snapshot(run)
    env = "TransfusorHighwayFast-v0" if "share" in extra[-1] else ENV
    assert agents_train.main(argv(run, "--overwrite", *extra, timesteps=40, env=env)) == 2
    assert re.search(message, capsys.readouterr().err)
    assert snapshot(run) == before
    assert not list(run.parent.glob("RUN.replaced-*"))


@pytest.mark.slow
def test_overwrite_with_bad_hyperparameters_keeps_the_old_run(run):
    before = snapshot(run)
    with pytest.raises(ValueError, match=r"dqn.yml with the hyper-parameters given: dqn buffer_size must be"):
        agents_train.train(TrainOptions(env_id=ENV, out=run, timesteps=40, overwrite=True,
                                        hyperparameters={"buffer_size": 10**12}))  # fmt: skip
    with pytest.raises(ValueError, match=r"dqn does not accept these hyper-parameters \(TypeError"):
        agents_train.train(TrainOptions(env_id=ENV, out=run, timesteps=40, overwrite=True,
                                        hyperparameters={"no_such_option": 1}))  # fmt: skip
    assert snapshot(run) == before


@pytest.mark.slow
def test_overwrite_moves_the_old_run_aside_whole(run, capsys):
    before = snapshot(run)
    assert agents_train.main(argv(run, "--overwrite", "--seed", "1")) == 0
    assert f"moved to {run.parent / 'RUN.replaced-1'}" in capsys.readouterr().err
    assert snapshot(run.parent / "RUN.replaced-1") == before  # the old run, whole and readable
    assert json.loads((run / "policy.json").read_text())["training"]["seed"] == 1
    assert (run / RESUME / STATE_JSON).read_bytes() != before[f"{RESUME}/{STATE_JSON}"]


# --- 2: a resumed run meets new episodes -----------------------------------------------------------------


def episode_rows(folder: Path) -> list[list[str]]:
    return [line.split(",") for line in (folder / TRAINING_EPISODES).read_text().splitlines()[1:]]


@pytest.mark.slow
def test_a_resumed_run_meets_new_episodes(run):
    first = episode_rows(run)
    # As documented: python -m agents.train ... --resume --timesteps 60 --out RUN
    result = run_module("transfusor_agents.train", *argv(run, "--resume", timesteps=60), cwd=run.parent)
    assert result.returncode == 0, result.stderr
    rows = episode_rows(run)
    assert rows[: len(first)] == first  # the rows up to the resume state are kept
    resumed = [row[1:] for row in rows[len(first) :]]
    assert resumed, "the resumed run finished no episode"
    # The SB3 constructor used to reseed the env with the run's seed: the first episode came back.
    assert resumed[0] != first[0][1:]
    assert all(row not in [old[1:] for old in first] for row in resumed)


@pytest.mark.slow
def test_a_resumed_model_is_reseeded_past_the_steps_taken(run, monkeypatch):
    seeds = []
    real = agents_train.BaseAlgorithm.set_random_seed

    def record(self, seed=None):
        seeds.append(seed)
        real(self, seed)

    monkeypatch.setattr(agents_train.BaseAlgorithm, "set_random_seed", record)
    agents_train.train(TrainOptions(env_id=ENV, out=run, timesteps=40, eval_freq=30, eval_episodes=1,
                                    progress_bar=False, tensorboard=False, resume=True,
                                    checkpoint_freq=10))  # fmt: skip
    assert seeds[-1] == 30  # seed 0 + the 30 steps the resume state had taken


# --- 9 and 26: weights that are not sane are refused before anything is written -----------------------


@pytest.mark.slow
@pytest.mark.parametrize("value", [float("nan"), 1e30])
def test_resume_from_weights_that_are_not_sane_writes_nothing(run, capsys, value):
    tensors = load_file(run / RESUME / STATE_WEIGHTS)
    name = sorted(k for k in tensors if k.startswith("policy."))[0]
    tensors[name] = torch.full_like(tensors[name], value)
    save_file(tensors, run / RESUME / STATE_WEIGHTS)
    before = snapshot(run)
    assert agents_train.main(argv(run, "--resume", timesteps=40)) == 2
    err = capsys.readouterr().err
    assert str(run / RESUME / STATE_WEIGHTS) in err and name.removeprefix("policy.") in err
    assert ("not finite" if value != value else "beyond ±1e+06") in err
    assert snapshot(run) == before


@pytest.mark.slow
def test_load_policy_refuses_huge_weights(run):
    state = load_file(run / policy_io.WEIGHTS)
    save_file({k: torch.full_like(v, 1e30) for k, v in state.items()}, run / policy_io.WEIGHTS)
    with pytest.raises(ValueError, match=r"policy.safetensors .*hold weights beyond ±1e\+06"):
        policy_io.load_policy(run, gym.make(ENV))


@pytest.mark.slow
def test_a_policy_that_is_not_finite_is_never_saved(finished_run, tmp_path):
    model = policy_io.load_policy(finished_run, gym.make(ENV))
    with torch.no_grad():
        next(model.policy.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match=r"nothing was written\): tensor\(s\) .* are not finite"):
        policy_io.save_policy(model, tmp_path / "p", "dqn", {"net_arch": [256, 256]}, {})
    assert not (tmp_path / "p").exists()


# --- 11: corrupt resume files are errors naming the file -------------------------------------------------


def _write(path: Path, text: str) -> None:
    path.write_text(text)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:1000])


def _edit_state(run: Path, edit) -> None:
    path = run / RESUME / STATE_JSON
    state = json.loads(path.read_text())
    path.write_text(json.dumps(edit(state)))


def _drop_policy_tensor(run: Path) -> None:
    tensors = load_file(run / RESUME / STATE_WEIGHTS)
    del tensors[sorted(k for k in tensors if k.startswith("policy."))[0]]
    save_file(tensors, run / RESUME / STATE_WEIGHTS)


def _move_buffer_position(run: Path) -> None:
    with np.load(run / RESUME / REPLAY_BUFFER) as saved:
        arrays = {name: saved[name] for name in saved.files}
    arrays["position"] = np.array([10**12, 0])
    np.savez(run / RESUME / REPLAY_BUFFER, **arrays)


def _bad_lr(state: dict) -> dict:
    return {**state, "param_groups": [{**state["param_groups"][0], "lr": "fast"}]}


def _garbage_row(run: Path) -> None:
    _write(run / EVALUATIONS, (run / EVALUATIONS).read_text() + "soon,1,2,3,4\n")


# Each: how the run is tampered with, and what the error says (the file's name first).
TAMPERING = {
    "truncated buffer": (
        lambda run: _truncate(run / RESUME / REPLAY_BUFFER),
        f"{REPLAY_BUFFER}: it is not a readable",
    ),
    "state a list": (
        lambda run: _write(run / RESUME / STATE_JSON, "[]"),
        f"{STATE_JSON}: it must hold a JSON",
    ),
    "state not JSON": (
        lambda run: _write(run / RESUME / STATE_JSON, "{"),
        f"{STATE_JSON} is not valid JSON",
    ),
    "no num_timesteps": (
        lambda run: _edit_state(run, lambda s: {k: v for k, v in s.items() if k != "num_timesteps"}),
        f"{STATE_JSON}: it lacks num_timesteps",
    ),
    "num_timesteps text": (
        lambda run: _edit_state(run, lambda s: {**s, "num_timesteps": "30"}),
        f"{STATE_JSON}: num_timesteps must be an integer",
    ),
    "param_groups empty": (
        lambda run: _edit_state(run, lambda s: {**s, "param_groups": []}),
        f"{STATE_JSON}: param_groups has 0 groups",
    ),
    "param_groups bad lr": (
        lambda run: _edit_state(run, _bad_lr),
        f"{STATE_JSON}: param_groups[0].lr is 'fast'",
    ),
    "policy tensor missing": (_drop_policy_tensor, f"{STATE_WEIGHTS}: the weights do not fit the policy"),
    "state weights truncated": (
        lambda run: _truncate(run / RESUME / STATE_WEIGHTS),
        f"{STATE_WEIGHTS}: it is not a readable",
    ),
    "buffer position 1e12": (_move_buffer_position, f"{REPLAY_BUFFER}: position"),
    "best.json garbage": (lambda run: _write(run / BEST_JSON, "{nope"), f"{BEST_JSON} is not valid JSON"),
    "best.json a list": (lambda run: _write(run / BEST_JSON, "[1]"), f"{BEST_JSON} must hold"),
    "CSV garbage row": (_garbage_row, f"{EVALUATIONS} line 3 is not a row"),
    "CSV another header": (
        lambda run: _write(run / TRAINING_EPISODES, "a,b\n1,2\n"),
        f"{TRAINING_EPISODES} does not start",
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(TAMPERING))
def test_a_corrupt_resume_file_is_an_error_naming_it(run, capsys, case):
    tamper, message = TAMPERING[case]
    tamper(run)
    before = snapshot(run)
    assert agents_train.main(argv(run, "--resume", timesteps=40)) == 2
    err = capsys.readouterr().err
    assert err.startswith("agents.train: error: ") and message in err, err
    assert snapshot(run) == before


# --- 13: a bad env config with K workers is one clear error from the main process ------------------------


@pytest.mark.slow
def test_n_envs_2_with_a_bad_env_config_is_one_clear_error(tmp_path):
    result = run_module(
        "transfusor_agents.train", "--env", "TransfusorHighwayFast-v0", "--n-envs", "2", "--timesteps", "10",
        "--env-config", '{"transfusor": {"share": 2}}', "--out", "p", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 2
    assert 'config["transfusor"]["share"] must be in [0, 1]' in result.stderr
    assert "Traceback" not in result.stderr and "ConnectionResetError" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "p").exists()


# --- 14: one writer per run folder; a run named twice is refused -----------------------------------------


@pytest.mark.slow
def test_train_egos_refuses_a_seed_or_setup_named_twice(tmp_path):
    result = run_module(
        "transfusor_agents.train_egos", "--setup", "highway", "--seeds", "0", "0", "--timesteps", "30",
        "--jobs", "2",
        "--eval-episodes", "1", "--out", "egos", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 2 and "--seeds names 0 more than once" in result.stderr
    assert train_egos_main(["--setup", "highway", "--setup", "highway", "--out", str(tmp_path)]) == 2
    assert not (tmp_path / "egos").exists()


@pytest.mark.slow
def test_a_run_folder_being_written_is_refused(run, capsys):
    before = snapshot(run)
    with run_folder_lock(run):
        assert agents_train.main(argv(run, "--resume", timesteps=40)) == 2
        assert "is being written by another process" in capsys.readouterr().err
        assert agents_train.main(argv(run, "--overwrite")) == 2
    assert snapshot(run) == before and not list(run.parent.glob("RUN.replaced-*"))


@pytest.mark.slow
def test_train_egos_reports_a_busy_run_and_trains_the_others(tmp_path, capsys):
    with run_folder_lock(tmp_path / "highway_seed0"):
        code = train_egos_main(["--setup", "highway", "--seeds", "0", "--timesteps", "30", "--jobs", "1",
                                "--eval-episodes", "1", "--out", str(tmp_path)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "error in ('highway', 0)" in err and "being written by another process" in err
    assert not (tmp_path / "highway_seed0" / "policy.json").exists()


# --- 18 for agents: a resume that changes hyper-parameters says which it keeps ---------------------------


@pytest.mark.slow
def test_a_resume_keeps_its_hyperparameters_and_says_which(run, capsys):
    agents_train.train(TrainOptions(env_id=ENV, out=run, timesteps=40, eval_freq=30, eval_episodes=1,
                                    progress_bar=False, tensorboard=False, resume=True, checkpoint_freq=10,
                                    hyperparameters={"learning_rate": 1e-3}))  # fmt: skip
    err = capsys.readouterr().err
    assert (
        "note: resuming with the hyper-parameters of" in err and "learning_rate 0.0005 (asked 0.001)" in err
    )
    training = json.loads((run / "policy.json").read_text())["training"]
    assert training["hyperparameters"]["learning_rate"] == 5e-4 and training["resumed"]


# --- 24: counts out of range name their option and the valid range --------------------------------------


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seed", "-1"], "seed (--seed) must be an integer in 0..2147483647, got -1"),
        (["--n-envs", "0"], "n_envs (--n-envs) must be an integer in 1..64, got 0"),
        (["--n-envs", "100000"], "n_envs (--n-envs) must be an integer in 1..64"),
        (["--eval-episodes", "0"], "eval_episodes (--eval-episodes) must be an integer in 1..10000"),
        (["--checkpoint-freq", "-5"], "checkpoint_freq (--checkpoint-freq) must be an integer in 1.."),
    ],
)
def test_counts_out_of_range_name_the_option(tmp_path, capsys, extra, message):
    assert agents_train.main(argv(tmp_path / "p", *extra)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seeds", "-1"], "--seeds must be an integer in 0..2147483647, got -1"),
        (["--jobs", "0"], "--jobs must be an integer in 1..64, got 0"),
        (["--timesteps", "10000000000"], "--timesteps must be an integer in 1..1000000000"),
    ],
)
def test_train_egos_counts_out_of_range_name_the_option(tmp_path, capsys, extra, message):
    assert train_egos_main(["--out", str(tmp_path / "egos"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "egos").exists()


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert agents_train.main(argv(tmp_path / "f")) == 2
    assert "--out" in capsys.readouterr().err and (tmp_path / "f").read_text() == "x"


# --- 17: a failed write is reported, and leaves logs and checkpoints consistent --------------------------


@pytest.mark.slow
@pytest.mark.parametrize("error", [SafetensorError("I/O error: No space left on device (os error 28)"),
                                   OSError(28, "No space left on device")])  # fmt: skip
def test_a_failed_write_is_reported_and_the_run_resumes(tmp_path, capsys, monkeypatch, error):
    real, states = resume_module.save_file, []

    def failing(tensors, path, metadata=None):
        states.extend([path] if Path(path).name.startswith(f".{Path(STATE_WEIGHTS).stem}-") else [])
        if len(states) == 2:  # the resume state at step 10 is written, the one at step 20 fails half-way
            Path(path).write_bytes(b"\0" * 10)
            raise error
        return real(tensors, path, metadata=metadata)

    out = tmp_path / "RUN"
    monkeypatch.setattr(resume_module, "save_file", failing)
    code = agents_train.main(argv(out, "--eval-freq", "10"))
    err = capsys.readouterr().err
    assert code == 1 and "could not write the run in" in err and "resume state at step 10" in err
    assert json.loads((out / RESUME / STATE_JSON).read_text())["num_timesteps"] == 10
    assert not list(out.rglob(".*.tmp*")) and not (out / "policy.json").exists()
    # An interrupted append leaves a row without its newline: the resumed run drops it.
    with (out / TRAINING_EPISODES).open("a") as handle:
        handle.write("4")
    monkeypatch.setattr(resume_module, "save_file", real)
    assert agents_train.main(argv(out, "--resume", "--eval-freq", "10")) == 0
    steps = [int(row[0]) for row in episode_rows(out)]
    assert steps == sorted(steps) and 4 not in steps
    evaluated = [int(line.split(",")[0]) for line in (out / EVALUATIONS).read_text().splitlines()[1:]]
    assert evaluated == [10, 20, 30]  # each once: the 20 logged before the failed save was dropped, redone
    assert json.loads((out / "policy.json").read_text())["training"]["timesteps"] == 30


# --- the entry points as users run them ------------------------------------------------------------------


@pytest.mark.slow
def test_train_egos_runs_as_documented(tmp_path):
    result = run_module(
        "transfusor_agents.train_egos", "--setup", "highway", "--seeds", "0", "--timesteps", "30",
        "--jobs", "1",
        "--eval-episodes", "1", "--out", "egos", cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "egos/highway_seed0: trained to 30 steps" in result.stdout
    assert (tmp_path / "egos" / "highway_seed0" / "policy.json").is_file()
    env_id, config = SETUPS["highway"]
    assert policy_io.load_policy(tmp_path / "egos" / "highway_seed0", gym.make(env_id, config=config)).policy


# --- a kill -9 at any moment leaves the previous results readable and the run resumable ------------------


@pytest.mark.slow
@pytest.mark.parametrize("point", range(2))
def test_a_kill_at_a_random_moment_leaves_a_resumable_run(tmp_path, point):
    import random
    import time

    delay = random.Random(point).uniform(0.0, 2.0)  # after the first resume state: mid-training or saving
    out = tmp_path / "RUN"
    args = [sys.executable, "-m", "transfusor_agents.train", *argv(out, "--eval-freq", "20", timesteps=60)]
    environment = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(args, cwd=tmp_path, env=environment, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 120
    while (
        process.poll() is None and not (out / RESUME / STATE_JSON).is_file() and time.monotonic() < deadline
    ):
        time.sleep(0.05)
    time.sleep(delay)
    process.kill()
    process.wait()
    for name in (TRAINING_EPISODES, EVALUATIONS):  # the learning curves stay readable CSV
        assert not (out / name).is_file() or (out / name).read_text().startswith("timesteps,")
    if (out / "policy.json").is_file():
        policy_io.load_policy(out, gym.make(ENV))
    done = agents_train.read_training_state(out / RESUME)["num_timesteps"]
    if done < 60:
        assert agents_train.main(argv(out, "--resume", "--eval-freq", "20", timesteps=60)) == 0
    assert json.loads((out / "policy.json").read_text())["training"]["timesteps"] == 60
    steps = [int(row[0]) for row in episode_rows(out)]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)


# --- 23 for agents: the weights files keep the user's umask ---------------------------------------------


@pytest.mark.slow
def test_weights_files_keep_the_users_umask(finished_run):
    umask = os.umask(0)
    os.umask(umask)
    for path in (finished_run / policy_io.WEIGHTS, finished_run / "best_policy.safetensors",
                 finished_run / RESUME / STATE_WEIGHTS, finished_run / RESUME / REPLAY_BUFFER):  # fmt: skip
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path


@pytest.mark.slow
def test_a_kill_before_the_final_policy_leaves_a_run_resume_finishes(run, monkeypatch):
    """Issue 26 (kill window found by tests/agents/test_agents_train_kill.py): the periodic resume
    state is not written at the run's last step, so a kill before the final policy write leaves a state
    short of the target and the same ``--resume`` finishes the run instead of refusing it."""

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stands for SIGKILL just before the final policy is written

    longer = argv(run, "--resume", timesteps=40)
    with monkeypatch.context() as patch:
        patch.setattr(agents_train, "save_policy", killed)
        with pytest.raises(KeyboardInterrupt):
            agents_train.main(longer)
    state = json.loads((run / "resume" / "state.json").read_text())
    assert state["num_timesteps"] < 40
    assert agents_train.main(longer) == 0
    assert json.loads((run / "policy.json").read_text())["training"]["timesteps"] == 40


def test_policy_kwargs_are_parsed_not_evaluated():
    assert parse_policy_kwargs("dict(net_arch=dict(pi=[256, 256], vf=[256, 256]))") == {
        "net_arch": {"pi": [256, 256], "vf": [256, 256]}
    }
    assert parse_policy_kwargs("dict(net_arch=[64, 64])") == {"net_arch": [64, 64]}
    for escape in (
        "dict(x=().__class__.__base__.__subclasses__())",
        "dict(x=[c for c in ().__class__.__base__.__subclasses__()])",
        "dict(**{'a': 1})",
        "dict(x=__import__('os').getcwd())",
    ):
        with pytest.raises(ValueError, match="policy_kwargs"):
            parse_policy_kwargs(escape)
