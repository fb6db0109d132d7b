"""A recording's scenes as highD tables: image coordinates, measurement noise, frames and track
ids, the neighbour columns and the two meta tables.

Measurement noise is a few cm on positions (AR(1), as tracking errors are correlated in time)
and a few cm/s on velocities; accelerations are the true ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from transfusor_env.data.highd import (
    LOWER,
    TRACKS_COLUMNS,
    UPPER,
    RecordingFacts,
    compute_neighbours,
    recording_meta,
    tracks_meta,
)
from transfusor_env.data.synthetic.road import Road
from transfusor_env.data.synthetic.scenes import SceneMotion
from transfusor_env.data.synthetic.schedule import schedule_scenes
from transfusor_env.data.synthetic.settings import CorpusSettings

# The recordingMeta facts the tracks do not imply, drawn as highD's: its six locations, German
# motorways with no limit or 120 km/h, weekdays from September to December 2017 in daylight.
LOCATIONS = 6
NO_SPEED_LIMIT_SHARE = 0.6
SPEED_LIMIT = 33.33  # m/s
NO_SPEED_LIMIT = -1.0  # highD's value for a road without a limit
YEAR = 2017
MONTHS = (9, 12)  # first and last
WEEKDAYS = ("Mon", "Tue", "Wed", "Thu", "Fri")
START_HOURS = (8, 16)  # first and last


@dataclass(frozen=True)
class _ImageMotion:
    """True motion in highD's image axes, (vehicles, grid) each: m, m/s, m/s^2."""

    x: np.ndarray
    y: np.ndarray
    x_velocity: np.ndarray
    y_velocity: np.ndarray
    x_acceleration: np.ndarray
    y_acceleration: np.ndarray


