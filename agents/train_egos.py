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
it does not train on). Each run is :func:`agents.train.train` in a process of its
own, ``--jobs`` at a time (one core each); a run whose folder holds a resume state resumes, one
that is finished is skipped, so the command can be repeated until every run is done. Runs go to
``OUT/{setup}_seed{k}/``.
"""

from __future__ import annotations

import argparse
import copy
import shlex
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from agents.policy_io import ALGORITHMS
from agents.train import RESUME, STATE_JSON, load_hyperparams, train
from transfusor_env.envs.cut_in import BENCHMARK_EGO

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
    import json

    import torch

    torch.set_num_threads(1)  # one core a run: --jobs runs share the machine
    env_id, env_config = SETUPS[setup]
    folder = run_folder(out, setup, seed)
    # The entry's env_kwargs belong to TransfusorCutInMix-v0: the setup states its own config.
    hyperparameters = {**load_hyperparams(algo, HYPERPARAMETER_ENTRY), "env_kwargs": {}}
    state = folder / RESUME / STATE_JSON
    done = json.loads(state.read_text())["num_timesteps"] if state.is_file() else 0
    if done >= timesteps and (folder / "policy.json").is_file():
        return f"{folder}: {done} steps, finished"
    train(
        env_id, algo, timesteps, 1, seed, folder, copy.deepcopy(env_config), eval_freq=5000,
        eval_episodes=eval_episodes,
        progress_bar=False, command=command, hyperparameters=hyperparameters, tensorboard=False,
        resume=done > 0, keep="best",
    )  # fmt: skip
    return f"{folder}: trained to {timesteps} steps"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.train_egos", description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default="dqn", help="SB3 algorithm")
    parser.add_argument("--setup", action="append", choices=sorted(SETUPS), help="setups (default: both)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--timesteps", type=int, default=100_000, help="environment steps per run")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time, one core each")
    parser.add_argument("--out", default="runs/egos", help="folder of the runs")
    parser.add_argument("--eval-episodes", type=int, default=10, help="greedy episodes per evaluation")
    args = parser.parse_args(argv)
    if min(args.jobs, args.timesteps, args.eval_episodes) < 1:
        print("agents.train_egos: error: --jobs, --timesteps and --eval-episodes must be >= 1",
              file=sys.stderr)  # fmt: skip
        return 2
    command = shlex.join(["python", "-m", "agents.train_egos", *(sys.argv[1:] if argv is None else argv)])
    runs = [(setup, seed) for seed in args.seeds for setup in (args.setup or list(SETUPS))]
    failed = 0
    with ProcessPoolExecutor(args.jobs, mp_context=get_context("forkserver")) as pool:
        futures = {
            pool.submit(
                _train_one, *run, args.algo, args.timesteps, Path(args.out), command, args.eval_episodes
            ): run
            for run in runs
        }
        for future in as_completed(futures):
            try:
                print(future.result(), flush=True)
            except (ValueError, FileNotFoundError) as error:
                failed += 1
                print(f"agents.train_egos: error in {futures[future]}: {error}", file=sys.stderr, flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
