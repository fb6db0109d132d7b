"""The accelerated core's road: highway-env's ``Road`` with a per-step lane index and batched collisions.

Results are those of highway-env, bit for bit; only the work is organised differently:

- ``AxisStraightLane``: a ``StraightLane`` along a coordinate axis (highway-env's straight
  roads), whose lane coordinates are plain float arithmetic. With a direction of (+-1, 0) or
  (0, +-1) one of the two products in highway-env's ``np.dot`` is zero and the other is exact, so
  both give the same floats.
- ``LaneIndexedRoad.act``: while the vehicles decide (positions do not move during ``act``), every
  vehicle's coordinates on every lane are computed once, the vehicles on each lane (highway-env's
  ``on_lane(margin=1)``) are sorted by their longitudinal coordinate, and ``neighbour_vehicles``
  is a bisection instead of a scan of every vehicle. Ties resolve as in highway-env's scan.
  Outside ``act`` (or with ``neighbour_vehicles_connected_lanes``) it is highway-env's scan.
- ``LaneIndexedRoad.step``: the pairs that highway-env's spherical pre-check would reject, and
  those whose boxes a separating axis keeps apart even after this step's motion, are rejected all
  at once with numpy, with a margin, and ``handle_collisions`` runs, in highway-env's order, on
  the rest only.
"""

from __future__ import annotations

from bisect import bisect_left

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from transfusor_env.envs.idm import FastIDMVehicle

# Collision methods whose first step is highway-env's spherical pre-check (or a stricter one):
# pairs beyond reach may be skipped without calling them. A vehicle class with another
# `_is_colliding` makes the road check every pair, as highway-env does.
SPHERICAL_PRECHECKS: set = {RoadObject._is_colliding}

# Relative slack on the batched pre-check: numpy's vectorised distance may differ from
# highway-env's np.linalg.norm in the last bit, so only pairs clearly beyond reach are skipped.
_PRECHECK_SLACK = 1e-6
# m: boxes are skipped only when separated by more than this beyond their relative motion, far
# above the rounding of highway-env's polygon corners and projections.
_SEPARATION_MARGIN = 1e-6


class AxisStraightLane(StraightLane):
    """A straight lane along a coordinate axis, with highway-env's coordinates in plain floats."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if not is_axis_aligned(self):
            raise ValueError(f"AxisStraightLane needs a direction along an axis, got {self.direction}")
        self._start = (float(self.start[0]), float(self.start[1]))
        self._dir = (float(self.direction[0]), float(self.direction[1]))
        self._heading = float(self.heading)

    @classmethod
    def from_lane(cls, lane: StraightLane) -> AxisStraightLane:
        """The same lane (geometry, lines, limits) as this class."""
        return cls(
            lane.start,
            lane.end,
            width=lane.width,
            line_types=lane.line_types,
            forbidden=lane.forbidden,
            speed_limit=lane.speed_limit,
            priority=lane.priority,
        )

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        dx = float(position[0]) - self._start[0]
        dy = float(position[1]) - self._start[1]
        cos, sin = self._dir
        # (cos, sin) . d and (-sin, cos) . d with one exact product and one zero, as np.dot.
        return dx * cos + dy * sin, dx * -sin + dy * cos


def is_axis_aligned(lane: AbstractLane) -> bool:
    """Whether ``lane`` is a StraightLane whose direction is exactly (+-1, 0) or (0, +-1)."""
    if type(lane) not in (StraightLane, AxisStraightLane):
        return False
    return sorted(abs(float(c)) for c in lane.direction) == [0.0, 1.0]


class AxisRoadNetwork(RoadNetwork):
    """highway-env's RoadNetwork whose closest-lane search (every vehicle, every step) is inlined
    for AxisStraightLanes, with highway-env's arithmetic and its first-minimum (NaN-first) rule."""

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        best_index, best = None, None
        for _from, destinations in self.graph.items():
            for _to, lanes in destinations.items():
                for _id, lane in enumerate(lanes):
                    if type(lane) is AxisStraightLane:
                        s, r = lane.local_coordinates(position)
                        distance = abs(r) + max(s - lane.length, 0) + max(0 - s, 0)
                        if heading is not None:
                            # AbstractLane.local_angle: wrap_to_pi(heading - lane heading), in
                            # Python floats (the same IEEE operations, % included, as numpy's).
                            angle = ((float(heading) - lane._heading + np.pi) % (2 * np.pi)) - np.pi
                            distance = distance + 1.0 * abs(angle)
                    else:
                        distance = lane.distance_with_heading(position, heading)
                    if distance != distance:  # np.argmin returns the first NaN
                        return _from, _to, _id
                    if best is None or distance < best:
                        best_index, best = (_from, _to, _id), distance
        return best_index


