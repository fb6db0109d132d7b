"""The reference drivers (agents/reference_drivers.py) for a batch: the same decisions, from the arrays.

``idm`` builds, per decision, a TrafficVehicle at the ego's state with the ego's size and its
starting speed as the desired speed, takes highway-env's front vehicle in the ego's lane and
turns IDM's acceleration into the meta action whose target speed tracks it; ``constant`` is always
IDLE. Here both act on every slot of a :class:`~transfusor_env.envs.batched.engine.BatchedCutInEngine`.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from transfusor_env.envs.batched.control import front_vehicles, gather, idm_acceleration
from transfusor_env.envs.batched.engine import BatchedCutInEngine

BATCHED_DRIVERS: tuple[str, ...] = ("idm", "constant")


def _index(engine: BatchedCutInEngine, name: str) -> int:
    return next(index for index, action in engine.actions.items() if action == name)


class BatchedConstantDriver:
    """IDLE for every slot."""

    def __init__(self, engine: BatchedCutInEngine) -> None:
        self.engine, self.idle = engine, _index(engine, "IDLE")

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return np.full(self.engine.n, self.idle, dtype=np.int64)


class BatchedIDMDriver:
    """reference_drivers.IDMDriver for every slot (its desired speed: the ego's at the episode's start).

    :param engine: the batch it drives
    :param time_headway: IDM's desired time headway in s; None: TrafficVehicle's
    :param comfort_deceleration: IDM's comfortable deceleration (negative) in m/s^2; None: TrafficVehicle's
    """

    def __init__(
        self,
        engine: BatchedCutInEngine,
        time_headway: float | None = None,
        comfort_deceleration: float | None = None,
    ) -> None:
        self.engine = engine
        self.time_headway = IDMVehicle.TIME_WANTED if time_headway is None else time_headway
        self.comfort_deceleration = (
            IDMVehicle.COMFORT_ACC_MIN if comfort_deceleration is None else comfort_deceleration
        )
        self.idle, self.faster, self.slower = (_index(engine, a) for a in ("IDLE", "FASTER", "SLOWER"))

    def acceleration(self) -> np.ndarray:
        """(N,) IDM's acceleration of the model vehicle at each ego, m/s^2."""
        engine = self.engine
        v, road = engine.vehicles, engine.road
        front = front_vehicles(road, v.x, v.y, v.present, v.lane)[:, 0]
        found = front >= 0
        leader = tuple(gather(a, front[:, None])[:, 0] for a in (v.x, v.y, v.heading, v.speed, v.length))
        x, y, heading, speed = v.x[:, 0], v.y[:, 0], v.heading[:, 0], v.speed[:, 0]
        # The model vehicle's lane: its own closest lane (RoadObject.__init__), as the ego's normally is.
        lane = road.closest_lane(x, y, heading)
        ones = np.ones(engine.n)
        params = tuple(
            ones * p
            for p in (
                IDMVehicle.DELTA,
                IDMVehicle.COMFORT_ACC_MAX,
                self.comfort_deceleration,
                self.time_headway,
                IDMVehicle.DISTANCE_WANTED,
            )
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            acceleration = idm_acceleration(
                road, x, y, heading, speed, v.length[:, 0], lane, engine.start_speed, params, (found, *leader)
            )
        return np.clip(acceleration, -IDMVehicle.ACC_MAX, IDMVehicle.ACC_MAX)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        engine = self.engine
        speed = engine.vehicles.speed[:, 0]
        wanted = speed + self.acceleration() * ControlledVehicle.TAU_ACC
        wanted_index, current = engine.speed_to_index(wanted), engine.speed_index
        return np.where(
            wanted_index < current, self.slower, np.where(wanted_index > current, self.faster, self.idle)
        ).astype(np.int64)


def batched_driver(name: str, engine: BatchedCutInEngine, **idm_parameters):
    """The batched reference driver ``name`` ('idm' or 'constant'): observations (N, ...) -> actions (N,).

    :param name: one of :data:`BATCHED_DRIVERS`
    :param engine: the batch it drives
    :param idm_parameters: ``idm``'s time_headway and comfort_deceleration (:class:`BatchedIDMDriver`)
    """
    if name == "idm":
        return BatchedIDMDriver(engine, **idm_parameters)
    if name == "constant":
        return BatchedConstantDriver(engine)
    raise ValueError(f"unknown reference driver {name!r}; valid: {', '.join(BATCHED_DRIVERS)}")
