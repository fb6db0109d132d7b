"""When Transfusor-driven vehicles change lanes and cut in, with which label and trajectory.

One :class:`LaneChangePlanner` per episode decides, each simulation step, whether a
Transfusor-driven vehicle starts a cut-in ahead of the ego or a spontaneous lane change, performs
the lane changes MOBIL asks for, draws each change's label from the label mix and its trajectory
from the trajectory bank, and measures cut-ins (2D time-to-collision and gap to the ego). It is
given what it needs, not the environment: the settings, the bank, the random stream (all its
randomness; the environment's ``np_random``), the simulation step, a clock and the ego.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.kinematics import Vehicle

from transfusor_env.envs.label_mix import aggressiveness_probabilities
from transfusor_env.envs.vehicles import (
    CutInEvent,
    Manoeuvre,
    TransfusorVehicle,
    check_trajectory,
    plan_manoeuvre,
)
from transfusor_env.labels import TIME_STEP, Label

if TYPE_CHECKING:
    from transfusor_env.envs.settings import TransfusorSettings
    from transfusor_env.generation.sampler import TrajectoryBank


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
    and measures cut-ins. One per episode; all randomness comes from ``rng``.

    :param settings: ``config["transfusor"]``, validated
    :param bank: the trajectory bank the lane changes draw from
    :param rng: the episode's random stream (the environment's ``np_random``)
    :param dt: the simulation step, s
    :param clock: the episode's time now, s (a cut-in's start time)
    :param ego: the ego vehicle now (None before it exists)
    """

    def __init__(
        self,
        settings: TransfusorSettings,
        bank: TrajectoryBank,
        rng: np.random.Generator,
        dt: float,
        clock: Callable[[], float],
        ego: Callable[[], Vehicle | None],
    ) -> None:
        self.bank = bank
        self.settings = settings
        self.rng = rng
        self.dt = dt
        self.clock = clock
        self._ego = ego
        self.label_probabilities = self.settings.label_probabilities
        # s a cut-in is measured after its manoeuvre ends (its vehicle counts it down).
        self.measure_after = self.settings.cut_in.measure_after
        self.speed_conditioned = bank.sampler.speed_conditioned
        self.cut_ins: list[CutInEvent] = []
        self.lane_changes: list[dict] = []

    @property
    def ego(self) -> Vehicle | None:
        return self._ego()

    def consider(self, vehicle: TransfusorVehicle) -> None:
        """Each simulation step: maybe start a cut-in or a spontaneous lane change."""
        cut_in, rate = self.settings.cut_in, self.settings.lane_change_rate
        if (
            cut_in.enabled
            and self._may_cut_in(vehicle)
            and self.rng.random() < cut_in.probability_per_second * self.dt
        ):
            ego_lane = self.ego.lane_index
            self.request_lane_change(vehicle, (*vehicle.lane_index[:2], ego_lane[2]), reason="cut_in")
            return
        if rate > 0 and self.rng.random() < rate * self.dt:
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
        low, high = self.settings.cut_in.trigger_gap
        return low <= gap <= high

    def _side_gap_is_free(self, vehicle: TransfusorVehicle, lane_index: LaneIndex, ignore=None) -> bool:
        front, rear = vehicle.road.neighbour_vehicles(vehicle, lane_index)
        for other in (front, rear):
            if other is None or other is ignore:
                continue
            gap = abs(vehicle.lane_distance_to(other)) - (vehicle.LENGTH + other.LENGTH) / 2
            if gap < self.settings.min_side_gap:
                return False
        return True

    def request_lane_change(self, vehicle: TransfusorVehicle, target: LaneIndex, reason: str) -> bool:
        """Start a Transfusor lane change to ``target`` if the mix allows its direction; True if started."""
        if reason == "mobil" and not self.settings.mobil:
            return False
        if target[:2] != vehicle.lane_index[:2] or abs(target[2] - vehicle.lane_index[2]) != 1:
            return False
        ego = self.ego if reason == "cut_in" else None
        if not self._side_gap_is_free(vehicle, target, ignore=ego):
            return False
        # highway-env's lane 0 is the leftmost: a lower index is the driver's left.
        direction = "left" if target[2] < vehicle.lane_index[2] else "right"
        probabilities = aggressiveness_probabilities(
            self.label_probabilities, vehicle.vehicle_type, direction
        )
        if probabilities is None:
            return False
        aggressiveness = ("less", "normal", "over")[int(self.rng.choice(3, p=probabilities))]
        label = Label(vehicle.vehicle_type, direction, aggressiveness)
        speed = float(np.clip(vehicle.speed, 1.0, 60.0)) if self.speed_conditioned else None
        trajectory = self.draw(str(label), speed)
        trajectory = self._match_speed(trajectory, vehicle.speed, direction)
        if trajectory is None:
            return False
        manoeuvre = self.plan(vehicle, trajectory, target, label)
        if reason == "cut_in":
            event = CutInEvent(vehicle.transfusor_id, str(label), float(self.clock()))
            manoeuvre.cut_in = event
            self.cut_ins.append(event)
        vehicle.start_manoeuvre(manoeuvre)
        self.lane_changes.append({"vehicle_id": vehicle.transfusor_id, "label": str(label), "reason": reason})
        return True

    def plan(
        self, vehicle: Vehicle, trajectory: np.ndarray, target_lane_index: LaneIndex, label: Label
    ) -> Manoeuvre:
        """The manoeuvre that follows a drawn, speed-matched trajectory from the vehicle's pose into
        the target lane (:func:`~transfusor_env.envs.vehicles.plan_manoeuvre` at the simulation step).

        :param vehicle: the vehicle about to change lanes
        :param trajectory: (15, 2) positions in metres, +x forward, +y to the driver's left
        :param target_lane_index: the lane it ends in
        :param label: the trajectory's class
        """
        return plan_manoeuvre(vehicle, trajectory, target_lane_index, self.dt, label)

    def draw(self, label: str, speed: float | None) -> np.ndarray:
        """A trajectory of the label from the bank, checked to be one a vehicle can follow
        (:func:`~transfusor_env.envs.vehicles.check_trajectory`): the sampler's garbage is an error
        naming the checkpoint, not NaN positions."""
        trajectory = self.bank.draw(label, speed)
        checkpoint = self.settings.checkpoint or "transfusor"
        check_trajectory(trajectory, f"a {label} lane change sampled from checkpoint {checkpoint!r}")
        return trajectory

    @staticmethod
    def _match_speed(trajectory: np.ndarray, speed: float, direction: str) -> np.ndarray | None:
        """Scale the longitudinal motion so that the first increment matches the vehicle's speed.

        A speed-conditioned draw is within half a speed bin of it already; a labels-only
        checkpoint's trajectory keeps its shape and takes the vehicle's speed. Degenerate samples
        (not moving forward, or ending no further toward the label's side than they began) are
        refused. A sample that moves only a little toward it is kept: in slow traffic a gentle
        lane change covers a few centimetres in its 6 s (car-right-less at 3 m/s: 4 cm, median),
        and :func:`~transfusor_env.envs.vehicles.complete_lane_change` carries it to the lane.
        """
        sampled_speed = trajectory[0, 0] / TIME_STEP
        toward = trajectory[-1, 1] * (1 if direction == "left" else -1)
        if sampled_speed <= 0.5 or toward <= 0.0 or speed <= 0.5:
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
