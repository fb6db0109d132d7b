"""The stress test's cut-in suite on the batched engine (``python -m agents.stress_test --engine batched``).

A chunk of the suite's tasks (one policy's) runs on one
:class:`~transfusor_env.envs.batched.engine.BatchedCutInEngine`, the policy acting on the whole
batch at once (the batched reference drivers, or one forward pass of a policy), and each task's
result is the dict ``agents.stress_test.run_episode`` returns for it, with the CPU time of the
chunk shared out evenly. The per-episode engine stays the reference.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from agents.reference_drivers import REFERENCE_DRIVERS

BATCH = 256  # episodes at once: beyond it the batch's arrays outgrow the CPU's caches for little gain
CUT_IN_FIELDS = ("min_ttc", "min_gap", "peak_deceleration", "time_ttc_below_1_5", "collided_with_cutter",
                 "collided_with_other")  # fmt: skip


def chunks(indexed_tasks: list, workers: int) -> list[list]:
    """The (index, task) pairs split per policy, then into about ``workers`` chunks of at least BATCH."""
    by_policy: dict[str, list] = {}
    for item in indexed_tasks:
        by_policy.setdefault(item[1].policy, []).append(item)
    result = []
    for items in by_policy.values():
        count = max(1, min(workers, len(items) // BATCH))
        result += [items[k::count] for k in range(count)]
    return result


def _actor(policy: str):
    from transfusor_env.envs.batched.drivers import batched_driver

    if policy in REFERENCE_DRIVERS:
        return lambda engine: batched_driver(policy, engine)

    def build(engine):
        from agents.policy_io import load_policy

        model = load_policy(policy, engine.env)

        def act(observations: np.ndarray) -> np.ndarray:
            actions, _ = model.predict(observations, deterministic=True)
            return np.asarray(actions).reshape(-1)

        return act

    return build


def run_chunk(chunk: list, env_overrides: dict, batch: int = BATCH) -> list[tuple[int, dict]]:
    """(index, result) of each (index, cut-in task) of one policy's chunk."""
    from transfusor_env.envs.batched.runner import run_episodes

    if not chunk:
        return []
    started = time.process_time()
    tasks = [task for _, task in chunk]
    episodes = [
        (
            t.seed,
            {
                "config": {
                    "cut_in_scenario": {"label": t.label, "gap": t.gap, "relative_speed": t.relative_speed}
                }
            },
        )
        for t in tasks
    ]
    outcomes, _ = run_episodes(episodes, _actor(tasks[0].policy), batch, config=dict(env_overrides) or None)
    cpu_s = (time.process_time() - started) / len(tasks)
    results = []
    for (index, task), outcome in zip(chunk, outcomes, strict=True):
        result = {
            **asdict(task),
            "crashed": outcome.crashed,
            "distance_km": (outcome.end_x - outcome.start_x) / 1000.0,
            "mean_speed": float(np.mean(outcome.speeds)),
            "cpu_s": cpu_s,
        }
        result.update({key: outcome.cut_in[key] for key in CUT_IN_FIELDS})
        results.append((index, result))
    return results
