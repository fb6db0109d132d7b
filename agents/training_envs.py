"""The environments an ``agents.train`` run trains and evaluates on, for either engine.

``episode``: ``n_envs`` highway-env environments, each in :class:`EpisodeSpeed` and SB3's Monitor
(in SubprocVecEnv workers when ``n_envs`` > 1). ``batched``: the batched engine's
:class:`~transfusor_env.envs.batched.vector_env.BatchedCutInVecEnv` in this process, its episodes
logged by :class:`VecEpisodeSpeed` and SB3's VecMonitor the same way. The greedy evaluations run
on one per-episode environment with either engine, the reference.
"""

from __future__ import annotations

import copy
import functools
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper, VecMonitor

from transfusor_agents.policy_io import describe_space
from transfusor_agents.train_options import BATCHED_ENV_IDS

# What a user's env config or hyper-parameters can make an environment or SB3's constructor raise.
CONFIG_ERRORS = (ValueError, TypeError, KeyError, IndexError, AttributeError, AssertionError, ImportError)
EPISODE_INFO = ("crashed", "mean_speed")  # what Monitor adds to an episode's record


class EpisodeSpeed(gym.Wrapper):
    """Adds ``info["mean_speed"]``: the ego's mean ``info["speed"]`` so far in the episode, m/s."""

    def reset(self, **kwargs):
        self._speeds = 0.0, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        total, count = self._speeds
        self._speeds = total + float(info.get("speed", float("nan"))), count + 1
        return obs, reward, terminated, truncated, {**info, "mean_speed": self._speeds[0] / self._speeds[1]}


class VecEpisodeSpeed(VecEnvWrapper):
    """:class:`EpisodeSpeed` for an auto-resetting VecEnv: ``info["mean_speed"]`` per environment."""

    def reset(self) -> np.ndarray:
        self._totals, self._counts = np.zeros(self.num_envs), np.zeros(self.num_envs, dtype=int)
        return self.venv.reset()

    def step_wait(self):
        observations, rewards, dones, infos = self.venv.step_wait()
        for slot, info in enumerate(infos):
            self._totals[slot] += float(info.get("speed", float("nan")))
            self._counts[slot] += 1
            info["mean_speed"] = self._totals[slot] / self._counts[slot]
            if dones[slot]:  # the slot's next episode has started
                self._totals[slot], self._counts[slot] = 0.0, 0
        return observations, rewards, dones, infos


def make_speed_logged_env(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` in :class:`EpisodeSpeed` (Monitor then logs its mean speed).

    :param env_id: the (qualified) env id
    :param kwargs: passed to ``gym.make`` (config)
    """
    return EpisodeSpeed(gym.make(env_id, **kwargs))


def probe_env(env_id: str, config: dict, seed: int) -> gym.Env:
    """Build, reset and step one environment in this process: a config the env refuses fails here.

    Run before anything is written and before SubprocVecEnv starts its workers, whose errors would
    otherwise arrive as tracebacks from other processes. Its spaces must be ones a policy can save.

    :param env_id: the qualified env id
    :param config: the env config the run will use
    :param seed: the reset's seed
    """
    try:
        env = make_speed_logged_env(env_id, config=copy.deepcopy(config))
        env.reset(seed=seed)
        env.step(env.action_space.sample())
    except CONFIG_ERRORS as error:
        message = str(error).splitlines()[0] if str(error) else ""
        raise ValueError(
            f"--env-config: {env_id.split(':')[-1]} does not run with the env config "
            f"{json.dumps(config, default=str)} ({type(error).__name__}: {message})"
        ) from None
    for space in (env.observation_space, env.action_space):
        describe_space(space)
    return env


def batched_vec_env(env_id: str, n_envs: int, config: dict) -> VecEnv:
    """The batched engine's SB3 VecEnv of ``env_id`` (one of ``BATCHED_ENV_IDS``).

    :param env_id: the (qualified) env id
    :param n_envs: episodes at once
    :param config: the env config
    """
    from transfusor_env.envs.batched.mixture import BatchedCutInMixVecEnv
    from transfusor_env.envs.batched.vector_env import BatchedCutInVecEnv

    vec_envs = {"TransfusorCutIn-v0": BatchedCutInVecEnv, "TransfusorCutInMix-v0": BatchedCutInMixVecEnv}
    bare = env_id.split(":")[-1]
    if bare not in vec_envs:
        raise ValueError(f"the batched engine simulates {', '.join(BATCHED_ENV_IDS)}, not {bare}")
    return vec_envs[bare](n_envs, copy.deepcopy(config))


def training_env(
    env_id: str, config: dict, *, engine: str, n_envs: int, seed: int, monitor_dir: Path, resume: bool
) -> VecEnv:
    """The VecEnv a run trains on, its episodes logged (reward, length, crashed, mean_speed).

    :param env_id: the qualified env id
    :param config: the env config
    :param engine: 'episode' or 'batched'
    :param n_envs: environments at once
    :param seed: the seed of the first episodes
    :param monitor_dir: where Monitor writes its CSVs
    :param resume: append to the monitor CSVs instead of replacing them
    """
    if engine == "batched":
        monitor_dir.mkdir(parents=True, exist_ok=True)
        batched = VecEpisodeSpeed(batched_vec_env(env_id, n_envs, config))
        env = VecMonitor(batched, str(monitor_dir / "batched"), info_keywords=EPISODE_INFO)
        env.seed(seed)
        return env
    vec_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    vec_kwargs = {"start_method": "forkserver"} if n_envs > 1 else None
    monitor = {"info_keywords": EPISODE_INFO, "override_existing": not resume}
    return make_vec_env(
        functools.partial(make_speed_logged_env, env_id), n_envs=n_envs, seed=seed,
        env_kwargs={"config": config}, monitor_dir=str(monitor_dir), vec_env_cls=vec_cls,
        vec_env_kwargs=vec_kwargs, monitor_kwargs=monitor,
    )  # fmt: skip


def evaluation_env(env_id: str, config: dict, seed: int) -> VecEnv:
    """One per-episode environment for the greedy evaluations, its episodes logged as in training.

    :param env_id: the qualified env id
    :param config: the env config
    :param seed: the evaluations' seed
    """
    return make_vec_env(
        functools.partial(make_speed_logged_env, env_id), n_envs=1, seed=seed,
        env_kwargs={"config": config}, monitor_kwargs={"info_keywords": EPISODE_INFO},
    )  # fmt: skip
