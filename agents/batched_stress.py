"""The stress test's cut-in suite on the batched engine (``python -m agents.stress_test --engine batched``).

A chunk of the suite's tasks (one policy's) runs on one
:class:`~transfusor_env.envs.batched.engine.BatchedCutInEngine`, the policy acting on the whole
batch at once (the batched reference drivers, or one forward pass of a policy), and each task's
result is the dict ``agents.stress_test.run_episode`` returns for it, with the CPU time of the
chunk shared out evenly. The per-episode engine stays the reference.
"""

from __future__ import annotations

import time

import numpy as np

from transfusor_agents.reference_drivers import (
    CAUTIOUS_COMFORT_DECELERATION,
    CAUTIOUS_TIME_HEADWAY,
    REFERENCE_DRIVERS,
)
from transfusor_agents.stress_test import episode_result, task_scenario

BATCH = 256  # episodes at once: beyond it the batch's arrays outgrow the CPU's caches for little gain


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
    if policy == "idm_cautious":
        return lambda engine: batched_driver(
            "idm", engine, time_headway=CAUTIOUS_TIME_HEADWAY,
            comfort_deceleration=CAUTIOUS_COMFORT_DECELERATION,
        )  # fmt: skip

    def build(engine):
        from transfusor_agents.policy_io import load_policy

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
    episodes = [(t.seed, {"config": {"cut_in_scenario": task_scenario(t)}}) for t in tasks]
    outcomes, _ = run_episodes(episodes, _actor(tasks[0].policy), batch, config=dict(env_overrides) or None)
    cpu_s = (time.process_time() - started) / len(tasks)
    return [
        (
            index,
            episode_result(
                task,
                crashed=outcome.crashed,
                start_x=outcome.start_x,
                end_x=outcome.end_x,
                start_speed=outcome.start_speed,
                speeds=outcome.speeds,
                cpu_s=cpu_s,
                cut_in=outcome.cut_in,
            ),
        )  # fmt: skip
        for (index, task), outcome in zip(chunk, outcomes, strict=True)
    ]
