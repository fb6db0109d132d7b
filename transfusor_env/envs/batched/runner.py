"""Run a list of cut-in episodes on the batched engine, ``batch`` at a time, and collect each one's outcome.

The engine's slots take the episodes in order as they free up; each outcome is what a per-episode
run reads at the end (the crash, ``info["cut_in"]``, the ego's travel and speeds) and, if asked,
the first observations (the reset's, then one per decision).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from transfusor_env.envs.batched.engine import BatchedCutInEngine

# The engine -> observations (N, ...) -> actions (N,): a batched driver or a policy's forward pass.
ActorFactory = Callable[[BatchedCutInEngine], Callable[[np.ndarray], np.ndarray]]


@dataclass
class EpisodeOutcome:
    """One finished episode."""

    seed: int
    crashed: bool
    cut_in: dict
    start_x: float
    end_x: float
    start_speed: float
    speeds: list[float] = field(default_factory=list)  # the ego's after each decision
    observations: list[np.ndarray] = field(default_factory=list)


def run_episodes(
    tasks: Sequence[tuple[int, dict | None]],
    actor: ActorFactory,
    batch: int = 256,
    config: dict | None = None,
    record: int = 0,
    batch_sampling: bool = True,
) -> tuple[list[EpisodeOutcome], BatchedCutInEngine]:
    """Every task's episode on one engine; the outcomes in the tasks' order, and the engine.

    :param tasks: (seed, reset options) per episode
    :param actor: builds the policy of the whole batch from the engine
    :param batch: episodes at once
    :param config: the per-episode env's config
    :param record: keep the observations of the first ``record`` decisions (and the reset's)
    :param batch_sampling: see :class:`BatchedCutInEngine`
    """
    queue = list(range(len(tasks)))[::-1]
    running: dict[int, int] = {}

    def source(slot: int):
        if not queue:
            return None
        running[slot] = queue.pop()
        return tasks[running[slot]]

    engine = BatchedCutInEngine(max(1, min(batch, len(tasks))), source, config, batch_sampling)
    act = actor(engine)
    outcomes: list[EpisodeOutcome | None] = [None] * len(tasks)
    partial: dict[int, EpisodeOutcome] = {}

    def begin(slots, observations: np.ndarray) -> None:
        for slot in slots:
            index = running[slot]
            first = [observations[slot]] if record else []
            partial[index] = EpisodeOutcome(
                tasks[index][0],
                False,
                {},
                float(engine.vehicles.x[slot, 0]),
                0.0,
                float(engine.vehicles.speed[slot, 0]),
                [],
                first,
            )

    observations = engine.reset()
    begin(np.flatnonzero(engine.active), observations)
    while engine.active.any():
        before = {slot: running[slot] for slot in np.flatnonzero(engine.active)}
        observations, _, terminated, truncated, infos = engine.step(act(observations))
        restarted = []
        for slot, index in before.items():
            info, outcome = infos[slot], partial[index]
            ended = bool(terminated[slot] or truncated[slot])
            outcome.speeds.append(info["speed"])
            if len(outcome.observations) <= record:
                outcome.observations.append(info["final_observation"] if ended else observations[slot])
            if ended:
                outcome.crashed, outcome.cut_in, outcome.end_x = info["crashed"], info["cut_in"], info["x"]
                outcomes[index] = partial.pop(index)
                if engine.active[slot]:
                    restarted.append(slot)
        begin(restarted, observations)
    return outcomes, engine
