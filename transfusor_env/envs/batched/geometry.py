"""The cut-in road's lanes as arrays: highway-env's StraightLane geometry for many vehicles at once.

TransfusorCutIn-v0 drives on highway-env's straight road: parallel StraightLanes of one edge.
Each function below is the lane method it names, applied to arrays of positions and lane ids, with
highway-env's operations in its order (``local_coordinates``'s two dot products with one exact
product and one zero, ``get_closest_lane_index``'s L1 distance plus heading and first minimum), so
that it gives highway-env's floats.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import RoadNetwork


@dataclass(frozen=True)
class StraightRoad:
    """The lanes of one straight edge of a road network, indexed by lane id.

    :param edge: the (from, to) nodes of the lanes
    :param start_x: (L,) lane start x
    :param start_y: (L,) lane start y
    :param cos: (L,) lane direction x
    :param sin: (L,) lane direction y
    :param heading: (L,) lane heading (rad)
    :param width: (L,) lane width, m
    :param length: (L,) lane length, m
    :param speed_limit: (L,) speed limit, m/s (inf for None)
    """

    edge: tuple[str, str]
    start_x: np.ndarray
    start_y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    heading: np.ndarray
    width: np.ndarray
    length: np.ndarray
    speed_limit: np.ndarray

    @classmethod
    def from_network(cls, network: RoadNetwork) -> StraightRoad:
        """The road's lanes; ValueError unless it is one edge of axis-aligned StraightLanes."""
        edges = [(a, b) for a, destinations in network.graph.items() for b in destinations]
        if len(edges) != 1:
            raise ValueError(f"the batched engine drives on one straight edge, the road has {edges}")
        edge = edges[0]
        lanes = network.graph[edge[0]][edge[1]]
        for lane in lanes:
            direction = sorted(abs(float(c)) for c in lane.direction)
            if not isinstance(lane, StraightLane) or direction != [0.0, 1.0]:
                raise ValueError("the batched engine needs axis-aligned StraightLanes")

        def column(values) -> np.ndarray:
            return np.array([float(v) for v in values], dtype=float)

        return cls(
            edge=edge,
            start_x=column(lane.start[0] for lane in lanes),
            start_y=column(lane.start[1] for lane in lanes),
            cos=column(lane.direction[0] for lane in lanes),
            sin=column(lane.direction[1] for lane in lanes),
            heading=column(lane.heading for lane in lanes),
            width=column(lane.width for lane in lanes),
            length=column(lane.length for lane in lanes),
            speed_limit=column(np.inf if lane.speed_limit is None else lane.speed_limit for lane in lanes),
        )

    @property
    def lanes(self) -> int:
        return len(self.start_x)

    def local_coordinates(
        self, lane: np.ndarray, x: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(longitudinal, lateral) of positions on lanes (arrays broadcast together)."""
        dx = x - self.start_x[lane]
        dy = y - self.start_y[lane]
        cos, sin = self.cos[lane], self.sin[lane]
        return dx * cos + dy * sin, dx * -sin + dy * cos

    def position(self, lane: np.ndarray, s: np.ndarray, lateral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """StraightLane.position: start + s direction + lateral (-sin, cos)."""
        cos, sin = self.cos[lane], self.sin[lane]
        return (self.start_x[lane] + s * cos) + lateral * -sin, (self.start_y[lane] + s * sin) + lateral * cos

    def closest_lane(self, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """RoadNetwork.get_closest_lane_index's lane id (with the heading term; first minimum, NaN first)."""
        shape = np.shape(x)
        lanes = np.arange(self.lanes).reshape((self.lanes,) + (1,) * len(shape))
        s, r = self.local_coordinates(lanes, x[None], y[None])
        length = self.length.reshape(lanes.shape)
        distance = np.abs(r) + np.maximum(s - length, 0) + np.maximum(0 - s, 0)
        angle = ((heading[None] - self.heading.reshape(lanes.shape) + np.pi) % (2 * np.pi)) - np.pi
        distance = distance + 1.0 * np.abs(angle)
        return np.argmin(distance, axis=0)

    def on_lane(
        self, lane: np.ndarray, s: np.ndarray, lateral: np.ndarray, margin: float = 0.0
    ) -> np.ndarray:
        """AbstractLane.on_lane from lane coordinates."""
        return (
            (np.abs(lateral) <= self.width[lane] / 2 + margin)
            & (s >= -AbstractLane.VEHICLE_LENGTH)
            & (s < self.length[lane] + AbstractLane.VEHICLE_LENGTH)
        )

    def is_reachable_from(self, lane: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """AbstractLane.is_reachable_from."""
        s, lateral = self.local_coordinates(lane, x, y)
        return (
            (np.abs(lateral) <= 2 * self.width[lane])
            & (s >= 0)
            & (s < self.length[lane] + AbstractLane.VEHICLE_LENGTH)
        )
