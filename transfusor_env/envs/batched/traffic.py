"""highway-env's IDM/MOBIL traffic for a batch: neighbours, IDM of any two vehicles, MOBIL, its abort rule.

- :func:`neighbours`: ``Road.neighbour_vehicles`` (front: the nearest with ``s <= s_v``, ties to
  the last in the road's list; rear: the nearest with ``s_v < s``, ties to the first; both
  ``on_lane(margin=1)``) of chosen vehicles on chosen lanes.
- :func:`idm`: ``self.acceleration(ego_vehicle, front_vehicle)`` with ``self``'s IDM parameters
  and TrafficVehicle's bumper-aware gap, ``ego_vehicle``'s speed, target speed and lane (0 where
  there is no ego vehicle), as MOBIL evaluates it for other vehicles.
- :func:`mobil`: ``IDMVehicle.mobil`` (no route: the acceleration-gain branch).
- :func:`aborts`: ``change_lane_policy``'s abort of a lane change into a lane another vehicle is
  changing into, within the desired gap.

Every function takes queries as arrays of (row, column) and evaluates them all at once.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from transfusor_env.envs.batched.control import desired_gap, idm_acceleration
from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.state import VehicleArrays

# MOBIL's constants: class attributes of highway-env's IDMVehicle (the loader refuses other values).
MOBIL_CONSTANTS = (
    "POLITENESS",
    "LANE_CHANGE_MIN_ACC_GAIN",
    "LANE_CHANGE_MAX_BRAKING_IMPOSED",
    "LANE_CHANGE_DELAY",
)


def check_mobil_constants(vehicle) -> None:
    """ValueError unless the vehicle's MOBIL constants are highway-env's IDMVehicle defaults."""
    for name in MOBIL_CONSTANTS:
        if getattr(vehicle, name) != getattr(IDMVehicle, name):
            raise ValueError(
                f"the batched traffic uses IDMVehicle.{name} = {getattr(IDMVehicle, name)}, "
                f"{type(vehicle).__name__} has {getattr(vehicle, name)}"
            )


def params_of(vehicles: VehicleArrays, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, ...]:
    """(delta, comfort_acc_max, comfort_acc_min, time_wanted, distance_wanted) of (rows, cols)."""
    v = vehicles
    arrays = (v.delta, v.comfort_acc_max, v.comfort_acc_min, v.time_wanted, v.distance_wanted)
    return tuple(a[rows, cols] for a in arrays)


def neighbours(
    road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray, cols: np.ndarray, lane: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(front, rear) columns of the vehicles (rows, cols) projected on ``lane``, -1 where none.

    :param rows: (K,) the queries' episodes
    :param cols: (K,) the queries' vehicles
    :param lane: (K,) the lane each query looks along
    """
    v = vehicles
    k, m = len(rows), v.x.shape[1]
    if k == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    s, _ = road.local_coordinates(lane, v.x[rows, cols], v.y[rows, cols])
    x, y = v.x[rows], v.y[rows]
    lanes = np.broadcast_to(lane[:, None], x.shape)
    s_other, lateral = road.local_coordinates(lanes, x, y)
    candidate = (
        v.present[rows]
        & (np.arange(m)[None, :] != cols[:, None])
        & road.on_lane(lanes, s_other, lateral, margin=1)
    )
    index = np.arange(k)
    ahead = candidate & (s[:, None] <= s_other)
    # The front: the last column among equal minima (argmin over the reversed columns).
    last = m - 1 - np.argmin(np.where(ahead, s_other, np.inf)[:, ::-1], axis=1)
    front = np.where(ahead[index, last], last, -1)
    behind = candidate & (s_other < s[:, None])
    first = np.argmax(np.where(behind, s_other, -np.inf), axis=1)  # the first among equal maxima
    rear = np.where(behind[index, first], first, -1)
    return front, rear


