"""Environment settings that crashed mid-episode are errors at gym.make, or at reset when edited in
place; highway-env's own keys stay accepted."""

from __future__ import annotations

import warnings

import gymnasium as gym
import matplotlib
import pytest

import transfusor_env  # noqa: F401  (registers the environments)

matplotlib.use("Agg")


@pytest.mark.parametrize(
    "config, message",
    [
        ({"transfusor": {"sampler": {"steps": 500}}}, r"\['steps'\] must be an integer in 1..99 \(the"),
        ({"transfusor": {"checkpoint": "cvae"}}, r"'cvae' is a cvae checkpoint.*use a transfusor checkpoint"),
        ({"transfusor": {"label_mix": {"car-left-over": 1e308, "car-right-over": 1e308}}}, r"sum to inf"),
        ({"transfusor": {"label_mix": {"aggressiveness": {"over": 1e306}}}}, r"sum to inf"),
        ({"transfusor": {"sampler": {"per_bin": 10**7}}}, r"\['per_bin'\] must be an int in 1..1024"),
        ({"transfusor": {"sampler": {"guidance": 1e30}}}, r"\['guidance'\] must be a number in 0..20"),
        (
            {"transfusor": {"checkpoint": "transfusor_distilled", "sampler": {"guidance": 2.0}}},
            r"\['guidance'\] must be None .* distilled student with guidance 2 built in",
        ),
        ({"lanes_count": 0}, r"config\['lanes_count'\] must be an int in 1..10, got 0"),
        ({"simulation_frequency": 0}, r"config\['simulation_frequency'\] must be in \[1, 200\], got 0"),
        ({"policy_frequency": 30}, r"policy_frequency.*must not exceed"),
        ({"initial_lane_id": 5}, r"initial_lane_id.*0..2"),
        # Upper bounds (#21): 10**7 vehicles hung make; limits.py gives each bound's reason.
        ({"vehicles_count": 10**7}, r"config\['vehicles_count'\] must be an int in 0..1000, got 10000000"),
        ({"lanes_count": 1000}, r"config\['lanes_count'\] must be an int in 1..10"),
        ({"duration": 2000}, r"config\['duration'\] must be in \[0.01, 300\], got 2000"),
        ({"simulation_frequency": 1e6}, r"config\['simulation_frequency'\] must be in \[1, 200\]"),
        ({"vehicles_density": 1e3}, r"config\['vehicles_density'\] must be in \[0.01, 5\]"),
        ({"controlled_vehicles": 10**6}, r"config\['controlled_vehicles'\] must be an int in 1..1000"),
        # A thread count that oversubscribed 2 cores 64-fold (#15).
        ({"transfusor": {"sampler": {"threads": 10**6}}}, r"\['threads'\] must be an int in 1..64, got 10+$"),
        # A misspelt top-level key was merged in and never read (#20).
        ({"lane_count": 2}, r"unknown key\(s\) \['lane_count'\] in config; valid: .*lanes_count"),
        ("lanes_count=2", r"config must be a dict of environment settings, got 'lanes_count=2'"),
        # other_vehicles_type names a vehicle class, and imports nothing outside the two packages (#22).
        ({"other_vehicles_type": "os.system"}, r"other_vehicles_type.*'os.system' \(a builtin_function"),
        ({"other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle"}, r"subclass of .*TrafficVehicle"),
        ({"other_vehicles_type": "no_such_module.Car"}, r"module 'no_such_module' is not imported"),
        ({"other_vehicles_type": "highway_env.nowhere.Car"}, r"cannot import 'highway_env.nowhere'"),
        ({"other_vehicles_type": 7}, r"other_vehicles_type'\] must be the import path 'module.Class'"),
    ],
)
def test_settings_that_crashed_mid_episode_fail_at_make(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make("TransfusorHighwayFast-v0", config=config)


def test_highway_envs_own_keys_stay_accepted():
    """Every key of highway-env's own config (AbstractEnv's and HighwayEnv's) is still valid."""
    from highway_env.envs.highway_env import HighwayEnv

    config = HighwayEnv.default_config()
    del config["other_vehicles_type"]  # highway-env's IDMVehicle: Transfusor traffic needs a TrafficVehicle
    env = gym.make("TransfusorHighwayFast-v0", config=config)
    assert env.unwrapped.config["lanes_count"] == 4  # highway-v0's, given explicitly
    env.close()


def test_other_vehicles_type_imports_no_module_outside_the_packages(monkeypatch):
    import importlib
    import sys

    imported = []
    real = importlib.import_module
    monkeypatch.setattr(importlib, "import_module", lambda name, *a: imported.append(name) or real(name, *a))
    monkeypatch.delitem(sys.modules, "antigravity", raising=False)  # a module with a side effect on import
    with pytest.raises(ValueError, match="module 'antigravity' is not imported"):
        gym.make("TransfusorHighwayFast-v0", config={"other_vehicles_type": "antigravity.Car"})
    assert "antigravity" not in imported and "antigravity" not in sys.modules


def test_a_disabled_environment_takes_any_highway_env_idm_vehicle():
    idm = "highway_env.vehicle.behavior.IDMVehicle"
    config = {"transfusor": {"enabled": False}, "other_vehicles_type": idm}
    env = gym.make("TransfusorHighwayFast-v0", config=config)
    env.reset(seed=0)
    env.close()
    with pytest.raises(ValueError, match=r"subclass of highway_env.vehicle.behavior.IDMVehicle"):
        gym.make("TransfusorHighwayFast-v0", config={**config, "other_vehicles_type": "os.path"})


def test_an_edited_other_vehicles_type_is_checked_at_reset():
    env = gym.make("TransfusorHighwayFast-v0")
    env.unwrapped.config["other_vehicles_type"] = "os.system"
    with pytest.raises(ValueError, match=r"other_vehicles_type.*'os.system'"):
        env.reset(seed=0)


def test_traffic_that_would_leave_the_road_is_warned_of():
    """Many vehicles line up far ahead; a long episode at the speed limit takes them off the 10 km road."""
    with pytest.warns(UserWarning, match=r"reaches its end within the episode.*drives off it"):
        gym.make("TransfusorHighwayFast-v0", config={"duration": 300, "vehicles_count": 100})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym.make("TransfusorHighway-v0").reset(seed=0)  # highway-v0's 40 s and 50 vehicles stay on it


@pytest.mark.slow
def test_an_in_place_edit_of_a_count_is_checked_at_reset():
    """10**7 vehicles edited into the config would hang the reset that builds them."""
    env = gym.make("TransfusorHighwayFast-v0")
    env.unwrapped.config["vehicles_count"] = 10**7
    with pytest.raises(ValueError, match=r"\['vehicles_count'\] must be an int in 0..1000, got 10000000"):
        env.reset(seed=0)


def test_in_place_top_level_typo_is_refused_at_reset():
    """Issue 26 #20: an in-place typo is refused at the next reset, as one given to make."""
    env = gym.make("TransfusorCutIn-v0")
    env.unwrapped.config["lane_count"] = 2
    with pytest.raises(ValueError, match="lane_count"):
        env.reset(seed=1)
