import gymnasium as gym
import numpy as np
import pytest

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_agents.reference_drivers import ConstantDriver, IDMDriver
from transfusor_env.envs.cut_in import (
    CUT_IN_LABELS,
    LATERAL_ONSET,
    TARGET_SPEEDS,
    CutInScenario,
    from_lateral_onset,
)
from transfusor_env.envs.vehicles import TransfusorVehicle

ENV = "TransfusorCutIn-v0"


def make(**scenario):
    return gym.make(ENV, config={"cut_in_scenario": scenario})


def run(env, driver, seed=0):
    obs, info = env.reset(seed=seed)
    core = env.unwrapped
    lanes = {
        id(v): v.lane_index for v in core.road.vehicles if v is not core.vehicle and v is not core.cutter
    }
    done, steps = False, 0
    while not done:
        obs, _, terminated, truncated, info = env.step(driver(obs))
        done, steps = terminated or truncated, steps + 1
        for vehicle in core.road.vehicles:
            if id(vehicle) in lanes:  # nobody else changes lanes: the cut-in is the only one
                assert vehicle.lane_index == lanes[id(vehicle)]
    return info, terminated, steps


def test_registered_with_the_benchmark_action_space_and_frequencies():
    env = gym.make(ENV)
    assert env.unwrapped.config["policy_frequency"] == 2.5
    assert env.unwrapped.config["simulation_frequency"] == 10
    assert tuple(env.unwrapped.action_type.target_speeds) == TARGET_SPEEDS and TARGET_SPEEDS[0] == 0
    assert env.action_space == gym.spaces.Discrete(5)  # the shipped policies' space


@pytest.mark.slow
@pytest.mark.parametrize("label", ["truck-left-over", "car-right-less", "highway-env"])
def test_gap_and_relative_speed_hold_at_the_start_of_the_lateral_movement(label):
    env = make(label=label, onset_gap=12.0, relative_speed=-4.0)
    env.reset(seed=1)
    core = env.unwrapped
    ego, cutter = core.vehicle, core.cutter
    lane = ego.lane
    gap = lane.local_coordinates(cutter.position)[0] - lane.local_coordinates(ego.position)[0]
    gap -= (ego.LENGTH + cutter.LENGTH) / 2
    assert gap == pytest.approx(12.0, abs=1e-6) and cutter.speed - ego.speed == pytest.approx(-4.0)
    assert abs(lane.local_coordinates(cutter.position)[1]) == pytest.approx(lane.width_at(0), abs=1e-6)
    # A left change starts from the lane to the ego's right (highway-env's lane index + 1).
    side = {"left": 1, "right": -1}.get(label.split("-")[1])
    if side is not None:
        assert cutter.lane_index[2] == ego.lane_index[2] + side
        assert isinstance(cutter, TransfusorVehicle) and cutter.manoeuvre.target_lane_index == ego.lane_index
    assert (cutter.LENGTH == 14.0) == label.startswith("truck")
    first_step = env.step(1)[4]["cut_in"]
    assert first_step["label"] == label and first_step["gap_at_start"] == pytest.approx(12.0)


def test_from_lateral_onset_drops_the_straight_part():
    t = np.arange(1, 16) * 0.4
    lateral = np.clip((t - 2.0) * 0.5, 0, None)  # still for 2 s, then 0.5 m/s to the left
    trajectory = np.stack([25 * t, lateral], axis=1)
    trimmed = from_lateral_onset(trajectory, "left")
    assert trimmed[0, 1] > 0 and trimmed[1, 1] > LATERAL_ONSET and trimmed[0, 1] <= LATERAL_ONSET + 0.2
    assert len(trimmed) == 10 and trimmed[0, 0] == pytest.approx(10.0)
    assert len(from_lateral_onset(trajectory * [1, -1], "right")) == 10


def test_unavoidable_cut_in_crashes_into_the_cutter_and_a_clear_one_settles():
    env = make(label="highway-env", onset_gap=3.0, relative_speed=-12.0)
    info, terminated, _ = run(env, ConstantDriver(env))
    event = info["cut_in"]
    assert terminated and event["collided_with_cutter"] and not event["collided_with_other"]
    assert event["min_ttc"] == 0.0 and event["time_ttc_below_1_5"] > 0
    env = make(label="highway-env", onset_gap=40.0, relative_speed=0.0)
    info, terminated, steps = run(env, ConstantDriver(env))
    event = info["cut_in"]
    assert not terminated and not event["collided_with_cutter"] and event["completed_at"] is not None
    assert steps * 0.4 == pytest.approx(event["completed_at"] + 3.0, abs=0.41)  # settle_time after
    # Its speed is along its heading: steering across, it falls back a few metres, no more.
    assert 30.0 < event["min_gap"] <= 40.0 + 1e-6 and event["peak_deceleration"] == 0.0


