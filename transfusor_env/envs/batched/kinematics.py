"""highway-env's vehicle motion for a batch: ``Vehicle.step``'s bicycle model and its action clipping.

The same operations as ``Vehicle.clip_actions`` and ``Vehicle.step`` (FastIDMVehicle.step computes
the same floats), then ``on_state_update``'s closest lane, and the project's
``keep_crashed_on_road`` for crashed vehicles pushed off the road.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.state import VehicleArrays


def clip_actions(vehicles: VehicleArrays, mask: np.ndarray) -> None:
    """Vehicle.clip_actions where ``mask``: a crashed vehicle brakes to a stop, speeds stay in range."""
    crashed = mask & vehicles.crashed
    vehicles.steering[crashed] = 0.0
    vehicles.acceleration[crashed] = -1.0 * vehicles.speed[crashed]
    speed, acceleration = vehicles.speed, vehicles.acceleration
    fast = mask & (speed > Vehicle.MAX_SPEED)
    slow = mask & ~fast & (speed < Vehicle.MIN_SPEED)
    acceleration[fast] = np.minimum(acceleration[fast], 1.0 * (Vehicle.MAX_SPEED - speed[fast]))
    acceleration[slow] = np.maximum(acceleration[slow], 1.0 * (Vehicle.MIN_SPEED - speed[slow]))


def bicycle_step(road: StraightRoad, vehicles: VehicleArrays, mask: np.ndarray, dt: float) -> None:
    """Vehicle.step for the vehicles in ``mask``: clip, integrate, apply an impact, update the lane."""
    clip_actions(vehicles, mask)
    v = vehicles
    beta = np.arctan(1 / 2 * np.tan(v.steering[mask]))
    speed, heading = v.speed[mask], v.heading[mask]
    x = v.x[mask] + speed * np.cos(heading + beta) * dt
    y = v.y[mask] + speed * np.sin(heading + beta) * dt
    impact = v.has_impact[mask]
    x = np.where(impact, x + v.impact_x[mask], x)
    y = np.where(impact, y + v.impact_y[mask], y)
    v.x[mask], v.y[mask] = x, y
    v.crashed[mask] |= impact
    v.has_impact[mask] = False
    v.heading[mask] = heading + speed * np.sin(beta) / (v.length[mask] / 2) * dt
    v.speed[mask] = speed + v.acceleration[mask] * dt
    update_lanes(road, vehicles, mask)


def update_lanes(road: StraightRoad, vehicles: VehicleArrays, mask: np.ndarray) -> None:
    """on_state_update: the closest lane of each vehicle in ``mask``."""
    vehicles.lane[mask] = road.closest_lane(vehicles.x[mask], vehicles.y[mask], vehicles.heading[mask])


def keep_on_road(road: StraightRoad, vehicles: VehicleArrays, mask: np.ndarray) -> None:
    """keep_crashed_on_road: a crashed vehicle off its lane is put back at the lane's edge."""
    mask = mask & vehicles.crashed
    if not mask.any():
        return
    lane = vehicles.lane[mask]
    s, lateral = road.local_coordinates(lane, vehicles.x[mask], vehicles.y[mask])
    off = ~road.on_lane(lane, s, lateral)
    if not off.any():
        return
    half_width = road.width[lane] / 2
    x, y = road.position(lane, s, np.clip(lateral, -half_width, half_width))
    rows, cols = np.nonzero(mask)
    rows, cols = rows[off], cols[off]
    vehicles.x[rows, cols], vehicles.y[rows, cols] = x[off], y[off]