def idm(
    road: StraightRoad,
    vehicles: VehicleArrays,
    rows: np.ndarray,
    self_cols: np.ndarray,
    ego_cols: np.ndarray,
    front_cols: np.ndarray,
) -> np.ndarray:
    """``self.acceleration(ego_vehicle=ego, front_vehicle=front)`` for each query (-1: None), m/s^2.

    :param rows: (K,) episodes
    :param self_cols: (K,) the vehicle whose IDM parameters are used
    :param ego_cols: (K,) the vehicle whose acceleration is computed (-1: None, acceleration 0)
    :param front_cols: (K,) its front vehicle (-1: None, the free-road term only)
    """
    v = vehicles
    ego, front = np.maximum(ego_cols, 0), np.maximum(front_cols, 0)
    leader = (front_cols >= 0, *(a[rows, front] for a in (v.x, v.y, v.heading, v.speed, v.length)))
    with np.errstate(divide="ignore", invalid="ignore"):
        acceleration = idm_acceleration(
            road,
            *(a[rows, ego] for a in (v.x, v.y, v.heading, v.speed, v.length, v.lane, v.target_speed)),
            params_of(v, rows, self_cols),
            leader,
        )
    return np.where(ego_cols >= 0, acceleration, 0.0)


def mobil(
    road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray, cols: np.ndarray, lane: np.ndarray
) -> np.ndarray:
    """IDMVehicle.mobil(lane) of the vehicles (rows, cols): whether MOBIL recommends the change."""
    new_preceding, new_following = neighbours(road, vehicles, rows, cols, lane)
    new_following_a = idm(road, vehicles, rows, cols, new_following, new_preceding)
    new_following_pred_a = idm(road, vehicles, rows, cols, new_following, cols)
    old_preceding, old_following = neighbours(road, vehicles, rows, cols, vehicles.lane[rows, cols])
    self_pred_a = idm(road, vehicles, rows, cols, cols, new_preceding)
    self_a = idm(road, vehicles, rows, cols, cols, old_preceding)
    old_following_a = idm(road, vehicles, rows, cols, old_following, cols)
    old_following_pred_a = idm(road, vehicles, rows, cols, old_following, old_preceding)
    # The same expression as highway-env's (a NaN gain passes its `jerk < gain` test, here too).
    jerk = (
        self_pred_a
        - self_a
        + IDMVehicle.POLITENESS
        * (new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
    )
    unsafe = new_following_pred_a < -IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED
    return ~unsafe & ~(jerk < IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN)


def lane_change_targets(
    road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray, cols: np.ndarray
) -> np.ndarray:
    """The lane change_lane_policy's MOBIL loop leaves as target (its side lanes in order, the last
    recommended one wins; a side lane not reachable or a vehicle under 1 m/s is skipped)."""
    v = vehicles
    target = v.target_lane[rows, cols].copy()
    for side in (-1, 1):  # RoadNetwork.side_lanes: the lower id first
        lane = v.lane[rows, cols] + side
        ok = (lane >= 0) & (lane < road.lanes)
        ok[ok] = road.is_reachable_from(lane[ok], v.x[rows[ok], cols[ok]], v.y[rows[ok], cols[ok]])
        ok &= np.abs(v.speed[rows, cols]) >= 1
        chosen = np.flatnonzero(ok)
        if len(chosen):
            recommended = mobil(road, v, rows[chosen], cols[chosen], lane[chosen])
            target[chosen[recommended]] = lane[chosen[recommended]]
    return target


def aborts(
    road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray, cols: np.ndarray, live: np.ndarray
) -> np.ndarray:
    """Whether change_lane_policy aborts each (rows, cols) lane change: another vehicle (not in the
    target lane, heading for it) is ahead of it within its desired gap.

    :param live: (N, M) the vehicles on the road (every one is a ControlledVehicle here)
    """
    v = vehicles
    if len(rows) == 0:
        return np.zeros(0, dtype=bool)
    m = v.x.shape[1]
    target = v.target_lane[rows, cols][:, None]
    others = (
        live[rows]
        & (np.arange(m)[None, :] != cols[:, None])
        & (v.lane[rows] != target)
        & (v.target_lane[rows] == target)
    )
    own_lane = v.lane[rows, cols][:, None]
    s_self, _ = road.local_coordinates(own_lane, v.x[rows, cols][:, None], v.y[rows, cols][:, None])
    s_other, _ = road.local_coordinates(np.broadcast_to(own_lane, v.x[rows].shape), v.x[rows], v.y[rows])
    d = s_other - s_self
    params = tuple(p[:, None] for p in params_of(v, rows, cols))
    d_star = desired_gap(
        v.heading[rows, cols][:, None],
        v.speed[rows, cols][:, None],
        v.length[rows, cols][:, None],
        v.heading[rows],
        v.speed[rows],
        v.length[rows],
        params,
    )
    return (others & (d > 0) & (d < d_star)).any(axis=1)