@pytest.mark.slow
def test_idm_brakes_for_a_slow_transfusor_cutter():
    env = make(label="car-left-over", onset_gap=25.0, relative_speed=-8.0)
    info, _, _ = run(env, IDMDriver(env), seed=3)
    event = info["cut_in"]
    assert event["finished"] and event["peak_deceleration"] > 3.0 and np.isfinite(event["min_ttc"])


def test_scenario_mix_and_ranges_are_drawn_from_the_environments_generator():
    scenario = CutInScenario.from_partial(
        {"label": {"car-left-over": 1.0, "highway-env": 3.0}, "onset_gap": [5, 10], "relative_speed": -2.0,
         "ego_speed": 25.0, "settle_time": 3.0, "truck_length": 14.0}
    )  # fmt: skip
    draws = [scenario.draw(np.random.default_rng(k)) for k in range(200)]
    assert {d[0] for d in draws} == {"car-left-over", "highway-env"}
    assert 0.6 < np.mean([d[0] == "highway-env" for d in draws]) < 0.9
    assert all(5 <= d[1] <= 10 and d[2] == -2.0 for d in draws)
    assert CutInScenario.from_config({**scenario.config, "label": None}).labels == CUT_IN_LABELS


@pytest.mark.parametrize(
    "scenario, message",
    [
        ({"gaps": 10}, r"unknown key\(s\) \['gaps'\].*valid: label, onset_gap"),
        ({"label": "bus-left-over"}, r"unknown label 'bus-left-over'.*highway-env"),
        ({"onset_gap": [30, 10]}, r'\["onset_gap"\] must be \[min, max\] with min <= max'),
        ({"onset_gap": -1}, r'\["onset_gap"\] must be in \[0, 200\], got -1'),
        ({"relative_speed": -30}, r"cutter's speed .* must stay in \[1, 45\]"),
        ({"label": {"car-left-over": 0}}, r"every label weight 0"),
    ],
)
def test_bad_scenario_is_a_clear_error(scenario, message):
    with pytest.raises(ValueError, match=message):
        make(**scenario)


@pytest.mark.slow
@pytest.mark.parametrize(("ego_speed", "relative_speed"), [(25.0, -20.0), (8.0, -5.0)])
def test_every_label_cuts_in_from_slow_traffic(ego_speed, relative_speed):
    """The grid's slowest cutter (5 m/s) and a jam's (3 m/s): a gentle lane change there moves a few
    centimetres in its sampled 6 s, and the tail completes it; none is refused as degenerate."""
    for label in CUT_IN_LABELS:
        env = make(label=label, ego_speed=ego_speed, relative_speed=relative_speed, onset_gap=20.0)
        for seed in range(3):
            env.reset(seed=seed)
            cutter = env.unwrapped.cutter
            assert cutter.speed == pytest.approx(ego_speed + relative_speed)
            if label != "highway-env":
                assert cutter.manoeuvre.target_lane_index == env.unwrapped.vehicle.lane_index


def test_an_in_place_edit_of_the_scenario_is_used_at_the_next_reset():
    """As config["transfusor"] is: the edit is validated and drawn from, not the scenario frozen at make."""
    env = gym.make(ENV)
    env.unwrapped.config["cut_in_scenario"].update(onset_gap=[150, 150], label="truck-right-over")
    info = env.reset(seed=1)[1]["cut_in"]
    assert info["label"] == "truck-right-over" and info["gap_at_start"] == pytest.approx(150.0)
    env.unwrapped.config["cut_in_scenario"]["onset_gap"] = -1e9
    with pytest.raises(ValueError, match=r'\["onset_gap"\] must be in \[0, 200\], got -1000000000.0'):
        env.reset(seed=1)
    env.unwrapped.config["cut_in_scenario"] = {"gaps": 10}
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['gaps'\] in config\[\"cut_in_scenario\"\]"):
        env.reset(seed=1)


