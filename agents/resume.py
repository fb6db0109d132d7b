"""An ``agents.train`` run's resume state: safetensors, npz and JSON (never a pickle), read back checked.

``out/resume`` holds ``state.safetensors`` (policy weights and optimizer tensors), ``state.json``
(what the run is, its counters, the optimizer's param_groups) and, for DQN, ``replay_buffer.npz``.
Every file is checked (names, shapes, finite values, the optimizer's groups, the buffer's position)
before a model is changed; errors are ValueErrors that name the file.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from stable_baselines3.common.base_class import BaseAlgorithm

from transfusor_agents.policy_io import check_weights, policy_state
from transfusor_agents.train_options import check_count
from transfusor_env.files import read_json, replace_together
from transfusor_env.generation.checkpoint import non_finite_tensors
from transfusor_env.generation.train import optimizer_tensors
from transfusor_env.limits import MAX_TRAINING_TIMESTEPS

RESUME, STATE_WEIGHTS, STATE_JSON = "resume", "state.safetensors", "state.json"
REPLAY_BUFFER = "replay_buffer.npz"
BEST_WEIGHTS, BEST_JSON = "best_policy.safetensors", "best.json"  # the best greedy evaluation's policy
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
# What a resumed run must share with its state; its hyper-parameters are kept from the state (with a note).
RESUME_MUST_AGREE = ("algo", "env_id", "env_config", "seed", "n_envs")
STATE_COUNTERS = ("num_timesteps", "n_updates", "episode_num", "n_calls")
DEFAULT_ENGINE = "episode"  # a state.json without "engine" was trained on it


@dataclass
class RunRecord:
    """What a run is, as its resume state records it (a resumed run takes the state's hyper-parameters).

    :param algo: the SB3 algorithm
    :param env_id: the env id as the user gave it
    :param env_config: the env config trained on
    :param seed: the run's seed
    :param n_envs: environments trained on at once
    :param engine: 'episode' or 'batched' (recorded for batched runs only: older states lack it)
    :param hyperparameters: the algorithm's arguments with its policy_kwargs
    :param timesteps: the steps to train in all
    :param wall_time_s: training time of the earlier sessions of a resumed run, s
    :param started: ``time.perf_counter()`` when this session started
    """

    algo: str
    env_id: str
    env_config: dict
    seed: int
    n_envs: int
    engine: str
    hyperparameters: dict
    timesteps: int
    wall_time_s: float = 0.0
    started: float = field(default_factory=time.perf_counter)

    def wall_time(self) -> float:
        """Training time of every session so far, s."""
        return self.wall_time_s + time.perf_counter() - self.started

    def state(self) -> dict:
        """The record as ``state.json`` holds it (wall time up to now)."""
        engine = {} if self.engine == DEFAULT_ENGINE else {"engine": self.engine}
        return {
            "algo": self.algo, "env_id": self.env_id, "env_config": self.env_config, "seed": self.seed,
            "n_envs": self.n_envs, **engine, "hyperparameters": self.hyperparameters,
            "timesteps": self.timesteps, "wall_time_s": self.wall_time(),
        }  # fmt: skip

    def check_agrees(self, meta: dict, folder: Path) -> None:
        """ValueError unless the state ``meta`` was trained as this run asks (RESUME_MUST_AGREE, engine)."""
        asked = {**self.state(), "engine": self.engine}
        for key in (*RESUME_MUST_AGREE, "engine"):
            saved, wanted = meta.get(key, DEFAULT_ENGINE) if key == "engine" else meta[key], asked[key]
            if as_json(saved) != as_json(wanted):
                raise ValueError(
                    f"cannot resume from {folder}: it was trained with {key} {saved!r}, this run asks for "
                    f"{wanted!r}"
                )


def as_json(value: object) -> object:
    """``value`` as it reads back from JSON (tuples as lists, keys as strings), for comparisons."""
    return json.loads(json.dumps(value, default=str))


def is_number(value: object) -> bool:
    """A finite int or float, not a bool."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def replay_arrays(buffer) -> tuple[str, ...]:
    """The replay buffer's arrays to save: optimize_memory_usage leaves next_observations None."""
    return tuple(name for name in REPLAY_ARRAYS if getattr(buffer, name, None) is not None)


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
    if not (is_number(wall_time) and wall_time >= 0):
        raise ValueError(
            f"cannot resume from {path}: wall_time_s must be a number of seconds, got {wall_time!r}"
        )
    hyperparameters = meta["hyperparameters"]
    if not isinstance(hyperparameters, dict) or not isinstance(hyperparameters.get("policy_kwargs"), dict):
        raise ValueError(f"cannot resume from {path}: hyperparameters must be an object with policy_kwargs")
    groups = meta["param_groups"]
    if not isinstance(groups, list) or not all(isinstance(group, dict) for group in groups):
        raise ValueError(f"cannot resume from {path}: param_groups must be a list of objects")
    return meta


def _param_group_value_is_bad(key: str, value: object, like: object) -> bool:
    """Whether a saved param_groups value does not have the kind of the fresh optimizer's ``like``."""
    if is_number(like):
        return not is_number(value)
    if isinstance(like, (list, tuple)) and key != "params":
        return not (isinstance(value, list) and len(value) == len(like) and all(map(is_number, value)))
    return (like is None or isinstance(like, (bool, str))) and type(value) is not type(like)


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
            if _param_group_value_is_bad(key, value, expected[key]):
                raise ValueError(
                    f"{where}: param_groups[{index}].{key} is {value!r}, expected one like {expected[key]!r}"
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


def read_best(out: Path) -> dict | None:
    """The run's ``best.json`` (validated), or None when there is none.

    :param out: the run's folder
    """
    path = out / BEST_JSON
    if not path.is_file():
        return None
    try:
        best = read_json(path)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot resume: {error}") from None  # the error names the file
    if not (
        isinstance(best, dict) and type(best.get("timesteps")) is int and best["timesteps"] >= 0
        and is_number(best.get("mean_reward"))
    ):  # fmt: skip
        raise ValueError(f"cannot resume: {path} must hold the best evaluation's timesteps and mean_reward")
    return best


def read_best_weights(out: Path, model: BaseAlgorithm) -> dict:
    """The best evaluation's weights, checked to fit ``model``'s policy.

    :param out: the run's folder
    :param model: the model the weights must fit
    """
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


def trimmed_csv(path: Path, header: tuple[str, ...], timesteps: int) -> str | None:
    """A learning-curve CSV's text without the rows logged after ``timesteps`` (the resumed run logs
    them again), validated; None when there is no such file.

    A last line without its newline is a row cut short by an interrupted write: dropped.

    :param path: the CSV
    :param header: the columns it must start with
    :param timesteps: the resume state's step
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


def checked_policy_state(model: BaseAlgorithm, path: Path) -> dict:
    """The model's policy weights, refused (ValueError) if training diverged to NaN or huge values.

    :param model: the model being trained
    :param path: the file they are for, named in the message
    """
    state = policy_state(model)
    check_weights(
        state, f"training diverged at step {model.num_timesteps}: {path} was not written (it keeps its last "
        "sane version)",
    )  # fmt: skip
    return state


def save_training_state(model: BaseAlgorithm, folder: Path, record: RunRecord) -> None:
    """The state a run resumes from, as safetensors, npz and JSON (no pickle).

    :param model: the SB3 model being trained
    :param folder: where to write it (replaced as a whole)
    :param record: what the run is (algo, env, seed, target timesteps, cumulative wall time...)
    """
    weights = {f"policy.{name}": tensor for name, tensor in checked_policy_state(model, folder).items()}
    optimizer, param_groups = optimizer_tensors(model.policy.optimizer)
    counters = {
        "num_timesteps": int(model.num_timesteps), "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num), "n_calls": int(getattr(model, "_n_calls", 0)),
    }  # fmt: skip
    meta = {**record.state(), **counters, "param_groups": param_groups}
    files: dict = {folder / STATE_WEIGHTS: lambda p: save_file({**weights, **optimizer}, p)}
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        arrays = {name: getattr(buffer, name) for name in replay_arrays(buffer)}
        arrays["position"] = np.array([buffer.pos, int(buffer.full)])
        # Before state.json, so that it is renamed into place before the JSON a reader checks.
        files[folder / REPLAY_BUFFER] = lambda p: np.savez(p, **arrays)
    files[folder / STATE_JSON] = lambda p: p.write_text(json.dumps(meta, indent=2, default=str))
    folder.mkdir(parents=True, exist_ok=True)
    replace_together(files)


def load_training_state(model: BaseAlgorithm, folder: Path, meta: dict) -> None:
    """Restore what :func:`save_training_state` wrote into a freshly built ``model``.

    Every file is read and checked before the model is changed; a ValueError names the file otherwise.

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


def kept_hyperparameters(meta: dict, asked: dict, source: str, path: Path) -> dict:
    """A resumed run keeps the hyper-parameters it was trained with; a note lists those that differ.

    :param meta: the resume state's state.json
    :param asked: the hyper-parameters today's file and options give
    :param source: where ``asked`` comes from, for the note
    :param path: the resume folder, for the note
    """
    kept = meta["hyperparameters"]
    if as_json(kept) != as_json(asked):
        differing = ", ".join(
            f"{key} {kept.get(key, '(unset)')!r} (asked {asked.get(key, '(unset)')!r})"
            for key in sorted(set(kept) | set(asked), key=str)
            if as_json(kept.get(key)) != as_json(asked.get(key))
        )
        print(f"agents.train: note: resuming with the hyper-parameters of {path}, not those of {source}: "
              f"{differing}", file=sys.stderr)  # fmt: skip
    return kept


def resumable(out: Path) -> str:
    """What a failed run leaves to resume from, for the error message.

    :param out: the run's folder
    """
    try:
        done = read_training_state(out / RESUME)["num_timesteps"]
    except (ValueError, OSError):
        return "It left no resume state: run it again once the cause is fixed."
    return f"Its files are those of its resume state at step {done}: --resume continues from there."