def accelerate_network(network: RoadNetwork) -> AxisRoadNetwork:
    """The same network as an AxisRoadNetwork, its axis-aligned StraightLanes as AxisStraightLanes."""
    accelerated = AxisRoadNetwork()
    accelerated.reversed_lane_indices = set(network.reversed_lane_indices)
    for _from, destinations in network.graph.items():
        for _to, lanes in destinations.items():
            for lane in lanes:
                if type(lane) is StraightLane and is_axis_aligned(lane):
                    lane = AxisStraightLane.from_lane(lane)
                accelerated.add_lane(_from, _to, lane)
    return accelerated


class _LaneBucket:
    """The objects on one lane (on_lane with a 1 m margin), sorted by longitudinal coordinate."""

    __slots__ = ("keys", "objects")

    def __init__(self, keys: list[float], objects: list) -> None:
        self.keys, self.objects = keys, objects

    def neighbours(self, vehicle, s: float) -> tuple[RoadObject | None, RoadObject | None]:
        """highway-env's front (s_v >= s, nearest, the last in list order on a tie) and rear
        (s_v < s, nearest, the first in list order on a tie), never ``vehicle`` itself."""
        keys, objects = self.keys, self.objects
        start = bisect_left(keys, s)
        front = None
        i = start
        while i < len(keys):
            # Entries with equal keys are in list order: the run's last one wins.
            end = i
            while end + 1 < len(keys) and keys[end + 1] == keys[i]:
                end += 1
            for j in range(end, i - 1, -1):
                if objects[j] is not vehicle:
                    front = objects[j]
                    break
            if front is not None:
                break
            i = end + 1
        rear = None
        i = start - 1
        while i >= 0:
            first = i
            while first > 0 and keys[first - 1] == keys[i]:
                first -= 1
            for j in range(first, i + 1):
                if objects[j] is not vehicle:
                    rear = objects[j]
                    break
            if rear is not None:
                break
            i = first - 1
        return front, rear


