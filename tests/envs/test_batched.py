"""The batched cut-in engine against TransfusorCutIn-v0: a few episodes, small batches."""

import gymnasium as gym
import numpy as np
import pytest

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_agents.reference_drivers import reference_driver
from transfusor_env.envs.batched.drivers import batched_driver
from transfusor_env.envs.batched.engine import BatchedCutInEngine
from transfusor_env.envs.batched.runner import run_episodes

ENV = "TransfusorCutIn-v0"
# A crash into the cutter, a highway-env cutter, a truck, a clear cut-in (seeds of the stress test's kind).
TASKS = [
    (11, {"label": "car-left-over", "onset_gap": 5.0, "relative_speed": -20.0}),
    (12, {"label": "highway-env", "onset_gap": 10.0, "relative_speed": -10.0}),
    (13, {"label": "truck-right-normal", "onset_gap": 20.0, "relative_speed": -5.0}),
    (14, {"label": "car-right-less", "onset_gap": 40.0, "relative_speed": 0.0}),
]


def options(scenario: dict) -> dict:
    return {"config": {"cut_in_scenario": scenario}}


def per_episode(seed: int, scenario: dict, driver: str, decisions: int = 20):
    env = gym.make(ENV)
    act = reference_driver(driver, env)
    obs, info = env.reset(seed=seed, options=options(scenario))
    observed, done = [obs], False
    while not done:
        obs, _, terminated, truncated, info = env.step(act(obs))
        done = terminated or truncated
        if len(observed) <= decisions:
            observed.append(obs)
    return bool(env.unwrapped.vehicle.crashed), info["cut_in"], observed


@pytest.mark.slow
@pytest.mark.parametrize("driver", ["constant", "idm"])
def test_exact_starts_give_the_per_episode_episodes_bit_for_bit(driver):
    tasks = [(seed, options(scenario)) for seed, scenario in TASKS]
    outcomes, _ = run_episodes(
        tasks, lambda engine: batched_driver(driver, engine), batch=3, record=20, batch_sampling=False
    )
    for (seed, scenario), outcome in zip(TASKS, outcomes, strict=True):
        crashed, cut_in, observed = per_episode(seed, scenario, driver)
        assert outcome.crashed == crashed
        assert outcome.cut_in == cut_in
        assert len(outcome.observations) == len(observed)
        for a, b in zip(outcome.observations, observed, strict=True):
            np.testing.assert_array_equal(a, b)
    assert any(o.crashed for o in outcomes) and not all(o.crashed for o in outcomes)


@pytest.mark.slow
def test_batch_sampled_starts_match_to_the_benchmarks_tolerances():
    tasks = [(seed, options(scenario)) for seed, scenario in TASKS]
    outcomes, _ = run_episodes(tasks, lambda engine: batched_driver("idm", engine), batch=4, record=20)
    for (seed, scenario), outcome in zip(TASKS, outcomes, strict=True):
        crashed, cut_in, observed = per_episode(seed, scenario, "idm")
        assert outcome.crashed == crashed
        if np.isfinite(cut_in["min_ttc"]):
            assert outcome.cut_in["min_ttc"] == pytest.approx(cut_in["min_ttc"], rel=0.01)
        for a, b in zip(outcome.observations, observed, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["dpmsolver++", "sde-dpmsolver++"])
def test_sample_rows_are_their_calls_rows(sampler):
    from transfusor_env.generation.sampler import RowRequest, TrajectorySampler

    model = TrajectorySampler.from_checkpoint(None, num_threads=1)
    requests = [
        RowRequest("car-left-normal", 4, 11, 2, np.array([20.0, 21.0, 22.0, 23.0])),
        RowRequest("truck-right-over", 3, 5, 0, 15.0),
        RowRequest("car-right-less", 4, 7, 3),  # speeds drawn from the seed, as sample() draws them
    ]
    rows = model.sample_rows(requests, sampler=sampler)
    for request, row in zip(requests, rows, strict=True):
        speed, seed = request.initial_speed, request.seed
        call = model.sample(request.label, n=request.n, initial_speed=speed, seed=seed, sampler=sampler)
        # Equal up to float32 rounding (other batch shapes), and unlike the call's other rows.
        np.testing.assert_allclose(row, call[request.row], atol=1e-4)
        others = np.delete(call, request.row, axis=0)
        assert np.abs(others - row).max(axis=(1, 2)).min() > 1e-2


