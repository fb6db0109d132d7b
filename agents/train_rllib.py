"""Train a PPO ego policy with RLlib (Ray) on any registered environment, locally or on a cluster.

    python -m agents.train_rllib --env TransfusorHighwayFast-v0 --algo ppo --env-runners 2 \
        --timesteps 20000 --out DIR [--address ADDR]

RLlib's current API stack (RLModule, Learner, EnvRunner): the environment is registered with a
creator that imports transfusor_env inside each EnvRunner process, so remote workers need the
package installed, not the driver's registrations. Hyper-parameters come from the same rl-zoo3
file as ``agents.train`` (``agents/hyperparams/ppo.yml``), translated to RLlib's names. The trained
module is exported into the project's policy format (safetensors + JSON, an SB3 PPO MlpPolicy with
the same layers), so that ``agents.policy_io.load_policy`` and the stress test evaluate it exactly
like a policy trained with ``agents.train``. Needs the extra: ``pip install 'transfusor-env[ray]'``.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from transfusor_agents.command_line import run_command
from transfusor_agents.policy_io import save_policy
from transfusor_agents.ray_pool import require_ray
from transfusor_agents.train import machine_record
from transfusor_agents.train_options import (
    check_count,
    load_hyperparams,
    parse_env_config,
    parse_policy_kwargs,
    qualified_env_id,
)
from transfusor_env.limits import MAX_TRAINING_PROCESSES, MAX_TRAINING_SEED, MAX_TRAINING_TIMESTEPS

RLLIB_ENV_NAME = "transfusor_rllib_env"
LOG = "progress.csv"
# RLlib's PPO module names -> SB3's PPO MlpPolicy names (separate actor and critic MLPs, tanh).
ENCODER_LAYERS = {"actor_encoder": "policy_net", "critic_encoder": "value_net"}
HEADS = {"pi": "action_net", "vf": "value_net"}


def make_flat_env(env_config: dict) -> gym.Env:
    """The environment an EnvRunner builds: imports the registering packages in the worker itself.

    :param env_config: ``{"env_id": ..., "config": {...}}`` as passed by RLlib
    """
    import highway_env  # noqa: F401  (registers highway-env's ids in this process)

    import transfusor_env  # noqa: F401  (registers the Transfusor ids in this process)

    env = gym.make(env_config["env_id"].split(":")[-1], config=dict(env_config.get("config") or {}))
    # RLlib's default encoders take flat vectors; SB3's FlattenExtractor flattens the same way (C order).
    return gym.wrappers.FlattenObservation(env)


def rllib_training_settings(hyper: dict) -> dict:
    """rl-zoo3 PPO hyper-parameters in RLlib's names (``PPOConfig.training`` arguments).

    :param hyper: the yml entry (n_steps, n_envs, batch_size, n_epochs, learning_rate, gamma, ...)
    """
    # SB3 collects n_steps per environment; the same batch per update whatever the worker count.
    batch = int(hyper.get("n_steps", 2048)) * int(hyper.get("n_envs", 1))
    settings = {
        "train_batch_size_per_learner": batch,
        "minibatch_size": int(hyper.get("batch_size", 64)),
        "num_epochs": int(hyper.get("n_epochs", 10)),
        "lr": float(hyper.get("learning_rate", 3e-4)),
        "gamma": float(hyper.get("gamma", 0.99)),
        "lambda_": float(hyper.get("gae_lambda", 0.95)),
        "clip_param": float(hyper.get("clip_range", 0.2)),
        "entropy_coeff": float(hyper.get("ent_coef", 0.0)),
        "vf_loss_coeff": float(hyper.get("vf_coef", 0.5)),
        "grad_clip": float(hyper.get("max_grad_norm", 0.5)),
    }
    if settings["minibatch_size"] > batch:
        raise ValueError(f"batch_size {settings['minibatch_size']} exceeds the batch per update {batch}")
    return settings


def hidden_layers(policy_kwargs: dict) -> list[int]:
    """The MLP widths of an SB3 net_arch (a list, or a dict whose pi and vf must agree for RLlib)."""
    net_arch = policy_kwargs.get("net_arch", [64, 64])
    if isinstance(net_arch, dict):
        if list(net_arch.get("pi", [])) != list(net_arch.get("vf", [])):
            raise ValueError(f"RLlib's default PPO module needs equal pi and vf layers, got {net_arch}")
        net_arch = net_arch["pi"]
    return [int(width) for width in net_arch]


def sb3_state_dict(rllib_state: dict[str, np.ndarray], layers: int) -> dict[str, torch.Tensor]:
    """Rename an RLlib DefaultPPOTorchRLModule state dict into SB3's PPO MlpPolicy names.

    :param rllib_state: the learner's module state (numpy arrays, separate actor and critic encoders)
    :param layers: number of hidden layers of each encoder
    """
    state: dict[str, torch.Tensor] = {}
    for encoder, sb3_net in ENCODER_LAYERS.items():
        for layer in range(layers):
            for part in ("weight", "bias"):
                source = f"encoder.{encoder}.net.mlp.{2 * layer}.{part}"
                if source not in rllib_state:
                    raise ValueError(f"the RLlib module has no {source}: not a default PPO MLP module")
                state[f"mlp_extractor.{sb3_net}.{2 * layer}.{part}"] = torch.as_tensor(rllib_state[source])
    for head, sb3_head in HEADS.items():
        for part in ("weight", "bias"):
            state[f"{sb3_head}.{part}"] = torch.as_tensor(rllib_state[f"{head}.net.mlp.0.{part}"])
    return {name: tensor.float().contiguous() for name, tensor in state.items()}


def export_policy(
    rllib_state: dict, env_id: str, env_config: dict, hidden: list[int], out: Path, training: dict
) -> Path:
    """Write an RLlib PPO module as the project's policy folder (an SB3 PPO MlpPolicy)."""
    from stable_baselines3 import PPO

    policy_kwargs = {"net_arch": {"pi": list(hidden), "vf": list(hidden)}}
    env = gym.make(env_id, config=env_config)
    model = PPO("MlpPolicy", env, policy_kwargs=policy_kwargs, device="cpu", n_steps=8, batch_size=8)
    model.policy.load_state_dict(sb3_state_dict(rllib_state, len(hidden)))
    env.close()
    return save_policy(model, out, "ppo", policy_kwargs, training)


