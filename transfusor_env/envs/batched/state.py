"""The batch's state: N cut-in episodes' vehicles as (N, M) arrays, and loading one episode into a row.

A row is one episode; its columns are the vehicles in ``road.vehicles``'s order (the ego first,
the cutter last), because highway-env's loops (collisions, neighbour ties) depend on that order.
Unused columns are absent (``present`` False). :func:`load_episode` copies a freshly reset
TransfusorCutIn-v0 into a row: the same seed gives the same traffic and the same fitted cutter path.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from highway_env.vehicle.controller import MDPVehicle

from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.cut_in import ControllerCutInVehicle, TransfusorCutInEnv
from transfusor_env.envs.vehicles import Manoeuvre, TrafficVehicle, TransfusorVehicle

# What drives a vehicle: the ego (MDPVehicle), IDM (TrafficVehicle), the Transfusor cutter (its
# fitted path, then IDM) and highway-env's lane-change controller cutter (IDM toward the ego's lane).
EGO, IDM, PATH, CONTROLLER = 0, 1, 2, 3
KINDS: dict[type, int] = {
    MDPVehicle: EGO,
    TrafficVehicle: IDM,
    TransfusorVehicle: PATH,
    ControllerCutInVehicle: CONTROLLER,
}


@dataclass
class VehicleArrays:
    """(N, M) arrays of the vehicles' state, parameters and stored actions."""

    present: np.ndarray
    kind: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    diagonal: np.ndarray
    lane: np.ndarray  # lane id of lane_index
    target_lane: np.ndarray
    target_speed: np.ndarray
    delta: np.ndarray  # IDM parameters, per vehicle (trucks and randomised DELTA differ)
    comfort_acc_max: np.ndarray
    comfort_acc_min: np.ndarray
    time_wanted: np.ndarray
    distance_wanted: np.ndarray
    acc_max: np.ndarray
    max_steering: np.ndarray
    steering: np.ndarray  # the stored action
    acceleration: np.ndarray
    crashed: np.ndarray
    has_impact: np.ndarray
    impact_x: np.ndarray
    impact_y: np.ndarray

    @classmethod
    def empty(cls, n: int, m: int) -> VehicleArrays:
        arrays = {}
        for f in fields(cls):
            if f.name in ("present", "crashed", "has_impact"):
                arrays[f.name] = np.zeros((n, m), dtype=bool)
            elif f.name in ("kind", "lane", "target_lane"):
                arrays[f.name] = np.zeros((n, m), dtype=np.int64)
            else:
                arrays[f.name] = np.zeros((n, m), dtype=float)
        # Absent vehicles get harmless sizes (no division by zero) and are masked everywhere.
        arrays["length"][:] = arrays["width"][:] = 1.0
        return cls(**arrays)


@dataclass
class PathArrays:
    """The Transfusor cutter's fitted path per episode, padded to K steps."""

    x: np.ndarray  # (N, K)
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    size: np.ndarray  # (N,) points of the path (0: no path)
    step: np.ndarray  # (N,) the manoeuvre's step counter
    following: np.ndarray  # (N,) the cutter follows it now

    @classmethod
    def empty(cls, n: int, k: int) -> PathArrays:
        return cls(
            *(np.zeros((n, k)) for _ in range(4)),
            np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=bool),
        )

    def grow(self, k: int) -> None:
        """Room for a path of k points."""
        if k <= self.x.shape[1]:
            return
        for name in ("x", "y", "heading", "speed"):
            old = getattr(self, name)
            new = np.zeros((old.shape[0], k))
            new[:, : old.shape[1]] = old
            setattr(self, name, new)


@dataclass
class EventArrays:
    """info["cut_in"]'s measures (CutInOutcome), per episode; NaN stands for None."""

    vehicle_id: np.ndarray
    min_ttc: np.ndarray
    min_gap: np.ndarray
    crashed: np.ndarray
    finished: np.ndarray
    gap_at_start: np.ndarray
    relative_speed_at_start: np.ndarray
    peak_deceleration: np.ndarray
    time_ttc_below: np.ndarray
    collided_with_cutter: np.ndarray
    collided_with_other: np.ndarray
    completed_at: np.ndarray
    elapsed: np.ndarray  # CutInPlanner.elapsed
    previous_ego_speed: np.ndarray  # CutInPlanner._ego_speed

    @classmethod
    def empty(cls, n: int) -> EventArrays:
        arrays = {}
        for f in fields(cls):
            boolean = f.name in ("crashed", "finished", "collided_with_cutter", "collided_with_other")
            arrays[f.name] = np.zeros(n, dtype=bool) if boolean else np.zeros(n)
        return cls(**arrays)


