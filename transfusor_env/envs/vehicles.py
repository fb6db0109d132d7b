"""Background vehicles: IDM/MOBIL traffic with real sizes, and the vehicle that follows a sampled lane change.

``TrafficVehicle`` is highway-env's IDMVehicle with a vehicle type: trucks get a truck's length,
width and IDM parameters, and every vehicle keeps a bumper-to-bumper jam distance (highway-env's
IDM uses 10 m centre to centre, too short behind a 12-16 m truck).

``TransfusorVehicle`` changes lanes by following a Transfusor-sampled trajectory, mapped into the
road frame (highway-env's +y is the driver's right: a left label moves to lane index - 1),
completed to the target lane's centre where the 6 s window ends before the change does, and
fitted by a quintic spline (:func:`fit_path`) that starts from the vehicle's own position,
velocity and acceleration and ends in the target lane's centre with no lateral speed or
acceleration, so heading and lateral acceleration are continuous at the start and at the
hand-over; heading and speed come from the spline's derivative, so that collision
checks, followers' IDM and observations see what it really does. It stops following on impact,
and at the end hands back to IDM/MOBIL with a cooldown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.kinematics import Vehicle
from scipy.interpolate import BSpline

from transfusor_env.envs.idm import FastIDMVehicle
from transfusor_env.envs.road import SPHERICAL_PRECHECKS
from transfusor_env.labels import AGGRESSIVENESS_COLOURS, TIME_STEP, Label
from transfusor_env.limits import MAX_TRAJECTORY_SPEED

TRUCK_LENGTH = (11.5, 16.5)  # m, rigid and articulated
TRUCK_WIDTH = 2.5  # m
JAM_GAP = 4.0  # m bumper to bumper
TRANSFUSOR_IDLE_COLOR = (170, 140, 210)
# The followed path: a quintic spline with a knot every PATH_KNOT_SPACING s, penalised for jerk
# (benchmarks/bench_lane_change_path.py measures the choice against the corpus's lane changes).
PATH_KNOT_SPACING = 1.2  # s
PATH_JERK_WEIGHT = 0.05  # s^6


def keep_crashed_on_road(vehicle: Vehicle) -> None:
    """A collision's impact (or a crash mid lane change) may push a crashed vehicle over the road's
    edge: keep it on the road, at the edge of its lane."""
    if vehicle.crashed and vehicle.lane is not None and not vehicle.on_road:
        s, lateral = vehicle.lane.local_coordinates(vehicle.position)
        half_width = vehicle.lane.width_at(s) / 2
        vehicle.position = vehicle.lane.position(s, float(np.clip(lateral, -half_width, half_width)))


class TrafficVehicle(FastIDMVehicle):
    """An IDM/MOBIL vehicle of a type ('car' or 'truck') with a size-aware jam distance."""

    vehicle_type = "car"

    def make_truck(self, length: float) -> None:
        """Turn this vehicle into a truck of the given length: size, and gentler, slower IDM."""
        self.vehicle_type = "truck"
        self.LENGTH, self.WIDTH = float(length), TRUCK_WIDTH
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))
        self.COMFORT_ACC_MAX = 1.0
        self.COMFORT_ACC_MIN = -3.0
        self.TIME_WANTED = 2.0
        self.target_speed = min(self.target_speed, 25.0)

    def step(self, dt: float) -> None:
        super().step(dt)
        self.keep_on_road()

    def _is_colliding(self, other, dt):
        # The same spherical pre-check as highway-env's, in plain floats: most pairs end here, and
        # Transfusor-driven vehicles check every pair (numpy's norm costs more than the test).
        dx = other.position[0] - self.position[0]
        dy = other.position[1] - self.position[1]
        reach = (self.diagonal + other.diagonal) / 2 + self.speed * dt
        if dx * dx + dy * dy > reach * reach:
            return False, False, np.zeros(2)
        return super()._is_colliding(other, dt)

    def keep_on_road(self) -> None:
        keep_crashed_on_road(self)

    def desired_gap(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True
    ) -> float:
        # highway-env measures gaps centre to centre: add both half lengths to a bumper jam distance.
        gap = super().desired_gap(ego_vehicle, front_vehicle, projected)
        return gap - self.DISTANCE_WANTED + JAM_GAP + (ego_vehicle.LENGTH + front_vehicle.LENGTH) / 2


SPHERICAL_PRECHECKS.add(TrafficVehicle._is_colliding)


@dataclass
class CutInEvent:
    """A lane change into the ego's lane ahead of it, measured while it lasts."""

    vehicle_id: int
    label: str
    start_time: float
    min_ttc: float = float("inf")
    min_gap: float = float("inf")
    crashed: bool = False
    finished: bool = False

    def to_dict(self) -> dict:
        return {
            "vehicle_id": self.vehicle_id,
            "label": self.label,
            "start_time": round(self.start_time, 3),
            "min_ttc": self.min_ttc,
            "min_gap": self.min_gap,
            "crashed": self.crashed,
            "finished": self.finished,
        }


