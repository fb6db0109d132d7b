"""highway-env's collision rule for a batch: the rotated-rectangle check and its crash handling.

``Road.step`` checks every pair (i, j > i) in the road's order with ``handle_collisions``: a
spherical pre-check (the ego's ``RoadObject._is_colliding`` with ``np.linalg.norm``, the traffic's
``TrafficVehicle._is_colliding`` in plain floats), then ``utils.are_polygons_intersecting`` on the
two boxes and their displacements over dt: a pair about to intersect gets half the translation as
an impact each (a later pair overwrites it), an intersecting pair is crashed. Here the pairs that
highway-env's pre-check or a separating axis keeps apart are dropped for the whole batch at once,
with a margin (the accelerated road's own filters), and the rest, rare, run highway-env's code.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env import utils
from highway_env.vehicle.objects import RoadObject

from transfusor_env.envs.batched.state import EGO, VehicleArrays
from transfusor_env.envs.road import _PRECHECK_SLACK, _boxes_clearly_apart


class _Box:
    """The state highway-env's RoadObject.polygon and velocity read, for one vehicle."""

    polygon = RoadObject.polygon

    def __init__(self, vehicles: VehicleArrays, row: int, column: int) -> None:
        self.position = np.array([vehicles.x[row, column], vehicles.y[row, column]])
        self.heading = float(vehicles.heading[row, column])
        self.speed = float(vehicles.speed[row, column])
        self.LENGTH = float(vehicles.length[row, column])
        self.WIDTH = float(vehicles.width[row, column])
        self.diagonal = float(vehicles.diagonal[row, column])
        self.kind = int(vehicles.kind[row, column])

    @property
    def velocity(self) -> np.ndarray:
        return self.speed * np.array([math.cos(self.heading), math.sin(self.heading)])


def _is_colliding(a: _Box, b: _Box, dt: float) -> tuple[bool, bool, np.ndarray | None]:
    """``a._is_colliding(b, dt)`` for a's class."""
    if a.kind == EGO:
        if np.linalg.norm(b.position - a.position) > (a.diagonal + b.diagonal) / 2 + a.speed * dt:
            return False, False, None
    else:
        dx = b.position[0] - a.position[0]
        dy = b.position[1] - a.position[1]
        reach = (a.diagonal + b.diagonal) / 2 + a.speed * dt
        if dx * dx + dy * dy > reach * reach:
            return False, False, None
    return utils.are_polygons_intersecting(a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt)


def candidate_pairs(
    vehicles: VehicleArrays, dt: float, checks: np.ndarray | None = None
) -> list[tuple[int, int, int]]:
    """(row, i, j) pairs, j > i, that highway-env's check may find colliding, in its order.

    :param checks: (N, M) the vehicles' ``check_collisions`` (a pair is checked where either is
        set, as in RoadObject.handle_collisions); None: every vehicle checks
    """
    v = vehicles
    n, m = v.x.shape
    dx = v.x[:, None, :] - v.x[:, :, None]
    dy = v.y[:, None, :] - v.y[:, :, None]
    distance = np.sqrt(dx**2 + dy**2)
    reach = (v.diagonal[:, :, None] + v.diagonal[:, None, :]) / 2 + np.abs(v.speed[:, :, None]) * dt
    later = np.triu(np.ones((m, m), dtype=bool), 1)
    candidate = (
        (distance <= reach * (1 + _PRECHECK_SLACK) + _PRECHECK_SLACK)
        & later[None]
        & v.present[:, :, None]
        & v.present[:, None, :]
    )
    if checks is not None:
        candidate &= checks[:, :, None] | checks[:, None, :]
    rows, first, second = np.nonzero(candidate)
    if not len(rows):
        return []
    state = np.stack([v.x, v.y, v.diagonal, v.speed, v.heading, v.length, v.width], axis=-1).reshape(n * m, 7)
    keep = ~_boxes_clearly_apart(state, rows * m + first, rows * m + second, dt)
    return list(zip(rows[keep].tolist(), first[keep].tolist(), second[keep].tolist(), strict=True))


def handle_collisions(vehicles: VehicleArrays, dt: float, checks: np.ndarray | None = None) -> None:
    """Road.step's collision loop for every episode (after every vehicle has moved); ``checks``: see
    :func:`candidate_pairs`."""
    for row, i, j in candidate_pairs(vehicles, dt, checks):
        a, b = _Box(vehicles, row, i), _Box(vehicles, row, j)
        intersecting, will_intersect, transition = _is_colliding(a, b, dt)
        if will_intersect:
            vehicles.has_impact[row, i] = vehicles.has_impact[row, j] = True
            vehicles.impact_x[row, i], vehicles.impact_y[row, i] = transition / 2
            vehicles.impact_x[row, j], vehicles.impact_y[row, j] = -transition / 2
        if intersecting:
            vehicles.crashed[row, i] = vehicles.crashed[row, j] = True