def load_path(path: PathArrays, row: int, manoeuvre: Manoeuvre) -> None:
    """Copy a cutter's manoeuvre (its path at every simulation step) into ``row``."""
    k = len(manoeuvre.positions)
    path.grow(k)
    path.x[row, :k], path.y[row, :k] = manoeuvre.positions[:, 0], manoeuvre.positions[:, 1]
    path.heading[row, :k], path.speed[row, :k] = manoeuvre.headings, manoeuvre.speeds
    path.size[row], path.step[row] = k, manoeuvre.step


def _check_vehicle(vehicle) -> int:
    kind = KINDS.get(type(vehicle))
    if kind is None:
        raise ValueError(f"the batched engine has no model of {type(vehicle).__name__}")
    if kind != EGO and vehicle.enable_lane_change:
        raise ValueError(
            "the batched engine drives the cut-in scenario's traffic, whose lane changes are off"
        )
    if not (vehicle.collidable and vehicle.solid and vehicle.check_collisions):
        raise ValueError("the batched engine checks every pair's collisions, as TransfusorCutIn-v0 does")
    return kind


def load_vehicle(vehicles: VehicleArrays, row: int, column: int, vehicle, kind: int) -> None:
    """Copy one highway-env vehicle (state, size, lanes, stored action, IDM parameters) into (row, column)."""
    values = {
        "present": True,
        "kind": kind,
        "x": vehicle.position[0],
        "y": vehicle.position[1],
        "heading": vehicle.heading,
        "speed": vehicle.speed,
        "length": vehicle.LENGTH,
        "width": vehicle.WIDTH,
        "diagonal": vehicle.diagonal,
        "lane": vehicle.lane_index[2],
        "target_lane": vehicle.target_lane_index[2],
        "target_speed": vehicle.target_speed,
        "max_steering": vehicle.MAX_STEERING_ANGLE,
        "steering": vehicle.action["steering"],
        "acceleration": vehicle.action["acceleration"],
        "crashed": vehicle.crashed,
        "has_impact": vehicle.impact is not None,
    }
    if vehicle.impact is not None:
        values.update(impact_x=vehicle.impact[0], impact_y=vehicle.impact[1])
    if kind != EGO:
        values.update(
            delta=vehicle.DELTA,
            comfort_acc_max=vehicle.COMFORT_ACC_MAX,
            comfort_acc_min=vehicle.COMFORT_ACC_MIN,
            time_wanted=vehicle.TIME_WANTED,
            distance_wanted=vehicle.DISTANCE_WANTED,
            acc_max=vehicle.ACC_MAX,
        )
    for name, value in values.items():
        getattr(vehicles, name)[row, column] = value


def load_episode(
    env: TransfusorCutInEnv,
    road: StraightRoad,
    vehicles: VehicleArrays,
    path: PathArrays,
    event: EventArrays,
    row: int,
) -> int:
    """Copy the reset episode of ``env`` into ``row``; the cutter's column."""
    on_road = env.road.vehicles
    if len(on_road) > vehicles.x.shape[1]:
        raise ValueError(f"{len(on_road)} vehicles do not fit {vehicles.x.shape[1]} columns")
    if on_road[0] is not env.vehicle or on_road[-1] is not env.cutter:
        raise ValueError("the batched engine expects the ego first and the cutter last on the road")
    for name in ("present", "crashed", "has_impact"):
        getattr(vehicles, name)[row] = False
    for column, vehicle in enumerate(on_road):
        kind = _check_vehicle(vehicle)
        if vehicle.lane_index[:2] != road.edge or vehicle.target_lane_index[:2] != road.edge:
            raise ValueError("the batched engine drives on one edge of the road")
        load_vehicle(vehicles, row, column, vehicle, kind)
    vehicles.present[row, len(on_road) :] = False
    cutter = env.cutter
    manoeuvre = getattr(cutter, "manoeuvre", None)
    path.following[row] = manoeuvre is not None
    path.size[row] = path.step[row] = 0
    if manoeuvre is not None:
        load_path(path, row, manoeuvre)
    outcome = env.event
    for f in fields(EventArrays):
        if f.name == "elapsed":
            value = env.planner.elapsed
        elif f.name == "previous_ego_speed":
            value = np.nan if env.planner._ego_speed is None else env.planner._ego_speed
        elif f.name == "time_ttc_below":
            value = outcome.time_ttc_below
        else:
            value = getattr(outcome, f.name)
        getattr(event, f.name)[row] = np.nan if value is None else value
    return len(on_road) - 1
