"""The accelerated core gives highway-env's results: step-by-step parity and unit checks."""

import copy

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import numpy as np
import pytest
from highway_env.envs.common.observation import KinematicObservation, observation_factory
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.lane import SineLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Obstacle

import transfusor_env  # noqa: F401  (registers the Transfusor environments)
from transfusor_env.envs.idm import FastIDMVehicle
from transfusor_env.envs.observation import NumpyKinematicObservation
from transfusor_env.envs.road import AxisStraightLane, LaneIndexedRoad, accelerate_network
from transfusor_env.envs.transfusor_highway import TransfusorHighwayFastEnv

OFF = {"transfusor": {"enabled": False}}


def _episode_mismatch(reference, accelerated, seed: int, steps: int, infos=None) -> str | None:
    """None if both environments give the same episode for a seed and random actions (the
    accelerated one's infos go to ``infos`` if given)."""
    actions = np.random.default_rng(seed).integers(reference.action_space.n, size=steps)
    obs_a, _ = reference.reset(seed=seed)
    obs_b, _ = accelerated.reset(seed=seed)
    for step, action in enumerate(actions):
        if np.abs(obs_a - obs_b).max(initial=0.0) > 1e-9:
            return f"seed {seed} step {step}: observations differ by {np.abs(obs_a - obs_b).max()}"
        obs_a, reward_a, term_a, trunc_a, _ = reference.step(int(action))
        obs_b, reward_b, term_b, trunc_b, info = accelerated.step(int(action))
        if infos is not None:
            infos.append(info)
        ends = (reward_a, term_a, trunc_a, reference.unwrapped.vehicle.crashed)
        ends_b = (reward_b, term_b, trunc_b, accelerated.unwrapped.vehicle.crashed)
        if ends != ends_b:
            return f"seed {seed} step {step}: (reward, terminated, truncated, crashed) {ends} != {ends_b}"
        if term_a or trunc_a:
            obs_a, _ = reference.reset()
            obs_b, _ = accelerated.reset()
    return None


@pytest.mark.slow
@pytest.mark.parametrize(
    "parent, ours, seeds, steps",
    [
        ("highway-fast-v0", "TransfusorHighwayFast-v0", (0, 1, 2), 60),
        ("highway-v0", "TransfusorHighway-v0", (3,), 12),
    ],
)
def test_disabled_env_gives_the_parents_episodes_step_by_step(parent, ours, seeds, steps):
    reference, accelerated = gym.make(parent), gym.make(ours, config=OFF)
    for seed in seeds:
        assert _episode_mismatch(reference, accelerated, seed, steps) is None
    core = accelerated.unwrapped
    assert isinstance(core.road, LaneIndexedRoad)
    assert isinstance(core.observation_type, NumpyKinematicObservation)
    background = [v for v in core.road.vehicles if v is not core.vehicle]
    assert background and all(type(v) is FastIDMVehicle for v in background)


@pytest.mark.slow
@pytest.mark.parametrize(
    "observation",
    [
        {"order": "shuffled", "vehicles_count": 7},
        {"absolute": True, "normalize": False, "see_behind": True},
        {"clip": False, "features": ["presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h"]},
        {
            "features": ["presence", "cos_d", "sin_d", "long_off", "lat_off", "ang_off"],
            "observe_intentions": True,
        },
        {"vehicles_count": 30, "features_range": {"x": [-50, 50], "vx": [-10, 10]}},
        {"vehicles_count": 1},
    ],
)
def test_numpy_kinematics_matches_highway_env_for_every_option(observation):
    config = {"vehicles_count": 12, "observation": {"type": "Kinematics", **observation}}
    reference = gym.make("highway-fast-v0", config=config)
    accelerated = gym.make("TransfusorHighwayFast-v0", config={**config, **OFF})
    assert _episode_mismatch(reference, accelerated, seed=5, steps=12) is None


def test_other_observation_types_are_highway_envs_own():
    env = gym.make("TransfusorHighwayFast-v0", config={"observation": {"type": "OccupancyGrid"}, **OFF})
    env.reset(seed=0)
    assert not isinstance(env.unwrapped.observation_type, KinematicObservation)


class _ParentCoreFastEnv(TransfusorHighwayFastEnv):
    """The enabled environment on highway-env's own road and observation, as a reference."""

    def _make_road(self):
        HighwayEnv._create_road(self)
        return self.road

    def _make_observation_type(self):
        return observation_factory(self, self.config["observation"])


