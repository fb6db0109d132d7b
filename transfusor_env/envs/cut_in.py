"""TransfusorCutIn-v0: exactly one controlled cut-in per episode, measured as one event.

UN Regulation 157 (ALKS) defines a cut-in by the bumper gap and the relative speed (cutter minus
ego) at the start of the cutting vehicle's lateral movement, plus its lateral motion. Here the
episode's gap and relative speed hold exactly at that moment (the episode's start), and the
lateral motion is the label's: a Transfusor trajectory of the label, sampled at the cutter's
speed and taken from the point where it starts to move sideways, or, for the label
``highway-env``, highway-env's own lane-change controller (the one MOBIL uses). The cutter is of
the label's vehicle type and starts in the lane beside the ego's (right of it for a left change).
The rest is TransfusorHighway traffic with lane changes off, so that this cut-in is the only one;
the ego's lane is clear ahead of the cutter and around both.

``config["cut_in_scenario"]["trajectory"]`` replaces the sampled trajectory with a recorded one
(envs/recorded_trajectories.py: an array or a .npz/.csv file of lane changes in the dataset's
frame): the cutter follows it from its lateral onset at its own speed, as it would a sample. The
environment's ``cutter_trajectory`` is the (15, 2) trajectory an episode's cutter followed (sampled
or recorded) and :meth:`TransfusorCutInEnv.replay_scenario` the ``cut_in_scenario`` dict that, with
the same seed, policy and config, replays the episode bit for bit.

The episode ends at the ego's crash, or ``settle_time`` seconds after the cutter is centred in
the ego's lane. ``info["cut_in"]`` reports the event: label, gap and relative speed at the start,
minimum 2D TTC, minimum gap, peak ego deceleration, time with TTC below 1.5 s, and whether the ego
collided with the cutter or with another vehicle.

The benchmark's ego acts through DiscreteMetaAction with target speeds 0, 5, .., 30 m/s (the
default 20, 25, 30 cannot slow for a slower cutter), 2.5 decisions per second (the dataset's
0.4 s step) and a 10 Hz simulation.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from highway_env import utils

from transfusor_env.envs.label_mix import check_weight, check_weight_total
from transfusor_env.envs.planner import LaneChangePlanner, time_to_collision_and_gap
from transfusor_env.envs.recorded_trajectories import load_trajectories
from transfusor_env.envs.settings import (
    Section,
    knobs,
    number_in,
    range_in,
    refuse_unknown_keys,
    setting,
    with_current_names,
)
from transfusor_env.envs.transfusor_highway import TransfusorHighwayEnv
from transfusor_env.envs.vehicles import (
    TRUCK_LENGTH,
    CutInEvent,
    TrafficVehicle,
    TransfusorVehicle,
)
from transfusor_env.labels import AGGRESSIVENESS, LABELS, TIME_STEP, Label

HIGHWAY_ENV_LABEL = "highway-env"  # the cut-in by highway-env's lane-change controller
CUT_IN_LABELS: tuple[str, ...] = (*LABELS, HIGHWAY_ENV_LABEL)
LEVELS: tuple[str, ...] = (*AGGRESSIVENESS, HIGHWAY_ENV_LABEL)  # aggressiveness of a cut-in label
TARGET_SPEEDS: tuple[float, ...] = tuple(float(v) for v in range(0, 35, 5))  # m/s, the ego's actions
# The benchmark's ego, in every suite and in training: one decision per 0.4 s, the dataset's time step;
# a 10 Hz simulation agrees with 15 Hz (benchmarks/check_cut_in_frequency.py).
BENCHMARK_EGO: dict = {
    "action": {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS)},
    "simulation_frequency": 10,
    "policy_frequency": 1 / TIME_STEP,  # 2.5 Hz
}
BENCHMARK_GAPS: tuple[float, ...] = (5.0, 10.0, 20.0, 40.0, 60.0)  # m, bumper gap at the lateral onset
BENCHMARK_RELATIVE_SPEEDS: tuple[float, ...] = (-20.0, -15.0, -10.0, -5.0, 0.0)  # m/s, cutter minus ego
LATERAL_ONSET = 0.1  # m toward the target lane: a sampled trajectory's lateral movement starts here
TTC_THRESHOLD = 1.5  # s; time spent below it is reported
CENTRED = 0.1  # m from the target lane's centre: highway-env's controller has completed the change
CLEAR_BEHIND, CLEAR_AHEAD = 30.0, 150.0  # m cleared of background traffic around the scenario


def label_level(label: str) -> str:
    """The aggressiveness of a cut-in label ('less', 'normal', 'over' or 'highway-env')."""
    return HIGHWAY_ENV_LABEL if label == HIGHWAY_ENV_LABEL else Label.parse(label).aggressiveness


def label_direction(label: str) -> str:
    """The direction of a class label ('left' or 'right')."""
    return Label.parse(label).direction


def label_vehicle_type(label: str) -> str:
    """The cutter's vehicle type: highway-env's controller drives a car."""
    return "car" if label == HIGHWAY_ENV_LABEL else Label.parse(label).vehicle_type


def _where(name: str) -> str:
    return f'{CutInScenario.PATH}["{name}"]'


def _canonical_label(label) -> str:
    if label == HIGHWAY_ENV_LABEL:
        return label
    try:
        return str(Label.parse(label))
    except ValueError:
        raise ValueError(
            f"{_where('label')} has unknown label {label!r}; valid: {', '.join(CUT_IN_LABELS)}"
        ) from None


def _labels_and_weights(label: object) -> tuple[list[str], list[float]]:
    """The labels ``config["cut_in_scenario"]["label"]`` may draw (canonical names) and their weights."""
    if label is None:
        labels, weights = list(CUT_IN_LABELS), [1.0] * len(CUT_IN_LABELS)
    elif isinstance(label, str):
        labels, weights = [label], [1.0]
    elif isinstance(label, Mapping):
        labels, weights = list(label), list(label.values())
    elif isinstance(label, (list, tuple)):
        labels, weights = list(label), [1.0] * len(label)
    else:
        raise ValueError(
            f"{_where('label')} must be None, a label, a list of labels or a dict label -> weight, "
            f"got {label!r}"
        )
    labels = [_canonical_label(name) for name in labels]
    if not labels or len(set(labels)) != len(labels):
        raise ValueError(f"{_where('label')} must name distinct labels, got {label!r}")
    for name, w in zip(labels, weights, strict=True):
        check_weight(w, f"{_where('label')} weight of {name!r}")
    # The same guard as label_mix's: weights near the float maximum sum to inf (numpy's choice
    # would then fail at reset), and only their ratios matter.
    check_weight_total(sum(weights), f"{_where('label')} {label!r}", item="label")
    return labels, weights


@dataclass(frozen=True)
class CutInScenario(Section):
    """``config["cut_in_scenario"]`` as typed settings: what each episode's cut-in draws from.

    Checked once where built (:meth:`from_partial`); ``label`` is read as the derived ``labels`` and
    ``weights``, ``trajectory`` as ``trajectories`` and ``followable``, and ``config`` is the section
    dict the settings were built from (every key, values as given).

    :ivar labels: the labels a cut-in may have
    :ivar weights: their probabilities (sum 1)
    :ivar trajectories: (N, 15, 2) recorded lane changes the cutter follows, None: sampled ones
    :ivar followable: direction -> indices of the trajectories the cutter can follow that way
    :ivar config: the complete section dict, as given
    """

    PATH: ClassVar[str] = 'config["cut_in_scenario"]'
    RENAMED: ClassVar[Mapping[str, str]] = {"gap": "onset_gap"}

    label: object = setting(
        None,
        "the cutter's label: a class string, `\"highway-env\"` (highway-env's lane-change controller), "
        "a list (drawn uniformly) or a dict label -> weight; `None`: all 13",
    )
    onset_gap: tuple[float, float] = setting(
        (5.0, 40.0),
        "m, bumper gap between the ego and the cutter at the start of the cutter's lateral movement; "
        "a number or [min, max] in [0, 200] (was `gap`)",
        range_in(0.0, 200.0, scalar=True),
    )
    relative_speed: tuple[float, float] = setting(
        (-10.0, 0.0),
        "m/s, cutter minus ego speed at that moment; a number or [min, max] in [-40, 20]",
        range_in(-40.0, 20.0, scalar=True),
    )
    ego_speed: float = setting(25.0, "m/s, the ego's speed at the start", number_in(1.0, 40.0))
    settle_time: float = setting(
        3.0, "s the episode goes on after the cutter is centred in the ego's lane", number_in(0.0, 60.0)
    )
    truck_length: float = setting(
        14.0,
        "m, the length of a truck cutter (one length: exposure stays controlled)",
        number_in(*TRUCK_LENGTH),
    )
    trajectory: object = setting(
        None,
        "`None`: sampled; else recorded lane change(s) the cutter follows (one drawn per episode where "
        "several fit the label's direction): an array (15, 2) / (N, 15, 2) or a .npz/.csv file",
        compare=False,
    )
    labels: tuple[str, ...] = field(init=False)
    weights: tuple[float, ...] = field(init=False)
    trajectories: np.ndarray | None = field(init=False, compare=False, repr=False)
    followable: Mapping[str, tuple[int, ...]] = field(init=False, compare=False, repr=False)
    config: dict = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        given = copy.deepcopy({knob.name: getattr(self, knob.name) for knob in knobs(self)})
        labels, weights = _labels_and_weights(self.label)
        super().__post_init__()
        low, high = self.relative_speed
        if self.ego_speed + low < 1.0 or self.ego_speed + high > 45.0:
            raise ValueError(
                f"{self.PATH}: the cutter's speed ego_speed + relative_speed must stay in "
                f"[1, 45] m/s, got {self.ego_speed:g} + {[low, high]}"
            )
        trajectories, followable = _recorded(self.trajectory, labels, weights)
        derived = {
            "labels": tuple(labels),
            "weights": tuple(float(w) / sum(weights) for w in weights),
            "trajectories": trajectories,
            "followable": followable,
            "config": given,
        }
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_partial(cls, *sections: Mapping) -> CutInScenario:
        """The defaults with each of ``sections``' keys replaced in turn, checked once.

        A deprecated key is read as its new name (with a warning); an unknown key is refused.

        :param sections: dicts of some of the section's keys, later ones replacing earlier ones
        """
        merged = cls.default_config()
        valid = [knob.name for knob in knobs(cls)]
        for section in sections:
            if not isinstance(section, Mapping):
                raise ValueError(f"{cls.PATH} must be a dict, got {section!r}")
            section = with_current_names(section, cls)
            refuse_unknown_keys(section, valid, cls.PATH)
            merged.update(copy.deepcopy(dict(section)))
        return cls.from_config(merged)

    def draw(self, rng: np.random.Generator) -> tuple[str, float, float]:
        """(label, onset gap, relative speed) of one episode."""
        label = self.labels[int(rng.choice(len(self.labels), p=self.weights))]
        return label, float(rng.uniform(*self.onset_gap)), float(rng.uniform(*self.relative_speed))


# The default config["cut_in_scenario"] (every key, as TransfusorCutInEnv.default_config() holds it).
CUT_IN_SCENARIO_DEFAULTS: dict = CutInScenario.default_config()


def _recorded(
    source: object, labels: list[str], weights: list[float]
) -> tuple[np.ndarray | None, dict[str, tuple[int, ...]]]:
    """The recorded trajectories of ``config["cut_in_scenario"]["trajectory"]`` and, per direction,
    those the cutter can follow (from the lateral onset, as a sample);
    every label that may be drawn needs one of its direction."""
    if source is None:
        return None, {}
    where = _where("trajectory")
    trajectories = load_trajectories(source, where)
    followable = {
        direction: tuple(
            index for index, trajectory in enumerate(trajectories)
            if LaneChangePlanner._match_speed(from_lateral_onset(trajectory, direction), 1.0, direction)
            is not None
        )
        for direction in ("left", "right")
    }  # fmt: skip
    drawn = [label for label, weight in zip(labels, weights, strict=True) if weight > 0]
    if HIGHWAY_ENV_LABEL in drawn:
        raise ValueError(
            f'{where} is given, but config["cut_in_scenario"]["label"] may draw {HIGHWAY_ENV_LABEL!r}, '
            "whose cutter follows highway-env's controller, not a trajectory: name class labels"
        )
    for label in drawn:
        direction = label_direction(label)
        if not followable[direction]:
            raise ValueError(
                f"{where} holds no {direction} lane change the cutter can follow for label {label!r}: each "
                f"must move forward (> 0.5 m/s over its first step from the lateral onset) and end further "
                f"{direction} than it starts moving sideways (+y is the driver's left)"
            )
    return trajectories, followable


def same_scenario_section(a: object, b: object) -> bool:
    """Whether two ``config["cut_in_scenario"]`` dicts are equal (a recorded trajectory may be an array)."""
    if not (isinstance(a, Mapping) and isinstance(b, Mapping)) or a.keys() != b.keys():
        return a == b
    for key, value in a.items():
        other = b[key]
        if isinstance(value, np.ndarray) or isinstance(other, np.ndarray):
            same = (
                type(value) is type(other)
                and value.shape == other.shape
                and value.dtype == other.dtype
                and np.array_equal(value, other)
            )
        else:
            same = value == other
        if not same:
            return False
    return True


def merge_cut_in_scenario(base: Mapping, override: Mapping) -> dict:
    """``base`` with ``override``'s keys replaced, validated (:class:`CutInScenario`); keys neither
    gives take their defaults, and deprecated keys their new names."""
    return copy.deepcopy(CutInScenario.from_partial(base, override).config)


def from_lateral_onset(trajectory: np.ndarray, direction: str) -> np.ndarray:
    """A (15, 2) sample from the start of its lateral movement, as positions relative to that point.

    The start is the last point (the origin included) before the offset toward the target side
    first exceeds :data:`LATERAL_ONSET`; the sample's earlier, straight part is dropped, so that
    the episode's gap and relative speed hold when the cutter starts to move sideways.
    """
    points = np.vstack([np.zeros((1, 2)), trajectory])
    toward = points[:, 1] * (1.0 if direction == "left" else -1.0)
    beyond = np.flatnonzero(toward > LATERAL_ONSET)
    start = int(beyond[0]) - 1 if beyond.size else 0
    return points[start + 1 :] - points[start]


@dataclass
class CutInOutcome(CutInEvent):
    """A benchmark cut-in: the parent's TTC and gap, and what the ego went through."""

    gap_at_start: float = float("nan")
    relative_speed_at_start: float = float("nan")
    peak_deceleration: float = 0.0  # m/s^2, the ego's largest speed loss per second before any crash
    time_ttc_below: float = 0.0  # s with TTC < TTC_THRESHOLD
    collided_with_cutter: bool = False
    collided_with_other: bool = False
    completed_at: float | None = None  # s after the start when the cutter was centred in the ego's lane

    def to_dict(self) -> dict:
        return {
            **super().to_dict(),
            "gap_at_start": self.gap_at_start,
            "relative_speed_at_start": self.relative_speed_at_start,
            "peak_deceleration": self.peak_deceleration,
            "time_ttc_below_1_5": self.time_ttc_below,
            "collided_with_cutter": self.collided_with_cutter,
            "collided_with_other": self.collided_with_other,
            "completed_at": self.completed_at,
        }


