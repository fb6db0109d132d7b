"""highway-env's Kinematics observation for a batch, as NumpyKinematicObservation computes it.

The ego's row, then up to ``vehicles_count - 1`` vehicles closer than the perception distance
(and not more than two ego lengths behind unless ``see_behind``), sorted by the absolute distance
along the ego's lane (a stable sort: ties in the road's order), relative to the ego unless
``absolute``; normalised with the observation's feature ranges (set from the road on the first
observation, as highway-env does), clipped, zero-padded, float32. Covered: the features presence,
x, y, vx, vy, heading, cos_h, sin_h and ``order="sorted"``; other configs raise ValueError.
"""

from __future__ import annotations

import numpy as np

from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.state import VehicleArrays
from transfusor_env.envs.observation import (
    _DISTANCE_SLACK,
    _RELATIVE,
    _VECTOR_FEATURES,
    NumpyKinematicObservation,
)


class BatchedKinematics:
    """The observation of every episode of a batch.

    :param observation: the per-episode env's observation type (its config and feature ranges)
    :param perception_distance: the env's PERCEPTION_DISTANCE
    """

    def __init__(self, observation: NumpyKinematicObservation, perception_distance: float) -> None:
        if not set(observation.features) <= set(_VECTOR_FEATURES) or observation.order != "sorted":
            raise ValueError(
                f"the batched observation covers the features {_VECTOR_FEATURES} in sorted order, "
                f"got {observation.features} ({observation.order})"
            )
        if not observation.features_range and observation.normalize:
            raise ValueError("observe once with the per-episode env first: its feature ranges are set lazily")
        self.features = list(observation.features)
        self.vehicles_count = observation.vehicles_count
        self.absolute = observation.absolute
        self.normalize = observation.normalize
        self.clip = observation.clip
        self.see_behind = observation.see_behind
        self.features_range = {k: tuple(v) for k, v in (observation.features_range or {}).items()}
        self.perception_distance = perception_distance
        self.shape = (self.vehicles_count, len(self.features))

    def _columns(self, vehicles: VehicleArrays, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """(..., features) of vehicles (rows, columns) as Vehicle.to_dict gives them."""
        heading = vehicles.heading[rows, columns]
        speed = vehicles.speed[rows, columns]
        cos, sin = np.cos(heading), np.sin(heading)
        values = {
            "presence": np.ones_like(heading),
            "x": vehicles.x[rows, columns],
            "y": vehicles.y[rows, columns],
            "vx": speed * cos,
            "vy": speed * sin,
            "heading": heading,
            "cos_h": cos,
            "sin_h": sin,
        }
        return np.stack([values[f] for f in self.features], axis=-1)

    def observe(
        self, road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray | None = None
    ) -> np.ndarray:
        """(len(rows), vehicles_count, features) float32 observations (all rows by default)."""
        v = vehicles
        rows = np.arange(v.x.shape[0]) if rows is None else rows
        n, m = len(rows), v.x.shape[1]
        ego_x, ego_y = v.x[rows, :1], v.y[rows, :1]
        dx, dy = v.x[rows] - ego_x, v.y[rows] - ego_y
        distance = np.sqrt(dx**2 + dy**2)
        limit = self.perception_distance
        near_limit = np.abs(distance - limit) <= _DISTANCE_SLACK * limit
        for r, c in zip(*np.nonzero(near_limit), strict=True):
            distance[r, c] = np.linalg.norm(np.array([dx[r, c], dy[r, c]]))
        keep = (distance < limit) & v.present[rows]
        keep[:, 0] = False
        lane = v.lane[rows, :1]
        ego_s, _ = road.local_coordinates(lane, ego_x, ego_y)
        s, _ = road.local_coordinates(np.broadcast_to(lane, (n, m)), v.x[rows], v.y[rows])
        lane_distance = s - ego_s
        if not self.see_behind:
            keep &= lane_distance > -2 * v.length[rows, :1]
        key = np.where(keep, np.abs(lane_distance), np.inf)
        order = np.argsort(key, axis=1, kind="stable")[:, : self.vehicles_count - 1]
        chosen = np.take_along_axis(keep, order, axis=1)
        row_index = rows[:, None]
        table = np.zeros((n, self.vehicles_count, len(self.features)))
        table[:, 0] = self._columns(v, rows, np.zeros(n, dtype=np.int64))
        others = self._columns(v, np.broadcast_to(row_index, order.shape), order)
        if not self.absolute:
            for feature in _RELATIVE:
                if feature in self.features:
                    k = self.features.index(feature)
                    others[..., k] = others[..., k] - table[:, :1, k]
        table[:, 1:] = others
        if self.normalize:
            for feature, (low, high) in self.features_range.items():
                if feature in self.features:
                    k = self.features.index(feature)
                    table[..., k] = -1 + (table[..., k] - low) * (1 - -1) / (high - low)
                    if self.clip:
                        table[..., k] = np.clip(table[..., k], -1, 1)
        table[:, 1:][~chosen] = 0.0
        return table.astype(np.float32)
