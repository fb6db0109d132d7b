"""The vehicles' decisions for a batch: highway-env's controllers and the project's IDM, as arrays.

- :func:`front_vehicles`: ``Road.neighbour_vehicles``'s front vehicle (the nearest ahead on the
  lane, ``on_lane(margin=1)``, ties to the last in the road's list).
- :func:`steering_control`: ``ControlledVehicle.steering_control`` (FastIDMVehicle's is the same floats).
- :func:`idm_acceleration`: ``FastIDMVehicle.acceleration`` with TrafficVehicle's bumper-aware
  ``desired_gap``, in the same order of operations.
"""

from __future__ import annotations

import numpy as np

from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.state import VehicleArrays
from transfusor_env.envs.vehicles import JAM_GAP

NOT_ZERO_EPS = 1e-2  # highway_env.utils.not_zero's eps


def not_zero_array(x: np.ndarray) -> np.ndarray:
    """highway_env.utils.not_zero elementwise."""
    return np.where(np.abs(x) > NOT_ZERO_EPS, x, np.where(x >= 0, NOT_ZERO_EPS, -NOT_ZERO_EPS))


def wrap_to_pi(x: np.ndarray) -> np.ndarray:
    """highway_env.utils.wrap_to_pi."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def front_vehicles(
    road: StraightRoad, x: np.ndarray, y: np.ndarray, present: np.ndarray, lane: np.ndarray
) -> np.ndarray:
    """(N, M) column of each vehicle's front vehicle on ``lane`` (N, M), -1 where none.

    highway-env's scan keeps the smallest s_v >= s (``<=`` lets a later vehicle win a tie).

    :param x: (N, M) positions of the vehicles of N episodes
    :param y: (N, M)
    :param present: (N, M) which columns are vehicles
    :param lane: (N, M) the lane each vehicle looks along
    """
    n, m = x.shape
    s_self, _ = road.local_coordinates(lane, x, y)
    # Every other vehicle's coordinates on the queried lane: (N, M query, M other).
    query_lane = np.broadcast_to(lane[:, :, None], (n, m, m))
    s_other, lat_other = road.local_coordinates(query_lane, x[:, None, :], y[:, None, :])
    candidate = (
        present[:, None, :]
        & ~np.eye(m, dtype=bool)[None]
        & road.on_lane(query_lane, s_other, lat_other, margin=1)
        & (s_self[:, :, None] <= s_other)
    )
    key = np.where(candidate, s_other, np.inf)
    # The last column among equal minima: argmin over the reversed columns.
    last = m - 1 - np.argmin(key[:, :, ::-1], axis=2)
    found = np.take_along_axis(candidate, last[:, :, None], axis=2)[:, :, 0]
    return np.where(found, last, -1)


def steering_control(
    road: StraightRoad, vehicles: VehicleArrays, target_lane: np.ndarray, kp_lateral: float, kp_heading: float
) -> np.ndarray:
    """ControlledVehicle.steering_control toward ``target_lane``, clipped to the steering limit."""
    speed, heading, length = vehicles.speed, vehicles.heading, vehicles.length
    _, lateral = road.local_coordinates(target_lane, vehicles.x, vehicles.y)
    # heading_at(s + speed TAU_PURSUIT): a straight lane has one heading.
    lane_future_heading = road.heading[target_lane]
    lateral_speed_command = -kp_lateral * lateral
    heading_command = np.arcsin(np.clip(lateral_speed_command / not_zero_array(speed), -1, 1))
    heading_ref = lane_future_heading + np.clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = kp_heading * wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(np.clip(length / 2 / not_zero_array(speed) * heading_rate_command, -1, 1))
    steering_angle = np.arctan(2 * np.tan(slip_angle))
    max_steering = vehicles.max_steering
    return np.clip(steering_angle, -max_steering, max_steering)


def idm_acceleration(
    road: StraightRoad,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    lane: np.ndarray,
    target_speed: np.ndarray,
    params: tuple[np.ndarray, ...],
    front: tuple[np.ndarray, ...] | None,
) -> np.ndarray:
    """FastIDMVehicle.acceleration(self, front) with TrafficVehicle.desired_gap, before the ACC_MAX clip.

    :param params: (delta, comfort_acc_max, comfort_acc_min, time_wanted, distance_wanted)
    :param front: the front vehicles' (found, x, y, heading, speed, length) or None for none at all
    """
    delta, acc_max, acc_min, _, _ = params
    limit = road.speed_limit[lane]
    ego_target_speed = np.minimum(np.maximum(target_speed, 0), limit)
    acceleration = acc_max * (
        1 - np.power(np.maximum(speed, 0) / np.abs(not_zero_array(ego_target_speed)), delta)
    )
    if front is None:
        return acceleration
    found, fx, fy, fheading, fspeed, flength = front
    s_front, _ = road.local_coordinates(lane, fx, fy)
    s_self, _ = road.local_coordinates(lane, x, y)
    d = s_front - s_self
    gap = desired_gap(heading, speed, length, fheading, fspeed, flength, params)
    with np.errstate(invalid="ignore", divide="ignore"):
        braking = acc_max * np.power(gap / not_zero_array(d), 2)
    return np.where(found, acceleration - braking, acceleration)


def desired_gap(
    heading: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    front_heading: np.ndarray,
    front_speed: np.ndarray,
    front_length: np.ndarray,
    params: tuple[np.ndarray, ...],
) -> np.ndarray:
    """TrafficVehicle.desired_gap(ego, front) with ``params`` of the vehicle that computes it.

    :param params: (delta, comfort_acc_max, comfort_acc_min, time_wanted, distance_wanted)
    """
    _, acc_max, acc_min, time_wanted, distance_wanted = params
    # FastIDMVehicle.desired_gap: the ego's direction once, np.dot of 2-vectors as a0 b0 + a1 b1.
    ab = -acc_max * acc_min
    cos, sin = np.cos(heading), np.sin(heading)
    dv = (speed * cos - front_speed * np.cos(front_heading)) * cos + (
        speed * sin - front_speed * np.sin(front_heading)
    ) * sin
    gap = distance_wanted + speed * time_wanted + speed * dv / (2 * np.sqrt(ab))
    return gap - distance_wanted + JAM_GAP + (length + front_length) / 2


def gather(values: np.ndarray, column: np.ndarray) -> np.ndarray:
    """values[n, column[n, i]] for (N, M) columns (-1 reads column 0: mask it)."""
    return np.take_along_axis(values, np.maximum(column, 0), axis=1)
