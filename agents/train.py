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
``out/resume``; ``--resume`` continues from it, to a larger --timesteps if asked. The resumed run
meets new episodes (its environments are seeded past the steps already taken), so it is not
bit-identical to an uninterrupted one. The policy is saved as safetensors + JSON
(``agents.policy_io``) with how it was trained.
"""

from __future__ import annotations

import argparse
import ast
import csv
import functools
import importlib.util
import json
import os
import platform
import shlex
import shutil
import sys
import time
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

from agents.policy_io import ALGORITHMS, policy_state, save_policy
from transfusor_env.files import atomic_write_text, replace_together

HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"
FALLBACK_ENV = "highway-fast-v0"
# Keys of an rl-zoo3 entry that are not arguments of the algorithm.
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "policy_kwargs", "normalize")
TRAINING_EPISODES, EVALUATIONS = "training_episodes.csv", "evaluations.csv"
TRAINING_EPISODES_HEADER = ("timesteps", "reward", "length", "crashed", "mean_speed")
EVALUATIONS_HEADER = ("timesteps", "mean_reward", "crash_rate", "mean_speed", "episodes")
# The resume state: weights and optimizer, counters and the run's record, the replay buffer (DQN).
RESUME, STATE_WEIGHTS, STATE_JSON = "resume", "state.safetensors", "state.json"
REPLAY_BUFFER = "replay_buffer.npz"
BEST_WEIGHTS, BEST_JSON = "best_policy.safetensors", "best.json"  # the best greedy evaluation's policy
KEEP = ("last", "best")  # which weights a run's policy folder keeps
EVAL_SEED_OFFSET = 10_000  # evaluation episodes are seeded apart from the training ones
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
RESUME_MUST_AGREE = ("algo", "env_id", "env_config", "seed", "n_envs", "hyperparameters")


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
    entries = yaml.safe_load(path.read_text())
    bare = env_id.split(":")[-1]
    entry = entries.get(bare, entries.get(FALLBACK_ENV))
    if entry is None:
        raise ValueError(f"{path} has no entry for {bare} nor {FALLBACK_ENV}")
    return dict(entry)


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


class LearningCurve(BaseCallback):
    """Logs every training episode and, every ``eval_freq`` steps, a greedy evaluation, as CSV.

    ``training_episodes.csv``: timesteps, reward, length, crashed, mean_speed of each finished
    training episode. ``evaluations.csv``: timesteps, mean reward, crash rate and mean speed over
    ``eval_episodes`` deterministic episodes of ``eval_env``, seeded with ``eval_seed`` each time.
    The weights of the evaluation with the highest mean reward so far go to
    ``best_policy.safetensors``, its step and reward to ``best.json`` (a resumed run keeps them).
    """

    def __init__(self, out: Path, eval_env, eval_freq: int, eval_episodes: int, eval_seed: int) -> None:
        super().__init__()
        self.out, self.eval_env, self.eval_seed = out, eval_env, eval_seed
        self.eval_freq, self.eval_episodes = eval_freq, eval_episodes
        self.last_mean_reward: float | None = None
        self.last_evaluated_at: int | None = None
        self.best = json.loads((out / BEST_JSON).read_text()) if (out / BEST_JSON).is_file() else None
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
            self.best = {"timesteps": self.num_timesteps, "mean_reward": self.last_mean_reward,
                         "crash_rate": row[2], "mean_speed": row[3]}  # fmt: skip
            state = policy_state(self.model)
            best = dict(self.best)
            replace_together({
                self.out / BEST_WEIGHTS: lambda path: save_file(state, path),
                self.out / BEST_JSON: lambda path: path.write_text(json.dumps(best, indent=2)),
            })  # fmt: skip


class ResumePoint(BaseCallback):
    """Writes the resumable training state every ``every`` steps (:func:`save_training_state`)."""

    def __init__(self, out: Path, every: int, record: dict) -> None:
        super().__init__()
        self.out, self.every, self.record = out, every, record
        self._next = 0

    def _init_callback(self) -> None:
        self._next = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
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


def _trim_csv(path: Path, timesteps: int) -> None:
    """Drop the rows logged after ``timesteps``: a resumed run logs them again."""
    if not path.is_file():
        return
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    kept = rows[:1] + [row for row in rows[1:] if int(row[0]) <= timesteps]
    atomic_write_text(path, "".join(",".join(row) + "\n" for row in kept))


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


def save_training_state(model: BaseAlgorithm, folder: Path, record: dict) -> None:
    """The state a run resumes from, as safetensors, npz and JSON (no pickle).

    :param model: the SB3 model being trained
    :param folder: where to write it (replaced as a whole)
    :param record: what the run is (algo, env, seed, target timesteps, cumulative wall time...)
    """
    weights = {f"policy.{name}": tensor for name, tensor in policy_state(model).items()}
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
        arrays = {name: getattr(buffer, name) for name in REPLAY_ARRAYS}
        arrays["position"] = np.array([buffer.pos, int(buffer.full)])
        files[folder / REPLAY_BUFFER] = lambda p: np.savez(p, **arrays)
    folder.mkdir(parents=True, exist_ok=True)
    replace_together(files)


def load_training_state(model: BaseAlgorithm, folder: Path, record: dict) -> dict:
    """Restore what :func:`save_training_state` wrote into a freshly built ``model``; its JSON record.

    :param model: built with the same algorithm, hyper-parameters and spaces
    :param folder: the resume folder
    :param record: the new run's record: algo, env, config, seed and hyper-parameters must agree
    """
    try:
        meta = json.loads((folder / STATE_JSON).read_text())
        tensors = load_file(folder / STATE_WEIGHTS)
    except (OSError, json.JSONDecodeError, SafetensorError) as error:
        raise ValueError(f"cannot resume from {folder}: {error}") from None
    for key in RESUME_MUST_AGREE:
        if _as_json(meta.get(key)) != _as_json(record[key]):
            raise ValueError(
                f"cannot resume from {folder}: it was trained with {key} {meta.get(key)!r}, "
                f"this run asks for {record[key]!r}"
            )
    policy = {k.removeprefix("policy."): v for k, v in tensors.items() if k.startswith("policy.")}
    model.policy.load_state_dict(policy)
    optimizer_state: dict = {}
    for name, value in tensors.items():
        if name.startswith("optimizer."):
            _, index, key = name.split(".", 2)
            optimizer_state.setdefault(int(index), {})[key] = value
    model.policy.optimizer.load_state_dict({"state": optimizer_state, "param_groups": meta["param_groups"]})
    model.num_timesteps, model._n_updates = meta["num_timesteps"], meta["n_updates"]
    model._episode_num = meta["episode_num"]
    if hasattr(model, "_n_calls"):
        model._n_calls = meta["n_calls"]
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        with np.load(folder / REPLAY_BUFFER, allow_pickle=False) as saved:
            for name in REPLAY_ARRAYS:
                if saved[name].shape != getattr(buffer, name).shape:
                    raise ValueError(f"cannot resume from {folder}: replay buffer {name} has another shape")
                setattr(buffer, name, saved[name].copy())
            buffer.pos, buffer.full = int(saved["position"][0]), bool(saved["position"][1])
    return meta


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
    :param resume: continue the run whose resume state is in ``out/resume`` up to ``timesteps``
    :param overwrite: start afresh in an ``out`` that holds a policy or a resume state
    :param checkpoint_freq: environment steps between resume states
    :param keep: the policy saved: 'last' (the final weights) or 'best' (the greedy evaluation with the
        highest mean reward; the final weights stay in the resume state)
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGORITHMS)}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if timesteps is not None and timesteps < 1:
        raise ValueError(f"timesteps must be >= 1, got {timesteps}")
    if min(eval_freq, eval_episodes, checkpoint_freq) < 1:
        raise ValueError(
            f"eval_freq, eval_episodes and checkpoint_freq must be >= 1, got {eval_freq}, {eval_episodes}, "
            f"{checkpoint_freq}"
        )
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other")
    if keep not in KEEP:
        raise ValueError(f"unknown keep {keep!r}; valid: {', '.join(KEEP)}")
    out = Path(out)
    has_state = (out / RESUME / STATE_JSON).is_file()
    if resume and not has_state:
        raise FileNotFoundError(f"nothing to resume: {out / RESUME} holds no training state")
    if not (resume or overwrite) and (has_state or (out / "policy.json").is_file()):
        raise ValueError(f"{out} already holds a policy or a training state: pass resume or overwrite")
    qualified = qualified_env_id(env_id)
    hyper = {**load_hyperparams(algo, qualified), **(hyperparameters or {})}
    timesteps = int(timesteps if timesteps is not None else hyper["n_timesteps"])
    config = {**(hyper.get("env_kwargs") or {}).get("config", {}), **(env_config or {})}
    policy_kwargs = parse_policy_kwargs(hyper.get("policy_kwargs"))
    algo_kwargs = {k: v for k, v in hyper.items() if k not in ZOO_KEYS}
    record = {
        "algo": algo, "env_id": env_id, "env_config": config, "seed": seed, "n_envs": n_envs,
        "hyperparameters": {**algo_kwargs, "policy_kwargs": policy_kwargs}, "timesteps": timesteps,
        "wall_time_s": 0.0, "_started": time.perf_counter(),
    }  # fmt: skip

    tensorboard_log = tensorboard_folder(out, tensorboard)
    if overwrite:
        shutil.rmtree(out / RESUME, ignore_errors=True)
        for name in (TRAINING_EPISODES, EVALUATIONS, BEST_WEIGHTS, BEST_JSON):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    # A resumed run meets new episodes: its environments are seeded past the steps already taken.
    done = json.loads((out / RESUME / STATE_JSON).read_text())["num_timesteps"] if resume else 0
    if done >= timesteps:
        raise ValueError(f"{out} has trained {done} steps already: ask for more than that to resume")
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
    model = ALGORITHMS[algo](
        hyper.get("policy", "MlpPolicy"), env, policy_kwargs=policy_kwargs, seed=seed,
        tensorboard_log=tensorboard_log, device="cpu", verbose=0, **algo_kwargs,
    )  # fmt: skip
    if resume:
        record["wall_time_s"] = load_training_state(model, out / RESUME, record)["wall_time_s"]
    for name in (TRAINING_EPISODES, EVALUATIONS):
        _trim_csv(out / name, done)
    if (out / BEST_JSON).is_file() and json.loads((out / BEST_JSON).read_text())["timesteps"] > done:
        (out / BEST_JSON).unlink()  # an evaluation after the resume state: the resumed run repeats it
    curve = LearningCurve(out, eval_env, eval_freq, eval_episodes, eval_seed=seed + EVAL_SEED_OFFSET)
    callbacks = CallbackList([curve, ResumePoint(out, checkpoint_freq, record)])
    model.learn(
        total_timesteps=timesteps - done, callback=callbacks, progress_bar=progress_bar,
        reset_num_timesteps=not resume,
    )  # fmt: skip
    if curve.last_evaluated_at != model.num_timesteps:
        curve.evaluate()
    save_training_state(model, out / RESUME, record)
    env.close()
    wall_time = record["wall_time_s"] + time.perf_counter() - record["_started"]
    if keep == "best":
        model.policy.load_state_dict(load_file(out / BEST_WEIGHTS))
    unwrapped = gym.make(qualified, config=config).unwrapped
    training = {
        "command": command,
        "env_id": env_id,
        "env_config": config,
        "transfusor_config": unwrapped.config.get("transfusor"),
        "seed": seed,
        "timesteps": timesteps,
        "n_envs": n_envs,
        "hyperparameters": {**algo_kwargs, "policy_kwargs": policy_kwargs},
        "wall_time_s": round(wall_time, 1),
        "resumed": resume,
        "last_eval_mean_reward": curve.last_mean_reward,
        "kept": {"weights": keep, **({"best_evaluation": curve.best} if keep == "best" else {})},
        "machine": machine_record(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return save_policy(model, out, algo, policy_kwargs, training)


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
    parser.add_argument("--checkpoint-freq", type=int, default=10_000,
                        help="environment steps between resume states (out/resume)")
    parser.add_argument("--keep", choices=KEEP, default="last",
                        help="the policy saved: the last weights or the best greedy evaluation's")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--resume", action="store_true",
                       help="continue the run in --out up to --timesteps (the steps already taken included)")
    start.add_argument("--overwrite", action="store_true",
                       help="start afresh in an --out that holds a policy or a resume state")
    logging = parser.add_mutually_exclusive_group()
    logging.add_argument("--tensorboard", dest="tensorboard", action="store_true", default=None,
                         help="require TensorBoard logs (default: log when tensorboard is installed)")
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
    except (ValueError, FileNotFoundError) as error:
        print(f"agents.train: error: {error}", file=sys.stderr)
        return 2
    print(f"policy written to {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