class CutInPlanner(LaneChangePlanner):
    """Measures the episode's one cut-in every simulation step; starts no lane change of its own."""

    def __init__(self, *args, **kwargs) -> None:  # LaneChangePlanner's
        super().__init__(*args, **kwargs)
        # The event is measured until the episode ends, not for a while after the manoeuvre.
        self.measure_after = float("inf")
        self.elapsed = 0.0
        self._ego_speed: float | None = None

    def consider(self, vehicle: TransfusorVehicle) -> None:
        return  # background vehicles keep their lanes: the episode's cut-in is the only one

    def measure_cut_in(self, vehicle: TrafficVehicle, event: CutInOutcome) -> None:
        """Called by the cutter after every vehicle has moved, each simulation step."""
        ego = self.ego
        self.elapsed += self.dt
        if event.finished and event.completed_at is None:
            event.completed_at = self.elapsed
        if self.resolve_collision(vehicle, event):
            return
        ttc, gap = time_to_collision_and_gap(ego, vehicle)
        event.min_ttc = min(event.min_ttc, ttc)
        if gap is not None:
            event.min_gap = min(event.min_gap, gap)
        if ttc < TTC_THRESHOLD:
            event.time_ttc_below += self.dt
        if self._ego_speed is not None:
            event.peak_deceleration = max(event.peak_deceleration, (self._ego_speed - ego.speed) / self.dt)
        self._ego_speed = float(ego.speed)

    def resolve_collision(self, vehicle: TrafficVehicle, event: CutInOutcome) -> bool:
        """Once the ego has crashed: with the cutter if the cutter is crashed too. True if crashed."""
        if not self.ego.crashed:
            return False
        if not (event.collided_with_cutter or event.collided_with_other):
            event.collided_with_cutter = bool(vehicle.crashed)
            event.collided_with_other = not vehicle.crashed
            event.crashed = event.collided_with_cutter
            if event.collided_with_cutter:
                event.min_ttc = event.min_gap = 0.0
        return True


