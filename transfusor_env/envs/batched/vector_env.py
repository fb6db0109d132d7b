"""The batched engine as a Gymnasium vector environment and as an SB3 VecEnv.

Both run ``num_envs`` TransfusorCutIn-v0 episodes in one process on a
:class:`~transfusor_env.envs.batched.engine.BatchedCutInEngine`, so that a policy acts on the
whole batch with one forward pass. Episode k (counted over the whole run, in the order they
start) has the seed ``seed + k``; the scenario is the config's (``config["cut_in_scenario"]``,
drawn per episode from its own seed) or ``options["config"]`` given to ``reset``. An episode
that ends restarts in the same step (Gymnasium's same-step autoreset; SB3's convention):
its last observation is in ``infos["final_obs"]`` (SB3: ``info["terminal_observation"]``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from stable_baselines3.common.vec_env import VecEnv

from transfusor_env.envs.batched.engine import BatchedCutInEngine


class _SeedCounter:
    """The engine's episode source: seed + k for the k-th episode started, the same reset options."""

    def __init__(self) -> None:
        self.seed = 0
        self.started = 0
        self.options: dict | None = None

    def restart(self, seed: int | None, options: dict | None) -> None:
        self.seed = int(np.random.default_rng().integers(2**31)) if seed is None else int(seed)
        self.started, self.options = 0, options

    def __call__(self, slot: int) -> tuple[int, dict | None]:
        seed = self.seed + self.started
        self.started += 1
        return seed, self.options


class BatchedCutInVectorEnv(VectorEnv):
    """``num_envs`` TransfusorCutIn-v0 episodes in lockstep (see the module docstring).

    :param num_envs: episodes at once
    :param config: TransfusorCutIn-v0's config
    :param batch_sampling: see :class:`BatchedCutInEngine`
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
    # What steps the episodes: (num_envs, source, config, batch_sampling) -> an engine (mixture.py's too).
    engine_class: type = BatchedCutInEngine

    def __init__(self, num_envs: int, config: dict | None = None, batch_sampling: bool = True) -> None:
        self.seeds = _SeedCounter()
        self.engine = self.engine_class(num_envs, self.seeds, config, batch_sampling)
        self.num_envs = num_envs
        self.single_observation_space = self.engine.env.observation_space
        self.single_action_space = self.engine.env.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.seeds.restart(seed, options)
        return self.engine.reset(), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        observations, rewards, terminated, truncated, infos = self.engine.step(np.asarray(actions))
        vector_infos: dict[str, Any] = {}
        for slot, info in enumerate(infos):
            info = {k: v for k, v in info.items() if k not in ("final_observation", "final_info")}
            vector_infos = self._add_info(vector_infos, info, slot)
        ended = terminated | truncated
        if ended.any():
            final = np.full(self.num_envs, None, dtype=object)
            for slot in np.flatnonzero(ended):
                final[slot] = infos[slot]["final_observation"]
            vector_infos["final_obs"], vector_infos["_final_obs"] = final, ended
        return observations, rewards, terminated, truncated, vector_infos

    def close_extras(self, **kwargs: Any) -> None:
        self.engine.env.close()


class BatchedCutInVecEnv(VecEnv):
    """SB3's VecEnv on the batched engine: ``agents.train``-style training with one process.

    :param num_envs: episodes at once
    :param config: TransfusorCutIn-v0's config
    :param batch_sampling: see :class:`BatchedCutInEngine`
    """

    vector_class: type = BatchedCutInVectorEnv  # the Gymnasium vector env it wraps

    def __init__(self, num_envs: int, config: dict | None = None, batch_sampling: bool = True) -> None:
        self.vector = self.vector_class(num_envs, config, batch_sampling)
        super().__init__(num_envs, self.vector.single_observation_space, self.vector.single_action_space)
        self._actions: np.ndarray | None = None

    @property
    def engine(self) -> BatchedCutInEngine:
        return self.vector.engine

    def reset(self) -> np.ndarray:
        seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        options = self._options[0] if self._options else None
        observations, _ = self.vector.reset(seed=seed, options=options or None)
        self._reset_seeds()
        self._reset_options()
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        observations, rewards, terminated, truncated, infos = self.engine.step(self._actions)
        for slot in np.flatnonzero(terminated | truncated):
            info = infos[slot]
            info["terminal_observation"] = info.pop("final_observation")
            info.pop("final_info", None)
            info["TimeLimit.truncated"] = bool(truncated[slot] and not terminated[slot])
        return observations, rewards.astype(np.float32), terminated | truncated, infos

    def close(self) -> None:
        self.vector.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        # One per-episode env builds every episode: its attributes stand for each.
        return [getattr(self.engine.env, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.engine.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        method = getattr(self.engine.env, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
