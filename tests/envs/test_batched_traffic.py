"""The batched TransfusorHighwayFast-v0 traffic and TransfusorCutInMix-v0 against the per-episode envs."""

from __future__ import annotations

import numpy as np
import pytest

from transfusor_env.envs.batched.highway import BatchedHighwayEngine
from transfusor_env.envs.batched.mixture import (
    BatchedCutInMixEngine,
    BatchedCutInMixVecEnv,
    BatchedCutInMixVectorEnv,
)
from transfusor_env.envs.batched.state import IDM, PATH
from transfusor_env.envs.cut_in_mixture import TransfusorCutInMixEnv
from transfusor_env.envs.transfusor_highway import TransfusorHighwayFastEnv

SEEDS = (3, 4, 5)
# Short episodes keep the test small; lane changes of both kinds of traffic happen within them.
TRAFFIC = {**TransfusorCutInMixEnv.default_config()["traffic"], "duration": 8}


def actions_of(seed: int) -> np.ndarray:
    """Every meta action, IDLE most often: the ego changes lanes and speeds too."""
    return np.random.default_rng(seed).choice(5, size=100, p=[0.1, 0.5, 0.1, 0.2, 0.1])


def per_episode_run(env, seed: int) -> tuple[list[np.ndarray], bool]:
    observation, _ = env.reset(seed=seed)
    observations = [observation]
    for action in actions_of(seed):
        observation, _, terminated, truncated, info = env.step(int(action))
        observations.append(observation)
        if terminated or truncated:
            return observations, bool(info["crashed"])
    raise AssertionError("the episode did not end")


def batched_run(engine_class, config, seeds, batch_sampling: bool = True) -> tuple[dict, object]:
    """seed -> (observations, crashed) with each slot running one seed, and (the engine, lanes changed)."""
    queue = list(seeds)
    source = lambda slot: (queue.pop(0), None) if queue else None  # noqa: E731
    engine = engine_class(len(seeds), source, config, batch_sampling)
    observations = engine.reset()
    recorded = {slot: [observations[slot]] for slot in range(len(seeds))}
    results, step = {}, 0
    lanes_at_start = engine.vehicles.lane.copy() if hasattr(engine, "vehicles") else None
    changed = np.zeros_like(engine.vehicles.present) if lanes_at_start is not None else None
    while engine.active.any():
        actions = np.array([actions_of(seeds[s])[step] for s in range(len(seeds))])
        running = np.flatnonzero(engine.active)
        observations, _, terminated, truncated, infos = engine.step(actions)
        if changed is not None:
            changed |= engine.vehicles.present & (engine.vehicles.lane != lanes_at_start)
        for slot in running:
            ended = terminated[slot] or truncated[slot]
            recorded[slot].append(infos[slot]["final_observation"] if ended else observations[slot])
            if ended:
                results[seeds[slot]] = (recorded[slot], bool(infos[slot]["crashed"]))
        step += 1
    return results, (engine, changed)


# Naturalistic cut-ins, frequent and from a wide gap range: the cut-in test runs on the arrays.
CUTTING_IN = {
    **TRAFFIC,
    "transfusor": {"cut_in": {"probability_per_second": 5.0, "trigger_gap": [-5.0, 80.0]}},
}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("batch_sampling", "config"), [(True, TRAFFIC), (False, TRAFFIC), (True, CUTTING_IN)]
)
def test_traffic_episodes_match_the_per_episode_env(batch_sampling, config):
    results, (engine, changed) = batched_run(BatchedHighwayEngine, config, SEEDS, batch_sampling)
    env = TransfusorHighwayFastEnv(config=config)
    for seed in SEEDS:
        observations, crashed = per_episode_run(env, seed)
        got, got_crashed = results[seed]
        assert got_crashed == crashed, seed
        assert len(got) == len(observations), seed
        np.testing.assert_allclose(
            np.array(got), np.array(observations), atol=1e-6, rtol=0, err_msg=f"seed {seed}"
        )
    # The episodes exercise what they test: MOBIL lane changes of IDM vehicles and Transfusor-driven ones.
    kinds = engine.vehicles.kind
    assert (changed & (kinds == IDM)).any()
    assert (kinds == PATH).any()
    assert any(engine.envs[slot].planner.lane_changes for slot in range(len(SEEDS)))
    if config is CUTTING_IN:
        assert any(engine.envs[slot].planner.cut_ins for slot in range(len(SEEDS)))


@pytest.mark.slow
def test_mixture_episodes_are_the_mixture_env_episodes_of_their_seeds():
    config = {"traffic": {"duration": 8}, "cut_in_share": 0.5}
    seeds = (0, 1, 2, 3)
    results, _ = batched_run(BatchedCutInMixEngine, config, seeds)
    env = TransfusorCutInMixEnv(config=config)
    for seed in seeds:
        observations, crashed = per_episode_run(env, seed)
        got, got_crashed = results[seed]
        assert got_crashed == crashed, seed
        np.testing.assert_allclose(
            np.array(got), np.array(observations), atol=1e-6, rtol=0, err_msg=f"seed {seed}"
        )


@pytest.mark.slow
def test_mixture_vec_env_resets_in_place_and_names_each_episode_kind():
    config = {"traffic": {"duration": 2}, "cut_in": {"duration": 2}, "cut_in_share": 0.5}
    vec_env = BatchedCutInMixVecEnv(4, config=config)
    vec_env.seed(10)
    observations = vec_env.reset()
    assert observations.shape == (4, *vec_env.observation_space.shape)
    reference = TransfusorCutInMixEnv(config=config)
    expected_kinds = [reference.reset(seed=10 + k)[1]["episode_kind"] for k in range(4)]
    kinds, ended = [None] * 4, 0
    for _ in range(6):  # 2 s at 2.5 decisions per second: every episode ends within 5 steps
        observations, rewards, dones, infos = vec_env.step(np.ones(4, dtype=np.int64))
        assert rewards.dtype == np.float32 and observations.shape[0] == 4
        for slot, info in enumerate(infos):
            kinds[slot] = kinds[slot] or info["episode_kind"]
            assert ("cut_in" in info) == (info["episode_kind"] == "cut-in")
            assert ("cut_ins" in info) == (info["episode_kind"] == "traffic")
            if dones[slot]:
                ended += 1
                assert info["terminal_observation"].shape == vec_env.observation_space.shape
    assert kinds == expected_kinds
    assert ended >= 4
    vec_env.close()


@pytest.mark.slow
def test_mixture_vector_env_gives_the_final_observations_of_ended_episodes():
    config = {"traffic": {"duration": 2}, "cut_in": {"duration": 2}}
    vector_env = BatchedCutInMixVectorEnv(2, config=config)
    observations, _ = vector_env.reset(seed=5)
    assert observations.shape == (2, *vector_env.single_observation_space.shape)
    for _ in range(5):  # 2 s at 2.5 decisions per second
        observations, _, terminated, truncated, infos = vector_env.step(np.ones(2, dtype=np.int64))
        assert set(infos["episode_kind"][infos["_episode_kind"]]) <= {"traffic", "cut-in"}
    ended = terminated | truncated
    assert ended.all()
    np.testing.assert_array_equal(infos["_final_obs"], ended)
    assert all(obs.shape == vector_env.single_observation_space.shape for obs in infos["final_obs"])
    vector_env.close()


def test_the_engine_refuses_traffic_it_has_no_model_of():
    with pytest.raises(ValueError, match="enabled"):
        BatchedHighwayEngine(1, lambda slot: None, {"transfusor": {"enabled": False}})