@dataclass
class Manoeuvre:
    """A lane change being followed: states at every simulation step, and its measurements."""

    label: Label
    target_lane_index: LaneIndex
    positions: np.ndarray  # (k, 2) world positions at t = 0, dt, 2 dt, ...
    headings: np.ndarray
    speeds: np.ndarray
    step: int = 0
    cut_in: CutInEvent | None = None


# check_trajectory's likely cause of a trajectory no vehicle can follow, for a sampled one.
GARBAGE_SAMPLE = (
    "the checkpoint that sampled it gives garbage (its weights or normalisation statistics are corrupt)"
)


def check_trajectory(trajectory: np.ndarray, what: str, cause: str = GARBAGE_SAMPLE) -> None:
    """Refuse a sampled lane change that no vehicle can follow, before one does.

    A corrupt checkpoint (finite but garbage weights or normalisation) samples NaN or positions
    far off the road; followed, they end in ``cannot convert float NaN to integer`` deep in the
    path fit, or a vehicle teleporting. A trajectory must be (k, 2) finite points, none further
    from the one before (the first from the origin) than :data:`MAX_TRAJECTORY_SPEED` allows in
    one time step along either axis.

    :param what: what the trajectory is, for the message (e.g. "a car-left-over lane change")
    :param cause: the likely cause, for the message (a sample's: a corrupt checkpoint)
    """
    points = np.asarray(trajectory)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        # (15, 2) from the sampler; a cut-in's, from its lateral onset on, may be shorter
        raise ValueError(f"{what} has shape {points.shape}; a sampled lane change is (k, 2) positions")
    problem = None
    if not np.isfinite(points).all():
        problem = f"{int(np.sum(~np.isfinite(points)))} non-finite coordinate(s)"
    else:
        fastest = float(np.abs(np.diff(points, axis=0, prepend=np.zeros((1, 2)))).max()) / TIME_STEP
        if fastest > MAX_TRAJECTORY_SPEED:
            problem = f"a step at {fastest:.3g} m/s, beyond {MAX_TRAJECTORY_SPEED:g} m/s"
    if problem is not None:
        raise ValueError(f"{what} cannot be followed: {problem}; {cause}")


