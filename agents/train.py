"""Train an SB3 ego policy on any registered environment.

    python -m agents.train --env TransfusorHighwayFast-v0 --algo dqn --timesteps 20000 \
        --n-envs 1 --seed 0 --out DIR [--resume | --overwrite]

Hyper-parameters come from ``agents/hyperparams/{algo}.yml`` (rl-zoo3's format; values from
highway-env's own SB3 examples); an env id that file does not list uses its highway-fast-v0
entry. K > 1 environments run in a SubprocVecEnv; every environment is wrapped in Monitor. The
learning curves go to ``training_episodes.csv`` (every training episode: reward, length, crash,
mean speed) and ``evaluations.csv`` (greedy episodes every --eval-freq steps); a progress bar comes
along, and TensorBoard logs when tensorboard is installed (``--tensorboard`` insists on it,
``--no-tensorboard`` turns it off). Every --checkpoint-freq steps the run writes a resume state
(weights, optimizer, counters, DQN's replay buffer: safetensors, npz and JSON, never a pickle) to
``out/resume``; ``--resume`` continues from it, to a larger --timesteps if asked, with the
hyper-parameters it was trained with (a note lists any that today's file would change). The
resumed run meets new episodes (its environments, exploration and replay sampling are reseeded
past the steps already taken), so it is not bit-identical to an uninterrupted one. The policy is
saved as safetensors + JSON (``agents.policy_io``) with how it was trained.

Nothing in ``out`` is written or replaced before the run is validated: its arguments, its
hyper-parameters, its env config (one environment is built, reset and stepped in this process,
before any SubprocVecEnv worker starts) and, to resume, every file of the resume state, the
learning curves and ``best.json``. ``--overwrite`` then moves the old folder aside whole (one
rename, to ``OUT.replaced-N``); a run holds its folder's lock while it writes. Bad input is one
line on stderr and exit status 2; a failed write (a full disk) one line and exit status 1, the
files left as they were at the last resume state.
"""

from __future__ import annotations

import argparse
import ast
import copy
import csv
import functools
import importlib
import importlib.util
import json
import math
import numbers
import os
import platform
import shlex
import sys
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from transfusor_agents.policy_io import (
    ALGORITHMS,
    check_policy_kwargs,
    check_weights,
    describe_space,
    policy_state,
    save_policy,
)
from transfusor_env.files import (
    FolderBusyError,
    atomic_write_text,
    move_aside,
    read_json,
    replace_together,
    run_folder_lock,
)
from transfusor_env.generation.checkpoint import non_finite_tensors
from transfusor_env.limits import (
    MAX_EVAL_EPISODES,
    MAX_REPLAY_TRANSITIONS,
    MAX_TRAINING_PROCESSES,
    MAX_TRAINING_SEED,
    MAX_TRAINING_TIMESTEPS,
)

HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"
FALLBACK_ENV = "highway-fast-v0"
# Keys of an rl-zoo3 entry that are not arguments of the algorithm.
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "policy_kwargs", "normalize")
TRAINING_EPISODES, EVALUATIONS = "training_episodes.csv", "evaluations.csv"
TRAINING_EPISODES_HEADER = ("timesteps", "reward", "length", "crashed", "mean_speed")
EVALUATIONS_HEADER = ("timesteps", "mean_reward", "crash_rate", "mean_speed", "episodes")
CURVES = ((TRAINING_EPISODES, TRAINING_EPISODES_HEADER), (EVALUATIONS, EVALUATIONS_HEADER))
# The resume state: weights and optimizer, counters and the run's record, the replay buffer (DQN).
RESUME, STATE_WEIGHTS, STATE_JSON = "resume", "state.safetensors", "state.json"
REPLAY_BUFFER = "replay_buffer.npz"
BEST_WEIGHTS, BEST_JSON = "best_policy.safetensors", "best.json"  # the best greedy evaluation's policy
KEEP = ("last", "best")  # which weights a run's policy folder keeps
EVAL_SEED_OFFSET = 10_000  # evaluation episodes are seeded apart from the training ones
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")

# What a resumed run must share with its state; its hyper-parameters are kept from the state (with a note).
RESUME_MUST_AGREE = ("algo", "env_id", "env_config", "seed", "n_envs")
STATE_COUNTERS = ("num_timesteps", "n_updates", "episode_num", "n_calls")
# Hyper-parameters that size an allocation (a replay buffer, a rollout, a minibatch) of transitions.
SIZED_HYPERPARAMETERS = ("buffer_size", "n_steps", "batch_size")
# What a user's env config or hyper-parameters can make an environment or SB3's constructor raise.
CONFIG_ERRORS = (ValueError, TypeError, KeyError, IndexError, AttributeError, AssertionError, ImportError)
# What the command line reports as a user's error (exit 2), and as a failed write (exit 1).
USER_ERRORS = (ValueError, FileNotFoundError, FolderBusyError, PermissionError, IsADirectoryError,
               NotADirectoryError, FileExistsError)  # fmt: skip
WRITE_ERRORS = (OSError, SafetensorError)


def replay_arrays(buffer) -> tuple[str, ...]:
    """The replay buffer's arrays to save: optimize_memory_usage leaves next_observations None."""
    return tuple(name for name in REPLAY_ARRAYS if getattr(buffer, name, None) is not None)


