"""N TransfusorCutInMix-v0 episodes in lockstep; the mixture as a Gymnasium VectorEnv and an SB3 VecEnv.

A slot runs either a cut-in episode (on a :class:`~transfusor_env.envs.batched.engine.BatchedCutInEngine`)
or a traffic episode (on a :class:`~transfusor_env.envs.batched.highway.BatchedHighwayEngine`); both
engines have every slot, idle in the one not running it. Each episode is drawn as
TransfusorCutInMix-v0's ``reset(seed)`` draws it: from the mixture seed's generator, first the
kind (``cut_in_share``), then the episode's own seed. ``info["episode_kind"]`` says which kind each
step's episode is; ``info["cut_in"]`` (cut-in episodes) and ``info["cut_ins"]`` (traffic) are the
per-episode environments'.
"""

from __future__ import annotations

from functools import partial

import numpy as np
from gymnasium.utils import seeding

from transfusor_env.envs.batched.engine import BatchedCutInEngine, EpisodeSource
from transfusor_env.envs.batched.highway import BatchedHighwayEngine
from transfusor_env.envs.batched.vector_env import BatchedCutInVecEnv, BatchedCutInVectorEnv
from transfusor_env.envs.cut_in_mixture import EPISODE_KINDS, TransfusorCutInMixEnv, merge_mixture_config
from transfusor_env.envs.settings import check_number, refuse_unknown_keys

TRAFFIC, CUT_IN = EPISODE_KINDS.index("traffic"), EPISODE_KINDS.index("cut-in")


def mixture_config(config: dict | None) -> dict:
    """TransfusorCutInMix-v0's config with ``config``'s overrides, checked as the env checks it."""
    merged = TransfusorCutInMixEnv.default_config()
    if config is not None:
        if not isinstance(config, dict):
            raise ValueError(f"config must be a dict, got {config!r}")
        refuse_unknown_keys(config, merged, "config")
        merged = merge_mixture_config(merged, config)
    check_number(merged["cut_in_share"], 'config["cut_in_share"]', 0.0, 1.0)
    return merged


class BatchedCutInMixEngine:
    """N TransfusorCutIn-v0 / TransfusorHighwayFast-v0 episodes as TransfusorCutInMix-v0 draws them.

    :param n: episodes at once (slots)
    :param source: slot -> the next (mixture seed, reset options) for it, or None
    :param config: TransfusorCutInMix-v0's config overrides
    :param batch_sampling: both engines' (see :class:`BatchedCutInEngine` and :class:`BatchedHighwayEngine`)
    """

    def __init__(
        self, n: int, source: EpisodeSource, config: dict | None = None, batch_sampling: bool = True
    ) -> None:
        self.config = mixture_config(config)
        self.n, self.source = n, source
        self.kind = np.full(n, TRAFFIC, dtype=np.int64)
        self._next: list[tuple | None] = [None] * n  # (kind, episode seed, options) drawn, not started
        self.cut_in = BatchedCutInEngine(
            n, partial(self._task, CUT_IN), self.config["cut_in"], batch_sampling
        )
        self.traffic = BatchedHighwayEngine(
            n, partial(self._task, TRAFFIC), self.config["traffic"], batch_sampling
        )
        for space in ("observation_space", "action_space"):
            if getattr(self.cut_in.env, space) != getattr(self.traffic.env, space):
                raise ValueError(f'config["traffic"] and config["cut_in"] give different {space}s')
        self.env = self.cut_in.env
        self.engines = {CUT_IN: self.cut_in, TRAFFIC: self.traffic}

    @property
    def active(self) -> np.ndarray:
        """(N,) slots running an episode."""
        return self.cut_in.active | self.traffic.active

    def _draw(self, slot: int) -> None:
        """TransfusorCutInMixEnv.reset(seed)'s draws for the slot's next mixture seed."""
        task = self.source(slot)
        if task is None:
            self._next[slot] = None
            return
        seed, options = task
        rng, _ = seeding.np_random(seed)
        kind = CUT_IN if rng.random() < self.config["cut_in_share"] else TRAFFIC
        self._next[slot] = (kind, int(rng.integers(np.iinfo(np.int32).max)), options)

    def _task(self, kind: int, slot: int) -> tuple[int, dict | None] | None:
        """A sub-engine's source: the slot's next episode if it is of ``kind`` (drawn here when the
        slot's episode has just ended in that engine), else None (the other engine starts it)."""
        if self._next[slot] is None:
            self._draw(slot)
        drawn = self._next[slot]
        if drawn is None or drawn[0] != kind:
            return None
        self._next[slot] = None
        self.kind[slot] = kind
        return drawn[1], drawn[2]

    def _start_pending(self) -> np.ndarray:
        """Start the slots whose next episode is drawn for the engine they idle in; the started slots."""
        started = []
        for kind, engine in self.engines.items():
            slots = [s for s in range(self.n) if self._next[s] is not None and self._next[s][0] == kind]
            if slots:
                started.extend(engine.start(slots).tolist())
        return np.array(sorted(started), dtype=np.int64)

    def observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The observations of ``rows`` (all by default), each from its slot's engine; idle: zeros."""
        rows = np.arange(self.n) if rows is None else rows
        observations = self.traffic.observe(rows)
        cut_in = self.kind[rows] == CUT_IN
        observations[cut_in] = self.cut_in.observe(rows[cut_in])
        return observations

    def reset(self) -> np.ndarray:
        """Start every slot; the observations (idle slots: zeros)."""
        for slot in range(self.n):
            for engine in self.engines.values():
                engine.active[slot] = False
                engine.vehicles.present[slot] = False
            self._draw(slot)
        self._start_pending()
        return self.observe()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """One decision of every active episode; ended ones restart in place with the next draw.

        :returns: as :meth:`BatchedCutInEngine.step`, with ``info["episode_kind"]``
        """
        kinds, active = self.kind.copy(), self.active.copy()
        results = {kind: engine.step(actions) for kind, engine in self.engines.items()}
        reward = np.zeros(self.n)
        terminated = np.zeros(self.n, dtype=bool)
        truncated = np.zeros(self.n, dtype=bool)
        infos: list[dict] = [{"idle": True} for _ in range(self.n)]
        for slot in np.flatnonzero(active):
            kind = int(kinds[slot])
            _, rewards, ended, cut, engine_infos = results[kind]
            reward[slot], terminated[slot], truncated[slot] = rewards[slot], ended[slot], cut[slot]
            info = {**engine_infos[slot], "episode_kind": EPISODE_KINDS[kind]}
            if "final_info" in info:
                info["final_info"] = {**info["final_info"], "episode_kind": EPISODE_KINDS[kind]}
            infos[slot] = info
        self._start_pending()
        return self.observe(), reward, terminated, truncated, infos


class BatchedCutInMixVectorEnv(BatchedCutInVectorEnv):
    """``num_envs`` TransfusorCutInMix-v0 episodes in lockstep as a Gymnasium VectorEnv: episode k
    (in the order they start) is the mixture's ``reset(seed=seed + k)`` episode.

    :param num_envs: episodes at once
    :param config: TransfusorCutInMix-v0's config overrides
    :param batch_sampling: see :class:`BatchedCutInEngine`
    """

    engine_class = BatchedCutInMixEngine


class BatchedCutInMixVecEnv(BatchedCutInVecEnv):
    """SB3's VecEnv on the batched mixture (:class:`BatchedCutInMixVectorEnv`).

    :param num_envs: episodes at once
    :param config: TransfusorCutInMix-v0's config overrides
    :param batch_sampling: see :class:`BatchedCutInEngine`
    """

    vector_class = BatchedCutInMixVectorEnv