def complete_lane_change(
    trajectory: np.ndarray, needed_left: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, forward, left) knots from the origin: the sampled 6 s, then the rest of the change.

    A sampled window covers 3 s either side of the crossing: a slow ("less") change has done
    only part of its lateral shift by then. Rather than stretch it (which would make it as quick
    as a normal one), the vehicle carries on from the window's end with a cubic Hermite tail
    that keeps the lateral speed it has and settles on the target lane's centre, at the final
    longitudinal speed. A sample that overshoots the centre is scaled down onto it.

    :param trajectory: (15, 2) sampled positions, +x forward, +y to the driver's left
    :param needed_left: lateral distance to the target lane's centre, + to the left
    """
    times = np.arange(len(trajectory) + 1) * TIME_STEP
    forward = np.concatenate([[0.0], trajectory[:, 0]])
    left = np.concatenate([[0.0], trajectory[:, 1]])
    if abs(left[-1]) > abs(needed_left):
        left *= needed_left / left[-1]
    remaining = needed_left - left[-1]
    if abs(remaining) < 0.05:
        left += remaining * times / times[-1]
        return times, forward, left
    lateral_speed = (left[-1] - left[-2]) / TIME_STEP
    toward = max(lateral_speed * np.sign(remaining), 0.2)
    # 1.5 x the time at the current lateral speed keeps the Hermite tail monotone (< 3 x).
    tail_time = float(np.clip(1.5 * abs(remaining) / toward, 1.0, 8.0))
    tail = np.arange(1, int(np.ceil(tail_time / TIME_STEP)) + 1) * TIME_STEP
    u = tail / tail[-1]
    duration = tail[-1]
    # Hermite basis from (left[-1], slope toward*sign) to (needed_left, 0).
    slope = toward * np.sign(remaining) * duration
    tail_left = (
        (2 * u**3 - 3 * u**2 + 1) * left[-1]
        + (u**3 - 2 * u**2 + u) * slope
        + (-2 * u**3 + 3 * u**2) * needed_left
    )
    forward_speed = (forward[-1] - forward[-2]) / TIME_STEP
    return (
        np.concatenate([times, times[-1] + tail]),
        np.concatenate([forward, forward[-1] + forward_speed * tail]),
        np.concatenate([left, tail_left]),
    )


def fit_path(
    times: np.ndarray,
    values: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    knot_spacing: float = PATH_KNOT_SPACING,
    jerk_weight: float = PATH_JERK_WEIGHT,
) -> BSpline:
    """A quintic spline near the knots with value, rate and acceleration fixed at both ends.

    It minimises the squared misses of the knots plus ``jerk_weight`` times the integrated
    squared jerk, subject to the six end conditions (one KKT system): the path starts from the
    vehicle's own state and hands over to lane keeping without a step in heading or
    acceleration, and it does not follow wiggles of the sample shorter than the knot spacing.

    :param times: (m,) knot times in s from 0
    :param values: (m, d) knot values
    :param start: (3, d) value, rate and acceleration at time 0
    :param end: (3, d) value, rate and acceleration at ``times[-1]``
    :param knot_spacing: s between the spline's interior knots
    :param jerk_weight: weight of the integrated squared jerk (s^6 per unit of squared miss)
    """
    duration = float(times[-1])
    intervals = max(int(round(duration / knot_spacing)), 1)
    order = 5
    knots = np.concatenate(
        [np.zeros(order), np.linspace(0.0, duration, intervals + 1), np.full(order, duration)]
    )
    count = len(knots) - order - 1
    basis = BSpline(knots, np.eye(count), order)  # every basis function at once
    design = basis(times)
    fine = np.linspace(0.0, duration, 16 * intervals + 1)
    third = basis(fine, 3)
    penalty = third.T @ third * (duration / len(fine))
    conditions = np.stack([basis(0.0, nu) for nu in range(3)] + [basis(duration, nu) for nu in range(3)])
    system = np.block(
        [[design.T @ design + jerk_weight * penalty, conditions.T], [conditions, np.zeros((6, 6))]]
    )
    right = np.concatenate([design.T @ values, np.concatenate([start, end])])
    return BSpline(knots, np.linalg.solve(system, right)[:count], order)


def follow_path(
    trajectory: np.ndarray, needed_left: float, start_rate: np.ndarray, start_acceleration: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The followed path in the origin lane's frame at the simulation's time steps.

    :param trajectory: (15, 2) sampled positions, +x forward, +y to the driver's left
    :param needed_left: lateral distance to the target lane's centre, + to the left
    :param start_rate: (forward, left) velocity of the vehicle now, m/s
    :param start_acceleration: its longitudinal acceleration now, m/s^2 (lateral: 0, in lane)
    :param dt: simulation time step in s
    :returns: times (k,), (k, 2) positions and (k, 2) velocities (forward, left) from 0 by dt
    """
    times, forward, left = complete_lane_change(trajectory, needed_left)
    end_speed = (forward[-1] - forward[-2]) / TIME_STEP
    start = np.array([[0.0, 0.0], start_rate, [start_acceleration, 0.0]])
    end = np.array([[forward[-1], needed_left], [end_speed, 0.0], [0.0, 0.0]])
    spline = fit_path(times, np.stack([forward, left], axis=1), start, end)
    grid = np.arange(0.0, times[-1] + 1e-9, dt)
    return grid, spline(grid), spline(grid, 1)


