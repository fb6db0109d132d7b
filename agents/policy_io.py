"""Save and load SB3 policies as safetensors weights + JSON, never as pickles.

SB3's own ``.zip`` stores the spaces and schedules with cloudpickle; a shipped or downloaded
policy should not run code when loaded. A policy folder holds ``policy.safetensors`` (the
policy's state dict) and ``policy.json`` (algorithm, hyper-parameters, observation and action
shapes, how it was trained); loading rebuilds the algorithm on the environment it will act in
and checks that the spaces match.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
from safetensors.torch import load_file, save_file
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm

FORMAT_VERSION = 1
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"dqn": DQN, "ppo": PPO}
WEIGHTS, CONFIG = "policy.safetensors", "policy.json"


def describe_space(space: gym.Space) -> dict:
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n)}
    if isinstance(space, gym.spaces.Box):
        return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype)}
    raise ValueError(f"unsupported space {space}: only Box observations and Discrete/Box actions")


def save_policy(
    model: BaseAlgorithm, folder: str | Path, algo: str, policy_kwargs: dict, training: dict
) -> Path:
    """Write ``policy.safetensors`` and ``policy.json`` into ``folder``.

    :param model: the trained SB3 model
    :param folder: destination folder
    :param algo: 'dqn' or 'ppo'
    :param policy_kwargs: the policy_kwargs it was built with (net_arch, ...)
    :param training: how it was trained (command, env id and config, seed, timesteps, wall time)
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {name: tensor.detach().cpu().contiguous() for name, tensor in model.policy.state_dict().items()}
    save_file(state, folder / WEIGHTS)
    config = {
        "format_version": FORMAT_VERSION,
        "algo": algo,
        "policy": "MlpPolicy",
        "policy_kwargs": policy_kwargs,
        "observation_space": describe_space(model.observation_space),
        "action_space": describe_space(model.action_space),
        "training": training,
    }
    (folder / CONFIG).write_text(json.dumps(config, indent=2, default=str))
    return folder


def shipped_policies() -> dict[str, Path]:
    """The policies shipped in checkpoints/agents/, by name (found through importlib.resources)."""
    from importlib.resources import files

    root = Path(str(files("transfusor_env._shipped"))) / "agents"
    return {p.parent.name: p.parent for p in sorted(root.glob(f"*/{CONFIG}"))} if root.is_dir() else {}


def resolve_policy(folder_or_name: str | Path) -> Path:
    """A policy folder, or the folder of a shipped policy name such as 'ego_dqn_transfusor'."""
    folder = Path(folder_or_name)
    if folder.is_dir():
        return folder
    shipped = shipped_policies()
    if str(folder_or_name) in shipped:
        return shipped[str(folder_or_name)]
    raise FileNotFoundError(
        f"policy {folder_or_name} is neither a folder nor a shipped policy "
        f"({', '.join(shipped) or 'none shipped'})"
    )


def read_policy_config(folder: str | Path) -> dict:
    folder = resolve_policy(folder)
    for name in (CONFIG, WEIGHTS):
        if not (folder / name).is_file():
            raise FileNotFoundError(
                f"policy {folder} has no {name} (a policy folder holds {CONFIG} and {WEIGHTS})"
            )
    config = json.loads((folder / CONFIG).read_text())
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{folder / CONFIG} has format version {config.get('format_version')}, expected {FORMAT_VERSION}"
        )
    if config.get("algo") not in ALGORITHMS:
        raise ValueError(
            f"{folder / CONFIG}: unknown algo {config.get('algo')!r}; valid: {', '.join(ALGORITHMS)}"
        )
    return config


def load_policy(folder: str | Path, env: gym.Env) -> BaseAlgorithm:
    """Rebuild a saved policy on ``env`` (a gymnasium env or SB3 VecEnv) and load its weights.

    :param folder: a folder written by :func:`save_policy`
    :param env: the environment it will act in; its spaces must match the saved ones
    """
    folder = resolve_policy(folder)
    config = read_policy_config(folder)
    for kind, space in (("observation_space", env.observation_space), ("action_space", env.action_space)):
        if describe_space(space) != config[kind]:
            raise ValueError(
                f"policy {folder} was trained with {kind} {config[kind]}, "
                f"the environment has {describe_space(space)}"
            )
    model = ALGORITHMS[config["algo"]](
        config["policy"], env, policy_kwargs=config["policy_kwargs"], device="cpu"
    )
    state = load_file(Path(folder) / WEIGHTS)
    expected = model.policy.state_dict()
    if set(state) != set(expected) or any(state[k].shape != expected[k].shape for k in state):
        raise ValueError(
            f"policy {folder}: weights do not fit a {config['algo']} policy {config['policy_kwargs']}"
        )
    model.policy.load_state_dict(state)
    return model


def predict(model: BaseAlgorithm, observation: np.ndarray) -> int:
    """Greedy action for one observation."""
    action, _ = model.predict(observation, deterministic=True)
    return int(np.asarray(action).item())
