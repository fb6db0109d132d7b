"""highway-env's collision rule for a batch: the rotated-rectangle check and its crash handling.

``Road.step`` checks every pair (i, j > i) in the road's order with ``handle_collisions``: a
spherical pre-check (the ego's ``RoadObject._is_colliding`` with ``np.linalg.norm``, the traffic's
``TrafficVehicle._is_colliding`` in plain floats), then ``utils.are_polygons_intersecting`` on the
two boxes and their displacements over dt: a pair about to intersect gets half the translation as
an impact each (a later pair overwrites it), an intersecting pair is crashed. Here the pairs that
highway-env's pre-check or a separating axis keeps apart are dropped for the whole batch at once,
with a margin (the accelerated road's own filters), and the rest run the pre-check and the
polygon test as arrays, with highway-env's operations in its order (its floats, bit for bit).
"""

from __future__ import annotations

import numpy as np

from transfusor_env.envs.batched.state import EGO, VehicleArrays
from transfusor_env.envs.road import _PRECHECK_SLACK, _boxes_clearly_apart


def box_polygons(x, y, heading, length, width) -> np.ndarray:
    """(P, 5, 2) RoadObject.polygon of P boxes: the four corners and the first again.

    The rotation is written out as its two products per coordinate, in the order highway-env's
    2x2 matrix product sums them.
    """
    half_length, half_width = length / 2, width / 2
    corner_x = np.stack([-half_length, -half_length, half_length, half_length], axis=-1)
    corner_y = np.stack([-half_width, half_width, half_width, -half_width], axis=-1)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    px = c * corner_x + -s * corner_y + x[:, None]
    py = s * corner_x + c * corner_y + y[:, None]
    polygon = np.stack([px, py], axis=-1)
    return np.concatenate([polygon, polygon[:, :1]], axis=1)


def polygons_intersecting(
    a: np.ndarray, b: np.ndarray, displacement_a: np.ndarray, displacement_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``utils.are_polygons_intersecting`` for P pairs of closed quadrilaterals at once.

    :param a: (P, 5, 2) polygons A (:func:`box_polygons`)
    :param b: (P, 5, 2) polygons B
    :param displacement_a: (P, 2) A's displacement over the step
    :param displacement_b: (P, 2) B's displacement
    :return: intersecting (P,), will intersect (P,), the translation (P, 2), meaningful where will
        intersect: highway-env's loop stops early only where neither holds, so every axis counts
    """
    edges = np.concatenate([a[:, 1:] - a[:, :-1], b[:, 1:] - b[:, :-1]], axis=1)  # (P, 8, 2)
    normal = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
    normal = normal / np.sqrt(normal[..., 0] ** 2 + normal[..., 1] ** 2)[..., None]

    def project(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        along = polygon[:, None, :, 0] * normal[..., None, 0] + polygon[:, None, :, 1] * normal[..., None, 1]
        return along.min(axis=-1), along.max(axis=-1)

    def interval_distance(min_a, max_a, min_b, max_b) -> np.ndarray:
        return np.where(min_a < min_b, min_b - max_a, min_a - max_b)

    (min_a, max_a), (min_b, max_b) = project(a), project(b)
    intersecting = ~(interval_distance(min_a, max_a, min_b, max_b) > 0).any(axis=1)
    relative = displacement_a - displacement_b
    velocity_projection = normal[..., 0] * relative[:, None, 0] + normal[..., 1] * relative[:, None, 1]
    swept_min = np.where(velocity_projection < 0, min_a + velocity_projection, min_a)
    swept_max = np.where(velocity_projection < 0, max_a, max_a + velocity_projection)
    distance = interval_distance(swept_min, swept_max, min_b, max_b)
    will_intersect = ~(distance > 0).any(axis=1)
    closest = np.argmin(np.abs(distance), axis=1)  # the first of equals, as the loop's strict "<"
    pair = np.arange(len(a))
    axis = normal[pair, closest]
    centres = a[:, :-1].mean(axis=1) - b[:, :-1].mean(axis=1)
    toward = (centres[:, 0] * axis[:, 0] + centres[:, 1] * axis[:, 1]) > 0
    translation = np.abs(distance[pair, closest])[:, None] * np.where(toward[:, None], axis, -axis)
    return intersecting, will_intersect, translation


def candidate_pairs(
    vehicles: VehicleArrays, dt: float, checks: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, i, j) of the pairs, j > i, that highway-env's check may find colliding, in its order.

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
        return rows, first, second
    state = np.stack([v.x, v.y, v.diagonal, v.speed, v.heading, v.length, v.width], axis=-1).reshape(n * m, 7)
    keep = ~_boxes_clearly_apart(state, rows * m + first, rows * m + second, dt)
    return rows[keep], first[keep], second[keep]


def handle_collisions(vehicles: VehicleArrays, dt: float, checks: np.ndarray | None = None) -> None:
    """Road.step's collision loop for every episode (after every vehicle has moved); ``checks``: see
    :func:`candidate_pairs`."""
    rows, first, second = candidate_pairs(vehicles, dt, checks)
    if not len(rows):
        return
    v = vehicles
    # The pre-check of the first vehicle's class: the ego's np.linalg.norm (the square root of the
    # sum of squares), the traffic's squares against the squared reach.
    dx, dy = v.x[rows, second] - v.x[rows, first], v.y[rows, second] - v.y[rows, first]
    reach = (v.diagonal[rows, first] + v.diagonal[rows, second]) / 2 + v.speed[rows, first] * dt
    ego = v.kind[rows, first] == EGO
    near = np.where(ego, np.sqrt(dx * dx + dy * dy) <= reach, dx * dx + dy * dy <= reach * reach)
    rows, first, second = rows[near], first[near], second[near]
    if not len(rows):
        return

    def boxes(column: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        heading, speed = v.heading[rows, column], v.speed[rows, column]
        polygon = box_polygons(v.x[rows, column], v.y[rows, column], heading, v.length[rows, column],
                               v.width[rows, column])  # fmt: skip
        return polygon, speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1) * dt

    (polygon_a, moved_a), (polygon_b, moved_b) = boxes(first), boxes(second)
    intersecting, will_intersect, translation = polygons_intersecting(polygon_a, polygon_b, moved_a, moved_b)
    # In the pairs' order: a later pair's impact overwrites an earlier one's.
    for k in np.flatnonzero(will_intersect).tolist():
        row, i, j = rows[k], first[k], second[k]
        v.has_impact[row, i] = v.has_impact[row, j] = True
        v.impact_x[row, i], v.impact_y[row, i] = translation[k] / 2
        v.impact_x[row, j], v.impact_y[row, j] = -translation[k] / 2
    v.crashed[rows[intersecting], first[intersecting]] = True
    v.crashed[rows[intersecting], second[intersecting]] = True
