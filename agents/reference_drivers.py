"""Reference drivers, usable wherever a policy name goes (``--policy idm``, ``--policy constant``).

Both act through the environment's own action space (a DiscreteMetaAction ego), so that they
face the same limits as a learned policy:

- ``idm``: the Intelligent Driver Model with the project's bumper-aware gap (TrafficVehicle),
  its desired speed the ego's speed at the start, its leader the vehicle highway-env's
  ``Road.neighbour_vehicles`` puts ahead in the ego's lane. Each decision picks the target speed
  whose tracking gives IDM's acceleration (target = speed + acceleration x the controller's time
  constant), one step of the target-speed grid at a time; it never changes lanes.
- ``constant``: keeps its lane and target speed (always IDLE): the floor a policy must beat.
- ``idm_cautious``: ``idm`` with a 3 s time headway (TrafficVehicle's is 1.5 s) and a harder
  comfortable deceleration (-6 m/s^2): it brakes earlier and harder for a cutter, the safe driver
  the accelerated evaluation's efficiency target needs (a crash probability per naturalistic cut-in
  of 1e-3 or less; benchmarks/bench_accelerated.py measures it).
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.vehicle.controller import ControlledVehicle

from transfusor_env.envs.vehicles import TrafficVehicle

REFERENCE_DRIVERS: tuple[str, ...] = ("idm", "constant")
# Drivers for the accelerated evaluation's targets, usable as policies too (not the benchmark's floor).
SAFE_DRIVERS: tuple[str, ...] = ("idm_cautious",)
DRIVERS: tuple[str, ...] = (*REFERENCE_DRIVERS, *SAFE_DRIVERS)
CAUTIOUS_TIME_HEADWAY = 3.0  # s
CAUTIOUS_COMFORT_DECELERATION = -6.0  # m/s^2


def _meta_action(env: gym.Env) -> DiscreteMetaAction:
    action_type = env.unwrapped.action_type
    if not isinstance(action_type, DiscreteMetaAction) or "SLOWER" not in action_type.actions_indexes:
        raise ValueError(
            f"reference drivers act through a DiscreteMetaAction with speed actions, "
            f"the environment has {type(action_type).__name__}"
        )
    return action_type


class ConstantDriver:
    """Holds its lane and target speed.

    :param env: the environment it drives in
    """

    def __init__(self, env: gym.Env) -> None:
        self.idle = _meta_action(env).actions_indexes["IDLE"]

    def __call__(self, observation: np.ndarray) -> int:
        return self.idle


class IDMDriver:
    """IDM through the meta actions (see the module docstring).

    :param env: the environment it drives in (its ego is read from ``env.unwrapped.vehicle``)
    :param desired_speed: IDM's desired speed in m/s; None: the ego's speed at the first decision
        of each episode
    :param time_headway: IDM's desired time headway in s; None: TrafficVehicle's
    :param comfort_deceleration: IDM's comfortable deceleration (negative) in m/s^2; None: TrafficVehicle's
    """

    def __init__(
        self,
        env: gym.Env,
        *,
        desired_speed: float | None = None,
        time_headway: float | None = None,
        comfort_deceleration: float | None = None,
    ) -> None:
        self.time_headway, self.comfort_deceleration = time_headway, comfort_deceleration
        self.env = env.unwrapped
        indexes = _meta_action(env).actions_indexes
        self.idle, self.faster, self.slower = indexes["IDLE"], indexes["FASTER"], indexes["SLOWER"]
        self.desired_speed = desired_speed
        self._episode_speed: tuple[int, float] | None = None

    def _desired(self, ego) -> float:
        if self.desired_speed is not None:
            return self.desired_speed
        # A new episode is a new ego object: take its starting speed.
        if self._episode_speed is None or self._episode_speed[0] != id(ego):
            self._episode_speed = (id(ego), float(ego.speed))
        return self._episode_speed[1]

    def acceleration(self) -> float:
        """IDM's acceleration for the ego now, m/s^2."""
        road, ego = self.env.road, self.env.vehicle
        front, _ = road.neighbour_vehicles(ego, ego.lane_index)
        model = TrafficVehicle(road, ego.position, ego.heading, ego.speed, target_speed=self._desired(ego))
        model.LENGTH, model.WIDTH = ego.LENGTH, ego.WIDTH
        if self.time_headway is not None:
            model.TIME_WANTED = self.time_headway
        if self.comfort_deceleration is not None:
            model.COMFORT_ACC_MIN = self.comfort_deceleration
        return float(np.clip(model.acceleration(model, front), -model.ACC_MAX, model.ACC_MAX))

    def __call__(self, observation: np.ndarray) -> int:
        ego = self.env.vehicle
        wanted = ego.speed + self.acceleration() * ControlledVehicle.TAU_ACC
        wanted_index, current = ego.speed_to_index(wanted), ego.speed_index
        if wanted_index < current:
            return self.slower
        if wanted_index > current:
            return self.faster
        return self.idle


def reference_driver(name: str, env: gym.Env) -> Callable[[np.ndarray], int]:
    """The driver ``name`` (one of DRIVERS) on ``env``: a callable observation -> action.

    :param name: one of DRIVERS
    :param env: the environment it drives in
    """
    if name == "idm":
        return IDMDriver(env)
    if name == "constant":
        return ConstantDriver(env)
    if name == "idm_cautious":
        return IDMDriver(
            env, time_headway=CAUTIOUS_TIME_HEADWAY, comfort_deceleration=CAUTIOUS_COMFORT_DECELERATION
        )
    raise ValueError(f"unknown reference driver {name!r}; valid: {', '.join(DRIVERS)}")