def recording_tables(
    recording_id: int,
    motion: SceneMotion,
    road: Road,
    grid: np.ndarray,
    settings: CorpusSettings,
    rng: np.random.Generator,
    scene_step: float | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(tracks, tracksMeta, recordingMeta) of a recording's scenes.

    :param recording_id: the recording's id
    :param motion: every vehicle of the recording on the scene grid
    :param road: the recording's road
    :param grid: s, the scene grid
    :param settings: the corpus settings
    :param rng: the random generator
    :param scene_step: s, scenes start on multiples of it (see :func:`.schedule.schedule_scenes`)
    """
    scene_time, in_view = schedule_scenes(motion, grid, settings, rng, scene_step)
    image = _image_motion(motion, road, settings)
    x_seen, y_seen, x_velocity_seen, y_velocity_seen = _measured(image, settings, rng)

    vehicle_rows, grid_rows = np.nonzero(in_view)
    frames = np.rint((scene_time[vehicle_rows] + grid[grid_rows]) * settings.frame_rate).astype(np.int64)
    frames -= frames.min() - 1
    track_id = _track_ids(frames, vehicle_rows, len(motion.vehicle_type))
    rows = (vehicle_rows, grid_rows)
    length, width = motion.length[vehicle_rows], motion.width[vehicle_rows]
    along = motion.longitudinal[rows]
    tracks = pd.DataFrame(
        {
            "frame": frames,
            "id": track_id[vehicle_rows],
            "x": x_seen[rows] - length / 2,
            "y": y_seen[rows] - width / 2,
            "width": length,
            "height": width,
            "xVelocity": x_velocity_seen[rows],
            "yVelocity": y_velocity_seen[rows],
            "xAcceleration": image.x_acceleration[rows],
            "yAcceleration": image.y_acceleration[rows],
            "frontSightDistance": settings.section_length - along,
            "backSightDistance": along,
            "laneId": road.lane_ids(image.y[rows], motion.carriageway[vehicle_rows]),
        }
    )
    neighbours = compute_neighbours(
        tracks,
        along=along,
        length=length,
        speed=motion.speed[rows],
        carriageway=motion.carriageway[vehicle_rows],
    )
    for column, values in neighbours.items():
        tracks[column] = values
    tracks = tracks.sort_values(["frame", "id"], ignore_index=True)[list(TRACKS_COLUMNS)]
    by_id = pd.DataFrame(
        {"vehicle_type": motion.vehicle_type, "carriageway": motion.carriageway}, index=track_id
    )
    by_id = by_id[by_id.index > 0]  # vehicles never in view have no track
    meta = tracks_meta(tracks, by_id["vehicle_type"], by_id["carriageway"])
    markings = (road.upper, road.lower)
    facts = _recording_facts(recording_id, rng)
    return tracks, meta, recording_meta(recording_id, settings.frame_rate, tracks, meta, markings, facts)


def _image_motion(motion: SceneMotion, road: Road, settings: CorpusSettings) -> _ImageMotion:
    """The scene motion (along the driving direction, to the driver's left) in image axes."""
    is_upper = motion.carriageway == UPPER
    lane = np.minimum(motion.lane_before, road.n_lanes - 1)
    centres = np.where(is_upper, road.centres(UPPER)[lane], road.centres(LOWER)[lane])
    sign_x = np.where(is_upper, -1.0, 1.0)[:, None]
    sign_left = np.where(is_upper, 1.0, -1.0)[:, None]  # image y per metre to the driver's left
    x_velocity = sign_x * motion.speed
    y_velocity = sign_left * motion.lateral_speed
    dt = 1.0 / settings.frame_rate
    return _ImageMotion(
        x=np.where(is_upper[:, None], settings.section_length - motion.longitudinal, motion.longitudinal),
        y=centres[:, None] + sign_left * motion.lateral,
        x_velocity=x_velocity,
        y_velocity=y_velocity,
        x_acceleration=np.gradient(x_velocity, dt, axis=1),
        y_acceleration=np.gradient(y_velocity, dt, axis=1),
    )


def _measured(
    image: _ImageMotion, settings: CorpusSettings, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, x velocity, y velocity) as a tracker measures them."""
    shape = image.x.shape
    sigma, rho = settings.position_noise, settings.position_noise_correlation
    x = image.x + _correlated_noise(shape, sigma, rho, rng)
    y = image.y + _correlated_noise(shape, sigma, rho, rng)
    x_velocity = image.x_velocity + settings.velocity_noise * rng.standard_normal(shape)
    y_velocity = image.y_velocity + settings.velocity_noise * rng.standard_normal(shape)
    return x, y, x_velocity, y_velocity


def _correlated_noise(
    shape: tuple[int, int], sigma: float, rho: float, rng: np.random.Generator
) -> np.ndarray:
    """AR(1) noise of stationary std sigma along the last axis."""
    white = rng.standard_normal(shape) * sigma * np.sqrt(1 - rho**2)
    start = rng.standard_normal(shape[0]) * sigma
    return lfilter([1.0], [1.0, -rho], white, axis=1, zi=(rho * start)[:, None])[0]


def _track_ids(frames: np.ndarray, vehicle_rows: np.ndarray, n_vehicles: int) -> np.ndarray:
    """highD's track id per vehicle (numbered from 1 in order of appearance; 0: never in view)."""
    first_frame = pd.Series(frames).groupby(vehicle_rows).min()
    appearance = np.argsort(np.argsort(first_frame.to_numpy(), kind="stable"), kind="stable")
    track_id = np.zeros(n_vehicles, dtype=np.int64)
    track_id[first_frame.index.to_numpy()] = appearance + 1
    return track_id


def _recording_facts(recording_id: int, rng: np.random.Generator) -> RecordingFacts:
    """Location, speed limit, date and time of a recording."""
    speed_limit = NO_SPEED_LIMIT if rng.random() < NO_SPEED_LIMIT_SHARE else SPEED_LIMIT
    month = f"{rng.integers(MONTHS[0], MONTHS[1] + 1):02d}.{YEAR}"
    week_day = WEEKDAYS[int(rng.integers(0, len(WEEKDAYS)))]
    start_time = f"{rng.integers(START_HOURS[0], START_HOURS[1] + 1):02d}:{rng.integers(0, 60):02d}"
    return RecordingFacts(
        location_id=1 + (recording_id - 1) % LOCATIONS,
        speed_limit=speed_limit,
        month=month,
        week_day=week_day,
        start_time=start_time,
    )