class LaneIndexedRoad(Road):
    """highway-env's Road with lane-indexed neighbours during ``act`` and batched collision pre-checks.

    Same constructor and results as ``Road``; see the module docstring for what is done faster.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._buckets: dict[LaneIndex, _LaneBucket] | None = None

    @classmethod
    def from_road(cls, road: Road) -> LaneIndexedRoad:
        """The same road (network with axis-aligned lanes accelerated, vehicles, objects, generator)."""
        return cls(
            network=accelerate_network(road.network),
            vehicles=road.vehicles,
            road_objects=road.objects,
            np_random=road.np_random,
            record_history=road.record_history,
            neighbour_vehicles_connected_lanes=road.neighbour_vehicles_connected_lanes,
        )

    def act(self) -> None:
        # Positions and lanes do not change while vehicles decide: one index serves every query.
        self._buckets = self._index_lanes()
        try:
            super().act()
        finally:
            self._buckets = None

    def _index_lanes(self) -> dict[LaneIndex, _LaneBucket]:
        others = [o for o in self.vehicles + self.objects if not isinstance(o, Landmark)]
        if not others:
            return {}
        positions = np.array([o.position for o in others], dtype=float)
        buckets = {}
        for lane_index, lane in self.network.lanes_dict().items():
            s, lateral = lane_coordinates(lane, positions)
            if type(lane).on_lane is not AbstractLane.on_lane:
                on_lane = np.array(
                    [lane.on_lane(p, a, b, margin=1) for p, a, b in zip(positions, s, lateral, strict=True)],
                    dtype=bool,
                )
            else:
                # AbstractLane.on_lane(margin=1), for every object at once.
                if isinstance(lane, StraightLane) and type(lane).width_at is StraightLane.width_at:
                    half_width = lane.width / 2
                else:
                    half_width = np.array([lane.width_at(float(v)) for v in s]) / 2
                on_lane = (
                    (np.abs(lateral) <= half_width + 1)
                    & (s >= -lane.VEHICLE_LENGTH)
                    & (s < lane.length + lane.VEHICLE_LENGTH)
                )
            rows = np.flatnonzero(on_lane)
            order = rows[np.argsort(s[rows], kind="stable")]
            buckets[lane_index] = _LaneBucket(s[order].tolist(), [others[i] for i in order])
        return buckets

    def neighbour_vehicles(
        self, vehicle: RoadObject, lane_index: LaneIndex = None
    ) -> tuple[RoadObject | None, RoadObject | None]:
        buckets = self._buckets
        if buckets is None or self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        bucket = buckets.get(lane_index)
        if bucket is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        s = self.network.get_lane(lane_index).local_coordinates(vehicle.position)[0]
        if s != s:  # NaN: highway-env's comparisons all fail
            return None, None
        return bucket.neighbours(vehicle, s)

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        colliders = self.vehicles + self.objects
        classes = set(map(type, colliders))
        if not all(
            cls._is_colliding in SPHERICAL_PRECHECKS and cls.handle_collisions is RoadObject.handle_collisions
            for cls in classes
        ):
            self._handle_collisions_one_by_one(dt)
            return
        boxes = all(_has_plain_box(cls) for cls in classes)
        for i, j in self._pairs_within_reach(colliders, dt, boxes):
            colliders[i].handle_collisions(colliders[j], dt)

    def _handle_collisions_one_by_one(self, dt: float) -> None:
        for i, vehicle in enumerate(self.vehicles):
            for other in self.vehicles[i + 1 :]:
                vehicle.handle_collisions(other, dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def _pairs_within_reach(self, colliders: list, dt: float, boxes: bool) -> list[tuple[int, int]]:
        """The (vehicle, other) pairs of highway-env's collision loop, in its order, that may pass
        its pre-check (both collidable, one checking collisions, within reach) and, if ``boxes``
        (highway-env's polygons and velocities), are not kept apart by a separating axis."""
        n_vehicles = len(self.vehicles)
        if n_vehicles == 0:
            return []
        state = np.array(
            [
                (*o.position, o.diagonal, o.speed, o.heading, o.LENGTH, o.WIDTH)
                + (o.check_collisions, o.collidable)
                for o in colliders
            ],
            dtype=float,
        )
        position, diagonal, speed = state[:, :2], state[:, 2], state[:, 3]
        checks, collidable = state[:, 7] != 0, state[:, 8] != 0
        delta = position[None, :, :] - position[:n_vehicles, None, :]
        distance = np.sqrt(delta[..., 0] ** 2 + delta[..., 1] ** 2)
        reach = (diagonal[:n_vehicles, None] + diagonal[None, :]) / 2 + np.abs(speed[:n_vehicles, None]) * dt
        candidate = (
            (distance <= reach * (1 + _PRECHECK_SLACK) + _PRECHECK_SLACK)
            & (checks[:n_vehicles, None] | checks[None, :])
            & collidable[:n_vehicles, None]
            & collidable[None, :]
        )
        # highway-env's loop: vehicle i against later vehicles, then against every object.
        index = np.arange(len(colliders))
        candidate &= (index[None, :] > index[:n_vehicles, None]) | (index[None, :] >= n_vehicles)
        rows, cols = np.nonzero(candidate)
        if boxes and len(rows):
            keep = ~_boxes_clearly_apart(state, rows, cols, dt)
            rows, cols = rows[keep], cols[keep]
        return list(zip(rows.tolist(), cols.tolist(), strict=True))


def _has_plain_box(cls: type) -> bool:
    """Whether highway-env's polygon and velocity (speed along the heading) describe ``cls``'s objects."""
    return (
        cls.polygon is RoadObject.polygon
        and cls.velocity in (RoadObject.velocity, Vehicle.velocity)
        and cls.direction in (RoadObject.direction, FastIDMVehicle.direction)
    )


def _boxes_clearly_apart(state: np.ndarray, rows: np.ndarray, cols: np.ndarray, dt: float) -> np.ndarray:
    """For each pair, whether one of the boxes' axes separates them by more than their relative
    displacement over ``dt`` (plus a margin): highway-env's separating-axis test would then find
    them neither intersecting nor about to, and its collision handler would do nothing.

    :param state: per object: x, y, diagonal, speed, heading, length, width, ...
    """
    position, speed, heading = state[:, :2], state[:, 3], state[:, 4]
    half_length, half_width = state[:, 5] / 2, state[:, 6] / 2
    cos, sin = np.cos(heading), np.sin(heading)
    velocity = speed[:, None] * np.stack([cos, sin], axis=1)
    centre = position[cols] - position[rows]
    displacement = (velocity[rows] - velocity[cols]) * dt
    apart = np.zeros(len(rows), dtype=bool)
    for owner in (rows, cols):
        for axis in (np.stack([cos[owner], sin[owner]], 1), np.stack([-sin[owner], cos[owner]], 1)):
            radius = 0.0
            for box in (rows, cols):
                along = np.abs(cos[box] * axis[:, 0] + sin[box] * axis[:, 1])
                across = np.abs(-sin[box] * axis[:, 0] + cos[box] * axis[:, 1])
                radius = radius + half_length[box] * along + half_width[box] * across
            gap = np.abs(np.sum(centre * axis, axis=1)) - radius
            motion = np.abs(np.sum(displacement * axis, axis=1))
            apart |= gap > motion + _SEPARATION_MARGIN
    return apart


def lane_coordinates(lane: AbstractLane, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(longitudinal, lateral) coordinates on ``lane`` of (n, 2) world positions, as highway-env's
    ``lane.local_coordinates`` gives them one by one (vectorised where that is exact)."""
    if is_axis_aligned(lane):
        dx = positions[:, 0] - float(lane.start[0])
        dy = positions[:, 1] - float(lane.start[1])
        cos, sin = float(lane.direction[0]), float(lane.direction[1])
        return dx * cos + dy * sin, dx * -sin + dy * cos
    coordinates = np.array([lane.local_coordinates(p) for p in positions], dtype=float).reshape(-1, 2)
    return coordinates[:, 0], coordinates[:, 1]