@dataclass(frozen=True, kw_only=True)
class RllibOptions:
    """One RLlib PPO run, checked when it is made.

    :param env_id: registered environment id, e.g. 'TransfusorHighwayFast-v0'
    :param out: output folder (policy.safetensors, policy.json, progress.csv)
    :param timesteps: environment steps to sample (training stops at the first iteration past it)
    :param env_runners: remote EnvRunner workers (0 samples in the driver process)
    :param seed: seed of RLlib's workers and of the environments
    :param env_config: environment config overrides, merged over the yml's env_kwargs config
    :param address: a Ray cluster address ('auto', 'ray://host:10001'); None starts a local Ray
    :param hyperparameters: overrides of the yml entry (n_steps, batch_size, n_epochs, ...)
    :param command: the command line to record
    """

    env_id: str
    out: Path
    timesteps: int = 20000
    env_runners: int = 2
    seed: int = 0
    env_config: dict | None = None
    address: str | None = None
    hyperparameters: dict = field(default_factory=dict)
    command: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "hyperparameters", dict(self.hyperparameters or {}))
        check_count(self.timesteps, "timesteps (--timesteps)", 1, MAX_TRAINING_TIMESTEPS)
        check_count(self.env_runners, "env_runners (--env-runners)", 0, MAX_TRAINING_PROCESSES)
        check_count(self.seed, "seed (--seed)", 0, MAX_TRAINING_SEED)


@dataclass(frozen=True)
class _RllibPlan:
    """An RLlib run's options resolved against ``hyperparams/ppo.yml``."""

    qualified_env_id: str
    env_config: dict
    hidden: list[int]
    settings: dict


@dataclass(frozen=True)
class _Trained:
    """What an RLlib run leaves: the module's weights, the steps sampled and the time it took."""

    rllib_state: dict
    sampled: int
    wall_time_s: float


def _plan(options: RllibOptions) -> _RllibPlan:
    qualified = qualified_env_id(options.env_id)
    hyper = {**load_hyperparams("ppo", qualified), **options.hyperparameters}
    config = {**(hyper.get("env_kwargs") or {}).get("config", {}), **(options.env_config or {})}
    hidden = hidden_layers(parse_policy_kwargs(hyper.get("policy_kwargs")))
    return _RllibPlan(qualified, config, hidden, rllib_training_settings(hyper))


