"""Train an SB3 ego policy on any registered environment.

    python -m agents.train --env TransfusorHighwayFast-v0 --algo dqn --timesteps 20000 \
        --n-envs 1 --seed 0 --out DIR

Hyper-parameters come from ``agents/hyperparams/{algo}.yml`` (rl-zoo3's format; values from
highway-env's own SB3 examples); an env id that file does not list uses its highway-fast-v0
entry. K > 1 environments run in a SubprocVecEnv; every environment is wrapped in Monitor; an
evaluation callback and a progress bar come along, and TensorBoard logs when tensorboard is installed
(``--tensorboard`` insists on it, ``--no-tensorboard`` turns it off). The policy is saved as
safetensors + JSON (``agents.policy_io``) with how it was trained.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import gymnasium as gym
import yaml
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from agents.policy_io import ALGORITHMS, save_policy

HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"
FALLBACK_ENV = "highway-fast-v0"
# Keys of an rl-zoo3 entry that are not arguments of the algorithm.
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "env_kwargs", "policy_kwargs", "normalize")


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
) -> Path:
    """Train, evaluate periodically and save a policy folder; returns it.

    :param env_id: registered environment id
    :param algo: 'dqn' or 'ppo'
    :param timesteps: environment steps; None takes the hyper-parameter file's n_timesteps
    :param n_envs: parallel environments (SubprocVecEnv when > 1)
    :param seed: random seed of the algorithm and the environments
    :param out: output folder (policy, logs, TensorBoard)
    :param env_config: environment config overrides, merged over the file's env_kwargs config
    :param eval_freq: environment steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param progress_bar: show SB3's progress bar
    :param command: the command line to record
    :param hyperparameters: overrides of the hyper-parameter file's entry (e.g. n_steps)
    :param tensorboard: True requires TensorBoard logs, False turns them off, None logs when installed
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGORITHMS)}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if timesteps is not None and timesteps < 1:
        raise ValueError(f"timesteps must be >= 1, got {timesteps}")
    qualified = qualified_env_id(env_id)
    hyper = {**load_hyperparams(algo, qualified), **(hyperparameters or {})}
    timesteps = int(timesteps if timesteps is not None else hyper["n_timesteps"])
    config = {**(hyper.get("env_kwargs") or {}).get("config", {}), **(env_config or {})}
    policy_kwargs = parse_policy_kwargs(hyper.get("policy_kwargs"))
    algo_kwargs = {k: v for k, v in hyper.items() if k not in ZOO_KEYS}

    out = Path(out)
    tensorboard_log = tensorboard_folder(out, tensorboard)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"config": config}
    vec_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    vec_kwargs = {"start_method": "forkserver"} if n_envs > 1 else None
    env = make_vec_env(
        qualified, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, monitor_dir=str(out / "monitor"),
        vec_env_cls=vec_cls, vec_env_kwargs=vec_kwargs,
    )  # fmt: skip
    eval_env = make_vec_env(qualified, n_envs=1, seed=seed + 10_000, env_kwargs=env_kwargs)
    callback = EvalCallback(
        eval_env,
        eval_freq=max(eval_freq // n_envs, 1),
        n_eval_episodes=eval_episodes,
        log_path=str(out / "eval"),
        deterministic=True,
        verbose=0,
    )
    model = ALGORITHMS[algo](
        hyper.get("policy", "MlpPolicy"), env, policy_kwargs=policy_kwargs, seed=seed,
        tensorboard_log=tensorboard_log, device="cpu", verbose=0, **algo_kwargs,
    )  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps, callback=callback, progress_bar=progress_bar)
    wall_time = time.perf_counter() - start
    env.close()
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
        "last_eval_mean_reward": float(callback.last_mean_reward) if callback.n_calls else None,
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
            tensorboard=args.tensorboard,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as error:
        print(f"agents.train: error: {error}", file=sys.stderr)
        return 2
    print(f"policy written to {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