class ControllerCutInVehicle(TrafficVehicle):
    """The ``highway-env`` cutter: highway-env's lane-change controller steers it into the ego's lane."""

    planner: CutInPlanner | None = None
    measured_cut_in: CutInOutcome | None = None

    def step(self, dt: float) -> None:
        super().step(dt)
        event = self.measured_cut_in
        if event is None:
            return
        if not event.finished:
            lateral = self.road.network.get_lane(self.target_lane_index).local_coordinates(self.position)[1]
            event.finished = abs(lateral) < CENTRED or self.crashed
        self.planner.measure_cut_in(self, event)


class TransfusorCutInEnv(TransfusorHighwayEnv):
    """One controlled cut-in per episode into the ego's lane; the event in ``info["cut_in"]``."""

    # The episode's planner (a subclass may plan the cutter's path otherwise: envs/batched/builder.py).
    planner_type: type[CutInPlanner] = CutInPlanner

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        utils.update_config(
            config,
            {
                **copy.deepcopy(BENCHMARK_EGO),
                "lanes_count": 3,
                "initial_lane_id": 1,  # the middle lane: a cutter can come from either side
                "vehicles_count": 12,
                "duration": 30,  # s, a cap: the episode normally ends settle_time after the cut-in
                "cut_in_scenario": copy.deepcopy(CUT_IN_SCENARIO_DEFAULTS),
            },
        )
        config["transfusor"].update(
            {"share": 0.0, "lane_change_rate": 0.0, "mobil": False, "cut_in": {
                **config["transfusor"]["cut_in"], "enabled": False}}
        )  # fmt: skip
        return config

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._scenario: CutInScenario | None = None
        self._scenario_source: object = None  # the config["cut_in_scenario"] it was built from
        self.cutter: TrafficVehicle | None = None
        self.event: CutInOutcome | None = None
        # The (15, 2) dataset-frame trajectory the episode's cutter follows (None for highway-env's
        # controller), and the episode's (label, onset gap, relative speed).
        self.cutter_trajectory: np.ndarray | None = None
        self._drawn: tuple[str, float, float] | None = None
        super().__init__(config, render_mode)

    @property
    def scenario(self) -> CutInScenario:
        """``config["cut_in_scenario"]`` validated, built again only where the dict has changed.

        As with ``config["transfusor"]`` (:attr:`settings`), an edit of the dict in place is checked
        and used at the next reset; keys left out of it keep their defaults, and a deprecated key set
        in place is moved to its new name.
        """
        section = self.config["cut_in_scenario"]
        if self._scenario is None or not same_scenario_section(section, self._scenario_source):
            section = self._scenario_section_current()
            self._use_scenario(section, CutInScenario.from_partial(section))
        return self._scenario

    def _scenario_section_current(self) -> object:
        """``config["cut_in_scenario"]`` (edited in place or not), deprecated keys under their new names."""
        section = self.config["cut_in_scenario"]
        if not isinstance(section, Mapping):  # CutInScenario.from_partial names it
            return section
        edited_from = self._scenario_source if isinstance(self._scenario_source, Mapping) else None
        current = with_current_names(section, CutInScenario, edited_from)
        if current.keys() != section.keys():
            self.config["cut_in_scenario"] = current
        return current

    def _use_scenario(self, section: Mapping, scenario: CutInScenario) -> None:
        self._scenario, self._scenario_source = scenario, copy.deepcopy(section)

    def configure(self, config: dict | None) -> None:
        if config and isinstance(config, Mapping) and "cut_in_scenario" in config:
            config = dict(config)
            # Over the current dict (edited in place or not), every key of the union checked: a value
            # the override replaces need not have been valid.
            current = self._scenario_section_current()
            base = current if isinstance(current, Mapping) else {}
            override = config.pop("cut_in_scenario")
            if not isinstance(override, Mapping):
                raise ValueError(f'config["cut_in_scenario"] must be a dict, got {override!r}')
            scenario = CutInScenario.from_partial(base, override)
            self.config["cut_in_scenario"] = copy.deepcopy(scenario.config)
            self._use_scenario(scenario.config, scenario)
        super().configure(config)
        self._check_cut_in_setup()

    def _check_cut_in_setup(self) -> None:
        """The settings every episode's cut-in needs, checked at configure() and at each reset (the
        config may have been edited in place), rather than failing at some seeds' resets."""
        if not self.settings.enabled:
            raise ValueError(
                'config["transfusor"]["enabled"] must be True in TransfusorCutIn-v0: its cut-in is '
                "placed and measured by the Transfusor planner (highway-v0 traffic has no controlled cut-in)"
            )
        lane, lanes = self.config["initial_lane_id"], self.config["lanes_count"]
        if lane is None:
            raise ValueError(
                "config['initial_lane_id'] must be a lane index in TransfusorCutIn-v0, got None: the "
                "cutter starts in the lane beside the ego's, and a random lane may have none on its side"
            )
        scenario = self.scenario
        directions = set()
        for label, weight in zip(scenario.labels, scenario.weights, strict=True):
            if weight > 0:  # highway-env's controller cuts in from either side
                directions |= {"left", "right"} if label == HIGHWAY_ENV_LABEL else {label_direction(label)}
        for direction in sorted(directions):
            # highway-env's lane 0 is the leftmost: a left change comes from the lane of index + 1.
            origin = lane + (1 if direction == "left" else -1)
            if not 0 <= origin < lanes:
                side = "right" if direction == "left" else "left"
                raise ValueError(
                    f"config['initial_lane_id'] {lane} with config['lanes_count'] {lanes} leaves the ego no "
                    f"lane to its {side}, where config['cut_in_scenario']['label']'s {direction} cut-ins "
                    f"start: use lanes_count >= 3 and an inner initial_lane_id, or only "
                    f"{'right' if direction == 'left' else 'left'} labels"
                )

    def _create_vehicles(self) -> None:
        self._check_cut_in_setup()
        super()._create_vehicles()
        self.planner = self._make_planner(self.planner_type, self.planner.bank)
        for vehicle in self.road.vehicles:
            if vehicle is not self.vehicle:
                vehicle.enable_lane_change = False  # the episode's cut-in is the only lane change
                if isinstance(vehicle, TransfusorVehicle):
                    vehicle.planner = self.planner
        label, onset_gap, relative_speed = self.scenario.draw(self.np_random)
        self._drawn, self.cutter_trajectory = (label, onset_gap, relative_speed), None
        ego = self.vehicle
        ego.speed = self.scenario.ego_speed
        if hasattr(ego, "speed_to_index"):  # a DiscreteMetaAction ego tracks the nearest target speed
            ego.speed_index = ego.speed_to_index(ego.speed)
            ego.target_speed = ego.index_to_speed(ego.speed_index)
        direction = (
            ("left", "right")[int(self.np_random.integers(2))]
            if label == HIGHWAY_ENV_LABEL
            else label_direction(label)
        )
        # highway-env's lane 0 is the leftmost: a left change comes from the lane of index + 1.
        origin = (*ego.lane_index[:2], ego.lane_index[2] + (1 if direction == "left" else -1))
        if not 0 <= origin[2] < self.config["lanes_count"]:
            side = "right" if direction == "left" else "left"
            raise ValueError(
                f"the ego's lane {ego.lane_index[2]} has no lane to its {side} for a {direction} cut-in: "
                "use lanes_count >= 3 and an inner initial_lane_id"
            )
        length = self.scenario.truck_length if label_vehicle_type(label) == "truck" else ego.LENGTH
        lane = self.road.network.get_lane(origin)
        ego_s = lane.local_coordinates(ego.position)[0]
        cutter_s = ego_s + onset_gap + (ego.LENGTH + length) / 2
        self._clear_traffic(ego.lane_index, ego_s - CLEAR_BEHIND, cutter_s + CLEAR_AHEAD)
        self._clear_traffic(origin, ego_s - CLEAR_BEHIND, cutter_s + length + CLEAR_BEHIND)
        speed = self.scenario.ego_speed + relative_speed
        # After its lane change, either cutter keeps its lane and speed (IDM).
        kind = ControllerCutInVehicle if label == HIGHWAY_ENV_LABEL else TransfusorVehicle
        cutter = kind(
            self.road, lane.position(cutter_s, 0.0), lane.heading_at(cutter_s), speed,
            target_lane_index=origin, target_speed=speed, enable_lane_change=False,
        )  # fmt: skip
        if length != ego.LENGTH:
            cutter.make_truck(length)
            cutter.target_speed = speed
        event = CutInOutcome(len(self.road.vehicles), label, 0.0)
        cutter_front = lane.local_coordinates(cutter.position)[0] - (ego.LENGTH + length) / 2
        event.gap_at_start = float(cutter_front - ego_s)
        event.relative_speed_at_start = float(cutter.speed - ego.speed)
        cutter.planner = self.planner
        if label == HIGHWAY_ENV_LABEL:
            cutter.target_lane_index = ego.lane_index
            cutter.measured_cut_in = event
        else:
            cutter.transfusor_id = event.vehicle_id
            trajectory = self._onset_trajectory(label, speed)
            manoeuvre = self.planner.plan(cutter, trajectory, ego.lane_index, Label.parse(label))
            manoeuvre.cut_in = event
            cutter.start_manoeuvre(manoeuvre)
        # Last in the list: it measures after every other vehicle has moved in a simulation step.
        self.road.vehicles.append(cutter)
        self.planner.cut_ins.append(event)
        self.cutter, self.event = cutter, event

    def _onset_trajectory(self, label: str, speed: float, attempts: int = 20) -> np.ndarray:
        """A trajectory of the label sampled at the cutter's speed (or the recorded one), from its
        lateral onset on; the whole trajectory is kept as :attr:`cutter_trajectory`."""
        direction = Label.parse(label).direction
        scenario = self.scenario
        if scenario.trajectories is not None:
            # After every other draw of the episode: a replay's random stream is the original's until here.
            candidates = scenario.followable[direction]
            index = (
                candidates[0]
                if len(candidates) == 1
                else candidates[int(self.np_random.integers(len(candidates)))]
            )
            trajectory = scenario.trajectories[index]
            self.cutter_trajectory = np.array(trajectory, dtype=np.float64)
            return self.planner._match_speed(from_lateral_onset(trajectory, direction), speed, direction)
        sample_speed = float(np.clip(speed, 1.0, 60.0)) if self.planner.speed_conditioned else None
        for _ in range(attempts):
            trajectory = self.planner.draw(label, sample_speed)
            matched = self.planner._match_speed(from_lateral_onset(trajectory, direction), speed, direction)
            if matched is not None:
                # float64 holds a float32 sample exactly: replayed from it, the episode is the same.
                self.cutter_trajectory = np.array(trajectory, dtype=np.float64)
                return matched
        raise RuntimeError(f"{attempts} samples of {label} at {speed:.1f} m/s in a row were degenerate")

    def replay_scenario(self) -> dict:
        """The ``config["cut_in_scenario"]`` that replays the last reset's episode bit for bit.

        The scenario as configured with the episode's label, onset gap and relative speed as drawn, and
        the cutter's trajectory as followed (a JSON-ready list): with the same seed, the rest of the
        config and the same ego policy, ``reset(seed=...)`` gives the same states, even with another
        checkpoint. highway-env's controller's cut-in has no trajectory: its replay needs the same seed.
        """
        if self._drawn is None:
            raise RuntimeError("replay_scenario() describes an episode: call reset() first")
        label, onset_gap, relative_speed = self._drawn
        trajectory = None if self.cutter_trajectory is None else self.cutter_trajectory.tolist()
        return {
            **copy.deepcopy({k: v for k, v in self.scenario.config.items() if k != "trajectory"}),
            "label": label,
            "onset_gap": onset_gap,
            "relative_speed": relative_speed,
            "trajectory": trajectory,
        }

    def _clear_traffic(self, lane_index, start: float, end: float) -> None:
        lane = self.road.network.get_lane(lane_index)
        self.road.vehicles = [
            v
            for v in self.road.vehicles
            if v is self.vehicle
            or v.lane_index != lane_index
            or not start <= lane.local_coordinates(v.position)[0] <= end
        ]

    def _is_truncated(self) -> bool:
        event = self.event
        settled = (
            event is not None
            and event.completed_at is not None
            and self.planner.elapsed - event.completed_at >= self.scenario.settle_time - 1e-9
        )
        return settled or super()._is_truncated()

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        # A crash in the last simulation step of a decision is seen here, not by the cutter.
        self.planner.resolve_collision(self.cutter, self.event)
        info["cut_in"] = self.event.to_dict()
        info["cut_ins"] = [info["cut_in"]]
        return obs, reward, terminated, truncated, info

    def _info(self, obs, action=None) -> dict:
        info = super()._info(obs, action)
        if self.event is not None:
            info["cut_in"] = self.event.to_dict()
        return info
