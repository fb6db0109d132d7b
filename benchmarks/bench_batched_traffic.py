"""Parity of the batched TransfusorHighwayFast-v0 traffic and of the batched TransfusorCutInMix-v0 with the
per-episode environments, episode by episode from the same seeds and the same actions.

``--scenario traffic``: TransfusorHighwayFast-v0 with the mixture's traffic config (the benchmark's
ego), on :class:`~transfusor_env.envs.batched.highway.BatchedHighwayEngine`. ``--scenario mixture``:
TransfusorCutInMix-v0 (mixture seed per episode) on
:class:`~transfusor_env.envs.batched.mixture.BatchedCutInMixEngine`. The ego's actions are a
seeded random sequence per episode (every meta action, IDLE most often), the same in both runs.
Printed: the crash outcome's agreement, the observations' agreement to 1e-6 over the first 20
decisions, every mismatch with its seed, and both runs' episodes per second.

    python benchmarks/bench_batched_traffic.py --scenario traffic --episodes 40 --batch 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from transfusor_env.envs.batched.highway import BatchedHighwayEngine
from transfusor_env.envs.batched.mixture import BatchedCutInMixEngine
from transfusor_env.envs.cut_in_mixture import TransfusorCutInMixEnv
from transfusor_env.envs.transfusor_highway import TransfusorHighwayFastEnv

ACTION_WEIGHTS = np.array([0.1, 0.5, 0.1, 0.2, 0.1])  # LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER
DECISIONS_COMPARED = 20
TOLERANCE = 1e-6


def actions_of(seed: int, count: int = 200) -> np.ndarray:
    """The episode's ego actions: a seeded random sequence of meta actions."""
    return np.random.default_rng(seed + 7919).choice(5, size=count, p=ACTION_WEIGHTS)


def per_episode(env, seed: int) -> tuple[bool, list[np.ndarray], str, int]:
    """(crashed, observations of the reset and of each decision up to DECISIONS_COMPARED, kind, decisions)."""
    observation, info = env.reset(seed=seed)
    observations, actions = [observation], actions_of(seed)
    for t in range(10_000):
        observation, _, terminated, truncated, info = env.step(int(actions[t]))
        if len(observations) <= DECISIONS_COMPARED:
            observations.append(observation)
        if terminated or truncated:
            return bool(info["crashed"]), observations, info.get("episode_kind", "traffic"), t + 1
    raise RuntimeError("the episode did not end")


def batched(
    engine_class, config: dict | None, seeds: list[int], batch: int, batch_sampling: bool
) -> dict[int, tuple]:
    """seed -> (crashed, observations, kind) of every seed's episode on the batched engine."""
    queue = list(seeds)[::-1]
    running: dict[int, int] = {}

    def source(slot: int):
        if not queue:
            return None
        running[slot] = queue.pop()
        return running[slot], None

    engine = engine_class(min(batch, len(seeds)), source, config, batch_sampling)
    results: dict[int, tuple] = {}
    observations = engine.reset()
    recorded = {slot: [observations[slot]] for slot in np.flatnonzero(engine.active)}
    step_of = {slot: 0 for slot in recorded}
    while engine.active.any():
        actions = np.array(
            [actions_of(running[s])[step_of[s]] if engine.active[s] else 0 for s in range(engine.n)]
        )
        before = {slot: running[slot] for slot in np.flatnonzero(engine.active)}
        observations, _, terminated, truncated, infos = engine.step(actions)
        for slot, seed in before.items():
            info = infos[slot]
            ended = bool(terminated[slot] or truncated[slot])
            if len(recorded[slot]) <= DECISIONS_COMPARED:
                recorded[slot].append(info["final_observation"] if ended else observations[slot])
            step_of[slot] += 1
            if ended:
                kind = info.get("episode_kind", "traffic")
                results[seed] = (bool(info["crashed"]), recorded[slot], kind, step_of[slot])
                if engine.active[slot]:
                    recorded[slot], step_of[slot] = [observations[slot]], 0
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", choices=("traffic", "mixture"), default="traffic")
    parser.add_argument("--episodes", type=int, default=40, help="episodes (seeds 0..episodes-1)")
    parser.add_argument("--batch", type=int, default=20, help="batched episodes at once")
    parser.add_argument(
        "--exact-sampling", action="store_true", help="the engines' batch_sampling off: bit-for-bit samples"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.batch < 1:
        parser.error("--episodes and --batch must be >= 1")
    seeds = list(range(args.episodes))
    if args.scenario == "traffic":
        config = TransfusorCutInMixEnv.default_config()["traffic"]
        env, engine_class = TransfusorHighwayFastEnv(config=config), BatchedHighwayEngine
    else:
        config = None
        env, engine_class = TransfusorCutInMixEnv(), BatchedCutInMixEngine
    started = time.process_time()
    reference = {seed: per_episode(env, seed) for seed in seeds}
    reference_s = time.process_time() - started
    started = time.process_time()
    results = batched(engine_class, config, seeds, args.batch, not args.exact_sampling)
    batched_s = time.process_time() - started
    crash_mismatches, observation_mismatches, length_mismatches = [], [], []
    for seed in seeds:
        crashed, observations, kind, decisions = reference[seed]
        other_crashed, other_observations, _, other_decisions = results[seed]
        if crashed != other_crashed:
            crash_mismatches.append((seed, kind, crashed, other_crashed))
        if decisions != other_decisions:
            length_mismatches.append((seed, kind, decisions, other_decisions))
        for t, (a, b) in enumerate(zip(observations, other_observations, strict=False)):
            error = float(np.max(np.abs(a - b)))
            if len(observations) != len(other_observations) or error > TOLERANCE:
                lengths = len(observations), len(other_observations)
                observation_mismatches.append((seed, kind, t, error, *lengths))
                break
    n = len(seeds)
    sampling = "exact" if args.exact_sampling else "batch (drawn rows only)"
    print(f"scenario {args.scenario}: {n} episodes, batch {args.batch}, sampling {sampling}")
    print(f"crash outcome identical: {n - len(crash_mismatches)}/{n}")
    print(f"observations within {TOLERANCE:g} over the first {DECISIONS_COMPARED} decisions: "
          f"{n - len(observation_mismatches)}/{n}")  # fmt: skip
    print(f"episode length identical: {n - len(length_mismatches)}/{n}")
    for seed, kind, expected, got in length_mismatches:
        print(f"  length mismatch: seed {seed} ({kind}) per-episode {expected} decisions, batched {got}")
    for seed, kind, expected, got in crash_mismatches:
        print(f"  crash mismatch: seed {seed} ({kind}) per-episode {expected}, batched {got}")
    for seed, kind, t, error, length, other_length in observation_mismatches:
        print(f"  observation mismatch: seed {seed} ({kind}) decision {t}: max error {error:.3g} "
              f"(recorded {length} vs {other_length})")  # fmt: skip
    print(f"per-episode {n / reference_s:.1f} episodes/s, batched {n / batched_s:.1f} episodes/s "
          f"(process time), ratio {reference_s / batched_s:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
