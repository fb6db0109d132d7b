import gymnasium as gym
import numpy as np
import pytest

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.envs.cut_in import BENCHMARK_EGO, TARGET_SPEEDS

ENV = "TransfusorCutInMix-v0"


def episode_kinds(env, seeds):
    return [env.reset(seed=seed)[1]["episode_kind"] for seed in seeds]


@pytest.mark.slow
def test_both_kinds_drive_with_the_benchmark_ego_and_the_share_sets_their_mix():
    env = gym.make(ENV, config={"cut_in_share": 0.5})
    kinds = episode_kinds(env, range(40))
    assert {"traffic", "cut-in"} == set(kinds) and 8 <= kinds.count("cut-in") <= 32
    for kind, core in env.unwrapped.envs.items():
        assert core.config["policy_frequency"] == BENCHMARK_EGO["policy_frequency"], kind
        assert tuple(core.action_type.target_speeds) == TARGET_SPEEDS, kind
    assert episode_kinds(gym.make(ENV, config={"cut_in_share": 0.0}), range(10)) == ["traffic"] * 10
    assert episode_kinds(gym.make(ENV, config={"cut_in_share": 1.0}), range(10)) == ["cut-in"] * 10


@pytest.mark.slow
def test_a_cut_in_episode_holds_one_controlled_cut_in_over_the_benchmark_range():
    env = gym.make(ENV, config={"cut_in_share": 1.0})
    for seed in range(4):
        _, info = env.reset(seed=seed)
        event = info["cut_in"]
        assert 5.0 - 1e-6 <= event["gap_at_start"] <= 60.0 + 1e-6
        assert -20.0 - 1e-6 <= event["relative_speed_at_start"] <= 1e-6


@pytest.mark.slow
def test_seeded_resets_repeat_their_episodes_step_by_step():
    env = gym.make(ENV)
    runs = []
    for _ in range(2):
        observations = [env.reset(seed=7)[0]]
        for _ in range(6):
            observations.append(env.step(3)[0])  # FASTER
        runs.append(np.stack(observations))
    assert np.array_equal(runs[0], runs[1])


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"cut_in_share": 1.5}, r'config\["cut_in_share"\] must be in \[0, 1\], got 1.5'),
        ({"cut_in_share": float("nan")}, r'config\["cut_in_share"\] must be a finite number, got nan'),
        ({"share": 0.5}, r"unknown key\(s\) \['share'\] in config; valid: cut_in_share, traffic, cut_in"),
        ({"traffic": {"observation": {"type": "Kinematics", "vehicles_count": 7}}}, "observation_spaces"),
    ],
)
def test_bad_config_is_a_clear_error(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV, config=config)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"cut_in": {"cut_in_scenario": "x"}}, r"'cut_in'\]\[\"cut_in_scenario\"\] must be a dict, got 'x'"),
        ({"traffic": {"lane_count": 2}}, r"config\['traffic'\]: unknown key\(s\) \['lane_count'\] in config"),
        ({"cut_in": {"lanes_count": 2}}, r"config\['cut_in'\]: config\['initial_lane_id'\] 1 .*2 leaves"),
    ],
)
def test_bad_sections_name_the_section(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV, config=config)