def plan_manoeuvre(
    vehicle: Vehicle, trajectory: np.ndarray, target_lane_index: LaneIndex, dt: float, label: Label
) -> Manoeuvre:
    """Map a (15, 2) vehicle-frame trajectory into the road frame from the vehicle's current pose.

    :param vehicle: the vehicle about to change lanes
    :param trajectory: (15, 2) sampled positions in metres, +x forward, +y to the driver's left
    :param target_lane_index: the lane to end on (its centre), via :func:`complete_lane_change`
    :param dt: simulation time step in s
    :param label: the trajectory's class
    """
    check_trajectory(trajectory, f"the {label} lane change")  # whoever planned it
    lane = vehicle.road.network.get_lane(vehicle.lane_index)
    target = vehicle.road.network.get_lane(target_lane_index)
    start_s, start_lat = lane.local_coordinates(vehicle.position)
    # Lateral offsets in the origin lane's frame (+ = right); the target centre as seen from it.
    target_lat = lane.local_coordinates(target.position(start_s, 0.0))[1]
    relative_heading = vehicle.heading - lane.heading_at(start_s)
    speed = vehicle.speed
    start_rate = np.array([speed * np.cos(relative_heading), -speed * np.sin(relative_heading)])
    action = vehicle.action if isinstance(vehicle.action, dict) else {}
    _, path, rate = follow_path(
        trajectory, start_lat - target_lat, start_rate, float(action.get("acceleration", 0.0)), dt
    )
    along, leftward = path.T
    along_rate, leftward_rate = rate.T
    if type(lane) is StraightLane:
        # StraightLane.position's and heading_at's arithmetic on the whole path at once (the same floats).
        longitudinal, lateral = (start_s + along)[:, None], (start_lat - leftward)[:, None]
        positions = lane.start + longitudinal * lane.direction + lateral * lane.direction_lateral
        heading_of_lane = np.full(len(along), lane.heading)
    else:
        positions = np.array(
            [lane.position(start_s + s, start_lat - y) for s, y in zip(along, leftward, strict=True)]
        )
        heading_of_lane = np.array([lane.heading_at(start_s + s) for s in along])
    headings = heading_of_lane + np.arctan2(-leftward_rate, along_rate)
    speeds = np.hypot(along_rate, leftward_rate)
    return Manoeuvre(label, target_lane_index, positions, headings, speeds)


