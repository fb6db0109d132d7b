"""highway-env's Kinematics observation computed with numpy instead of a pandas DataFrame.

Same features, ordering (``sorted``/``shuffled``), absolute or relative coordinates,
normalisation, clipping, ``see_behind``, ``vehicles_count`` and padding as
``highway_env.envs.common.observation.KinematicObservation``, with the same float64 arithmetic
(so the same float32 result). Scenes it does not cover the same way (obstacles to observe, a
vehicle class with its own ``to_dict``/``velocity``, an unknown feature) are handed to highway-env's
implementation.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from highway_env.envs.common.observation import KinematicObservation, observation_factory
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from transfusor_env.envs.idm import FastIDMVehicle
from transfusor_env.envs.road import lane_coordinates

# Features highway-env's Vehicle.to_dict gives; those below are computed per vehicle through it.
_VECTOR_FEATURES = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h")
_PER_VEHICLE_FEATURES = ("cos_d", "sin_d", "long_off", "lat_off", "ang_off")
_RELATIVE = ("x", "y", "vx", "vy")
# Relative band around the perception distance inside which the distance is recomputed with
# highway-env's np.linalg.norm (the vectorised one may differ in the last bit).
_DISTANCE_SLACK = 1e-9


def fast_observation(env, config: dict):
    """The accelerated observation for a Kinematics config, highway-env's for any other type."""
    if config.get("type") == "Kinematics":
        return NumpyKinematicObservation(env, **config)
    return observation_factory(env, config)


def _is_plain_vehicle(obj) -> bool:
    cls = type(obj)
    return (
        isinstance(obj, Vehicle)
        and cls.to_dict is Vehicle.to_dict
        and cls.velocity is Vehicle.velocity
        and cls.direction in (RoadObject.direction, FastIDMVehicle.direction)
    )


class NumpyKinematicObservation(KinematicObservation):
    """highway-env's ``KinematicObservation`` (same arguments and results), computed with numpy."""

    def observe(self) -> np.ndarray:
        road = self.env.road
        ego = self.observer_vehicle
        if (
            not road
            or ego is None
            or ego.lane is None
            or (road.objects and self.include_obstacles)
            or not set(self.features) <= set(_VECTOR_FEATURES + _PER_VEHICLE_FEATURES)
            or not all(_is_plain_vehicle(v) for v in road.vehicles)
            or not _is_plain_vehicle(ego)
        ):
            return super().observe()
        others = [v for v in road.vehicles if v is not ego]
        rows = self._features(ego, [ego], origin=None, observe_intentions=True)
        chosen = self._close_vehicles(ego, others)
        if chosen:
            origin = ego if not self.absolute else None
            rows = np.concatenate(
                [rows, self._features(ego, chosen, origin, self.observe_intentions)], axis=0
            )
        if self.normalize:
            rows = self._normalize(rows)
        obs = np.zeros((self.vehicles_count, len(self.features)))
        count = min(len(rows), self.vehicles_count)
        obs[:count] = rows[:count]
        if self.order == "shuffled":
            self.env.np_random.shuffle(obs[1:])
        return obs.astype(self.space().dtype)

    def _close_vehicles(self, ego: Vehicle, others: list[Vehicle]) -> list[Vehicle]:
        """highway-env's ``road.close_objects_to`` for vehicles, in its order."""
        count = self.vehicles_count - 1
        if not others or count <= 0:
            return []
        positions = np.array([v.position for v in others], dtype=float)
        delta = positions - ego.position
        distance = np.sqrt(delta[:, 0] ** 2 + delta[:, 1] ** 2)
        limit = self.env.PERCEPTION_DISTANCE
        for i in np.flatnonzero(np.abs(distance - limit) <= _DISTANCE_SLACK * limit):
            distance[i] = np.linalg.norm(others[i].position - ego.position)
        keep = distance < limit
        ego_s = ego.lane.local_coordinates(ego.position)[0]
        lane_distance = lane_coordinates(ego.lane, positions)[0] - ego_s
        if not self.see_behind:
            keep &= lane_distance > -2 * ego.LENGTH
        chosen = np.flatnonzero(keep)
        if self.order == "sorted":
            chosen = chosen[np.argsort(np.abs(lane_distance[chosen]), kind="stable")]
        return [others[i] for i in chosen[:count]]

    def _features(
        self, ego: Vehicle, vehicles: list[Vehicle], origin: Vehicle | None, observe_intentions: bool
    ) -> np.ndarray:
        """(len(vehicles), features) as Vehicle.to_dict(origin, observe_intentions) gives them."""
        position = np.array([v.position for v in vehicles], dtype=float)
        heading = np.array([v.heading for v in vehicles], dtype=float)
        speed = np.array([v.speed for v in vehicles], dtype=float)
        cos_h, sin_h = np.cos(heading), np.sin(heading)
        columns = {
            "presence": np.ones(len(vehicles)),
            "x": position[:, 0],
            "y": position[:, 1],
            "vx": speed * cos_h,
            "vy": speed * sin_h,
            "heading": heading,
            "cos_h": cos_h,
            "sin_h": sin_h,
        }
        wanted = [f for f in self.features if f in _PER_VEHICLE_FEATURES]
        if wanted:
            records = [v.to_dict(observe_intentions=observe_intentions) for v in vehicles]
            columns.update({f: np.array([r[f] for r in records], dtype=float) for f in wanted})
        if origin is not None:
            origin_row = self._features(ego, [origin], None, True)[0]
            for key in _RELATIVE:
                if key in self.features:
                    columns[key] = columns[key] - origin_row[self.features.index(key)]
        return np.stack([columns[f] for f in self.features], axis=1)

    def _normalize(self, rows: np.ndarray) -> np.ndarray:
        if not self.features_range:
            # highway-env sets its default ranges lazily from the observer's road: let it.
            self.normalize_obs(pd.DataFrame())
        rows = rows.copy()
        for feature, (low, high) in self.features_range.items():
            if feature in self.features:
                k = self.features.index(feature)
                # utils.lmap's operations, in its order.
                rows[:, k] = -1 + (rows[:, k] - low) * (1 - -1) / (high - low)
                if self.clip:
                    rows[:, k] = np.clip(rows[:, k], -1, 1)
        return rows