def check_count(value: object, name: str, low: int, high: int) -> int:
    """``value`` as an int, or a ValueError naming ``name`` and the valid range ``low..high``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    return int(value)


def qualified_env_id(env_id: str) -> str:
    """``module:id`` so that SubprocVecEnv workers (forkserver/spawn) import the registering package.

    :param env_id: a registered id such as 'TransfusorHighwayFast-v0' or 'highway-fast-v0'
    """
    import highway_env  # noqa: F401  (registers highway-env's ids)

    import transfusor_env

    if ":" in env_id:
        return env_id
    if env_id not in gym.registry:
        close = [name for name in gym.registry if env_id.lower().split("-")[0] in name.lower()][:8]
        raise ValueError(f"unknown env id {env_id!r}; registered ids like it: {close or 'none'}")
    if env_id in transfusor_env.ENV_IDS:
        return f"transfusor_env:{env_id}"
    entry_point = gym.registry[env_id].entry_point
    module = entry_point.split(":")[0].split(".")[0] if isinstance(entry_point, str) else None
    return f"{module}:{env_id}" if module else env_id


def load_hyperparams(algo: str, env_id: str, path: Path | None = None) -> dict:
    """The rl-zoo3 entry for ``env_id`` (or highway-fast-v0's) from the algorithm's yml file."""
    path = path or HYPERPARAMS / f"{algo}.yml"
    if not path.is_file():
        raise FileNotFoundError(f"hyper-parameter file {path} does not exist")
    try:
        entries = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as error:
        raise ValueError(f"hyper-parameter file {path} is not valid YAML: {error}") from None
    if not isinstance(entries, dict):
        raise ValueError(
            f"hyper-parameter file {path} must map env ids to entries, got {type(entries).__name__}"
        )
    bare = env_id.split(":")[-1]
    entry = entries.get(bare, entries.get(FALLBACK_ENV))
    if entry is None:
        raise ValueError(f"{path} has no entry for {bare} nor {FALLBACK_ENV}")
    if not isinstance(entry, dict):
        raise ValueError(f"{path}: the entry for {bare} must be a mapping of hyper-parameters, got {entry!r}")
    return dict(entry)


def check_hyperparameters(algo: str, algo_kwargs: dict, policy_kwargs: object, where: str) -> None:
    """ValueError naming ``where`` unless the algorithm's sizes are bounded and policy_kwargs is sane.

    SB3's constructor checks the rest (unknown names, types) when :func:`build_model` runs it.
    """
    for key in SIZED_HYPERPARAMETERS:
        if key in algo_kwargs:
            check_count(algo_kwargs[key], f"{where}: {algo} {key}", 1, MAX_REPLAY_TRANSITIONS)
    check_policy_kwargs(policy_kwargs, f"{where}: policy_kwargs")


def build_model(
    algo: str, env, policy_kwargs: dict, algo_kwargs: dict, where: str, **kwargs
) -> BaseAlgorithm:
    """The SB3 algorithm on ``env``, or a ValueError naming ``where`` when it refuses the hyper-parameters.

    :param kwargs: passed on (seed, tensorboard_log)
    """
    try:
        return ALGORITHMS[algo](
            "MlpPolicy", env, policy_kwargs=copy.deepcopy(policy_kwargs), device="cpu", verbose=0,
            **kwargs, **algo_kwargs,
        )  # fmt: skip
    except CONFIG_ERRORS as error:
        raise ValueError(f"{where}: {algo} does not accept these hyper-parameters ({type(error).__name__}: "
                         f"{error})") from None  # fmt: skip


def _literal(node: ast.expr, text: str) -> object:
    """A literal, or a ``dict(key=literal, ...)`` call, from a parsed expression; nothing is run."""
    if isinstance(node, ast.Call):
        if not (isinstance(node.func, ast.Name) and node.func.id == "dict") or node.args:
            raise ValueError(f"policy_kwargs {text!r}: only dict(key=value, ...) calls are allowed")
        if any(keyword.arg is None for keyword in node.keywords):
            raise ValueError(f"policy_kwargs {text!r}: dict(**...) is not allowed")
        return {keyword.arg: _literal(keyword.value, text) for keyword in node.keywords}
    if isinstance(node, ast.Dict):
        if any(key is None for key in node.keys):
            raise ValueError(f"policy_kwargs {text!r}: {{**...}} is not allowed")
        return {_literal(k, text): _literal(v, text) for k, v in zip(node.keys, node.values, strict=True)}
    if isinstance(node, (ast.List, ast.Tuple)):
        return [_literal(element, text) for element in node.elts]
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise ValueError(
            f"policy_kwargs {text!r}: {ast.unparse(node)!r} is not a literal (numbers, strings, lists, "
            "dicts and dict(...) calls only)"
        ) from None


def parse_policy_kwargs(text: str | dict | None) -> dict:
    """rl-zoo3 writes policy_kwargs as a Python expression such as "dict(net_arch=[256, 256])".

    It is parsed, never evaluated: literals and ``dict(key=value)`` calls only.
    """
    if text is None:
        return {}
    if isinstance(text, dict):
        return text
    try:
        tree = ast.parse(str(text), mode="eval")
    except SyntaxError as error:
        raise ValueError(f"policy_kwargs {text!r} is not a Python expression: {error.msg}") from None
    value = _literal(tree.body, str(text))
    if not isinstance(value, dict):
        raise ValueError(f"policy_kwargs must describe a dict, got {text!r}")
    return value


def parse_env_config(text: str | None) -> dict | None:
    """The ``--env-config`` JSON object, or a ValueError that names the option."""
    if not text:
        return None
    try:
        config = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"--env-config is not valid JSON ({error}): {text!r}") from None
    if not isinstance(config, dict):
        raise ValueError(f"--env-config must be a JSON object of env config keys, got {text!r}")
    return config


def machine_record() -> dict:
    """Where a training ran, for the policy's record."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}


def tensorboard_folder(out: Path, tensorboard: bool | None) -> str | None:
    """Where SB3 logs TensorBoard events, or None when it should not log.

    :param out: the policy's output folder
    :param tensorboard: True requires tensorboard, False turns logging off, None logs when it is installed
    """
    installed = importlib.util.find_spec("tensorboard") is not None
    if tensorboard and not installed:
        raise ValueError("--tensorboard was given but tensorboard is not installed: pip install tensorboard")
    return str(out / "tensorboard") if (installed if tensorboard is None else tensorboard) else None


class EpisodeSpeed(gym.Wrapper):
    """Adds ``info["mean_speed"]``: the ego's mean ``info["speed"]`` so far in the episode, m/s."""

    def reset(self, **kwargs):
        self._speeds = 0.0, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        total, count = self._speeds
        self._speeds = total + float(info.get("speed", float("nan"))), count + 1
        return obs, reward, terminated, truncated, {**info, "mean_speed": self._speeds[0] / self._speeds[1]}


def make_speed_logged_env(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` in :class:`EpisodeSpeed` (Monitor then logs its mean speed)."""
    return EpisodeSpeed(gym.make(env_id, **kwargs))


def probe_env(env_id: str, config: dict, seed: int) -> gym.Env:
    """Build, reset and step one environment in this process: a config the env refuses fails here.

    Run before anything is written and before SubprocVecEnv starts its workers, whose errors would
    otherwise arrive as tracebacks from other processes. Its spaces must be ones a policy can save.

    :param env_id: the qualified env id
    :param config: the env config the run will use
    :param seed: the reset's seed
    """
    try:
        env = make_speed_logged_env(env_id, config=copy.deepcopy(config))
        env.reset(seed=seed)
        env.step(env.action_space.sample())
    except CONFIG_ERRORS as error:
        message = str(error).splitlines()[0] if str(error) else ""
        raise ValueError(
            f"--env-config: {env_id.split(':')[-1]} does not run with the env config "
            f"{json.dumps(config, default=str)} ({type(error).__name__}: {message})"
        ) from None
    for space in (env.observation_space, env.action_space):
        describe_space(space)
    return env


def read_training_state(folder: Path) -> dict:
    """The validated ``state.json`` of a resume folder; a ValueError naming the file otherwise.

    :param folder: the resume folder (``out/resume``)
    """
    path = folder / STATE_JSON
    try:
        meta = read_json(path)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot resume from {folder}: {error}") from None  # the error names the file
    if not isinstance(meta, dict):
        raise ValueError(f"cannot resume from {path}: it must hold a JSON object, got {type(meta).__name__}")
    required = (*RESUME_MUST_AGREE, "hyperparameters", *STATE_COUNTERS, "wall_time_s", "param_groups")
    missing = [key for key in required if key not in meta]
    if missing:
        raise ValueError(f"cannot resume from {path}: it lacks {', '.join(missing)}")
    check_count(meta["num_timesteps"], f"cannot resume from {path}: num_timesteps", 0, MAX_TRAINING_TIMESTEPS)
    for key in STATE_COUNTERS[1:]:
        check_count(meta[key], f"cannot resume from {path}: {key}", 0, sys.maxsize)
    wall_time = meta["wall_time_s"]
    if (
        isinstance(wall_time, bool)
        or not isinstance(wall_time, (int, float))
        or not 0 <= wall_time < math.inf
    ):
        raise ValueError(
            f"cannot resume from {path}: wall_time_s must be a number of seconds, got {wall_time!r}"
        )
    hyperparameters = meta["hyperparameters"]
    if not isinstance(hyperparameters, dict) or not isinstance(hyperparameters.get("policy_kwargs"), dict):
        raise ValueError(f"cannot resume from {path}: hyperparameters must be an object with policy_kwargs")
    if not isinstance(meta["param_groups"], list) or not all(
        isinstance(g, dict) for g in meta["param_groups"]
    ):
        raise ValueError(f"cannot resume from {path}: param_groups must be a list of objects")
    return meta


def _is_number(value: object) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _check_param_groups(saved: list, fresh: list, where: str) -> None:
    """The optimizer's saved param_groups against a fresh optimizer's: same parameters, sane values."""
    if len(saved) != len(fresh):
        raise ValueError(f"{where}: param_groups has {len(saved)} groups, the optimizer has {len(fresh)}")
    for index, (group, expected) in enumerate(zip(saved, fresh, strict=True)):
        unknown = sorted(set(group) - set(expected))
        if unknown or group.get("params") != expected["params"]:
            raise ValueError(
                f"{where}: param_groups[{index}] does not fit the optimizer (unknown keys {unknown}, params "
                f"{group.get('params')!r:.80} instead of {expected['params']!r:.80})"
            )
        for key, value in group.items():
            like = expected[key]
            if _is_number(like) and not _is_number(value):
                bad = True
            elif isinstance(like, (list, tuple)) and key != "params":
                bad = not (
                    isinstance(value, list) and len(value) == len(like) and all(map(_is_number, value))
                )
            else:
                bad = (like is None or isinstance(like, (bool, str))) and type(value) is not type(like)
            if bad:
                raise ValueError(
                    f"{where}: param_groups[{index}].{key} is {value!r}, expected one like {like!r}"
                )


def _optimizer_state(tensors: dict, optimizer: torch.optim.Optimizer, param_groups: list, path: Path) -> dict:
    """The optimizer state dict from a resume state's tensors, checked against the optimizer's parameters."""
    _check_param_groups(param_groups, optimizer.state_dict()["param_groups"], f"cannot resume from {path}")
    parameters = [parameter for group in optimizer.param_groups for parameter in group["params"]]
    state: dict = {}
    for name, value in tensors.items():
        if not name.startswith("optimizer."):
            continue
        _, index, key = (name.split(".", 2) + ["", ""])[:3]
        if not index.isdigit() or int(index) >= len(parameters) or not key:
            raise ValueError(f"cannot resume from {path}: {name} names no parameter of the optimizer")
        shape = torch.Size([]) if key == "step" else parameters[int(index)].shape
        if value.numel() != shape.numel() or (key != "step" and value.shape != shape):
            raise ValueError(
                f"cannot resume from {path}: {name} has shape {list(value.shape)}, not {list(shape)}"
            )
        state.setdefault(int(index), {})[key] = value
    not_finite = non_finite_tensors({k: v for k, v in tensors.items() if k.startswith("optimizer.")})
    if not_finite:
        raise ValueError(
            f"cannot resume from {path}: tensor(s) {not_finite[:5]} are not finite (NaN or infinity)"
        )
    return {"state": state, "param_groups": param_groups}


def _read_replay_buffer(path: Path, buffer, done: int) -> dict[str, np.ndarray]:
    """The replay buffer's arrays from ``path``, checked against ``buffer``: shapes, dtypes, position."""
    try:
        with np.load(path, allow_pickle=False) as saved:
            arrays = {name: saved[name] for name in (*replay_arrays(buffer), "position")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
        raise ValueError(
            f"cannot resume from {path}: it is not a readable replay buffer ({type(error).__name__}: {error})"
        ) from None
    for name in replay_arrays(buffer):
        array, expected = arrays[name], getattr(buffer, name)
        if array.shape != expected.shape or array.dtype != expected.dtype:
            raise ValueError(
                f"cannot resume from {path}: {name} is {array.dtype}{list(array.shape)}, this run's buffer "
                f"{expected.dtype}{list(expected.shape)}"
            )
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise ValueError(f"cannot resume from {path}: {name} holds NaN or infinity")
    position = arrays["position"]
    # At most one transition is added per step of the vector env: done // n_envs of them so far.
    added = done // buffer.n_envs
    valid = (
        position.shape == (2,) and position.dtype.kind in "iu"
        and 0 <= position[0] < buffer.buffer_size and position[1] in (0, 1)
        and (position[0] <= added if not position[1] else added >= buffer.buffer_size)
    )  # fmt: skip
    if not valid:
        raise ValueError(
            f"cannot resume from {path}: position {position.tolist()!r:.60} is not [index, full] of a "
            f"buffer of {buffer.buffer_size} that has seen {added} transitions"
        )
    return arrays


def _read_best(out: Path) -> dict | None:
    """The run's ``best.json`` (validated), or None when there is none."""
    path = out / BEST_JSON
    if not path.is_file():
        return None
    try:
        best = read_json(path)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot resume: {error}") from None  # the error names the file
    if not (
        isinstance(best, dict) and type(best.get("timesteps")) is int and best["timesteps"] >= 0
        and _is_number(best.get("mean_reward"))
    ):  # fmt: skip
        raise ValueError(f"cannot resume: {path} must hold the best evaluation's timesteps and mean_reward")
    return best


def _trimmed_csv(path: Path, header: tuple[str, ...], timesteps: int) -> str | None:
    """A learning-curve CSV's text without the rows logged after ``timesteps`` (the resumed run logs
    them again), validated; None when there is no such file.

    A last line without its newline is a row cut short by an interrupted write: dropped.
    """
    if not path.is_file():
        return None
    try:
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"cannot resume: {path} is not a readable CSV ({error})") from None
    if lines and not lines[-1].endswith("\n"):
        lines.pop()
    rows = list(csv.reader(lines))
    if rows and tuple(rows[0]) != header:
        raise ValueError(f"cannot resume: {path} does not start with the header {','.join(header)}")
    kept = [list(header)]
    for number, row in enumerate(rows[1:], start=2):
        if len(row) != len(header) or not row[0].isdigit():
            raise ValueError(
                f"cannot resume: {path} line {number} is not a row of {','.join(header)}: {row!r:.80}"
            )
        if int(row[0]) <= timesteps:
            kept.append(row)
    return "".join(",".join(row) + "\n" for row in kept)


class LearningCurve(BaseCallback):
    """Logs every training episode and, every ``eval_freq`` steps, a greedy evaluation, as CSV.

    ``training_episodes.csv``: timesteps, reward, length, crashed, mean_speed of each finished
    training episode. ``evaluations.csv``: timesteps, mean reward, crash rate and mean speed over
    ``eval_episodes`` deterministic episodes of ``eval_env``, seeded with ``eval_seed`` each time.
    The weights of the evaluation with the highest mean reward so far go to
    ``best_policy.safetensors``, its step and reward to ``best.json`` (a resumed run passes its
    ``best`` on).
    """

    def __init__(
        self,
        out: Path,
        eval_env,
        eval_freq: int,
        eval_episodes: int,
        eval_seed: int,
        best: dict | None = None,
    ) -> None:
        super().__init__()
        self.out, self.eval_env, self.eval_seed = out, eval_env, eval_seed
        self.eval_freq, self.eval_episodes = eval_freq, eval_episodes
        self.last_mean_reward: float | None = None
        self.last_evaluated_at: int | None = None
        self.best = best
        self._next_eval = 0

    def _init_callback(self) -> None:
        self._next_eval = (self.model.num_timesteps // self.eval_freq + 1) * self.eval_freq

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                episode = info["episode"]
                row = (self.num_timesteps, episode["r"], episode["l"], int(episode["crashed"]),
                       episode["mean_speed"])  # fmt: skip
                _append_csv(self.out / TRAINING_EPISODES, TRAINING_EPISODES_HEADER, row)
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            self._next_eval += self.eval_freq
        return True

    def evaluate(self) -> None:
        outcomes: list[dict] = []

        def record(local_vars: dict, _globals: dict) -> None:
            info = local_vars["info"]
            if local_vars["done"] and "episode" in info:
                outcomes.append(info["episode"])

        # Every evaluation starts from the same seed: the checkpoints are compared on the same episodes.
        self.eval_env.seed(self.eval_seed)
        evaluate_policy(self.model, self.eval_env, self.eval_episodes, deterministic=True, callback=record)
        self.last_mean_reward = float(np.mean([o["r"] for o in outcomes]))
        row = (
            self.num_timesteps, self.last_mean_reward, float(np.mean([o["crashed"] for o in outcomes])),
            float(np.mean([o["mean_speed"] for o in outcomes])), len(outcomes),
        )  # fmt: skip
        _append_csv(self.out / EVALUATIONS, EVALUATIONS_HEADER, row)
        self.last_evaluated_at = self.num_timesteps
        if self.best is None or self.last_mean_reward > self.best["mean_reward"]:
            best = {"timesteps": self.num_timesteps, "mean_reward": self.last_mean_reward,
                    "crash_rate": row[2], "mean_speed": row[3]}  # fmt: skip
            state = _checked_policy_state(self.model, self.out / BEST_WEIGHTS)
            replace_together({
                self.out / BEST_WEIGHTS: lambda path: save_file(state, path),
                self.out / BEST_JSON: lambda path: path.write_text(json.dumps(best, indent=2)),
            })  # fmt: skip
            self.best = best  # only once written: a failed write keeps the previous best


class ResumePoint(BaseCallback):
    """Writes the resumable training state every ``every`` steps (:func:`save_training_state`).

    Not at the run's last step: the final state is written after the final policy, so that a kill
    between the two leaves a state short of the target, which ``--resume`` finishes, rather than
    a finished state beside the previous policy.
    """

    def __init__(self, out: Path, every: int, record: dict, total: int) -> None:
        super().__init__()
        self.out, self.every, self.record, self.total = out, every, record, total
        self._next = 0

    def _init_callback(self) -> None:
        self._next = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            if self.num_timesteps < self.total:
                save_training_state(self.model, self.out / RESUME, self.record)
            self._next += self.every
        return True


def _append_csv(path: Path, header: tuple[str, ...], row: tuple) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as handle:
        writer = csv.writer(handle)
        if new:
            writer.writerow(header)
        writer.writerow(row)


def _as_json(value: object) -> object:
    return json.loads(json.dumps(value, default=str))


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict, list]:
    state = optimizer.state_dict()
    tensors = {
        f"optimizer.{index}.{key}": torch.as_tensor(value).detach().cpu().contiguous()
        for index, entry in state["state"].items()
        for key, value in entry.items()
    }
    return tensors, state["param_groups"]


def _checked_policy_state(model: BaseAlgorithm, path: Path) -> dict:
    """The model's policy weights, refused (ValueError) if training diverged to NaN or huge values."""
    state = policy_state(model)
    check_weights(
        state, f"training diverged at step {model.num_timesteps}: {path} was not written (it keeps its last "
        "sane version)",
    )  # fmt: skip
    return state


def save_training_state(model: BaseAlgorithm, folder: Path, record: dict) -> None:
    """The state a run resumes from, as safetensors, npz and JSON (no pickle).

    :param model: the SB3 model being trained
    :param folder: where to write it (replaced as a whole)
    :param record: what the run is (algo, env, seed, target timesteps, cumulative wall time...)
    """
    weights = {f"policy.{name}": tensor for name, tensor in _checked_policy_state(model, folder).items()}
    optimizer, param_groups = _optimizer_tensors(model.policy.optimizer)
    counters = {
        "num_timesteps": int(model.num_timesteps), "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num), "n_calls": int(getattr(model, "_n_calls", 0)),
    }  # fmt: skip
    meta = {**record, **counters, "param_groups": param_groups,
            "wall_time_s": record["wall_time_s"] + time.perf_counter() - record["_started"]}  # fmt: skip
    meta.pop("_started")
    files: dict = {
        folder / STATE_WEIGHTS: lambda p: save_file({**weights, **optimizer}, p),
        folder / STATE_JSON: lambda p: p.write_text(json.dumps(meta, indent=2, default=str)),
    }
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        arrays = {name: getattr(buffer, name) for name in replay_arrays(buffer)}
        arrays["position"] = np.array([buffer.pos, int(buffer.full)])
        # Before state.json in the dict, so that it is renamed into place before the JSON a reader checks.
        files = {folder / STATE_WEIGHTS: files[folder / STATE_WEIGHTS],
                 folder / REPLAY_BUFFER: lambda p: np.savez(p, **arrays),
                 folder / STATE_JSON: files[folder / STATE_JSON]}  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    replace_together(files)


def load_training_state(model: BaseAlgorithm, folder: Path, meta: dict) -> None:
    """Restore what :func:`save_training_state` wrote into a freshly built ``model``.

    Every file is read and checked (names, shapes, finite values, optimizer groups, the buffer's
    position) before the model is changed; a ValueError names the file otherwise.

    :param model: built with the same algorithm, hyper-parameters and spaces
    :param folder: the resume folder
    :param meta: its state.json, from :func:`read_training_state`
    """
    path = folder / STATE_WEIGHTS
    try:
        tensors = load_file(path)
    except (OSError, ValueError, SafetensorError) as error:
        raise ValueError(
            f"cannot resume from {path}: it is not a readable safetensors file ({error})"
        ) from None
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    check_weights(policy, f"cannot resume from {path}", model.policy.state_dict())
    optimizer_state = _optimizer_state(
        tensors, model.policy.optimizer, meta["param_groups"], folder / STATE_JSON
    )
    buffer = getattr(model, "replay_buffer", None)
    arrays = _read_replay_buffer(folder / REPLAY_BUFFER, buffer, meta["num_timesteps"]) if buffer else {}
    model.policy.load_state_dict(policy)
    try:
        model.policy.optimizer.load_state_dict(optimizer_state)
    except (ValueError, KeyError, TypeError, RuntimeError) as error:
        raise ValueError(
            f"cannot resume from {folder / STATE_JSON}: its optimizer state does not load ({error})"
        ) from None
    model.num_timesteps, model._n_updates = meta["num_timesteps"], meta["n_updates"]
    model._episode_num = meta["episode_num"]
    if hasattr(model, "_n_calls"):
        model._n_calls = meta["n_calls"]
    if buffer is not None:
        for name in replay_arrays(buffer):
            setattr(buffer, name, arrays[name])
        buffer.pos, buffer.full = int(arrays["position"][0]), bool(arrays["position"][1])


def _kept_hyperparameters(meta: dict, asked: dict, source: str, path: Path) -> dict:
    """A resumed run keeps the hyper-parameters it was trained with; a note lists those that differ."""
    kept = meta["hyperparameters"]
    if _as_json(kept) != _as_json(asked):
        differing = ", ".join(
            f"{key} {kept.get(key, '(unset)')!r} (asked {asked.get(key, '(unset)')!r})"
            for key in sorted(set(kept) | set(asked), key=str)
            if _as_json(kept.get(key)) != _as_json(asked.get(key))
        )
        print(f"agents.train: note: resuming with the hyper-parameters of {path}, not those of {source}: "
              f"{differing}", file=sys.stderr)  # fmt: skip
    return kept


def _check_arguments(
    algo: str, timesteps: int | None, n_envs: int, seed: int, eval_freq: int, eval_episodes: int,
    checkpoint_freq: int, keep: str, resume: bool, overwrite: bool,
) -> None:  # fmt: skip
    """ValueErrors naming the parameter and its command-line option, with the valid values."""
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGORITHMS)}")
    check_count(n_envs, "n_envs (--n-envs)", 1, MAX_TRAINING_PROCESSES)
    check_count(seed, "seed (--seed)", 0, MAX_TRAINING_SEED)
    if timesteps is not None:
        check_count(timesteps, "timesteps (--timesteps)", 1, MAX_TRAINING_TIMESTEPS)
    check_count(eval_freq, "eval_freq (--eval-freq)", 1, MAX_TRAINING_TIMESTEPS)
    check_count(eval_episodes, "eval_episodes (--eval-episodes)", 1, MAX_EVAL_EPISODES)
    check_count(checkpoint_freq, "checkpoint_freq (--checkpoint-freq)", 1, MAX_TRAINING_TIMESTEPS)
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    if keep not in KEEP:
        raise ValueError(f"unknown keep {keep!r}; valid: {', '.join(KEEP)}")


def train(
    env_id: str,
    algo: str,
    timesteps: int | None,
    n_envs: int,
    seed: int,
    out: str | Path,
    env_config: dict | None = None,
    eval_freq: int = 5000,
    eval_episodes: int = 5,
    progress_bar: bool = True,
    command: str | None = None,
    hyperparameters: dict | None = None,
    tensorboard: bool | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    checkpoint_freq: int = 10_000,
    keep: str = "last",
) -> Path:
    """Train, evaluate periodically and save a policy folder; returns it.

    Everything is validated before anything in ``out`` is written or replaced: the arguments, the
    hyper-parameters, the env config (one environment is built, reset and stepped here) and, on a
    resume, every file of the run. ``overwrite`` then moves the previous ``out`` aside whole, to
    ``OUT.replaced-N`` (a note says where). The run holds ``out``'s lock while it writes it.

    :param env_id: registered environment id
    :param algo: 'dqn' or 'ppo'
    :param timesteps: environment steps in all (a resumed run's included); None takes the file's n_timesteps
    :param n_envs: parallel environments (SubprocVecEnv when > 1)
    :param seed: random seed of the algorithm and the environments
    :param out: output folder (policy, learning curves, resume state, logs)
    :param env_config: environment config overrides, merged over the file's env_kwargs config
    :param eval_freq: environment steps between greedy evaluations (evaluations.csv)
    :param eval_episodes: episodes per evaluation
    :param progress_bar: show SB3's progress bar
    :param command: the command line to record
    :param hyperparameters: overrides of the hyper-parameter file's entry (e.g. n_steps)
    :param tensorboard: True requires TensorBoard logs, False turns them off, None logs when installed
    :param resume: continue the run whose resume state is in ``out/resume`` up to ``timesteps``, with
        the hyper-parameters it was trained with (a note lists those that differ from today's)
    :param overwrite: start afresh in an ``out`` that holds a policy or a resume state
    :param checkpoint_freq: environment steps between resume states
    :param keep: the policy saved: 'last' (the final weights) or 'best' (the greedy evaluation with the
        highest mean reward; the final weights stay in the resume state)
    :raises FolderBusyError: another process is writing ``out``
    """
    _check_arguments(algo, timesteps, n_envs, seed, eval_freq, eval_episodes, checkpoint_freq, keep, resume,
                     overwrite)  # fmt: skip
    out = Path(out)
    qualified = qualified_env_id(env_id)
    source = str(HYPERPARAMS / f"{algo}.yml") + (
        " with the hyper-parameters given" if hyperparameters else ""
    )
    hyper = {**load_hyperparams(algo, qualified), **(hyperparameters or {})}
    if hyper.get("policy", "MlpPolicy") != "MlpPolicy":
        raise ValueError(
            f"{source}: policy must be 'MlpPolicy' (policies are saved as MLPs), got {hyper['policy']!r}"
        )
    if timesteps is None:
        planned = hyper.get("n_timesteps")  # rl-zoo3 files write it as a float: !!float 2e4
        planned = int(planned) if isinstance(planned, float) and planned.is_integer() else planned
        timesteps = check_count(planned, f"{source}: n_timesteps", 1, MAX_TRAINING_TIMESTEPS)
    env_kwargs = hyper.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict) or not isinstance(env_kwargs.get("config", {}), dict):
        raise ValueError(f"{source}: env_kwargs must be a mapping with a config mapping, got {env_kwargs!r}")
    config = {**env_kwargs.get("config", {}), **(env_config or {})}
    policy_kwargs = parse_policy_kwargs(hyper.get("policy_kwargs"))
    algo_kwargs = {k: v for k, v in hyper.items() if k not in ZOO_KEYS}
    check_hyperparameters(algo, algo_kwargs, policy_kwargs, source)
    record = {
        "algo": algo, "env_id": env_id, "env_config": config, "seed": seed, "n_envs": n_envs,
        "hyperparameters": {**algo_kwargs, "policy_kwargs": policy_kwargs}, "timesteps": timesteps,
        "wall_time_s": 0.0, "_started": time.perf_counter(),
    }  # fmt: skip
    tensorboard_log = tensorboard_folder(out, tensorboard)
    absolute = Path(os.path.abspath(out))
    if overwrite and (absolute == Path.cwd() or absolute in Path.cwd().parents):
        raise ValueError(
            f"--out {out} with --overwrite: the working folder cannot be moved aside; name a run folder"
        )
    with run_folder_lock(absolute):
        return _train_locked(
            out, qualified, algo, timesteps, n_envs, seed, config, eval_freq, eval_episodes, progress_bar,
            command, tensorboard_log, resume, overwrite, checkpoint_freq, keep, record, source,
        )  # fmt: skip


def _train_locked(
    out: Path, qualified: str, algo: str, timesteps: int, n_envs: int, seed: int, config: dict,
    eval_freq: int, eval_episodes: int, progress_bar: bool, command: str | None, tensorboard_log: str | None,
    resume: bool, overwrite: bool, checkpoint_freq: int, keep: str, record: dict, source: str,
) -> Path:  # fmt: skip
    """:func:`train` once its arguments are checked and ``out`` is locked."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a folder")
    has_state = (out / RESUME / STATE_JSON).is_file()
    if resume and not has_state:
        raise FileNotFoundError(f"nothing to resume: {out / RESUME} holds no training state")
    if not (resume or overwrite) and (has_state or (out / "policy.json").is_file()):
        raise ValueError(f"{out} already holds a policy or a training state: pass resume or overwrite")
    done, best, logs, meta = 0, None, {}, {}
    if resume:
        meta = read_training_state(out / RESUME)
        for key in RESUME_MUST_AGREE:
            if _as_json(meta[key]) != _as_json(record[key]):
                raise ValueError(
                    f"cannot resume from {out / RESUME}: it was trained with {key} {meta[key]!r}, "
                    f"this run asks for {record[key]!r}"
                )
        done = meta["num_timesteps"]
        if done >= timesteps:
            raise ValueError(f"{out} has trained {done} steps already: ask for more than that to resume")
        kept = meta["hyperparameters"]
        check_hyperparameters(algo, kept, kept["policy_kwargs"], str(out / RESUME / STATE_JSON))
        logs = {name: _trimmed_csv(out / name, header, done) for name, header in CURVES}
        best = _read_best(out)
        if best is not None and best["timesteps"] > done:
            best = None  # an evaluation after the resume state: the resumed run repeats it
    hyper = record["hyperparameters"] if not resume else meta["hyperparameters"]
    policy_kwargs = hyper["policy_kwargs"]
    algo_kwargs = {k: v for k, v in hyper.items() if k != "policy_kwargs"}
    where = str(out / RESUME / STATE_JSON) if resume else source  # where the hyper-parameters come from
    probe = probe_env(qualified, config, seed)
    try:
        if not resume:  # the hyper-parameters meet SB3's constructor before the old run is moved aside
            build_model(algo, probe, policy_kwargs, algo_kwargs, where)
        transfusor_config = copy.deepcopy(probe.unwrapped.config.get("transfusor"))
    finally:
        probe.close()
    if overwrite:
        moved = move_aside(out)
        if moved is not None:
            print(f"agents.train: the previous contents of {out} were moved to {moved}", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"config": config}
    vec_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    vec_kwargs = {"start_method": "forkserver"} if n_envs > 1 else None
    monitor = {"info_keywords": ("crashed", "mean_speed"), "override_existing": not resume}
    make_env = functools.partial(make_speed_logged_env, qualified)
    env = make_vec_env(
        make_env, n_envs=n_envs, seed=seed + done, env_kwargs=env_kwargs, monitor_dir=str(out / "monitor"),
        vec_env_cls=vec_cls, vec_env_kwargs=vec_kwargs, monitor_kwargs=monitor,
    )  # fmt: skip
    eval_env = make_vec_env(
        make_env, n_envs=1, seed=seed + EVAL_SEED_OFFSET, env_kwargs=env_kwargs,
        monitor_kwargs={"info_keywords": ("crashed", "mean_speed")},
    )  # fmt: skip
    try:
        model = build_model(algo, env, policy_kwargs, algo_kwargs, where, seed=seed,
                            tensorboard_log=tensorboard_log)  # fmt: skip
        if resume:
            load_training_state(model, out / RESUME, meta)
            if best is not None:
                _read_best_weights(out, model)
            record["wall_time_s"] = meta["wall_time_s"]
            record["hyperparameters"] = _kept_hyperparameters(
                meta, record["hyperparameters"], source, out / RESUME
            )
            # The constructor seeded the env, numpy and torch with ``seed``, which would replay the first
            # episodes and exploration draws: the resumed run meets new ones, seeded past the steps taken.
            model.set_random_seed(seed + done)
        # Validated: the learning curves drop what the resumed run repeats (all of it for a new run).
        for name, header in CURVES:
            text = logs.get(name) if resume else (",".join(header) + "\n" if (out / name).is_file() else None)
            if text is not None:
                atomic_write_text(out / name, text)
        if best is None:
            for name in (BEST_JSON, BEST_WEIGHTS):  # JSON first: weights without it are never read
                (out / name).unlink(missing_ok=True)
        curve = LearningCurve(out, eval_env, eval_freq, eval_episodes, seed + EVAL_SEED_OFFSET, best)
        callbacks = CallbackList([curve, ResumePoint(out, checkpoint_freq, record, timesteps)])
        model.learn(
            total_timesteps=timesteps - done, callback=callbacks, progress_bar=progress_bar,
            reset_num_timesteps=not resume,
        )  # fmt: skip
        if curve.last_evaluated_at != model.num_timesteps:
            curve.evaluate()
    finally:
        env.close()
        eval_env.close()
    wall_time = record["wall_time_s"] + time.perf_counter() - record["_started"]
    training = {
        "command": command,
        "env_id": record["env_id"],
        "env_config": config,
        "transfusor_config": transfusor_config,
        "seed": seed,
        "timesteps": timesteps,
        "n_envs": n_envs,
        "hyperparameters": record["hyperparameters"],
        "wall_time_s": round(wall_time, 1),
        "resumed": resume,
        "last_eval_mean_reward": curve.last_mean_reward,
        "kept": {"weights": keep, **({"best_evaluation": curve.best} if keep == "best" else {})},
        "machine": machine_record(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    weights = _read_best_weights(out, model) if keep == "best" else None
    # The policy before the final resume state: if either write fails, the state is the last
    # checkpoint's and --resume finishes the run and writes both again.
    folder = save_policy(model, out, algo, policy_kwargs, training, weights=weights)
    save_training_state(model, out / RESUME, record)
    return folder


def _read_best_weights(out: Path, model: BaseAlgorithm) -> dict:
    """The best evaluation's weights, checked to fit ``model``'s policy."""
    path = out / BEST_WEIGHTS
    try:
        state = load_file(path)
    except (OSError, ValueError, SafetensorError) as error:
        raise ValueError(
            f"{path}, the weights of the best evaluation {out / BEST_JSON} names, is not readable ({error}); "
            f"remove {BEST_JSON} to resume without it"
        ) from None
    check_weights(state, str(path), model.policy.state_dict())
    return state


def _resumable(out: Path) -> str:
    """What a failed run leaves to resume from, for the error message."""
    try:
        done = read_training_state(out / RESUME)["num_timesteps"]
    except (ValueError, OSError):
        return "It left no resume state: run it again once the cause is fixed."
    return f"Its files are those of its resume state at step {done}: --resume continues from there."


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, help="registered env id, e.g. TransfusorHighwayFast-v0")
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default="dqn", help="SB3 algorithm")
    parser.add_argument("--timesteps", type=int, default=None, help="environment steps (default: the yml's)")
    parser.add_argument("--n-envs", type=int, default=1, help="parallel environments (SubprocVecEnv if > 1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", required=True, help="output folder for the policy and its logs")
    parser.add_argument("--env-config", default=None, help="JSON of env config overrides")
    parser.add_argument("--eval-freq", type=int, default=5000, help="environment steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10_000,
        help="environment steps between resume states (out/resume)",
    )
    parser.add_argument(
        "--keep",
        choices=KEEP,
        default="last",
        help="the policy saved: the last weights or the best greedy evaluation's",
    )
    start = parser.add_mutually_exclusive_group()
    start.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out up to --timesteps (the steps already taken included)",
    )
    start.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in an --out that holds a policy or a resume state; once the new run "
        "is validated, the old folder is moved aside whole, to OUT.replaced-N",
    )
    logging = parser.add_mutually_exclusive_group()
    logging.add_argument(
        "--tensorboard",
        dest="tensorboard",
        action="store_true",
        default=None,
        help="require TensorBoard logs (default: log when tensorboard is installed)",
    )
    logging.add_argument(
        "--no-tensorboard", dest="tensorboard", action="store_false", help="no TensorBoard logs"
    )
    args = parser.parse_args(argv)
    try:
        env_config = parse_env_config(args.env_config)
        folder = train(
            args.env, args.algo, args.timesteps, args.n_envs, args.seed, args.out, env_config,
            args.eval_freq, args.eval_episodes, not args.no_progress,
            command=shlex.join(["python", "-m", "agents.train", *(sys.argv[1:] if argv is None else argv)]),
            tensorboard=args.tensorboard, resume=args.resume, overwrite=args.overwrite,
            checkpoint_freq=args.checkpoint_freq, keep=args.keep,
        )  # fmt: skip
    except USER_ERRORS as error:
        print(f"agents.train: error: {error}", file=sys.stderr)
        return 2
    except WRITE_ERRORS as error:  # a full disk, a quota, a file size limit: every file stays whole
        print(f"agents.train: error: could not write the run in {args.out}: {error}. "
              f"{_resumable(Path(args.out))}", file=sys.stderr)  # fmt: skip
        return 1
    print(f"policy written to {folder}")
    return 0


if __name__ == "__main__":
    # From a checkout, ``python -m agents.train`` runs this file as ``__main__``: run the
    # installed module instead, so that worker processes and pickles name one module.
    sys.exit(importlib.import_module("transfusor_agents.train").main())
