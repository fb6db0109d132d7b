"""Train the benchmark's ego policies in pairs: highway-env traffic against human-like cut-ins.

    python -m agents.train_egos [--algo dqn] [--setup highway --setup transfusor] [--seeds 0 1 2]
        [--timesteps 100000] [--jobs 2] [--out runs/egos]

Two setups, one variable changed: the traffic the ego trains in.

- ``highway``: TransfusorHighwayFast-v0 with ``config["transfusor"]["enabled"]`` False, which is
  highway-fast-v0's scenes (IDM/MOBIL traffic) on the accelerated core.
- ``transfusor``: TransfusorCutInMix-v0, half its episodes naturalistic traffic with
  Transfusor-driven lane changes, half one controlled cut-in of any label with a gap and a
  relative speed drawn over the benchmark's range.

Both use the benchmark's ego (target speeds 0..30 m/s, 2.5 decisions per second, a 10 Hz
simulation), the same algorithm, steps, seeds and hyper-parameters (the TransfusorCutInMix-v0 entry
of ``agents/hyperparams/{algo}.yml``). A run keeps the policy of its best greedy evaluation
(highest mean reward, every 5,000 steps, ``--eval-episodes`` episodes of its own traffic on seeds
it does not train on). Each run is :func:`transfusor_agents.train.train` in a process of its
own, ``--jobs`` at a time (one core each); a run whose folder holds a resume state resumes, one
that is finished is skipped, so the command can be repeated until every run is done. Runs go to
``OUT/{setup}_seed{k}/``; each holds its folder's lock while it trains, so a second command on
the same runs fails for them at once instead of writing the same files. A seed or setup named
twice is refused.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from transfusor_agents.command_line import run_command
from transfusor_agents.policy_io import ALGORITHMS
from transfusor_agents.resume import RESUME, STATE_JSON, read_training_state
from transfusor_agents.train import USER_ERRORS, WRITE_ERRORS, train
from transfusor_agents.train_options import TrainOptions, check_count, load_hyperparams
from transfusor_env.envs.cut_in import BENCHMARK_EGO
from transfusor_env.limits import (
    MAX_EVAL_EPISODES,
    MAX_TRAINING_PROCESSES,
    MAX_TRAINING_SEED,
    MAX_TRAINING_TIMESTEPS,
)

HYPERPARAMETER_ENTRY = "TransfusorCutInMix-v0"
SETUPS: dict[str, tuple[str, dict]] = {
    "highway": ("TransfusorHighwayFast-v0", {"transfusor": {"enabled": False}, **BENCHMARK_EGO}),
    "transfusor": ("TransfusorCutInMix-v0", {}),
}


def run_folder(out: Path, setup: str, seed: int) -> Path:
    return out / f"{setup}_seed{seed}"


def _train_one(
    setup: str, seed: int, algo: str, timesteps: int, out: Path, command: str, eval_episodes: int
) -> str:
    import torch

    torch.set_num_threads(1)  # one core a run: --jobs runs share the machine
    env_id, env_config = SETUPS[setup]
    folder = run_folder(out, setup, seed)
    # The entry's env_kwargs belong to TransfusorCutInMix-v0: the setup states its own config.
    hyperparameters = {**load_hyperparams(algo, HYPERPARAMETER_ENTRY), "env_kwargs": {}}
    state = folder / RESUME / STATE_JSON
    done = read_training_state(folder / RESUME)["num_timesteps"] if state.is_file() else 0
    if done >= timesteps and (folder / "policy.json").is_file():
        return f"{folder}: {done} steps, finished"
    options = TrainOptions(
        env_id=env_id, out=folder, algo=algo, timesteps=timesteps, seed=seed,
        env_config=copy.deepcopy(env_config), eval_freq=5000, eval_episodes=eval_episodes, keep="best",
        resume=done > 0, hyperparameters=hyperparameters, tensorboard=False, progress_bar=False,
        command=command,
    )  # fmt: skip
    train(options)
    return f"{folder}: trained to {timesteps} steps"


def check_arguments(args: argparse.Namespace) -> None:
    """ValueError naming the option, with its valid values, for counts out of range or repeated runs.

    A seed or setup named twice would train one run folder twice, concurrently with --jobs > 1.
    """
    check_count(args.jobs, "--jobs", 1, MAX_TRAINING_PROCESSES)
    check_count(args.timesteps, "--timesteps", 1, MAX_TRAINING_TIMESTEPS)
    check_count(args.eval_episodes, "--eval-episodes", 1, MAX_EVAL_EPISODES)
    for seed in args.seeds:
        check_count(seed, "--seeds", 0, MAX_TRAINING_SEED)
    for option, values in (("--seeds", args.seeds), ("--setup", args.setup or [])):
        repeated = sorted({value for value in values if values.count(value) > 1}, key=str)
        if repeated:
            raise ValueError(
                f"{option} names {', '.join(map(str, repeated))} more than once; each run trains once"
            )


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m agents.train_egos``."""
    parser = argparse.ArgumentParser(prog="python -m agents.train_egos", description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default="dqn", help="SB3 algorithm")
    parser.add_argument("--setup", action="append", choices=sorted(SETUPS), help="setups (default: both)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--timesteps", type=int, default=100_000, help="environment steps per run")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time, one core each")
    parser.add_argument("--out", default="runs/egos", help="folder of the runs")
    parser.add_argument("--eval-episodes", type=int, default=10, help="greedy episodes per evaluation")
    return parser


def _run(args: argparse.Namespace) -> int:
    check_arguments(args)
    runs = [(setup, seed) for seed in args.seeds for setup in (args.setup or list(SETUPS))]
    failed = 0
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("forkserver")) as pool:
        futures = {
            pool.submit(
                _train_one, *run, args.algo, args.timesteps, Path(args.out), args.command, args.eval_episodes
            ): run
            for run in runs
        }
        for future in as_completed(futures):
            try:
                print(future.result(), flush=True)
            except (*USER_ERRORS, *WRITE_ERRORS) as error:  # one run's failure, told; the others go on
                failed += 1
                print(f"agents.train_egos: error in {futures[future]}: {error}", file=sys.stderr, flush=True)
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agents.train_egos``: train every (setup, seed) run; 1 if any failed, 2 for bad options.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    return run_command("agents.train_egos", build_parser(), _run, argv)


if __name__ == "__main__":
    # From a checkout, ``python -m agents.train_egos`` runs this file as ``__main__``: run the
    # installed module instead, so that worker processes and pickles name one module.
    sys.exit(importlib.import_module("transfusor_agents.train_egos").main())