class TransfusorVehicle(TrafficVehicle):
    """A traffic vehicle whose lane changes follow Transfusor-sampled trajectories.

    The environment's planner (``self.planner``) decides when and where it changes lanes (MOBIL,
    spontaneous changes, cut-ins) and supplies the trajectory.
    """

    def __init__(self, road: Road, position, heading: float = 0, speed: float = 0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.planner = None
        self.transfusor_id = -1
        self.manoeuvre: Manoeuvre | None = None
        self.cooldown = 0.0
        self.lane_changes = 0
        self.color = TRANSFUSOR_IDLE_COLOR
        # A cut-in is measured while it lasts and for the planner's measure_after seconds after.
        self.measured_cut_in: CutInEvent | None = None
        self.measure_remaining = 0.0

    @classmethod
    def create_from(cls, vehicle: TrafficVehicle) -> TransfusorVehicle:
        created = super().create_from(vehicle)
        if vehicle.vehicle_type == "truck":
            created.make_truck(vehicle.LENGTH)
        created.DELTA = vehicle.DELTA
        return created

    @property
    def following_trajectory(self) -> bool:
        return self.manoeuvre is not None

    def start_manoeuvre(self, manoeuvre: Manoeuvre) -> None:
        self.manoeuvre = manoeuvre
        if manoeuvre.cut_in is not None:
            self.measured_cut_in = manoeuvre.cut_in
            self.measure_remaining = float("inf")
        self.target_lane_index = manoeuvre.target_lane_index
        self.color = AGGRESSIVENESS_COLOURS[manoeuvre.label.aggressiveness]
        self.lane_changes += 1

    def act(self, action: dict | str = None) -> None:
        if self.manoeuvre is not None or self.crashed:
            return
        super().act(action)
        if self.manoeuvre is None and self.cooldown <= 0 and self.planner is not None:
            self.planner.consider(self)

    def change_lane_policy(self) -> None:
        if self.cooldown > 0:
            return
        before = self.target_lane_index
        super().change_lane_policy()
        if self.planner is not None and self.target_lane_index != before:
            # MOBIL chose a lane change: Transfusor performs it, or it does not happen.
            wanted, self.target_lane_index = self.target_lane_index, before
            self.planner.request_lane_change(self, wanted, reason="mobil")

    def step(self, dt: float) -> None:
        self.cooldown = max(0.0, self.cooldown - dt)
        self._move(dt)
        if self.measured_cut_in is not None:
            self.planner.measure_cut_in(self, self.measured_cut_in)
            self.measure_remaining -= dt
            if self.measure_remaining <= 0:
                self.measured_cut_in = None

    def _move(self, dt: float) -> None:
        manoeuvre = self.manoeuvre
        if manoeuvre is None:
            super().step(dt)
            return
        if self.crashed or self.impact is not None:
            # On impact the trajectory no longer describes the vehicle: it brakes to a stop along
            # its lane (keeping the lane-change heading would slide it off the road).
            self._end_manoeuvre(crashed=True)
            self.heading = self.lane.heading_at(self.lane.local_coordinates(self.position)[0])
            self.action = {"steering": 0.0, "acceleration": 0.0}
            super().step(dt)
            return
        manoeuvre.step += 1
        self.timer += dt
        speed = float(manoeuvre.speeds[manoeuvre.step])
        # The action others may read (e.g. for prediction) is what the trajectory does.
        self.action = {"steering": 0.0, "acceleration": (speed - self.speed) / dt}
        self.position = manoeuvre.positions[manoeuvre.step].copy()
        self.heading = float(manoeuvre.headings[manoeuvre.step])
        self.speed = speed
        self.on_state_update()
        if manoeuvre.step >= len(manoeuvre.positions) - 1:
            self._end_manoeuvre(crashed=False)

    def _end_manoeuvre(self, crashed: bool) -> None:
        manoeuvre = self.manoeuvre
        self.manoeuvre = None
        if manoeuvre.cut_in is not None:
            manoeuvre.cut_in.crashed = manoeuvre.cut_in.crashed or crashed
            manoeuvre.cut_in.finished = True
            self.measure_remaining = self.planner.measure_after if self.planner else 0.0
        if not crashed:
            self.target_lane_index = manoeuvre.target_lane_index
            self.cooldown = self.planner.settings.cooldown if self.planner else 0.0
        self.color = TRANSFUSOR_IDLE_COLOR if not crashed else self.color
