"""highway-env's IDM/MOBIL vehicle with the same arithmetic in fewer numpy calls.

``FastIDMVehicle`` is ``highway_env.vehicle.behavior.IDMVehicle`` whose hot methods (``act``,
``acceleration``, ``steering_control``, ``step``) compute the same floats: ``np.clip`` on a
scalar (about 10 us each, eight a vehicle a step) becomes ``min``/``max``, and the bicycle
model's cos/sin come from ``math`` (glibc's, which numpy's float64 cos/sin also use). Functions
whose numpy versions round differently from ``math`` here (arcsin, arctan, tan, power, dot) stay
numpy calls. The parity test (tests/envs/test_core.py) drives it against highway-env step by step.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle


def clip(value: float, low: float, high: float) -> float:
    """np.clip for one number: the same value (NaN included), without the ufunc call."""
    return min(max(value, low), high)


class FastIDMVehicle(IDMVehicle):
    """highway-env's IDMVehicle (same decisions, same floats), with cheaper scalar arithmetic."""

    @property
    def direction(self) -> np.ndarray:
        # RoadObject.direction, from math's cos/sin (the same floats as numpy's here).
        return np.array([math.cos(self.heading), math.sin(self.heading)])

    def desired_gap(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True
    ) -> float:
        # IDMVehicle.desired_gap, the ego's direction computed once for its velocity and the projection.
        if not projected or type(ego_vehicle).velocity is not Vehicle.velocity:
            return super().desired_gap(ego_vehicle, front_vehicle, projected)
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        direction = ego_vehicle.direction
        dv = np.dot(ego_vehicle.speed * direction - front_vehicle.velocity, direction)
        return (
            self.DISTANCE_WANTED
            + ego_vehicle.speed * self.TIME_WANTED
            + ego_vehicle.speed * dv / (2 * np.sqrt(ab))
        )

    def act(self, action: dict | str = None) -> None:
        # IDMVehicle.act with np.clip on scalars replaced by clip().
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = self.steering_control(self.target_lane_index)
        action["steering"] = clip(steering, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(
            ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
        )
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_acceleration = self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
            )
            acceleration = min(acceleration, target_acceleration)
        action["acceleration"] = clip(acceleration, -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def acceleration(
        self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, rear_vehicle: Vehicle = None
    ) -> float:
        # IDMVehicle.acceleration with the target-speed np.clip replaced by clip().
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2
            )
        return acceleration

    def steering_control(self, target_lane_index) -> float:
        # ControlledVehicle.steering_control with np.clip on scalars replaced by clip().
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(
            clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1)
        )
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return float(clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def step(self, dt: float) -> None:
        # IDMVehicle.step + Vehicle.step, the velocity vector in math's cos/sin.
        self.timer += dt
        self.clip_actions()
        delta_f = self.action["steering"]
        beta = np.arctan(1 / 2 * np.tan(delta_f)) if delta_f else 0.0
        direction = self.heading + beta
        self.position += (self.speed * math.cos(direction) * dt, self.speed * math.sin(direction) * dt)
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading += self.speed * math.sin(beta) / (self.LENGTH / 2) * dt
        self.speed += self.action["acceleration"] * dt
        self.on_state_update()
