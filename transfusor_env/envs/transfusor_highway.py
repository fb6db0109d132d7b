"""TransfusorHighway-v0: highway-env's highway with human-like, controllable lane changes and cut-ins.

A share of the background vehicles is Transfusor-driven: their lane changes (those MOBIL decides,
spontaneous ones, and cut-ins in front of the ego) follow trajectories sampled from a Transfusor
checkpoint with a label drawn from a configurable mix. Everything else is highway-env's
``HighwayEnv``; the environment's own knobs sit under ``config["transfusor"]``, which, unlike
highway-env's nested sections, may be overridden partially.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from functools import lru_cache

import numpy as np
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnv, HighwayEnvFast
from highway_env.road.road import LaneIndex

from transfusor_env.envs.idm import FastIDMVehicle
from transfusor_env.envs.label_mix import aggressiveness_probabilities, parse_label_mix
from transfusor_env.envs.observation import fast_observation
from transfusor_env.envs.road import LaneIndexedRoad
from transfusor_env.envs.vehicles import (
    TRUCK_LENGTH,
    CutInEvent,
    TrafficVehicle,
    TransfusorVehicle,
    keep_crashed_on_road,
    plan_manoeuvre,
)
from transfusor_env.labels import TIME_STEP, Label
from transfusor_env.limits import MAX_PER_BIN

TRAFFIC_VEHICLE_PATH = f"{TrafficVehicle.__module__}.{TrafficVehicle.__qualname__}"
# With config["transfusor"]["enabled"] False: highway-env's IDMVehicle, on the accelerated core.
IDM_VEHICLE_PATH = f"{FastIDMVehicle.__module__}.{FastIDMVehicle.__qualname__}"

TRANSFUSOR_DEFAULTS: dict = {
    "checkpoint": None,  # checkpoint folder or shipped name; None: the shipped speed-conditioned one
    "share": 0.3,  # share of background vehicles that are Transfusor-driven
    "label_mix": None,  # None: naturalistic (paper's Table 1); per class or per factor, see label_mix.py
    "truck_share": 0.1,  # share of background vehicles that are trucks (11.5-16.5 m long, 2.5 m wide)
    "lane_change_rate": 0.02,  # spontaneous lane changes per second per Transfusor-driven vehicle
    "mobil": True,  # Transfusor-driven vehicles also perform the lane changes MOBIL decides on
    "min_side_gap": 3.0,  # m, bumper gap needed in the target lane for a spontaneous or MOBIL change
    "cooldown": 3.0,  # s after a lane change before the vehicle may change again
    "cut_in": {
        "enabled": True,
        "probability_per_second": 0.3,  # per Transfusor vehicle in a lane next to the ego, in the gap range
        "gap": [10.0, 40.0],  # m, bumper gap ahead of the ego within which a cut-in may start
        "measure_after": 2.0,  # s, TTC and gap are measured during the manoeuvre and this long after
    },
    "sampler": {
        "steps": None,  # sampler steps; None: the checkpoint's own (10 for transfusor, 2 for its student)
        "guidance": None,  # classifier-free guidance weight; None: the checkpoint's default
        "per_bin": 4,  # trajectories sampled at once per (label, speed bin) of the bank
        "speed_bin_width": 2.0,  # m/s
        "threads": 1,  # torch CPU threads of the sampler (1 suits vectorised environments)
    },
    # False: the scene and traffic of highway-v0 / highway-fast-v0 exactly (same episodes for the
    # same seed and actions), still on the accelerated core; the knobs above are then unused.
    "enabled": True,
}


def _check_number(value, where: str, low: float | None = None, high: float | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f'config["transfusor"]{where} must be a finite number, got {value!r}')
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
        raise ValueError(f'config["transfusor"]{where} must be in {bounds}, got {value!r}')


def merge_transfusor_config(base: Mapping, override: Mapping) -> dict:
    """``base`` with ``override`` merged in key by key (nested sections too), then validated."""
    if not isinstance(override, Mapping):
        raise ValueError(f'config["transfusor"] must be a dict, got {override!r}')
    merged = copy.deepcopy(dict(base))
    for key, value in override.items():
        if key not in TRANSFUSOR_DEFAULTS:
            raise ValueError(
                f'unknown key config["transfusor"][{key!r}]; valid: {", ".join(TRANSFUSOR_DEFAULTS)}'
            )
        if isinstance(TRANSFUSOR_DEFAULTS[key], dict):
            if not isinstance(value, Mapping):
                raise ValueError(f'config["transfusor"][{key!r}] must be a dict, got {value!r}')
            unknown = sorted(set(value) - set(TRANSFUSOR_DEFAULTS[key]))
            if unknown:
                raise ValueError(
                    f'unknown key(s) {unknown} in config["transfusor"][{key!r}]; '
                    f"valid: {', '.join(TRANSFUSOR_DEFAULTS[key])}"
                )
            merged[key] = {**merged[key], **copy.deepcopy(dict(value))}
        else:
            merged[key] = copy.deepcopy(value)
    validate_transfusor_config(merged)
    return merged


def validate_transfusor_config(section: Mapping) -> None:
    """Raise ValueError naming the first bad value of a complete ``config["transfusor"]``."""
    if not isinstance(section["enabled"], bool):
        raise ValueError(
            f'config["transfusor"]["enabled"] must be True or False, got {section["enabled"]!r}'
        )
    checkpoint = section["checkpoint"]
    if checkpoint is not None and not isinstance(checkpoint, str):
        raise ValueError(
            f'config["transfusor"]["checkpoint"] must be None or a path/name, got {checkpoint!r}'
        )
    _check_number(section["share"], '["share"]', 0, 1)
    _check_number(section["truck_share"], '["truck_share"]', 0, 1)
    _check_number(section["lane_change_rate"], '["lane_change_rate"]', 0, 10)
    _check_number(section["min_side_gap"], '["min_side_gap"]', 0, 100)
    _check_number(section["cooldown"], '["cooldown"]', 0, 1000)
    if not isinstance(section["mobil"], bool):
        raise ValueError(f'config["transfusor"]["mobil"] must be True or False, got {section["mobil"]!r}')
    parse_label_mix(section["label_mix"])
    cut_in = section["cut_in"]
    if not isinstance(cut_in["enabled"], bool):
        raise ValueError(
            f'config["transfusor"]["cut_in"]["enabled"] must be True or False, got {cut_in["enabled"]!r}'
        )
    _check_number(cut_in["probability_per_second"], '["cut_in"]["probability_per_second"]', 0, 100)
    _check_number(cut_in["measure_after"], '["cut_in"]["measure_after"]', 0, 60)
    gap = cut_in["gap"]
    if not (isinstance(gap, (list, tuple)) and len(gap) == 2):
        raise ValueError(f'config["transfusor"]["cut_in"]["gap"] must be [min, max] in m, got {gap!r}')
    _check_number(gap[0], '["cut_in"]["gap"][0]', -50, 500)
    _check_number(gap[1], '["cut_in"]["gap"][1]', gap[0], 500)
    sampler = section["sampler"]
    for key, high in (("steps", None), ("per_bin", MAX_PER_BIN), ("threads", None)):
        value = sampler[key]
        if key == "steps" and value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 1 or (high and value > high):
            raise ValueError(
                f'config["transfusor"]["sampler"][{key!r}] must be an int in 1..{high or "inf"}, '
                f"got {value!r}"
            )
    _check_number(sampler["speed_bin_width"], '["sampler"]["speed_bin_width"]', 0.1, 20)
    if section.get("enabled", True):
        _check_checkpoint(section)


def _check_checkpoint(section: Mapping) -> None:
    """The checkpoint is a diffusion checkpoint that accepts the sampler settings, within the
    limits the sampler applies itself (read from its config.json: no weights are loaded)."""
    from transfusor_env.generation.checkpoint import check_sampling, read_config

    where = 'config["transfusor"]["checkpoint"]'
    try:
        config = read_config(section["checkpoint"])
    except (ValueError, FileNotFoundError) as error:
        raise type(error)(f"{where} {section['checkpoint']!r}: {error}") from None
    if config["kind"] != "transfusor":
        raise ValueError(
            f"{where} {section['checkpoint']!r} is a {config['kind']} checkpoint; the environment "
            "samples lane changes with a diffusion sampler (steps, guidance): use a transfusor checkpoint"
        )
    sampler = section["sampler"]
    check_sampling(config, sampler["steps"], sampler["guidance"], 'config["transfusor"]["sampler"][{!r}]')


# highway-env settings that gym.make accepts but an episode crashes on (or silently mis-runs):
# key -> (kind, lowest value); the count keys must be integers.
HIGHWAY_LIMITS: dict[str, tuple[type, float]] = {
    "lanes_count": (int, 1),
    "vehicles_count": (int, 0),
    "controlled_vehicles": (int, 1),
    "simulation_frequency": (float, 1),
    "policy_frequency": (float, 0.01),
    "duration": (float, 0.01),
    "vehicles_density": (float, 0.01),
}


def validate_highway_config(config: Mapping) -> None:
    """Raise ValueError naming the first highway-env setting an episode cannot run with."""
    for key, (kind, low) in HIGHWAY_LIMITS.items():
        if key not in config:
            continue
        value = config[key]
        number = isinstance(value, (int, float)) and np.isfinite(value)
        valid = isinstance(value, int) if kind is int else number
        if isinstance(value, bool) or not valid or value < low:
            what = "an integer" if kind is int else "a finite number"
            raise ValueError(f"config[{key!r}] must be {what} >= {low:g}, got {value!r}")
    if config.get("policy_frequency", 1) > config.get("simulation_frequency", 1):
        raise ValueError(
            f"config['policy_frequency'] ({config['policy_frequency']}) must not exceed "
            f"config['simulation_frequency'] ({config['simulation_frequency']}): each action is simulated "
            "for simulation_frequency / policy_frequency steps"
        )
    lane = config.get("initial_lane_id")
    lanes = config["lanes_count"]
    if lane is not None and (isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < lanes):
        raise ValueError(
            f"config['initial_lane_id'] must be None or a lane index in 0..{lanes - 1}, got {lane!r}"
        )


@lru_cache(maxsize=4)
def _load_sampler(checkpoint: str | None, threads: int):
    # Imported here so that `import transfusor_env` (registration) stays light; loaded once per process.
    from transfusor_env.generation.sampler import TrajectorySampler

    return TrajectorySampler.from_checkpoint(checkpoint, num_threads=threads)


def box_time_to_collision(
    offset: np.ndarray, relative_velocity: np.ndarray, half_extent: np.ndarray
) -> float:
    """Time until two boxes overlap at constant velocities, laterally settling in the ego's lane.

    Lateral motion counts, so a vehicle cutting in fast toward the ego's path gets a lower TTC
    than one drifting in slowly, even before it overlaps the ego's lane. Once it overlaps the
    ego laterally it is taken to stay there (a cut-in ends in the ego's lane), rather than to
    carry on sideways as a plain constant-velocity extrapolation would. inf if they never meet.

    :param offset: (longitudinal, lateral) position of the other vehicle relative to the ego, m
    :param relative_velocity: its velocity relative to the ego in the same frame, m/s
    :param half_extent: sums of half lengths and of half widths, m
    """
    (dx, dy), (vx, vy), (hx, hy) = offset, relative_velocity, half_extent
    if abs(vx) < 1e-9:
        if abs(dx) >= hx:
            return float("inf")
        x_enter, x_leave = 0.0, float("inf")
    else:
        x_enter, x_leave = sorted(((-hx - dx) / vx, (hx - dx) / vx))
    if abs(dy) < hy:
        y_enter = 0.0
    elif dy * vy < 0:
        y_enter = (abs(dy) - hy) / abs(vy)
    else:
        return float("inf")
    start = max(0.0, x_enter, y_enter)
    return float(start) if start < x_leave else float("inf")


def time_to_collision_and_gap(ego, vehicle) -> tuple[float, float | None]:
    """2D time-to-collision (:func:`box_time_to_collision`) of ``vehicle`` to ``ego`` in the ego's
    lane frame, and its bumper gap along the lane where it is ahead of the ego (None behind)."""
    lane = ego.lane
    ego_s, ego_lat = lane.local_coordinates(ego.position)
    s, lat = lane.local_coordinates(vehicle.position)
    heading = lane.heading_at(ego_s)
    relative_velocity = vehicle.speed * np.array(
        [np.cos(vehicle.heading - heading), np.sin(vehicle.heading - heading)]
    ) - ego.speed * np.array([np.cos(ego.heading - heading), np.sin(ego.heading - heading)])
    ttc = box_time_to_collision(
        np.array([s - ego_s, lat - ego_lat]),
        relative_velocity,
        np.array([(vehicle.LENGTH + ego.LENGTH) / 2, (vehicle.WIDTH + ego.WIDTH) / 2]),
    )
    gap = float(s - ego_s - (vehicle.LENGTH + ego.LENGTH) / 2) if s > ego_s else None
    return ttc, gap


class LaneChangePlanner:
    """Decides when Transfusor-driven vehicles change lanes, draws their labels and trajectories,
    and measures cut-ins. One per episode; all randomness comes from the environment's np_random.
    """

    def __init__(self, env: TransfusorHighwayEnv, bank) -> None:
        settings = env.config["transfusor"]
        self.env = env
        self.bank = bank
        self.rng = env.np_random
        self.dt = 1.0 / env.config["simulation_frequency"]
        self.weights = parse_label_mix(settings["label_mix"])
        self.lane_change_rate = settings["lane_change_rate"]
        self.use_mobil = settings["mobil"]
        self.min_side_gap = settings["min_side_gap"]
        self.cooldown = settings["cooldown"]
        self.cut_in = settings["cut_in"]
        self.speed_conditioned = bank.sampler.speed_conditioned
        self.cut_ins: list[CutInEvent] = []
        self.lane_changes: list[dict] = []

    @property
    def ego(self):
        return self.env.vehicle

    def consider(self, vehicle: TransfusorVehicle) -> None:
        """Each simulation step: maybe start a cut-in or a spontaneous lane change."""
        if (
            self.cut_in["enabled"]
            and self._may_cut_in(vehicle)
            and self.rng.random() < self.cut_in["probability_per_second"] * self.dt
        ):
            ego_lane = self.ego.lane_index
            self.request_lane_change(vehicle, (*vehicle.lane_index[:2], ego_lane[2]), reason="cut_in")
            return
        if self.lane_change_rate > 0 and self.rng.random() < self.lane_change_rate * self.dt:
            sides = vehicle.road.network.side_lanes(vehicle.lane_index)
            if sides:
                self.request_lane_change(
                    vehicle, sides[int(self.rng.integers(len(sides)))], reason="spontaneous"
                )

    def _may_cut_in(self, vehicle: TransfusorVehicle) -> bool:
        ego = self.ego
        if ego is None or ego.crashed or vehicle.lane_index[:2] != ego.lane_index[:2]:
            return False
        if abs(vehicle.lane_index[2] - ego.lane_index[2]) != 1:
            return False
        gap = ego.lane_distance_to(vehicle) - (vehicle.LENGTH + ego.LENGTH) / 2
        return self.cut_in["gap"][0] <= gap <= self.cut_in["gap"][1]

    def _side_gap_is_free(self, vehicle: TransfusorVehicle, lane_index: LaneIndex, ignore=None) -> bool:
        front, rear = vehicle.road.neighbour_vehicles(vehicle, lane_index)
        for other in (front, rear):
            if other is None or other is ignore:
                continue
            gap = abs(vehicle.lane_distance_to(other)) - (vehicle.LENGTH + other.LENGTH) / 2
            if gap < self.min_side_gap:
                return False
        return True

    def request_lane_change(self, vehicle: TransfusorVehicle, target: LaneIndex, reason: str) -> bool:
        """Start a Transfusor lane change to ``target`` if the mix allows its direction; True if started."""
        if reason == "mobil" and not self.use_mobil:
            return False
        if target[:2] != vehicle.lane_index[:2] or abs(target[2] - vehicle.lane_index[2]) != 1:
            return False
        ego = self.ego if reason == "cut_in" else None
        if not self._side_gap_is_free(vehicle, target, ignore=ego):
            return False
        # highway-env's lane 0 is the leftmost: a lower index is the driver's left.
        direction = "left" if target[2] < vehicle.lane_index[2] else "right"
        probabilities = aggressiveness_probabilities(self.weights, vehicle.vehicle_type, direction)
        if probabilities is None:
            return False
        aggressiveness = ("less", "normal", "over")[int(self.rng.choice(3, p=probabilities))]
        label = Label(vehicle.vehicle_type, direction, aggressiveness)
        speed = float(np.clip(vehicle.speed, 1.0, 60.0)) if self.speed_conditioned else None
        trajectory = self.bank.draw(str(label), speed)
        trajectory = self._match_speed(trajectory, vehicle.speed, direction)
        if trajectory is None:
            return False
        manoeuvre = plan_manoeuvre(vehicle, trajectory, target, self.dt, label)
        if reason == "cut_in":
            event = CutInEvent(vehicle.transfusor_id, str(label), float(self.env.time))
            manoeuvre.cut_in = event
            self.cut_ins.append(event)
        vehicle.start_manoeuvre(manoeuvre)
        self.lane_changes.append({"vehicle_id": vehicle.transfusor_id, "label": str(label), "reason": reason})
        return True

    @staticmethod
    def _match_speed(trajectory: np.ndarray, speed: float, direction: str) -> np.ndarray | None:
        """Scale the longitudinal motion so that the first increment matches the vehicle's speed.

        A speed-conditioned draw is within half a speed bin of it already; a labels-only
        checkpoint's trajectory keeps its shape and takes the vehicle's speed. Degenerate samples
        (not moving forward, or not moving 0.3 m toward the label's side) are refused.
        """
        sampled_speed = trajectory[0, 0] / TIME_STEP
        toward = trajectory[-1, 1] * (1 if direction == "left" else -1)
        if sampled_speed <= 0.5 or toward < 0.3 or speed <= 0.5:
            return None
        scaled = trajectory.copy()
        scaled[:, 0] *= speed / sampled_speed
        return scaled

    def measure_cut_in(self, vehicle: TransfusorVehicle, event: CutInEvent) -> None:
        """Update a cut-in's minimum gap and time-to-collision to the ego (every simulation step)."""
        if vehicle.crashed and self.ego.crashed:
            event.crashed = True
        ttc, gap = time_to_collision_and_gap(self.ego, vehicle)
        event.min_ttc = min(event.min_ttc, ttc)
        if gap is not None:
            event.min_gap = min(event.min_gap, gap)

    def summary(self) -> dict:
        ttcs = [e.min_ttc for e in self.cut_ins if np.isfinite(e.min_ttc)]
        return {
            "cut_ins": len(self.cut_ins),
            "cut_in_crashes": sum(e.crashed for e in self.cut_ins),
            "min_ttc": min(ttcs) if ttcs else float("inf"),
            "lane_changes": len(self.lane_changes),
        }


class TransfusorHighwayEnv(HighwayEnv):
    """highway-v0 whose background traffic includes Transfusor-driven vehicles and trucks."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        utils.update_config(
            config,
            {"other_vehicles_type": TRAFFIC_VEHICLE_PATH, "transfusor": copy.deepcopy(TRANSFUSOR_DEFAULTS)},
        )
        return config

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self.planner: LaneChangePlanner | None = None
        self._bank = None
        self._bank_key = None
        self._reseeded = True
        self._episode_speeds: list[float] = []
        super().__init__(config, render_mode)

    def configure(self, config: dict | None) -> None:
        if config and "transfusor" in config:
            config = dict(config)
            self.config["transfusor"] = merge_transfusor_config(
                self.config["transfusor"], config.pop("transfusor")
            )
        super().configure(config)
        validate_highway_config(self.config)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # A seeded reset starts a new trajectory bank, so that the episode does not depend on what
        # earlier episodes left in it: reset(seed=s) reproduces an episode exactly.
        self._reseeded = seed is not None or self._bank is None
        self._episode_speeds = []
        return super().reset(seed=seed, options=options)

    def _trajectory_bank(self):
        settings = self.config["transfusor"]
        sampler_settings = settings["sampler"]
        key = (settings["checkpoint"], tuple(sorted(sampler_settings.items())))
        if self._reseeded or key != self._bank_key:
            sampler = _load_sampler(settings["checkpoint"], sampler_settings["threads"])
            chosen = ("steps", "guidance")
            options = {name: sampler_settings[name] for name in chosen if sampler_settings[name] is not None}
            self._bank = sampler.bank(
                self.np_random,
                per_bin=sampler_settings["per_bin"],
                speed_bin_width=sampler_settings["speed_bin_width"],
                **options,
            )
            self._bank_key = key
        return self._bank

    def define_spaces(self) -> None:
        super().define_spaces()
        self.observation_type = self._make_observation_type()
        self.observation_space = self.observation_type.space()

    def _make_observation_type(self):
        """The observation: highway-env's Kinematics in numpy, highway-env's own for other types."""
        return fast_observation(self, self.config["observation"])

    def _create_road(self) -> None:
        self.road = self._make_road()

    def _make_road(self) -> LaneIndexedRoad:
        """highway-env's road for this config, as a lane-indexed road (the accelerated core)."""
        super()._create_road()
        return LaneIndexedRoad.from_road(self.road)

    def _create_vehicles(self) -> None:
        if not self.config["transfusor"]["enabled"]:
            self.planner = None
            self._create_parent_vehicles()
            return
        other_type = utils.class_from_path(self.config["other_vehicles_type"])
        if not issubclass(other_type, TrafficVehicle):
            raise ValueError(
                f"config['other_vehicles_type'] must name a subclass of {TRAFFIC_VEHICLE_PATH} "
                f"(trucks and Transfusor vehicles need it), got {self.config['other_vehicles_type']!r}"
            )
        super()._create_vehicles()
        settings = self.config["transfusor"]
        self.planner = LaneChangePlanner(self, self._trajectory_bank())
        for index, vehicle in enumerate(self.road.vehicles):
            if vehicle in self.controlled_vehicles:
                continue
            if self.np_random.random() < settings["truck_share"]:
                self._make_truck(vehicle)
            if self.np_random.random() < settings["share"]:
                driven = TransfusorVehicle.create_from(vehicle)
                driven.planner = self.planner
                driven.transfusor_id = index
                self.road.vehicles[index] = driven

    def _create_parent_vehicles(self) -> None:
        """highway-v0's traffic: its IDM vehicles (or the configured type, if not the default)."""
        configured = self.config["other_vehicles_type"]
        if configured == TRAFFIC_VEHICLE_PATH:
            # HighwayEnv._create_vehicles reads the type from the config: lend it highway-env's IDM.
            self.config["other_vehicles_type"] = IDM_VEHICLE_PATH
        try:
            HighwayEnv._create_vehicles(self)
        finally:
            self.config["other_vehicles_type"] = configured

    def _make_truck(self, vehicle: TrafficVehicle) -> None:
        length = float(self.np_random.uniform(*TRUCK_LENGTH))
        lane = vehicle.lane
        s = lane.local_coordinates(vehicle.position)[0]
        for other in self.road.vehicles:
            if other is vehicle or other.lane_index != vehicle.lane_index:
                continue
            # Keep a truck only where it fits: a car's spacing is too tight for 16 m.
            if abs(lane.local_coordinates(other.position)[0] - s) < (length + other.LENGTH) / 2 + 5.0:
                return
        vehicle.make_truck(length)

    def _simulate(self, action=None) -> None:
        super()._simulate(action)
        if not self.config["transfusor"]["enabled"]:
            return
        # highway-env's ego slides on with its heading after a crash; keep it on the road too.
        for vehicle in self.controlled_vehicles:
            keep_crashed_on_road(vehicle)

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        if self.planner is not None:
            info["cut_ins"] = [event.to_dict() for event in self.planner.cut_ins]
        info["is_success"] = not self.vehicle.crashed
        return info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._episode_speeds.append(float(self.vehicle.speed))
        if terminated or truncated:
            info["episode_summary"] = {
                **(self.planner.summary() if self.planner is not None else {}),
                "crashed": bool(self.vehicle.crashed),
                "mean_speed": float(np.mean(self._episode_speeds)),
                "steps": len(self._episode_speeds),
            }
        return obs, reward, terminated, truncated, info


_FAST_KEYS = ("simulation_frequency", "lanes_count", "vehicles_count", "duration", "ego_spacing")


class TransfusorHighwayFastEnv(TransfusorHighwayEnv):
    """highway-fast-v0's settings: 5 Hz, 3 lanes, 20 vehicles, 30 s; collision checks only where they matter.

    As in highway-fast-v0, IDM background vehicles do not check collisions among themselves;
    Transfusor-driven ones keep their checks, so their cut-ins and crashes are real.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        fast = HighwayEnvFast.default_config()
        config.update({key: fast[key] for key in _FAST_KEYS})
        return config

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        for vehicle in self.road.vehicles:
            if vehicle not in self.controlled_vehicles and not isinstance(vehicle, TransfusorVehicle):
                vehicle.check_collisions = False