@pytest.mark.slow
def test_a_recorded_trajectory_runs_batched_bit_for_bit():
    from transfusor_env.generation.sampler import TrajectorySampler

    model = TrajectorySampler.from_checkpoint(None)
    recorded = model.sample("car-left-normal", n=1, initial_speed=20.0, seed=4)
    scenario = {"label": "car-left-normal", "relative_speed": -5.0, "trajectory": recorded[0]}
    outcomes, _ = run_episodes(
        [(31, options(scenario))], lambda engine: batched_driver("idm", engine), batch=1, record=20
    )
    crashed, cut_in, observed = per_episode(31, scenario, "idm")
    assert (outcomes[0].crashed, outcomes[0].cut_in) == (crashed, cut_in)
    for a, b in zip(outcomes[0].observations, observed, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_ended_episodes_restart_in_place_from_their_own_seeds():
    seeds = iter([21, 22, 23, 24, 25])
    scenario = {"label": "car-left-over", "onset_gap": 5.0, "relative_speed": -20.0}  # short episodes

    def source(slot):
        seed = next(seeds, None)
        return None if seed is None else (seed, options(scenario))

    engine = BatchedCutInEngine(2, source, batch_sampling=False)
    engine.reset()
    reference = gym.make(ENV)
    started, finished = [r.seed for r in engine.records], []
    for _ in range(200):
        if not engine.active.any():
            break
        obs, _, terminated, truncated, infos = engine.step(np.ones(2, dtype=int))
        for slot in np.flatnonzero(terminated | truncated):
            finished.append(infos[slot]["seed"])
            if engine.active[slot]:
                seed = engine.records[slot].seed
                started.append(seed)
                expected, _ = reference.reset(seed=seed, options=options(scenario))
                np.testing.assert_array_equal(obs[slot], expected)  # the new episode's first observation
                assert "final_observation" in infos[slot]
    assert sorted(started) == sorted(finished) == [21, 22, 23, 24, 25]
    assert not engine.active.any()


def test_info_cut_in_has_the_per_episode_keys():
    seed, scenario = TASKS[1]
    env = gym.make(ENV)
    env.reset(seed=seed, options=options(scenario))
    _, _, _, _, reference = env.step(1)
    tasks = iter([(seed, options(scenario))])
    engine = BatchedCutInEngine(1, lambda slot: next(tasks, None), batch_sampling=False)
    engine.reset()
    _, _, _, _, infos = engine.step(np.array([1]))
    assert set(infos[0]["cut_in"]) == set(reference["cut_in"])
    assert infos[0]["cut_in"] == reference["cut_in"]


@pytest.mark.slow
def test_vector_env_steps_the_batch_and_resets_in_the_same_step():
    from transfusor_env.envs.batched.vector_env import BatchedCutInVectorEnv

    scenario = {"label": "car-left-over", "onset_gap": 5.0, "relative_speed": -20.0}
    envs = BatchedCutInVectorEnv(3, config={"cut_in_scenario": scenario}, batch_sampling=False)
    obs, _ = envs.reset(seed=5)
    assert obs.shape == (3, *envs.single_observation_space.shape)
    reference = gym.make(ENV, config={"cut_in_scenario": scenario})
    np.testing.assert_array_equal(obs[1], reference.reset(seed=6)[0])  # episode k has seed + k
    for _ in range(80):  # the cutter's path ends after 13.6 s, the episode 3 s later
        obs, rewards, terminated, truncated, infos = envs.step(np.ones(3, dtype=int))
        if (terminated | truncated).any():
            slot = int(np.flatnonzero(terminated | truncated)[0])
            assert infos["_final_obs"][slot] and infos["final_obs"][slot].shape == obs[slot].shape
            assert rewards.shape == (3,)
            break
    else:
        pytest.fail("no episode ended")
    envs.close()


def test_sb3_dqn_learns_on_the_batched_vec_env():
    from stable_baselines3 import DQN

    from transfusor_env.envs.batched.vector_env import BatchedCutInVecEnv

    env = BatchedCutInVecEnv(4, config={"cut_in_scenario": {"label": "car-left-over"}})
    env.seed(3)
    model = DQN("MlpPolicy", env, learning_starts=8, buffer_size=500, batch_size=8, train_freq=1,
                policy_kwargs={"net_arch": [16]}, device="cpu", seed=3)  # fmt: skip
    model.learn(total_timesteps=48)
    assert model.num_timesteps >= 48
    actions, _ = model.predict(env.reset(), deterministic=True)  # one forward pass for the batch
    assert actions.shape == (4,)


@pytest.mark.slow
def test_stress_test_runs_its_cut_in_suite_on_the_batched_engine():
    from transfusor_agents.stress_test import stress_test

    grid = {"labels": ["car-left-over", "highway-env"], "gaps": [5.0], "relative_speeds": [-20.0]}
    documents = {
        engine: stress_test(
            ["constant"], episodes=1, out=None, workers=1, progress=False, engine=engine, **grid
        )
        for engine in ("episode", "batched")
    }
    cells = {engine: d["policies"]["constant"]["cells"] for engine, d in documents.items()}
    assert len(cells["batched"]) == len(cells["episode"]) == 2
    for a, b in zip(cells["episode"], cells["batched"], strict=True):
        assert a["crashes"] == b["crashes"]
        for q, ttc in a["min_ttc"].items():  # None: infinite
            assert (ttc is None) == (b["min_ttc"][q] is None)
            assert ttc is None or b["min_ttc"][q] == pytest.approx(ttc, rel=0.01)
    assert documents["batched"]["timing"]["engine"] == "batched"


def test_polygon_test_of_a_batch_gives_highway_envs_results_bit_for_bit():
    from highway_env import utils
    from highway_env.vehicle.objects import RoadObject

    from transfusor_env.envs.batched.collision import box_polygons, polygons_intersecting

    # Boxes within a few metres of each other (cars and trucks, small headings): most pairs touch
    # or are about to, a few only on the last axis highway-env's loop tries.
    rng = np.random.default_rng(0)
    pairs, dt = 2000, 1 / 15
    x, y = rng.uniform(0, 10, (2, pairs)), rng.uniform(-2, 2, (2, pairs))
    x[1] += rng.uniform(-6, 6, pairs)
    y[1] += rng.uniform(-3, 3, pairs)
    heading, speed = rng.normal(0, 0.2, (2, pairs)), rng.uniform(0, 40, (2, pairs))
    length, width = rng.choice([5.0, 12.0], (2, pairs)), np.full((2, pairs), 2.0)
    polygons = [box_polygons(x[k], y[k], heading[k], length[k], width[k]) for k in range(2)]
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    moved = [speed[k][:, None] * direction[k] * dt for k in range(2)]
    intersecting, will_intersect, translation = polygons_intersecting(*polygons, *moved)
    assert 0 < intersecting.sum() < will_intersect.sum() < pairs

    class Box:
        polygon = RoadObject.polygon

    for p in range(pairs):
        boxes = []
        for k in range(2):
            box = Box()
            box.position, box.heading = np.array([x[k, p], y[k, p]]), float(heading[k, p])
            box.LENGTH, box.WIDTH = length[k, p], width[k, p]
            boxes.append(box.polygon())
            assert np.array_equal(boxes[-1], polygons[k][p])
        expected = utils.are_polygons_intersecting(*boxes, moved[0][p], moved[1][p])
        assert (expected[0], expected[1]) == (intersecting[p], will_intersect[p]), p
        if expected[1]:
            assert np.array_equal(expected[2], translation[p]), p