@pytest.mark.slow
def test_enabled_env_on_the_core_matches_it_on_highway_envs_road_and_is_reproducible():
    # Transfusor-driven vehicles, trucks, cut-ins and collision checks included.
    settings = {"vehicles_count": 12, "transfusor": {"share": 0.6, "cut_in": {"probability_per_second": 1.0}}}
    reference = _ParentCoreFastEnv(config=settings)
    accelerated = gym.make("TransfusorHighwayFast-v0", config=settings).unwrapped
    infos = []
    assert _episode_mismatch(reference, accelerated, seed=7, steps=30, infos=infos) is None
    assert any(info["cut_ins"] for info in infos)  # Transfusor-driven cut-ins happened
    again = gym.make("TransfusorHighwayFast-v0", config=settings).unwrapped
    assert _episode_mismatch(accelerated, again, seed=8, steps=15) is None


def _scene(network, count: int, rng: np.random.Generator, ties: bool) -> Road:
    road = LaneIndexedRoad(network=network, np_random=np.random.RandomState(0))
    lanes = list(network.lanes_dict().items())
    for k in range(count):
        _, lane = lanes[int(rng.integers(len(lanes)))]
        s, lateral = float(rng.uniform(-10, 150)), float(rng.uniform(-3.5, 3.5))
        position = lane.position(s, lateral)
        if ties and k % 3 == 1:  # exactly where the previous vehicle is
            position = road.vehicles[-1].position.copy()
        elif ties and k % 3 == 2:  # beside it, at the same longitudinal coordinate
            position = road.vehicles[-1].position + np.array([0.0, 0.5])
        road.vehicles.append(IDMVehicle(road, position, lane.heading_at(s), 20.0))
    road.objects.append(Obstacle(road, lanes[0][1].position(60.0, 0.5)))
    return road


class _WideLane(StraightLane):
    """A lane with its own on_lane (twice highway-env's margin)."""

    def on_lane(self, position, longitudinal=None, lateral=None, margin=0):
        return super().on_lane(position, longitudinal, lateral, 2 * margin)


def _network(kind: str) -> RoadNetwork:
    if kind == "rotated":
        return RoadNetwork.straight_road_network(4, angle=0.3)
    network = accelerate_network(RoadNetwork.straight_road_network(3))
    assert all(isinstance(lane, AxisStraightLane) for lane in network.lanes_list())
    if kind == "mixed":  # lanes the index cannot vectorise, beside the axis-aligned ones
        network.add_lane("0", "1", SineLane([0, 12], [200, 12], amplitude=1.0, pulsation=0.1, phase=0.0))
        network.add_lane("a", "b", _WideLane([0, 2], [200, 9]))
    return network


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["axis", "rotated", "mixed"])
@pytest.mark.parametrize("ties", [False, True])
def test_lane_index_neighbours_equal_highway_envs_scan(kind, ties):
    rng = np.random.default_rng(ties)
    network = _network(kind)
    road = _scene(network, 40, rng, ties)
    road._buckets = road._index_lanes()
    for vehicle in road.vehicles:
        for lane_index in network.lanes_dict():
            assert road.neighbour_vehicles(vehicle, lane_index) == Road.neighbour_vehicles(
                road, vehicle, lane_index
            )


def test_axis_lanes_and_closest_lane_give_highway_envs_floats():
    plain = RoadNetwork.straight_road_network(3)
    fast = accelerate_network(RoadNetwork.straight_road_network(3))
    rng = np.random.default_rng(1)
    for _ in range(500):
        position = rng.uniform([-20, -6], [10_050, 14])
        heading = float(rng.uniform(-4, 4)) if rng.random() < 0.9 else None
        closest = plain.get_closest_lane_index(position, heading)
        assert fast.get_closest_lane_index(position, heading) == closest
        for lane_a, lane_b in zip(plain.lanes_list(), fast.lanes_list(), strict=True):
            assert lane_a.local_coordinates(position) == lane_b.local_coordinates(position)


@pytest.mark.slow
def test_batched_collision_checks_match_highway_envs_pairwise_loop():
    rng = np.random.default_rng(2)
    network = accelerate_network(RoadNetwork.straight_road_network(3))
    crashed = 0
    for trial in range(20):
        road = _scene(network, 25, rng, ties=trial % 2 == 0)
        for vehicle in road.vehicles:
            vehicle.heading += float(rng.normal(0, 0.2))
            vehicle.check_collisions = bool(rng.random() < 0.7)
        reference = copy.deepcopy(road)
        road.step(0.2)
        Road.step(reference, 0.2)
        pairs = zip(road.vehicles + road.objects, reference.vehicles + reference.objects, strict=True)
        for ours, theirs in pairs:
            assert ours.crashed == theirs.crashed
            crashed += ours.crashed
            assert np.array_equal(ours.position, theirs.position)
            assert (ours.impact is None) == (theirs.impact is None)
            if ours.impact is not None:
                assert np.array_equal(ours.impact, theirs.impact)
    assert 0 < crashed < 20 * 26  # some pairs collide, most do not


def test_enabled_must_be_a_bool():
    with pytest.raises(ValueError, match=r'\["enabled"\] must be True or False'):
        gym.make("TransfusorHighwayFast-v0", config={"transfusor": {"enabled": "no"}})