def _build_algorithm(options: RllibOptions, plan: _RllibPlan):
    """RLlib's PPO on the registered env, with the plan's settings and layers."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.tune.registry import register_env

    register_env(RLLIB_ENV_NAME, make_flat_env)
    model_config = DefaultModelConfig(
        fcnet_hiddens=plan.hidden, fcnet_activation="tanh", vf_share_layers=False
    )
    return (
        PPOConfig()
        .environment(RLLIB_ENV_NAME, env_config={"env_id": plan.qualified_env_id, "config": plan.env_config})
        .env_runners(
            num_env_runners=options.env_runners, num_envs_per_env_runner=1, num_cpus_per_env_runner=1
        )
        .learners(num_learners=0)
        .training(**plan.settings)
        .rl_module(model_config=model_config)
        .debugging(seed=options.seed)
        .build_algo()
    )


def _train_iterations(algo, timesteps: int, log_path: Path) -> _Trained:
    """Train until ``timesteps`` are sampled, a row of ``log_path`` per iteration; the module's weights."""
    from ray.rllib.core import COMPONENT_LEARNER, COMPONENT_RL_MODULE, DEFAULT_MODULE_ID

    start = time.perf_counter()
    sampled = 0
    with log_path.open("w", newline="") as log_file:
        log = csv.writer(log_file)
        log.writerow(["iteration", "env_steps", "wall_time_s", "episode_return_mean", "episode_len_mean"])
        while sampled < timesteps:
            result = algo.train()
            sampled = int(result["num_env_steps_sampled_lifetime"])
            runners = result.get("env_runners", {})
            log.writerow([
                result["training_iteration"], sampled, round(time.perf_counter() - start, 2),
                runners.get("episode_return_mean", float("nan")),
                runners.get("episode_len_mean", float("nan")),
            ])  # fmt: skip
            log_file.flush()
    wall_time = time.perf_counter() - start
    component = f"{COMPONENT_LEARNER}/{COMPONENT_RL_MODULE}"
    module_state = algo.learner_group.get_state(components=component)
    weights = module_state[COMPONENT_LEARNER][COMPONENT_RL_MODULE][DEFAULT_MODULE_ID]
    return _Trained(weights, sampled, wall_time)


def _training_record(options: RllibOptions, plan: _RllibPlan, trained: _Trained, ray_version: str) -> dict:
    """How the policy was trained, as its policy.json records it."""
    return {
        "trainer": "rllib",
        "ray_version": ray_version,
        "command": options.command,
        "env_id": options.env_id,
        "env_config": plan.env_config,
        "seed": options.seed,
        "timesteps": trained.sampled,
        "env_runners": options.env_runners,
        "address": options.address,
        "hyperparameters": {**plan.settings, "fcnet_hiddens": plan.hidden},
        "wall_time_s": round(trained.wall_time_s, 1),
        "env_steps_per_s": round(trained.sampled / trained.wall_time_s, 1),
        "machine": machine_record(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def train_rllib(options: RllibOptions) -> Path:
    """Train PPO with RLlib, log progress to CSV and export the policy folder; returns it.

    :param options: the run (see :class:`RllibOptions`)
    """
    ray = require_ray()
    plan = _plan(options)
    options.out.mkdir(parents=True, exist_ok=True)
    started_ray = not ray.is_initialized()
    if started_ray:
        ray.init(address=options.address, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})  # fmt: skip
    try:
        algo = _build_algorithm(options, plan)
        trained = _train_iterations(algo, options.timesteps, options.out / LOG)
        algo.stop()
    finally:
        if started_ray:
            ray.shutdown()
    training = _training_record(options, plan, trained, ray.__version__)
    bare_env_id = plan.qualified_env_id.split(":")[-1]
    return export_policy(
        trained.rllib_state, bare_env_id, plan.env_config, plan.hidden, options.out, training
    )


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m agents.train_rllib``."""
    parser = argparse.ArgumentParser(prog="python -m agents.train_rllib", description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, help="registered env id, e.g. TransfusorHighwayFast-v0")
    parser.add_argument("--algo", choices=["ppo"], default="ppo", help="RLlib algorithm (PPO)")
    parser.add_argument("--env-runners", type=int, default=2, help="remote EnvRunner workers (0: the driver)")
    parser.add_argument("--timesteps", type=int, default=20000, help="environment steps")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", required=True, help="output folder for the policy and its progress log")
    parser.add_argument("--env-config", default=None, help="JSON of env config overrides")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    return parser


def _run(args: argparse.Namespace) -> int:
    options = RllibOptions(
        env_id=args.env, out=Path(args.out), timesteps=args.timesteps, env_runners=args.env_runners,
        seed=args.seed, env_config=parse_env_config(args.env_config), address=args.address,
        command=args.command,
    )  # fmt: skip
    print(f"policy written to {train_rllib(options)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agents.train_rllib``: train PPO on RLlib; 0, or 2 for a user's error.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    user_errors = (ValueError, FileNotFoundError, ImportError)  # ImportError: Ray is not installed
    return run_command("agents.train_rllib", build_parser(), _run, argv, user_errors=user_errors)


if __name__ == "__main__":
    # From a checkout, ``python -m agents.train_rllib`` runs this file as ``__main__``: run the
    # installed module instead, so that worker processes and pickles name one module.
    sys.exit(importlib.import_module("transfusor_agents.train_rllib").main())
