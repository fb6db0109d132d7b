"""Episode starts for the batch: TransfusorCutIn-v0's reset, its cutter's sampling deferred to one batch.

:class:`BuilderEnv` is TransfusorCutIn-v0 whose bank is a LazyTrajectoryBank: its reset makes every
draw a per-episode reset makes (traffic, scenario, the bank's fill and pick), but the Transfusor
cutter gets a stand-in manoeuvre from its planner (:class:`DeferredPathPlanner`) and a
:class:`PendingPath` that says which sampled row it drew.
Nothing after that draw uses the generator, and the cutter's path depends only on its state
at the start, so :func:`resolve_paths` can sample the rows of many starts in one batch and plan
each path then (a degenerate row draws the next one from the same bank, as the reset would have).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.kinematics import Vehicle

from transfusor_env.envs.batched.sampling import LazyRow, LazyTrajectoryBank, generate_rows
from transfusor_env.envs.cut_in import CutInPlanner, TransfusorCutInEnv, from_lateral_onset
from transfusor_env.envs.planner import LaneChangePlanner
from transfusor_env.envs.road import LaneIndexedRoad
from transfusor_env.envs.vehicles import Manoeuvre, TrafficVehicle
from transfusor_env.labels import Label

# The trajectory the cutter's placeholder manoeuvre is planned from: its path is planned later.
_DEFERRED = np.zeros((1, 2))


@dataclass
class PendingPath:
    """A cutter whose trajectory is drawn but not sampled yet."""

    cutter: TrafficVehicle
    label: str
    speed: float
    sample_speed: float | None
    bank: LazyTrajectoryBank
    row: LazyRow
    attempts_left: int
    target_lane_index: tuple
    planner: CutInPlanner


class DeferredPathPlanner(CutInPlanner):
    """CutInPlanner whose cutter's placeholder gets a stand-in manoeuvre that holds its state:
    :func:`resolve_paths` plans the real one once the batch's rows are sampled."""

    def plan(
        self, vehicle: Vehicle, trajectory: np.ndarray, target_lane_index: LaneIndex, label: Label
    ) -> Manoeuvre:
        if trajectory is not _DEFERRED:
            return super().plan(vehicle, trajectory, target_lane_index, label)
        positions = np.array([vehicle.position, vehicle.position], dtype=float)
        return Manoeuvre(
            label, target_lane_index, positions, np.full(2, vehicle.heading), np.full(2, vehicle.speed)
        )


class BuilderEnv(TransfusorCutInEnv):
    """TransfusorCutIn-v0 whose reset defers the cutter's sampling (``self.pending``)."""

    planner_type = DeferredPathPlanner
    pending: PendingPath | None = None
    _spaces: tuple[str, str] | None = None
    _network: tuple | None = None

    def define_spaces(self) -> None:
        # A reset defines the spaces twice (3 % of it); a start's options change the scenario only,
        # and the observation and action types read the ego from the env when they act.
        key = (repr(self.config["observation"]), repr(self.config["action"]))
        if key != self._spaces:
            super().define_spaces()
            self._spaces = key

    def _make_observation_type(self):
        # The engine observes every episode itself: the reset's own observation (10 % of it) is skipped.
        return _Unobserved(super()._make_observation_type())

    def _info(self, obs, action=None) -> dict:
        return {}  # nor is the reset's info read

    def _make_road(self):
        # The lanes are the same every episode (lanes_count and the speed limit): built once, each
        # episode's road holds them with its own vehicles and generator.
        key = (self.config["lanes_count"], self.config["show_trajectories"])
        if self._network is None or self._network[0] != key:
            road = super()._make_road()
            self._network = (key, road.network)
            return road
        return LaneIndexedRoad(
            network=self._network[1],
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
            neighbour_vehicles_connected_lanes=self.config["neighbour_vehicles_connected_lanes"],
        )

    def _trajectory_bank(self):
        bank = super()._trajectory_bank()
        if not isinstance(bank, LazyTrajectoryBank):
            bank = self._bank = LazyTrajectoryBank.from_bank(bank)
        return bank

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.pending = None
        return super().reset(seed=seed, options=options)

    def _onset_trajectory(self, label: str, speed: float, attempts: int = 20) -> np.ndarray:
        if self.scenario.trajectories is not None:  # a recorded trajectory: nothing to sample
            return super()._onset_trajectory(label, speed, attempts)
        # The first of TransfusorCutInEnv._onset_trajectory's draws now; its sampling later.
        sample_speed = float(np.clip(speed, 1.0, 60.0)) if self.planner.speed_conditioned else None
        row = self.planner.bank.draw(label, sample_speed)
        self.pending = PendingPath(
            None, label, speed, sample_speed, self.planner.bank, row, attempts - 1, self.vehicle.lane_index,
            self.planner,
        )  # fmt: skip
        return _DEFERRED

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        if self.pending is not None:
            self.pending.cutter = self.cutter


class _Unobserved:
    """An observation type whose ``observe`` is zeros; ``inner`` is the real one."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self._zeros = np.zeros(inner.space().shape, dtype=inner.space().dtype)

    def observe(self) -> np.ndarray:
        return self._zeros

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def resolve_paths(pending: list[PendingPath]) -> list[Manoeuvre]:
    """The cutters' manoeuvres: their rows sampled in one batch, then planned as the reset plans them."""
    if not pending:
        return []
    sampler = pending[0].bank.sampler
    trajectories = generate_rows(sampler, [p.row for p in pending])
    manoeuvres = []
    for p, trajectory in zip(pending, trajectories, strict=True):
        direction = Label.parse(p.label).direction
        matched = _onset_match(trajectory, p.speed, direction)
        attempts = p.attempts_left
        while matched is None:
            if attempts <= 0:
                raise RuntimeError(f"samples of {p.label} at {p.speed:.1f} m/s in a row were degenerate")
            attempts -= 1
            row = p.bank.draw(p.label, p.sample_speed)
            matched = _onset_match(generate_rows(sampler, [row])[0], p.speed, direction)
        manoeuvres.append(p.planner.plan(p.cutter, matched, p.target_lane_index, Label.parse(p.label)))
    return manoeuvres


def _onset_match(trajectory: np.ndarray, speed: float, direction: str) -> np.ndarray | None:
    """_onset_trajectory's test of a draw: from its lateral onset, matched to the speed (None: degenerate)."""
    return LaneChangePlanner._match_speed(from_lateral_onset(trajectory, direction), speed, direction)
