"""Parity and speed of the batched cut-in engine against TransfusorCutIn-v0, side by side in one run.

Prints one JSON document (and writes it with --out):

- ``parity``: the stress test's cut-in episodes (its grid of labels x gaps x relative speeds,
  episode k of cell i with seed + 1000 i + k, cells first), ``--episodes`` of them split between
  the ``idm`` and ``constant`` reference drivers and the shipped policy ``--policy``, each run by
  the per-episode env and by the engine: the crash outcome (targets: identical in >= 99 %), the
  minimum TTC (within 1 % where finite) and the observations over the first 20 decisions (equal
  to 1e-6), every mismatch listed with its seed;
- ``speed``: episodes per CPU second (per core) of both engines on ``--speed-episodes`` grid
  episodes with the ``idm`` driver (target >= 10x), and the share of the engine's time spent in
  the per-episode resets it starts each episode from.

Measured on 16b25b6 (2 cores shared with four other jobs, load ~9; figures per CPU second):
parity on 1,000 episodes (2ad7ce6) and 300 more (--seed 1, 16b25b6): crash, min TTC and
observations all within their tolerances in 100 %, no mismatch, largest observation difference
6e-7 (batch sampling's float32 rows); speed on 500 idm episodes: 3.26 vs 28.9 episodes per
CPU second, 8.8x, 78 % of the batched engine's time in the episode starts (the Transfusor rows,
~2/3 of it, then highway-env's reset).

Measured on 4f13abb (sample_rows, the planner seam, plan_manoeuvre vectorised on straight lanes;
load ~15 on the 2 cores): parity on 1,020 episodes (--episodes 390, 300 --seed 1, 330 --seed 2)
all within tolerance, no mismatch, largest observation difference 5.4e-7; speed on 300 idm
episodes: 3.57 vs 33.8 episodes per CPU second, 9.5x (target 10x missed), 77 % of the batched
time in the starts. Per batched episode
(~30 ms CPU): its cutter's one sampled row ~18-19 ms (20 network passes of ~0.95 ms: the default
10-step DPM-Solver++ with guidance, compute-bound, no faster per row in larger batches), highway-env's
reset 3.2 ms, path fitting 1.5 ms, the batched simulation 5.8 ms. The sampling alone caps the
ratio near 14x at parity; more needs a cheaper network pass (transfusor_env/model/numpy_transfusor.py).

With the one-pass student (--checkpoint transfusor_distilled): benchmarks/results/bench_batched_student.md.

Usage: python benchmarks/bench_batched.py [--episodes 1000] [--speed-episodes 300] [--batch 256]
       [--policy ego_highway] [--seed 0] [--skip parity|speed] [--checkpoint NAME] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # per-core figures: one thread everywhere
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import transfusor_env  # noqa: E402, F401  (registers the environments)
from transfusor_agents.reference_drivers import REFERENCE_DRIVERS, reference_driver  # noqa: E402
from transfusor_env.envs.batched.drivers import batched_driver  # noqa: E402
from transfusor_env.envs.batched.engine import BatchedCutInEngine  # noqa: E402
from transfusor_env.envs.batched.runner import run_episodes  # noqa: E402
from transfusor_env.envs.cut_in import BENCHMARK_GAPS, BENCHMARK_RELATIVE_SPEEDS, CUT_IN_LABELS  # noqa: E402

CUT_IN_ENV = "transfusor_env:TransfusorCutIn-v0"
OBSERVED_DECISIONS = 20
OBS_TOLERANCE = 1e-6
TTC_TOLERANCE = 0.01


@dataclass(frozen=True)
class Episode:
    """One benchmark episode: a grid cell and its seed."""

    label: str
    gap: float
    relative_speed: float
    seed: int

    @property
    def options(self) -> dict:
        scenario = {"label": self.label, "onset_gap": self.gap, "relative_speed": self.relative_speed}
        return {"config": {"cut_in_scenario": scenario}}


@dataclass
class Outcome:
    """What parity compares: the crash, the cut-in's measures, the first observations."""

    crashed: bool
    cut_in: dict
    observations: list = field(default_factory=list)


