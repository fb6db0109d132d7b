"""highD-format recordings from a calibrated stochastic lane-change model.

Real highD is licensed and cannot be shipped; this generator writes recordings in its exact
format (three CSV files, every column, highD's units and conventions) whose lane changes,
once extracted with the fixed window, reproduce the paper's Table 1 (count, mean and std of the
speed ratio, shares of less/normal/over per direction and vehicle type).

The model, per lane change ("scene"):

- the lane changer drives at a speed drawn per (vehicle type, direction) from a log-normal
  free-flow distribution, or with a small probability from a slow dense-traffic one, with a
  small constant acceleration;
- its lateral motion is a logistic curve from the origin lane's centre (plus an offset) to the
  target lane's centre (plus an offset): smooth, with a 10-90 % duration drawn log-normally,
  which gives the heavy tail of slow lane changes real drivers show; a slow lane-keeping
  sway is added;
- a leader (in the origin lane for a left change, the overtaken vehicle; in the target lane
  for a right change) and a follower in the target lane, which follows with the Intelligent
  Driver Model and reacts to the cut-in: the vehicles that never change lanes are only those
  that car following around the changer needs;
- measurement noise of a few cm on positions (AR(1), as tracking errors are correlated in time)
  and of a few cm/s on velocities.

Scenes are scheduled per carriageway so that, in every lane, vehicles enter and leave the
420 m section in order with a time headway: vehicles never overlap.

Every parameter lives in :class:`LaneChangeProfile` (per direction and vehicle type, fitted
by ``scripts/fit_synthetic_profiles.py``) or :class:`CorpusSettings`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import lfilter
from scipy.special import expit, logit

from transfusor_env.data.highd import (
    HIGHD_FILE,
    LOWER,
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    UPPER,
    write_recording,
)
from transfusor_env.labels import DIRECTIONS, VEHICLE_TYPES

# 10-90 % of a logistic step takes 2 ln 9 scale units.
_LOGISTIC_10_90 = 2.0 * np.log(9.0)


@dataclass(frozen=True)
class LaneChangeProfile:
    """How one (vehicle type, direction) changes lanes.

    :param count: lane changes of this kind in the default corpus (the paper's Table 1 count)
    :param speed_median: m/s, median free-flow speed of the lane changer
    :param speed_log_sigma: log-normal sigma of the free-flow speed
    :param slow_share: probability that the change happens in dense, slow traffic
    :param slow_speed_median: m/s, median speed in dense traffic (log-normal sigma 0.35)
    :param duration_median: s, median 10-90 % duration of the lateral motion
    :param duration_log_sigma: log-normal sigma of that duration
    """

    count: int
    speed_median: float
    speed_log_sigma: float
    slow_share: float
    slow_speed_median: float
    duration_median: float
    duration_log_sigma: float


SLOW_SPEED_LOG_SIGMA = 0.35
MIN_SPEED = 8.0  # m/s: slower than this, highD's drivers rarely change lanes
TRUCK_SPEED = (23.5, 1.5)  # m/s, mean and std of a truck's own speed when it is a leader or follower

# Fitted by scripts/fit_synthetic_profiles.py to the paper's Table 1 (fixed window).
PROFILES: dict[tuple[str, str], LaneChangeProfile] = {
    ("car", "left"): LaneChangeProfile(3051, 31.36, 0.094, 0.075, 16.33, 4.68, 0.404),
    ("car", "right"): LaneChangeProfile(3745, 32.01, 0.096, 0.099, 19.81, 4.29, 0.407),
    ("truck", "left"): LaneChangeProfile(410, 25.79, 0.103, 0.066, 8.00, 4.59, 0.366),
    ("truck", "right"): LaneChangeProfile(369, 24.20, 0.050, 0.000, 9.51, 4.00, 0.500),
}


@dataclass(frozen=True)
class CorpusSettings:
    """Everything about a synthetic corpus that is not a lane-change profile.

    :param recordings: number of recordings (highD has 60); lane-change counts scale with it
    :param frame_rate: frames per second
    :param section_length: m, length of the observed road section
    :param three_lane_share: share of recordings with three lanes per carriageway (else two)
    :param lane_width: m, (low, high) of the uniform lane width
    :param median_width: m, (low, high) of the gap between the carriageways
    :param top_margin: m, (low, high) of the y of the first marking
    :param lane_offset_sigma: m, std of a vehicle's offset from its lane centre
    :param sway_amplitude: m, (low, high) of the lane-keeping sway
    :param sway_frequency: Hz, (low, high) of the lane-keeping sway
    :param acceleration_sigma: m/s^2, std of a vehicle's constant acceleration
    :param partial_share: extra lane changes whose 6 s window leaves the view (extraction skips them)
    :param leader_share: probability that a scene has a leader
    :param follower_share: probability that a scene has a follower in the target lane
    :param truck_share_context: probability that a leader or follower in the rightmost lane is a truck
    :param headway: s, minimum time gap between consecutive vehicles of a lane at entry and exit
    :param scene_gap_mean: s, mean extra time between scenes of a carriageway
    :param position_noise: m, std of the AR(1) position noise
    :param position_noise_correlation: AR(1) coefficient per frame of the position noise
    :param velocity_noise: m/s, std of the white velocity noise
    :param idm_time_headway: s, IDM desired time headway (car, truck)
    :param idm_jam_distance: m, IDM jam distance
    :param idm_max_acceleration: m/s^2, IDM maximum acceleration (car, truck)
    :param idm_comfortable_deceleration: m/s^2, IDM comfortable deceleration
    :param scene_half_span: s, scene-local time grid covers -span..+span around the CBT (longer than
        the slowest vehicle's time in view)
    """

    recordings: int = 60
    frame_rate: float = 25.0
    section_length: float = 420.0
    three_lane_share: float = 0.5
    lane_width: tuple[float, float] = (3.75, 4.10)
    median_width: tuple[float, float] = (3.0, 5.0)
    top_margin: tuple[float, float] = (7.5, 10.0)
    lane_offset_sigma: float = 0.15
    sway_amplitude: tuple[float, float] = (0.02, 0.10)
    sway_frequency: tuple[float, float] = (0.05, 0.20)
    acceleration_sigma: float = 0.08
    partial_share: float = 0.03
    leader_share: float = 0.8
    follower_share: float = 0.7
    truck_share_context: float = 0.4
    headway: float = 2.0
    scene_gap_mean: float = 2.0
    position_noise: float = 0.03
    position_noise_correlation: float = 0.9
    velocity_noise: float = 0.02
    idm_time_headway: tuple[float, float] = (1.2, 1.6)
    idm_jam_distance: float = 2.0
    idm_max_acceleration: tuple[float, float] = (1.2, 0.6)
    idm_comfortable_deceleration: float = 2.0
    scene_half_span: float = 95.0
    profiles: dict[tuple[str, str], LaneChangeProfile] = field(default_factory=lambda: dict(PROFILES))

    def __post_init__(self) -> None:
        if self.recordings < 1:
            raise ValueError(f"recordings must be >= 1, got {self.recordings}")
        missing = {(t, d) for t in VEHICLE_TYPES for d in DIRECTIONS} - set(self.profiles)
        if missing:
            raise ValueError(f"profiles lack {sorted(missing)}")


DEFAULT_SETTINGS = CorpusSettings()


# --- vehicles ------------------------------------------------------------------------------


def sample_dimensions(vehicle_type: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(length, width) in m: cars 3.8-5.6 m long; trucks rigid (~12 m) or articulated (~16.5 m)."""
    n = len(vehicle_type)
    is_truck = vehicle_type == "truck"
    car_length = np.clip(rng.normal(4.6, 0.35, n), 3.8, 5.6)
    articulated = rng.random(n) < 0.6
    truck_length = np.where(
        articulated, np.clip(rng.normal(16.5, 0.8, n), 14.5, 18.75), np.clip(rng.normal(11.5, 1.5, n), 8, 14)
    )
    length = np.where(is_truck, truck_length, car_length)
    width = np.where(
        is_truck, np.clip(rng.normal(2.5, 0.04, n), 2.35, 2.6), np.clip(rng.normal(1.9, 0.1, n), 1.6, 2.2)
    )
    return np.round(length, 2), np.round(width, 2)


@dataclass
class ChangerDraws:
    """Random draws of n lane changers of one profile (all per lane change)."""

    speed: np.ndarray
    acceleration: np.ndarray
    duration: np.ndarray
    start_offset: np.ndarray
    end_offset: np.ndarray
    sway_amplitude: np.ndarray
    sway_frequency: np.ndarray
    sway_phase: np.ndarray


def sample_changers(
    profile: LaneChangeProfile, n: int, settings: CorpusSettings, rng: np.random.Generator
) -> ChangerDraws:
    """Speed, acceleration, duration, lane offsets and sway of n lane changers."""
    slow = rng.random(n) < profile.slow_share
    speed = np.where(
        slow,
        profile.slow_speed_median * np.exp(SLOW_SPEED_LOG_SIGMA * rng.standard_normal(n)),
        profile.speed_median * np.exp(profile.speed_log_sigma * rng.standard_normal(n)),
    )
    speed = np.clip(speed, MIN_SPEED, 55.0)
    return ChangerDraws(
        speed=speed,
        acceleration=settings.acceleration_sigma * rng.standard_normal(n),
        duration=profile.duration_median * np.exp(profile.duration_log_sigma * rng.standard_normal(n)),
        start_offset=settings.lane_offset_sigma * rng.standard_normal(n),
        end_offset=settings.lane_offset_sigma * rng.standard_normal(n),
        **_sample_sway(n, settings, rng),
    )


def _sample_sway(n: int, settings: CorpusSettings, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "sway_amplitude": rng.uniform(*settings.sway_amplitude, n),
        "sway_frequency": rng.uniform(*settings.sway_frequency, n),
        "sway_phase": rng.uniform(0, 2 * np.pi, n),
    }


def _sway(amplitude: np.ndarray, frequency: np.ndarray, phase: np.ndarray, t: np.ndarray):
    """(offset, rate) of the lane-keeping sway on time grid t, one row per vehicle."""
    angle = 2 * np.pi * frequency[:, None] * t + phase[:, None]
    return amplitude[:, None] * np.sin(angle), amplitude[:, None] * 2 * np.pi * frequency[:, None] * np.cos(
        angle
    )


def changer_lateral(draws: ChangerDraws, shift: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, velocity) to the driver's left of the origin lane's centre, CBT at t = 0.

    :param draws: the lane changers
    :param shift: signed distance between origin and target lane centres (+ = left)
    :param t: time grid in s relative to the CBT
    """
    distance = shift + draws.end_offset - draws.start_offset
    scale = draws.duration / _LOGISTIC_10_90
    # The centre crosses the marking (half a lane width toward the target) at t = 0.
    crossing_fraction = np.clip((shift / 2 - draws.start_offset) / distance, 0.05, 0.95)
    centre_time = -scale * logit(crossing_fraction)
    phase = (t - centre_time[:, None]) / scale[:, None]
    step = expit(phase)
    sway, sway_rate = _sway(draws.sway_amplitude, draws.sway_frequency, draws.sway_phase, t)
    position = draws.start_offset[:, None] + distance[:, None] * step + sway
    velocity = distance[:, None] * step * (1 - step) / scale[:, None] + sway_rate
    return position, velocity


def fixed_window_speed_ratio(
    profile: LaneChangeProfile, n: int, settings: CorpusSettings, rng: np.random.Generator
) -> np.ndarray:
    """Speed ratios of n lane changers of a profile over the fixed 6 s window, without writing files.

    Used to fit the profiles; the full pipeline (files, extraction) is checked separately.
    """
    draws = sample_changers(profile, n, settings, rng)
    lane_width = rng.uniform(*settings.lane_width, n)
    t = np.arange(-75, 76) / settings.frame_rate
    _, lateral_velocity = changer_lateral(draws, lane_width, t)
    lateral_velocity = lateral_velocity + settings.velocity_noise * rng.standard_normal(
        lateral_velocity.shape
    )
    _, longitudinal_velocity = _kinematic(np.zeros(n), draws.speed, draws.acceleration, t)
    return np.mean(np.abs(lateral_velocity), axis=1) / np.mean(longitudinal_velocity, axis=1)


# --- one recording -------------------------------------------------------------------------


@dataclass
class _Vehicles:
    """Scene-local motion of every vehicle of a recording on a common grid around its CBT."""

    vehicle_type: list = field(default_factory=list)
    length: list = field(default_factory=list)
    width: list = field(default_factory=list)
    carriageway: list = field(default_factory=list)
    scene: list = field(default_factory=list)
    lane_before: list = field(default_factory=list)
    lane_after: list = field(default_factory=list)
    longitudinal: list = field(default_factory=list)  # (n, grid) s along the driving direction
    speed: list = field(default_factory=list)
    lateral: list = field(default_factory=list)  # (n, grid) offset to the left of lane_before's centre
    lateral_speed: list = field(default_factory=list)


def _kinematic(s_at_zero: np.ndarray, speed: np.ndarray, acceleration: np.ndarray, t: np.ndarray):
    """(position, speed) on grid t of vehicles at s_at_zero at t = 0, accelerating gently.

    The speed change is capped at 15 % of the speed at t = 0: drivers hold a speed rather than
    accelerate for a minute.
    """
    change = np.clip(acceleration[:, None] * t, -0.15 * speed[:, None], 0.15 * speed[:, None])
    velocity = speed[:, None] + change
    dt = t[1] - t[0]
    steps = 0.5 * (velocity[:, 1:] + velocity[:, :-1]) * dt
    travelled = np.concatenate([np.zeros((len(speed), 1)), np.cumsum(steps, axis=1)], axis=1)
    zero = int(np.argmin(np.abs(t)))
    return s_at_zero[:, None] + travelled - travelled[:, zero : zero + 1], velocity


def _idm_follow(
    start_s: np.ndarray,
    desired_speed: np.ndarray,
    leader_s: np.ndarray,
    leader_speed: np.ndarray,
    gap_length: np.ndarray,
    time_headway: np.ndarray,
    max_acceleration: np.ndarray,
    settings: CorpusSettings,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """IDM followers on the scene grid (vectorised over followers, stepping over the grid).

    leader_s is NaN where a follower has no leader; gap_length (n, grid) is the sum of half lengths.
    """
    n, steps = leader_s.shape
    s = np.empty((n, steps))
    v = np.empty((n, steps))
    s[:, 0], v[:, 0] = start_s, desired_speed
    b = settings.idm_comfortable_deceleration
    for k in range(steps - 1):
        free = 1 - (v[:, k] / desired_speed) ** 4
        gap = leader_s[:, k] - s[:, k] - gap_length[:, k]
        closing = v[:, k] - leader_speed[:, k]
        desired_gap = settings.idm_jam_distance + np.maximum(
            0.0, v[:, k] * time_headway + v[:, k] * closing / (2 * np.sqrt(max_acceleration * b))
        )
        interaction = np.where(np.isnan(gap), 0.0, (desired_gap / np.maximum(gap, 0.5)) ** 2)
        acceleration = np.clip(max_acceleration * (free - interaction), -8.0, max_acceleration)
        v[:, k + 1] = np.maximum(v[:, k] + acceleration * dt, 0.0)
        s[:, k + 1] = s[:, k] + 0.5 * (v[:, k] + v[:, k + 1]) * dt
    return s, v


def _lane_centres(markings: np.ndarray, carriageway: int) -> np.ndarray:
    """y of lane centres indexed from the driver's left (0 = next to the median)."""
    centres = (markings[:-1] + markings[1:]) / 2
    # The upper carriageway drives toward -x: its driver's left (the median) is at larger y.
    return centres[::-1] if carriageway == UPPER else centres


def _lane_ids(y: np.ndarray, upper: np.ndarray, lower: np.ndarray, carriageway: np.ndarray) -> np.ndarray:
    """highD laneId from y: 1 above the upper carriageway, its lanes from 2, the median, the lower lanes."""
    n_upper = len(upper) - 1
    upper_id = 1 + np.searchsorted(upper, y)
    lower_id = n_upper + 2 + np.searchsorted(lower, y)
    return np.where(carriageway == UPPER, upper_id, lower_id)


def _scene_lanes(
    vehicle_type: str, direction: str, n_lanes: int, rng: np.random.Generator
) -> tuple[int, int]:
    """(origin, target) lane indices from the driver's left; trucks keep to the right lanes."""
    step = -1 if direction == "left" else 1
    if vehicle_type == "truck":
        origin = n_lanes - 1 if direction == "left" else n_lanes - 2
    else:
        choices = np.arange(1, n_lanes) if direction == "left" else np.arange(0, n_lanes - 1)
        origin = int(rng.choice(choices))
    return origin, origin + step


def generate_recording(
    recording_id: int,
    scenes: list[tuple[str, str]],
    settings: CorpusSettings,
    rng: np.random.Generator,
    partial: np.ndarray | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(tracks, tracksMeta, recordingMeta) of one recording holding the given lane changes.

    :param recording_id: the recording's id
    :param scenes: (vehicle_type, direction) of each lane change
    :param settings: corpus settings
    :param rng: the random generator
    :param partial: per scene, True where its CBT lies too close to the view's edge for a 6 s window
    """
    fps = settings.frame_rate
    dt = 1.0 / fps
    grid = np.arange(-settings.scene_half_span * fps, settings.scene_half_span * fps + 1) * dt
    n_lanes = 3 if rng.random() < settings.three_lane_share else 2
    top = rng.uniform(*settings.top_margin)
    upper = np.round(top + np.concatenate([[0], np.cumsum(rng.uniform(*settings.lane_width, n_lanes))]), 2)
    lower_top = upper[-1] + rng.uniform(*settings.median_width)
    lower = np.round(
        lower_top + np.concatenate([[0], np.cumsum(rng.uniform(*settings.lane_width, n_lanes))]), 2
    )
    markings = {UPPER: upper, LOWER: lower}
    if partial is None:
        partial = np.zeros(len(scenes), dtype=bool)

    vehicles = _Vehicles()
    followers = []  # (vehicle index, leader index before CBT or -1, changer index, lane)
    order = rng.permutation(len(scenes))
    for scene_index, scene_number in enumerate(order):
        vehicle_type, direction = scenes[scene_number]
        profile = settings.profiles[vehicle_type, direction]
        carriageway = UPPER if rng.random() < 0.5 else LOWER
        origin, target = _scene_lanes(vehicle_type, direction, n_lanes, rng)
        centres = _lane_centres(markings[carriageway], carriageway)
        # + to the driver's left: lane index grows toward the right.
        shift = centres[origin] - centres[target]
        shift = abs(shift) if direction == "left" else -abs(shift)
        draws = sample_changers(profile, 1, settings, rng)
        speed = draws.speed
        view_time = settings.section_length / speed[0]
        if partial[scene_number]:
            since_entry = rng.uniform(0.4, 2.8) if rng.random() < 0.5 else view_time - rng.uniform(0.4, 2.8)
        else:
            since_entry = rng.uniform(3.4, view_time - 3.4)
        s_changer, v_changer = _kinematic(speed * since_entry, speed, draws.acceleration, grid)
        lateral, lateral_speed = changer_lateral(draws, np.array([shift]), grid)
        changer_size = sample_dimensions(np.array([vehicle_type]), rng)
        changer = len(vehicles.vehicle_type)
        _append(
            vehicles, vehicle_type, changer_size, carriageway, scene_index, origin, target,
            s_changer, v_changer, lateral, lateral_speed,
        )  # fmt: skip

        leader = -1
        if rng.random() < settings.leader_share:
            if direction == "left":  # the slower vehicle being overtaken, in the origin lane
                leader_speed = speed * rng.uniform(0.8, 0.95)
                lane = origin
            else:  # the vehicle the changer merges behind, in the target lane
                leader_speed = speed * rng.uniform(1.0, 1.1)
                lane = target
            leader_speed = np.maximum(leader_speed, 0.9 * MIN_SPEED)
            leader_type, leader_speed = _context_vehicle(
                lane, n_lanes, leader_speed, direction == "left", settings, rng
            )
            leader_length = sample_dimensions(np.array([leader_type]), rng)
            gap = speed * rng.uniform(1.0, 2.5) + (changer_size[0][0] + leader_length[0][0]) / 2
            s_leader, v_leader = _kinematic(
                s_changer[:, len(grid) // 2] + gap, leader_speed, np.zeros(1), grid
            )
            leader = len(vehicles.vehicle_type)
            _append_lane_keeper(
                vehicles, leader_type, leader_length, carriageway, scene_index, lane, s_leader, v_leader,
                grid, settings, rng,
            )  # fmt: skip
        if rng.random() < settings.follower_share:
            follower_speed = speed * (
                rng.uniform(1.0, 1.12) if direction == "left" else rng.uniform(0.95, 1.08)
            )
            follower_type, follower_speed = _context_vehicle(
                target, n_lanes, follower_speed, True, settings, rng
            )
            follower = len(vehicles.vehicle_type)
            _append_lane_keeper(
                vehicles, follower_type, sample_dimensions(np.array([follower_type]), rng), carriageway,
                scene_index, target, np.zeros((1, len(grid))), np.zeros((1, len(grid))), grid, settings, rng,
            )  # fmt: skip
            gap = float(follower_speed[0] * rng.uniform(0.9, 2.0))
            followers.append(
                (follower, leader if direction == "right" else -1, changer, gap, follower_speed[0])
            )

    vehicle_type = np.array(vehicles.vehicle_type)
    length, width = np.array(vehicles.length), np.array(vehicles.width)
    longitudinal = np.array(vehicles.longitudinal)
    speed = np.array(vehicles.speed)
    if followers:
        _simulate_followers(followers, longitudinal, speed, length, vehicle_type, grid, settings, dt)
    return _write_recording_frames(
        recording_id, vehicles, vehicle_type, length, width, longitudinal, speed, grid,
        upper, lower, n_lanes, settings, rng,
    )  # fmt: skip


def _append(
    vehicles, vehicle_type, size, carriageway, scene, lane_before, lane_after, s, v, lateral, lateral_speed
):
    vehicles.vehicle_type.append(vehicle_type)
    vehicles.length.append(size[0][0])
    vehicles.width.append(size[1][0])
    vehicles.carriageway.append(carriageway)
    vehicles.scene.append(scene)
    vehicles.lane_before.append(lane_before)
    vehicles.lane_after.append(lane_after)
    vehicles.longitudinal.append(s[0])
    vehicles.speed.append(v[0])
    vehicles.lateral.append(lateral[0])
    vehicles.lateral_speed.append(lateral_speed[0])


def _append_lane_keeper(vehicles, vehicle_type, size, carriageway, scene, lane, s, v, grid, settings, rng):
    sway = _sample_sway(1, settings, rng)
    offset = settings.lane_offset_sigma * rng.standard_normal()
    lateral, lateral_speed = _sway(sway["sway_amplitude"], sway["sway_frequency"], sway["sway_phase"], grid)
    _append(
        vehicles, vehicle_type, size, carriageway, scene, lane, lane, s, v, lateral + offset, lateral_speed
    )


def _context_vehicle(
    lane: int, n_lanes: int, speed: np.ndarray, may_be_slower: bool, settings: CorpusSettings,
    rng: np.random.Generator,
) -> tuple[str, np.ndarray]:  # fmt: skip
    """(type, speed) of a leader or follower: trucks keep to the rightmost lane and to truck speeds.

    A truck replaces the car only where its own speed is allowed to differ from the one asked
    (may_be_slower) or is not below it, so that the scene's gaps stay safe.
    """
    if lane == n_lanes - 1 and rng.random() < settings.truck_share_context:
        truck_speed = np.minimum(speed, rng.normal(*TRUCK_SPEED, 1))
        if may_be_slower or truck_speed[0] >= speed[0]:
            return "truck", truck_speed
    return "car", speed


def _simulate_followers(followers, longitudinal, speed, length, vehicle_type, grid, settings, dt):
    """Followers drive freely (or behind the scene's leader) before the CBT, behind the changer after."""
    index, pre_leader, changer, gap_at_cbt, desired = (
        np.array(column) for column in zip(*followers, strict=True)
    )
    index, pre_leader, changer = index.astype(int), pre_leader.astype(int), changer.astype(int)
    cbt = len(grid) // 2
    changer_half = (length[index] + length[changer]) / 2
    # Start so that, driving freely, the follower is gap_at_cbt behind the changer at the CBT.
    start = longitudinal[changer, cbt] - changer_half - gap_at_cbt - desired * (grid[cbt] - grid[0])
    after_cbt = grid >= 0
    leader_s = np.where(after_cbt, longitudinal[changer], np.nan)
    leader_v = np.where(after_cbt, speed[changer], 0.0)
    leader_half = np.broadcast_to(changer_half[:, None], leader_s.shape).copy()
    rows = np.flatnonzero(pre_leader >= 0)
    if rows.size:
        pre = pre_leader[rows]
        leader_s[rows] = np.where(after_cbt, leader_s[rows], longitudinal[pre])
        leader_v[rows] = np.where(after_cbt, leader_v[rows], speed[pre])
        pre_half = (length[index[rows]] + length[pre]) / 2
        leader_half[rows] = np.where(after_cbt, leader_half[rows], pre_half[:, None])
    is_truck = vehicle_type[index] == "truck"
    s, v = _idm_follow(
        start, desired, leader_s, leader_v, leader_half,
        np.where(is_truck, settings.idm_time_headway[1], settings.idm_time_headway[0]),
        np.where(is_truck, settings.idm_max_acceleration[1], settings.idm_max_acceleration[0]),
        settings, dt,
    )  # fmt: skip
    longitudinal[index], speed[index] = s, v


def _schedule(
    vehicles: _Vehicles, longitudinal: np.ndarray, grid: np.ndarray, settings: CorpusSettings,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Global time of each scene's CBT so that every lane's vehicles enter and leave in order.

    Returns (scene CBT time per vehicle, in-view mask on the scene grid per vehicle).
    """
    in_view = (longitudinal >= 0) & (longitudinal <= settings.section_length)
    if in_view[:, [0, -1]].any():
        raise RuntimeError("a vehicle is in view at the edge of the scene grid: raise scene_half_span")
    has_view = in_view.any(axis=1)
    first = np.where(has_view, in_view.argmax(axis=1), 0)
    last = np.where(has_view, len(grid) - 1 - in_view[:, ::-1].argmax(axis=1), 0)
    entry, exit_ = grid[first], grid[last]
    scene = np.array(vehicles.scene)
    carriageway = np.array(vehicles.carriageway)
    lanes = np.array([vehicles.lane_before, vehicles.lane_after]).T
    last_entry: dict[tuple[int, int], float] = {}
    last_exit: dict[tuple[int, int], float] = {}
    previous_start = {UPPER: 0.0, LOWER: 0.0}
    scene_time = np.zeros(scene.max() + 1)
    frame = 1.0 / settings.frame_rate
    for number in range(scene.max() + 1):
        members = np.flatnonzero((scene == number) & has_view)
        side = int(carriageway[members[0]]) if members.size else UPPER
        start = previous_start[side] + rng.exponential(settings.scene_gap_mean)
        for vehicle in members:
            for lane in set(lanes[vehicle].tolist()):
                key = (side, lane)
                if key in last_entry:
                    start = max(
                        start,
                        last_entry[key] + settings.headway - entry[vehicle],
                        last_exit[key] + settings.headway - exit_[vehicle],
                    )
        start = np.ceil(start / frame) * frame
        for vehicle in members:
            for lane in set(lanes[vehicle].tolist()):
                key = (side, lane)
                last_entry[key] = max(last_entry.get(key, -np.inf), start + entry[vehicle])
                last_exit[key] = max(last_exit.get(key, -np.inf), start + exit_[vehicle])
        previous_start[side] = start
        scene_time[number] = start
    return scene_time[scene], in_view


def _correlated_noise(
    shape: tuple[int, int], sigma: float, rho: float, rng: np.random.Generator
) -> np.ndarray:
    """AR(1) noise of stationary std sigma along the last axis."""
    white = rng.standard_normal(shape) * sigma * np.sqrt(1 - rho**2)
    start = rng.standard_normal(shape[0]) * sigma
    noise = lfilter([1.0], [1.0, -rho], white, axis=1, zi=(rho * start)[:, None])[0]
    return noise


def _write_recording_frames(
    recording_id, vehicles, vehicle_type, length, width, longitudinal, speed, grid,
    upper, lower, n_lanes, settings, rng,
):  # fmt: skip
    fps = settings.frame_rate
    scene_time, in_view = _schedule(vehicles, longitudinal, grid, settings, rng)
    carriageway = np.array(vehicles.carriageway)
    lane_before = np.array(vehicles.lane_before)
    lateral = np.array(vehicles.lateral)
    lateral_speed = np.array(vehicles.lateral_speed)
    is_upper = carriageway == UPPER
    centres = np.where(
        is_upper,
        _lane_centres(upper, UPPER)[np.minimum(lane_before, n_lanes - 1)],
        _lane_centres(lower, LOWER)[np.minimum(lane_before, n_lanes - 1)],
    )
    sign_x = np.where(is_upper, -1.0, 1.0)[:, None]
    sign_left = np.where(is_upper, 1.0, -1.0)[:, None]  # image y per metre to the driver's left
    x_true = np.where(is_upper[:, None], settings.section_length - longitudinal, longitudinal)
    y_true = centres[:, None] + sign_left * lateral
    x_velocity = sign_x * speed
    y_velocity = sign_left * lateral_speed
    dt = 1.0 / fps
    x_acceleration = np.gradient(x_velocity, dt, axis=1)
    y_acceleration = np.gradient(y_velocity, dt, axis=1)
    shape = longitudinal.shape
    sigma, rho = settings.position_noise, settings.position_noise_correlation
    x_seen = x_true + _correlated_noise(shape, sigma, rho, rng)
    y_seen = y_true + _correlated_noise(shape, sigma, rho, rng)
    x_velocity_seen = x_velocity + settings.velocity_noise * rng.standard_normal(shape)
    y_velocity_seen = y_velocity + settings.velocity_noise * rng.standard_normal(shape)

    vehicle_rows, grid_rows = np.nonzero(in_view)
    frames = np.rint((scene_time[vehicle_rows] + grid[grid_rows]) * fps).astype(np.int64)
    frames -= frames.min() - 1
    first_frame = pd.Series(frames).groupby(vehicle_rows).min()
    # highD numbers vehicles in order of appearance.
    appearance = np.argsort(np.argsort(first_frame.to_numpy(), kind="stable"), kind="stable")
    track_id = np.zeros(len(vehicle_type), dtype=np.int64)
    track_id[first_frame.index.to_numpy()] = appearance + 1
    lane_id = _lane_ids(y_true[vehicle_rows, grid_rows], upper, lower, carriageway[vehicle_rows])

    tracks = pd.DataFrame(
        {
            "frame": frames,
            "id": track_id[vehicle_rows],
            "x": x_seen[vehicle_rows, grid_rows] - length[vehicle_rows] / 2,
            "y": y_seen[vehicle_rows, grid_rows] - width[vehicle_rows] / 2,
            "width": length[vehicle_rows],
            "height": width[vehicle_rows],
            "xVelocity": x_velocity_seen[vehicle_rows, grid_rows],
            "yVelocity": y_velocity_seen[vehicle_rows, grid_rows],
            "xAcceleration": x_acceleration[vehicle_rows, grid_rows],
            "yAcceleration": y_acceleration[vehicle_rows, grid_rows],
            "frontSightDistance": settings.section_length - longitudinal[vehicle_rows, grid_rows],
            "backSightDistance": longitudinal[vehicle_rows, grid_rows],
            "laneId": lane_id,
        }
    )
    along = longitudinal[vehicle_rows, grid_rows]
    speed_along = speed[vehicle_rows, grid_rows]
    neighbours = compute_neighbours(
        tracks["frame"].to_numpy(), tracks["id"].to_numpy(), lane_id, along,
        length[vehicle_rows], speed_along, carriageway[vehicle_rows],
    )  # fmt: skip
    for column, values in neighbours.items():
        tracks[column] = values
    tracks["precedingXVelocity"] = np.where(
        tracks["precedingId"] > 0, sign_x[vehicle_rows, 0] * neighbours.pop("_preceding_speed"), 0.0
    )
    tracks = tracks.drop(columns=["_preceding_speed"]).sort_values(["frame", "id"], ignore_index=True)
    tracks = tracks[list(TRACKS_COLUMNS)]
    tracks_meta = _tracks_meta(tracks, track_id, vehicle_type, carriageway)
    recording_meta = _recording_meta(recording_id, tracks, tracks_meta, upper, lower, rng)
    return tracks, tracks_meta, recording_meta


def compute_neighbours(
    frame: np.ndarray,
    track_id: np.ndarray,
    lane_id: np.ndarray,
    along: np.ndarray,
    length: np.ndarray,
    speed: np.ndarray,
    carriageway: np.ndarray,
) -> dict[str, np.ndarray]:
    """highD's neighbour columns, per row, with pandas merges (no loop over frames).

    Preceding/following are the nearest vehicles wholly ahead/behind in a lane (bumper to
    bumper); alongside is the nearest one whose extent overlaps. dhw is the bumper-to-bumper gap.
    """
    rows = pd.DataFrame(
        {
            "row": np.arange(len(frame)),
            "frame": frame,
            "lane": lane_id,
            "id": track_id,
            "front": along + length / 2,
            "rear": along - length / 2,
            "centre": along,
            "speed": speed,
        }
    )
    # Driver's left is laneId + 1 on the upper carriageway (image y grows to its left), - 1 on the lower.
    left_step = np.where(carriageway == UPPER, 1, -1)
    result: dict[str, np.ndarray] = {}
    for side, offset in (("", 0), ("left", left_step), ("right", -left_step)):
        query = rows.assign(lane=rows["lane"] + offset)
        ahead = _nearest(query, rows, "front", "rear", "forward")
        behind = _nearest(query, rows, "rear", "front", "backward")
        result[f"{side}PrecedingId" if side else "precedingId"] = ahead["id"]
        result[f"{side}FollowingId" if side else "followingId"] = behind["id"]
        if side:
            alongside = _nearest(query, rows, "centre", "centre", "nearest")
            overlaps = (
                np.abs(alongside["centre"] - rows["centre"].to_numpy())
                < (rows["front"].to_numpy() - rows["rear"].to_numpy()) / 2 + alongside["half_length"]
            )
            result[f"{side}AlongsideId"] = np.where(overlaps, alongside["id"], 0)
        else:
            gap = np.where(ahead["id"] > 0, ahead["rear"] - rows["front"].to_numpy(), 0.0)
            closing = rows["speed"].to_numpy() - ahead["speed"]
            result["dhw"] = gap
            result["thw"] = np.where(ahead["id"] > 0, gap / np.maximum(rows["speed"].to_numpy(), 0.1), 0.0)
            result["ttc"] = np.where((ahead["id"] > 0) & (closing > 0), gap / np.maximum(closing, 1e-6), 0.0)
            result["_preceding_speed"] = np.where(ahead["id"] > 0, ahead["speed"], 0.0)
    return result


def _nearest(
    query: pd.DataFrame, table: pd.DataFrame, query_key: str, table_key: str, direction: str
) -> dict[str, np.ndarray]:
    """For each query row, the nearest table row of the same (frame, lane) by key, in query order."""
    left = query[["row", "frame", "lane", "id", query_key]].rename(columns={query_key: "key", "id": "self"})
    right = table[["frame", "lane", "id", "front", "rear", "centre", "speed"]].assign(key=table[table_key])
    merged = pd.merge_asof(
        left.sort_values("key", kind="stable"),
        right.sort_values("key", kind="stable"),
        on="key",
        by=["frame", "lane"],
        direction=direction,
    ).sort_values("row")
    # Only the nearest-centre search can find the vehicle itself (its rear never reaches its front).
    found = (merged["id"].notna() & (merged["id"] != merged["self"])).to_numpy()
    return {
        "id": np.where(found, merged["id"].fillna(0).to_numpy(), 0).astype(np.int64),
        "rear": merged["rear"].to_numpy(),
        "centre": merged["centre"].to_numpy(),
        "speed": merged["speed"].fillna(0).to_numpy(),
        "half_length": ((merged["front"] - merged["rear"]) / 2).fillna(0).to_numpy(),
    }


def _tracks_meta(tracks: pd.DataFrame, track_id, vehicle_type, carriageway) -> pd.DataFrame:
    grouped = tracks.groupby("id", sort=True)
    speed = tracks["xVelocity"].abs()
    lane_changes = grouped["laneId"].agg(lambda lanes: int(np.count_nonzero(np.diff(lanes.to_numpy()))))
    by_id = pd.DataFrame({"vehicle_type": vehicle_type, "carriageway": carriageway}, index=track_id)
    by_id = by_id[by_id.index > 0]

    def positive_min(column: str) -> pd.Series:
        return tracks[column].where(tracks[column] > 0).groupby(tracks["id"]).min().fillna(-1.0)

    meta = pd.DataFrame(
        {
            "id": grouped["id"].first(),
            "width": grouped["width"].first(),
            "height": grouped["height"].first(),
            "initialFrame": grouped["frame"].min(),
            "finalFrame": grouped["frame"].max(),
            "numFrames": grouped["frame"].size(),
            "class": by_id["vehicle_type"].map({"car": "Car", "truck": "Truck"}),
            "drivingDirection": by_id["carriageway"],
            "traveledDistance": (grouped["x"].last() - grouped["x"].first()).abs(),
            "minXVelocity": speed.groupby(tracks["id"]).min(),
            "maxXVelocity": speed.groupby(tracks["id"]).max(),
            "meanXVelocity": speed.groupby(tracks["id"]).mean(),
            "minDHW": positive_min("dhw"),
            "minTHW": positive_min("thw"),
            "minTTC": positive_min("ttc"),
            "numLaneChanges": lane_changes,
        }
    )
    return meta[list(TRACKS_META_COLUMNS)].reset_index(drop=True)


_WEEKDAYS = ("Mon", "Tue", "Wed", "Thu", "Fri")


def _recording_meta(recording_id, tracks, tracks_meta, upper, lower, rng) -> pd.DataFrame:
    is_truck = tracks_meta["class"] == "Truck"
    row = {
        "id": recording_id,
        "frameRate": 25,
        "locationId": 1 + (recording_id - 1) % 6,
        "speedLimit": -1.0 if rng.random() < 0.6 else 33.33,
        "month": f"{rng.integers(9, 13):02d}.2017",
        "weekDay": _WEEKDAYS[int(rng.integers(0, 5))],
        "startTime": f"{rng.integers(8, 17):02d}:{rng.integers(0, 60):02d}",
        "duration": (tracks["frame"].max() - tracks["frame"].min() + 1) / 25.0,
        "totalDrivenDistance": float(tracks_meta["traveledDistance"].sum()),
        "totalDrivenTime": float(tracks_meta["numFrames"].sum() / 25.0),
        "numVehicles": len(tracks_meta),
        "numCars": int((~is_truck).sum()),
        "numTrucks": int(is_truck.sum()),
        "upperLaneMarkings": ";".join(f"{m:.2f}" for m in upper),
        "lowerLaneMarkings": ";".join(f"{m:.2f}" for m in lower),
    }
    return pd.DataFrame([row])[list(RECORDING_META_COLUMNS)]


# --- the corpus ----------------------------------------------------------------------------


def corpus_lane_changes(
    settings: CorpusSettings, rng: np.random.Generator
) -> list[list[tuple[str, str, bool]]]:
    """Per recording, the (vehicle_type, direction, partial) lane changes it holds."""
    scale = settings.recordings / 60.0
    changes = []
    for (vehicle_type, direction), profile in settings.profiles.items():
        count = max(1, round(profile.count * scale))
        partial = round(count * settings.partial_share)
        changes += [(vehicle_type, direction, False)] * count + [(vehicle_type, direction, True)] * partial
    order = rng.permutation(len(changes))
    return [[changes[i] for i in part] for part in np.array_split(order, settings.recordings)]


def write_corpus(
    out: str | Path, settings: CorpusSettings = DEFAULT_SETTINGS, seed: int = 0, overwrite: bool = False
) -> list[Path]:
    """Write ``settings.recordings`` highD-format recordings into ``out``; returns the recording prefixes.

    :param out: folder for the NN_*.csv files
    :param settings: what to generate
    :param seed: random seed
    :param overwrite: replace the highD files ``out`` already holds (else they are an error, since
        old recordings would mix into the new corpus); other files are left alone
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file; synth writes recordings into a folder")
    existing = sorted(p for p in out.glob("*.csv") if HIGHD_FILE.match(p.name)) if out.is_dir() else []
    if existing and not overwrite:
        raise ValueError(
            f"{out} already holds {len(existing)} highD file(s) such as {existing[0].name}; "
            "choose an empty folder or pass --overwrite to replace them"
        )
    for path in existing:
        path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    root = np.random.SeedSequence(seed)
    plan = corpus_lane_changes(settings, np.random.default_rng(root.spawn(1)[0]))
    prefixes = []
    for recording_id, (changes, sequence) in enumerate(
        zip(plan, root.spawn(settings.recordings), strict=True), 1
    ):
        rng = np.random.default_rng(sequence)
        scenes = [(vehicle_type, direction) for vehicle_type, direction, _ in changes]
        partial = np.array([is_partial for *_, is_partial in changes], dtype=bool)
        tracks, tracks_meta, recording_meta = generate_recording(recording_id, scenes, settings, rng, partial)
        prefixes.append(write_recording(out / f"{recording_id:02d}", tracks, tracks_meta, recording_meta))
    return prefixes