@pytest.mark.parametrize(
    "config, message",
    [
        # Weights that each are finite but sum to inf: numpy's choice failed at reset.
        (
            {"cut_in_scenario": {"label": {"car-left-over": 1e308, "car-right-over": 1e308}}},
            r'\["label"\] .*the weights sum to inf \(float overflow\)',
        ),
        ({"cut_in_scenario": {"label": {"car-left-over": -1}}}, r"weight of 'car-left-over' must be .* >= 0"),
        ({"transfusor": {"enabled": False}}, r'\["enabled"\] must be True in TransfusorCutIn'),
        # These passed make, then failed at 50-75 % of the seeds' resets.
        ({"initial_lane_id": None}, r"config\['initial_lane_id'\] must be a lane index .*got None"),
        ({"lanes_count": 2}, r"\['initial_lane_id'\] 1 with config\['lanes_count'\] 2 leaves the ego no"),
        (
            {"initial_lane_id": 0, "cut_in_scenario": {"label": "car-right-over"}},
            r"no lane to its left, where .* right cut-ins start",
        ),
    ],
)
def test_cut_in_settings_that_failed_at_reset_fail_at_make(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(ENV, config=config)


@pytest.mark.slow
def test_two_lanes_are_enough_for_cut_ins_from_the_side_that_exists():
    scenario = {"label": "car-left-over"}
    env = gym.make(ENV, config={"lanes_count": 2, "initial_lane_id": 0, "cut_in_scenario": scenario})
    for seed in range(4):
        assert env.reset(seed=seed)[1]["cut_in"]["label"] == "car-left-over"


def test_an_in_place_edit_that_disables_transfusor_is_refused_at_reset():
    env = gym.make(ENV)
    env.unwrapped.config["transfusor"]["enabled"] = False
    with pytest.raises(ValueError, match=r'\["enabled"\] must be True in TransfusorCutIn-v0'):
        env.reset(seed=0)


def test_configure_over_an_edited_scenario_checks_every_key():
    env = gym.make(ENV)
    core = env.unwrapped
    core.config["cut_in_scenario"]["onset_gap"] = -5.0  # invalid, then replaced: fine
    core.configure({"cut_in_scenario": {"onset_gap": 20.0}})
    assert core.reset(seed=0)[1]["cut_in"]["gap_at_start"] == pytest.approx(20.0)
    core.config["cut_in_scenario"]["gapp"] = 20.0  # a typo edited in, kept by a later configure
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['gapp'\] in config\[\"cut_in_scenario\"\]"):
        core.configure({"cut_in_scenario": {"label": "car-left-over"}})


def test_the_old_gap_name_is_read_as_onset_gap_with_a_warning():
    with pytest.warns(DeprecationWarning, match=r'config\["cut_in_scenario"\]\["onset_gap"\]'):
        env = make(label="highway-env", gap=12.0)
    assert env.reset(seed=0)[1]["cut_in"]["gap_at_start"] == pytest.approx(12.0)
    replay = env.unwrapped.replay_scenario()
    assert replay["onset_gap"] == 12.0 and "gap" not in replay  # the new name in what is written
    with pytest.raises(ValueError, match=r'\["gap"\] and .*\["onset_gap"\] are both given'):
        make(gap=12.0, onset_gap=12.0)
    # A replay written before the rename:
    old_replay = {("gap" if key == "onset_gap" else key): value for key, value in replay.items()}
    with pytest.warns(DeprecationWarning, match="onset_gap"):
        again = gym.make(ENV, config={"cut_in_scenario": old_replay})
    assert again.reset(seed=0)[1]["cut_in"] == env.reset(seed=0)[1]["cut_in"]


def test_the_old_gap_name_edited_in_place_is_moved_to_onset_gap():
    env = gym.make(ENV)
    env.unwrapped.config["cut_in_scenario"].update(gap=[30.0, 30.0], label="car-left-over")
    with pytest.warns(DeprecationWarning, match="onset_gap"):
        assert env.reset(seed=1)[1]["cut_in"]["gap_at_start"] == pytest.approx(30.0)
    assert env.unwrapped.config["cut_in_scenario"]["onset_gap"] == [30.0, 30.0]
    env.unwrapped.config["cut_in_scenario"].update(gap=10.0, onset_gap=20.0)
    with pytest.raises(ValueError, match="are both given"):
        env.reset(seed=1)


@pytest.mark.slow
def test_the_scenario_is_checked_once_per_configure(monkeypatch):
    env = gym.make(ENV).unwrapped
    built = []
    original = CutInScenario.__post_init__
    monkeypatch.setattr(CutInScenario, "__post_init__", lambda self: (built.append(1), original(self)))
    env.configure({"cut_in_scenario": {"onset_gap": 15.0}})
    env.reset(seed=0)
    env.reset(seed=1)
    assert len(built) == 1
    env.config["cut_in_scenario"]["onset_gap"] = 16.0  # an edit in place: checked again at the reset
    env.reset(seed=2)
    assert len(built) == 2