def grid_episodes(count: int, seed: int = 0) -> list[Episode]:
    """``count`` stress-test episodes: episode 0 of every cell, then episode 1, ... (its seeds)."""
    cells = [(label, gap, speed) for label in CUT_IN_LABELS for gap in BENCHMARK_GAPS
             for speed in BENCHMARK_RELATIVE_SPEEDS]  # fmt: skip
    return [
        Episode(*cells[j % len(cells)], seed + 1000 * (j % len(cells)) + j // len(cells))
        for j in range(count)
    ]


def _policy_actor(policy: str, env):
    from transfusor_agents.policy_io import load_policy

    model = load_policy(policy, env)

    def act(observations: np.ndarray) -> np.ndarray:
        actions, _ = model.predict(observations, deterministic=True)
        return np.asarray(actions).reshape(-1)

    return act


def run_per_episode(
    episodes: list[Episode], driver: str, record: bool = True, config: dict | None = None
) -> list[Outcome]:
    """Each episode on TransfusorCutIn-v0 (with ``config``), as agents.stress_test.run_episode runs it."""
    env = gym.make(CUT_IN_ENV, config=config)
    if driver in REFERENCE_DRIVERS:
        actor = reference_driver(driver, env)
    else:
        batch_actor = _policy_actor(driver, env)

        def actor(observation):
            return int(batch_actor(observation[None])[0])

    outcomes = []
    for episode in episodes:
        obs, info = env.reset(seed=episode.seed, options=episode.options)
        observed, done = [obs] if record else [], False
        while not done:
            obs, _, terminated, truncated, info = env.step(actor(obs))
            done = terminated or truncated
            if record and len(observed) <= OBSERVED_DECISIONS:
                observed.append(obs)
        outcomes.append(Outcome(bool(env.unwrapped.vehicle.crashed), info["cut_in"], observed))
    env.close()
    return outcomes


def run_batched(
    episodes: list[Episode], driver: str, batch: int, record: bool = True, config: dict | None = None
) -> tuple[list[Outcome], BatchedCutInEngine]:
    """The same episodes on the batched engine, ``batch`` at a time (slots refill from the list)."""
    if driver in REFERENCE_DRIVERS:
        actor = lambda engine: batched_driver(driver, engine)  # noqa: E731
    else:
        policy = _policy_actor(driver, gym.make(CUT_IN_ENV, config=config))
        actor = lambda engine: policy  # noqa: E731
    tasks = [(e.seed, e.options) for e in episodes]
    outcomes, engine = run_episodes(
        tasks, actor, batch, config=config, record=OBSERVED_DECISIONS if record else 0
    )
    return [Outcome(o.crashed, o.cut_in, o.observations) for o in outcomes], engine


def _ttc_close(a: float, b: float) -> bool:
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= TTC_TOLERANCE * max(abs(a), abs(b), 1e-12)


def compare(episodes: list[Episode], reference: list[Outcome], batched: list[Outcome]) -> dict:
    """Crash, min TTC and observation parity; every mismatch with its seed."""
    mismatches, differences = [], []
    crash_same = ttc_same = obs_same = 0
    for episode, ref, bat in zip(episodes, reference, batched, strict=True):
        problems = []
        crash_same += ref.crashed == bat.crashed
        if ref.crashed != bat.crashed:
            problems.append(f"crashed {ref.crashed} vs {bat.crashed}")
        ttc_ok = _ttc_close(ref.cut_in["min_ttc"], bat.cut_in["min_ttc"])
        ttc_same += ttc_ok
        if not ttc_ok:
            problems.append(f"min_ttc {ref.cut_in['min_ttc']} vs {bat.cut_in['min_ttc']}")
        count = min(len(ref.observations), len(bat.observations))
        pairs = zip(ref.observations[:count], bat.observations[:count], strict=True)
        worst = max((float(np.abs(a - b).max()) for a, b in pairs), default=0.0)
        differences.append(worst)
        obs_ok = worst <= OBS_TOLERANCE and len(ref.observations) == len(bat.observations)
        obs_same += obs_ok
        if not obs_ok:
            problems.append(
                f"observations differ by {worst:.3g} ({len(ref.observations)} vs {len(bat.observations)})"
            )
        if problems:
            mismatches.append({"seed": episode.seed, "label": episode.label, "gap": episode.gap,
                               "relative_speed": episode.relative_speed, "problems": problems})  # fmt: skip
    n = len(episodes)
    return {
        "episodes": n,
        "crash_identical": crash_same / n,
        "min_ttc_within_1_percent": ttc_same / n,
        "observations_within_1e-6": obs_same / n,
        "max_observation_difference": max(differences, default=0.0),
        "crashes_per_episode_engine": sum(r.crashed for r in reference),
        "cut_in_identical": sum(r.cut_in == b.cut_in for r, b in zip(reference, batched, strict=True)) / n,
        "mismatches": mismatches,
    }


def parity(episodes: int, policy: str, batch: int, seed: int, config: dict | None = None) -> dict:
    drivers = ("idm", "constant", policy)
    grid = grid_episodes(episodes, seed)
    result = {}
    for k, driver in enumerate(drivers):
        chosen = grid[k :: len(drivers)]
        reference = run_per_episode(chosen, driver, config=config)
        batched, _ = run_batched(chosen, driver, batch, config=config)
        result[driver] = compare(chosen, reference, batched)
    total = sum(r["episodes"] for r in result.values())
    result["all"] = {
        key: sum(r[key] * r["episodes"] for r in result.values()) / total
        for key in ("crash_identical", "min_ttc_within_1_percent", "observations_within_1e-6")
    }
    result["all"]["episodes"] = total
    result["all"]["passes"] = (
        result["all"]["crash_identical"] >= 0.99
        and result["all"]["min_ttc_within_1_percent"] >= 0.99
        and result["all"]["observations_within_1e-6"] >= 0.99
    )
    return result


def speed(episodes: int, batch: int, seed: int, config: dict | None = None) -> dict:
    """Episodes per CPU second of both engines with the idm driver, on the same grid episodes."""
    grid = grid_episodes(episodes, seed + 7)
    # warm-up: the sampler's checkpoint is loaded once
    run_per_episode(grid[:2], "idm", record=False, config=config)
    started = time.process_time()
    run_per_episode(grid, "idm", record=False, config=config)
    per_episode_s = time.process_time() - started
    started = time.process_time()
    _, engine = run_batched(grid, "idm", batch, record=False, config=config)
    batched_s = time.process_time() - started
    return {
        "episodes": episodes,
        "batch": batch,
        "driver": "idm",
        "per_episode_engine": {
            "cpu_s": round(per_episode_s, 2),
            "episodes_per_cpu_s": episodes / per_episode_s,
        },
        "batched_engine": {
            "cpu_s": round(batched_s, 2),
            "episodes_per_cpu_s": episodes / batched_s,
            "reset_share": engine.reset_s / batched_s,
        },
        "ratio": per_episode_s / batched_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--episodes", type=int, default=1000, help="parity episodes, split over the 3 drivers"
    )
    parser.add_argument("--speed-episodes", type=int, default=300, help="episodes of the speed comparison")
    parser.add_argument("--batch", type=int, default=256, help="episodes the engine runs at once")
    parser.add_argument("--policy", default="ego_highway", help="the shipped policy of the parity runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip", default="", help="comma-separated sections to skip: parity, speed")
    parser.add_argument(
        "--checkpoint", default=None, help="the cutters' sampler checkpoint (default: the environments')"
    )
    parser.add_argument("--out", default=None, help="also write the JSON document here")
    args = parser.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    config = None if args.checkpoint is None else {"transfusor": {"checkpoint": args.checkpoint}}
    import torch

    torch.set_num_threads(1)
    document: dict = {"checkpoint": args.checkpoint}
    if "speed" not in skip:
        document["speed"] = speed(args.speed_episodes, args.batch, args.seed, config)
    if "parity" not in skip:
        document["parity"] = parity(args.episodes, args.policy, args.batch, args.seed, config)
    text = json.dumps(document, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
