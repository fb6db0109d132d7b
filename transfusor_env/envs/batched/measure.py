"""The cut-in's measures for a batch: planner.time_to_collision_and_gap and CutInPlanner.measure_cut_in.

The same 2D box time-to-collision in the ego's lane frame (:func:`box_time_to_collision`, one
episode at a time there), and the same updates of the minimum TTC and gap, the time below the TTC
threshold, the peak deceleration and the collision's attribution, each simulation step.
"""

from __future__ import annotations

import numpy as np

from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.state import EventArrays, VehicleArrays
from transfusor_env.envs.cut_in import TTC_THRESHOLD


def box_time_to_collision_array(
    dx: np.ndarray, dy: np.ndarray, vx: np.ndarray, vy: np.ndarray, hx: np.ndarray, hy: np.ndarray
) -> np.ndarray:
    """planner.box_time_to_collision elementwise (its branches as masks)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        still = np.abs(vx) < 1e-9
        a, b = (-hx - dx) / vx, (hx - dx) / vx
        x_enter = np.where(still, 0.0, np.minimum(a, b))
        x_leave = np.where(still, np.inf, np.maximum(a, b))
        never = still & (np.abs(dx) >= hx)
        inside = np.abs(dy) < hy
        closing = dy * vy < 0
        y_enter = np.where(inside, 0.0, (np.abs(dy) - hy) / np.abs(vy))
        never |= ~inside & ~closing
        start = np.maximum(np.maximum(0.0, x_enter), y_enter)
        return np.where(~never & (start < x_leave), start, np.inf)


def time_to_collision_and_gap(
    road: StraightRoad, vehicles: VehicleArrays, rows: np.ndarray, ego: np.ndarray, other: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """planner.time_to_collision_and_gap(ego, other) per row; the gap is NaN where the other is behind."""
    v = vehicles
    lane = v.lane[rows, ego]
    ego_s, ego_lat = road.local_coordinates(lane, v.x[rows, ego], v.y[rows, ego])
    s, lat = road.local_coordinates(lane, v.x[rows, other], v.y[rows, other])
    heading = road.heading[lane]
    other_speed, ego_speed = v.speed[rows, other], v.speed[rows, ego]
    other_heading, ego_heading = v.heading[rows, other] - heading, v.heading[rows, ego] - heading
    vx = other_speed * np.cos(other_heading) - ego_speed * np.cos(ego_heading)
    vy = other_speed * np.sin(other_heading) - ego_speed * np.sin(ego_heading)
    half_length = (v.length[rows, other] + v.length[rows, ego]) / 2
    half_width = (v.width[rows, other] + v.width[rows, ego]) / 2
    ttc = box_time_to_collision_array(s - ego_s, lat - ego_lat, vx, vy, half_length, half_width)
    gap = np.where(s > ego_s, s - ego_s - half_length, np.nan)
    return ttc, gap


def resolve_collision(
    event: EventArrays, rows: np.ndarray, ego_crashed: np.ndarray, cutter_crashed: np.ndarray
):
    """CutInPlanner.resolve_collision for ``rows``; the rows whose ego has crashed."""
    crashed = ego_crashed
    first = crashed & ~(event.collided_with_cutter[rows] | event.collided_with_other[rows])
    hit = rows[first]
    with_cutter = cutter_crashed[first]
    event.collided_with_cutter[hit] = with_cutter
    event.collided_with_other[hit] = ~with_cutter
    event.crashed[hit] = with_cutter
    zeroed = hit[with_cutter]
    event.min_ttc[zeroed] = event.min_gap[zeroed] = 0.0
    return crashed


def measure_cut_in(
    road: StraightRoad,
    vehicles: VehicleArrays,
    event: EventArrays,
    rows: np.ndarray,
    cutter: np.ndarray,
    dt: float,
) -> None:
    """CutInPlanner.measure_cut_in for ``rows`` (the ego is column 0, the cutter ``cutter[rows]``)."""
    ego = np.zeros(len(rows), dtype=np.int64)
    event.elapsed[rows] += dt
    done = rows[event.finished[rows] & np.isnan(event.completed_at[rows])]
    event.completed_at[done] = event.elapsed[done]
    crashed = resolve_collision(event, rows, vehicles.crashed[rows, 0], vehicles.crashed[rows, cutter])
    rows, cutter, ego = rows[~crashed], cutter[~crashed], ego[~crashed]
    ttc, gap = time_to_collision_and_gap(road, vehicles, rows, ego, cutter)
    event.min_ttc[rows] = np.fmin(event.min_ttc[rows], ttc)
    has_gap = ~np.isnan(gap)
    event.min_gap[rows[has_gap]] = np.fmin(event.min_gap[rows[has_gap]], gap[has_gap])
    event.time_ttc_below[rows[ttc < TTC_THRESHOLD]] += dt
    speed = vehicles.speed[rows, 0]
    previous = event.previous_ego_speed[rows]
    known = ~np.isnan(previous)
    event.peak_deceleration[rows[known]] = np.fmax(
        event.peak_deceleration[rows[known]], (previous[known] - speed[known]) / dt
    )
    event.previous_ego_speed[rows] = speed
