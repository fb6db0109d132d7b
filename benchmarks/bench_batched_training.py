"""Environment steps per second of TransfusorCutInMix-v0 under SB3 DQN training: per-episode vs batched.

Side by side in one run: SB3's DQN with agents/hyperparams/dqn.yml's TransfusorCutInMix-v0
settings (MLP 256x256, its learning rate, buffer, warm-up, train frequency, target updates) learns
for the same number of environment steps on (a) the per-episode env in a DummyVecEnv and (b) the
batched mixture (:class:`~transfusor_env.envs.batched.mixture.BatchedCutInMixVecEnv`) with
``--n-envs`` episodes in one process, in ``--rounds`` alternating rounds (a shared 2-core machine
moves one run's speed by a quarter from one minute to the next). Printed: each round's environment
steps per second of process time (one thread each) and wall time and their ratio, the median
ratio over the rounds, and with ``--profile`` the top functions by cumulative process time of a
last, profiled batched run.

    python benchmarks/bench_batched_training.py --steps 6000 --n-envs 64 --rounds 3 [--checkpoint NAME]
"""

from __future__ import annotations

import argparse
import ast
import cProfile
import io
import pstats
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import DummyVecEnv

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.envs.batched.mixture import BatchedCutInMixVecEnv

ENV_ID = "TransfusorCutInMix-v0"
HYPERPARAMS = Path(__file__).resolve().parents[1] / "agents" / "hyperparams" / "dqn.yml"
NOT_DQN_ARGUMENTS = ("n_timesteps", "policy", "env_kwargs")


def dqn_settings() -> tuple[str, dict]:
    """(policy, DQN keyword arguments) of dqn.yml's TransfusorCutInMix-v0 entry."""
    entry = dict(yaml.safe_load(HYPERPARAMS.read_text())[ENV_ID])
    policy = entry["policy"]
    kwargs = {k: v for k, v in entry.items() if k not in NOT_DQN_ARGUMENTS}
    if "policy_kwargs" in kwargs:
        call = ast.parse(kwargs["policy_kwargs"], mode="eval").body  # "dict(net_arch=[256, 256])"
        if not (isinstance(call, ast.Call) and getattr(call.func, "id", None) == "dict" and not call.args):
            raise ValueError(f"policy_kwargs {kwargs['policy_kwargs']!r} is not a dict(...) of literals")
        kwargs["policy_kwargs"] = {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
    return policy, kwargs


def make_model(env, seed: int) -> DQN:
    """DQN with dqn.yml's TransfusorCutInMix-v0 settings on ``env``."""
    policy, kwargs = dqn_settings()
    return DQN(policy, env, seed=seed, verbose=0, device="cpu", **kwargs)


def steps_per_second(env, steps: int, seed: int) -> tuple[float, float]:
    """(steps per process-second, steps per wall-second) of DQN learning ``steps`` environment steps."""
    model = make_model(env, seed)
    cpu, wall = time.process_time(), time.perf_counter()
    model.learn(total_timesteps=steps)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    return model.num_timesteps / cpu, model.num_timesteps / wall


def profile_of(env, steps: int, seed: int) -> str:
    """The top functions by cumulative process time of DQN learning ``steps`` on ``env``."""
    model = make_model(env, seed)
    profiler = cProfile.Profile(time.process_time)
    profiler.runcall(model.learn, total_timesteps=steps)
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("cumulative").print_stats(30)
    return out.getvalue()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=6000, help="environment steps each run learns for")
    parser.add_argument("--n-envs", type=int, default=64, help="episodes of the batched VecEnv")
    parser.add_argument("--rounds", type=int, default=3, help="alternating per-episode and batched rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="print a batched run's profile")
    parser.add_argument(
        "--checkpoint", default=None, help="the Transfusor vehicles' checkpoint (default: the environments')"
    )
    args = parser.parse_args(argv)
    sampler = {"transfusor": {"checkpoint": args.checkpoint}}
    config = None if args.checkpoint is None else {"traffic": sampler, "cut_in": sampler}
    if args.steps < 1 or args.n_envs < 1 or args.rounds < 1:
        parser.error("--steps, --n-envs and --rounds must be >= 1")
    torch.set_num_threads(1)  # one core each, as the targets count
    checkpoint = args.checkpoint or "the default checkpoint"
    print(f"{ENV_ID} ({checkpoint}), DQN ({HYPERPARAMS.name}), {args.steps} environment steps each run")
    ratios = []
    for round_index in range(args.rounds):
        per_episode = DummyVecEnv([lambda: gym.make(ENV_ID, config=config)])
        per_episode.seed(args.seed)
        reference_cpu, reference_wall = steps_per_second(per_episode, args.steps, args.seed)
        per_episode.close()
        batched = BatchedCutInMixVecEnv(args.n_envs, config)
        batched.seed(args.seed)
        batched_cpu, batched_wall = steps_per_second(batched, args.steps, args.seed)
        batched.close()
        rows = (("per-episode DummyVecEnv(1)", reference_cpu, reference_wall),
                (f"batched VecEnv({args.n_envs})", batched_cpu, batched_wall))  # fmt: skip
        print(f"round {round_index + 1}:")
        for name, cpu, wall in rows:
            print(f"  {name:28s} {cpu:8.1f} steps/s process time, {wall:8.1f} steps/s wall")
        ratios.append((batched_cpu / reference_cpu, batched_wall / reference_wall))
        print(f"  ratio: {ratios[-1][0]:.2f}x process time, {ratios[-1][1]:.2f}x wall")
    cpu_ratio, wall_ratio = (float(np.median([r[k] for r in ratios])) for k in (0, 1))
    print(f"median ratio over {args.rounds} rounds: {cpu_ratio:.2f}x process time, {wall_ratio:.2f}x wall "
          "(target >= 10x)")  # fmt: skip
    if args.profile:  # a last batched run, profiled (in process time)
        batched = BatchedCutInMixVecEnv(args.n_envs, config)
        batched.seed(args.seed)
        print(profile_of(batched, args.steps, args.seed))
        batched.close()


if __name__ == "__main__":
    main()
