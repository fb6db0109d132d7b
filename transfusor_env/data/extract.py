"""Lane changes from highD recordings: crossing-boundary times, fixed and dynamic windows.

A crossing-boundary time (CBT) is a frame at which a vehicle's laneId changes to an adjacent
lane. Each lane change comes out in the vehicle frame: origin at the window's first frame,
+x along the driving direction, +y to the driver's left, on both carriageways.

Skipped, and counted under these keys:
- ``across_two_lanes``: laneId jumps by more than one lane in one frame;
- ``second_cbt_in_window``: the same vehicle has another CBT within the window (e.g. a double
  lane change), so the window would mix two manoeuvres (both CBTs are skipped);
- ``window_leaves_track``: the window starts before the track's first or ends after its last frame;
- ``no_lateral_motion``: (dynamic window) the 1 s mean lateral speed at the CBT is already below
  the threshold, so the window would be empty;
- ``direction_mismatch``: the lateral displacement over the window disagrees with the side the
  laneId moved to.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from transfusor_env.data.dataset import WINDOW_KINDS, LaneChangeDataset
from transfusor_env.data.highd import FRAME_RATE, UPPER, HighDRecording, read_recordings
from transfusor_env.data.labelling import speed_ratio

POINTS = 15
DEFAULT_HALF_WIDTH = 3 * FRAME_RATE  # frames: 3 s before and 3 s after the CBT
DYNAMIC_SPEED_THRESHOLD = 0.2  # m/s
DYNAMIC_INTERVAL = FRAME_RATE  # frames: the 1 s moving interval
DYNAMIC_MAX_HALF_WIDTH = 15 * FRAME_RATE  # frames: the dynamic window is searched within 15 s of the CBT
SKIP_REASONS = (
    "across_two_lanes",
    "second_cbt_in_window",
    "window_leaves_track",
    "no_lateral_motion",
    "direction_mismatch",
)


@dataclass
class ExtractionSettings:
    """How lane changes are cut out of tracks.

    :param window: 'fixed' (half_width frames either side of the CBT) or 'dynamic'
    :param half_width: frames before and after the CBT for the fixed window (75 = 3 s; the paper
        also tried 150)
    :param dynamic_speed_threshold: m/s below which the 1 s mean lateral speed ends a dynamic window
    :param dynamic_interval: frames of the moving interval of the dynamic window
    """

    window: str = "fixed"
    half_width: int = DEFAULT_HALF_WIDTH
    dynamic_speed_threshold: float = DYNAMIC_SPEED_THRESHOLD
    dynamic_interval: int = DYNAMIC_INTERVAL

    def __post_init__(self) -> None:
        if self.window not in WINDOW_KINDS:
            raise ValueError(f"unknown window {self.window!r}; valid: {', '.join(WINDOW_KINDS)}")
        if self.half_width <= 0 or (2 * self.half_width) % POINTS:
            raise ValueError(
                f"half_width must be a positive number of frames with 2*half_width divisible by "
                f"{POINTS} (e.g. 75 or 150), got {self.half_width}"
            )
        if self.dynamic_speed_threshold <= 0 or self.dynamic_interval < 1:
            raise ValueError("dynamic_speed_threshold must be > 0 and dynamic_interval >= 1")


@dataclass
class RecordingLaneChanges:
    """The lane changes of one recording, before labelling."""

    positions: np.ndarray
    vehicle_type: np.ndarray
    direction: np.ndarray
    speed_ratio: np.ndarray
    vehicle_id: np.ndarray
    cbt_frame: np.ndarray
    duration: np.ndarray
    recording_id: int
    crossings: int = 0
    skipped: Counter = field(default_factory=Counter)


def _vehicle_frame_signs(driving_direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signs that turn image axes into (longitudinal, left) for each driving direction.

    The upper carriageway drives toward -x, and with the image's y axis pointing down its
    driver's left is +y; the lower one drives toward +x and its driver's left is -y.
    """
    upper = driving_direction == UPPER
    return np.where(upper, -1.0, 1.0), np.where(upper, 1.0, -1.0)


def _centred_moving_mean(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, width: int) -> np.ndarray:
    """Mean over the `width` rows centred on each row, NaN where that leaves the row's track."""
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    half = width // 2
    rows = np.arange(len(values))
    low, high = rows - half, rows + (width - half)
    inside = (low >= starts) & (high <= ends)
    mean = np.full(len(values), np.nan)
    mean[inside] = (cumulative[high[inside]] - cumulative[low[inside]]) / width
    return mean


def _first_below(means: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(index of the first entry per row below threshold, found?) scanning each row left to right.

    A NaN (outside the track) before any value below the threshold means not found.
    """
    below = means < threshold
    outside = np.isnan(means)
    first_below = np.where(below.any(axis=1), below.argmax(axis=1), means.shape[1])
    first_outside = np.where(outside.any(axis=1), outside.argmax(axis=1), means.shape[1])
    return first_below, first_below < first_outside


@dataclass(frozen=True)
class _Tracks:
    """A recording's rows as arrays, with each row's track bounds (rows sorted by id, frame)."""

    vehicle: np.ndarray
    frame: np.ndarray
    lane: np.ndarray
    new_track: np.ndarray  # the row starts a track
    start_row: np.ndarray  # first row of the row's track
    end_row: np.ndarray  # one past its last row

    @classmethod
    def of(cls, recording: HighDRecording) -> _Tracks:
        tracks = recording.tracks
        vehicle = tracks["id"].to_numpy()
        frame = tracks["frame"].to_numpy()
        n_rows = len(tracks)
        new_track = np.ones(n_rows, dtype=bool)
        new_track[1:] = vehicle[1:] != vehicle[:-1]
        if np.any(np.diff(frame)[~new_track[1:]] != 1):
            raise ValueError(f"recording {recording.recording_id}: frames of a track are not consecutive")
        starts = np.flatnonzero(new_track)
        lengths = np.diff(np.append(starts, n_rows))
        return cls(
            vehicle=vehicle,
            frame=frame,
            lane=tracks["laneId"].to_numpy().astype(np.int64),
            new_track=new_track,
            start_row=np.maximum.accumulate(np.where(new_track, np.arange(n_rows), 0)),
            end_row=np.repeat(starts + lengths, lengths).astype(np.int64),
        )


@dataclass
class _Windows:
    """The lane changes still kept, with what each window gives: positions, speed ratio, duration."""

    cbt_rows: np.ndarray
    lane_step: np.ndarray  # laneId after the CBT minus before
    sign_lon: np.ndarray
    sign_left: np.ndarray
    meta: pd.DataFrame  # the tracksMeta rows of the lane changers
    lon: np.ndarray | None = None
    left: np.ndarray | None = None
    ratios: np.ndarray | None = None
    duration: np.ndarray | None = None

    def keep(self, mask: np.ndarray) -> None:
        self.cbt_rows, self.lane_step = self.cbt_rows[mask], self.lane_step[mask]
        self.sign_lon, self.sign_left, self.meta = (
            self.sign_lon[mask],
            self.sign_left[mask],
            self.meta.iloc[mask],
        )


def _crossings(tracks: _Tracks, reach: int, skipped: Counter) -> tuple[np.ndarray, np.ndarray, int]:
    """(CBT rows, lane steps, laneId changes) of the lane changes to one adjacent lane that are
    alone within ``reach`` frames of their vehicle's other CBTs."""
    vehicle, lane = tracks.vehicle, tracks.lane
    cbt_rows = np.flatnonzero(~tracks.new_track & (np.diff(lane, prepend=lane[0]) != 0))
    lane_step = lane[cbt_rows] - lane[cbt_rows - 1]
    adjacent = np.abs(lane_step) == 1
    skipped["across_two_lanes"] += int(np.sum(~adjacent))
    # Another CBT of the same vehicle within the fixed window's reach on either side.
    same_vehicle_next = np.append(vehicle[cbt_rows[1:]] == vehicle[cbt_rows[:-1]], False)
    gap_next = np.append(np.diff(cbt_rows), np.iinfo(np.int64).max)
    crowded_next = same_vehicle_next & (gap_next <= reach)
    crowded = crowded_next | np.concatenate([[False], crowded_next[:-1]])
    skipped["second_cbt_in_window"] += int(np.sum(crowded & adjacent))
    keep = adjacent & ~crowded
    return cbt_rows[keep], lane_step[keep], len(cbt_rows)


def _fixed_window(
    windows: _Windows, tracks: _Tracks, recording: HighDRecording, half: int, skipped: Counter
) -> None:
    """Cut ``half`` frames either side of each CBT; 15 points every 2 * half / 15 frames."""
    rows = recording.tracks
    x, y = rows["x_center"].to_numpy(), rows["y_center"].to_numpy()
    v_lon_all, v_lat_all = rows["xVelocity"].to_numpy(), rows["yVelocity"].to_numpy()
    cbt_rows = windows.cbt_rows
    inside = (cbt_rows - half >= tracks.start_row[cbt_rows]) & (cbt_rows + half < tracks.end_row[cbt_rows])
    skipped["window_leaves_track"] += int(np.sum(~inside))
    windows.keep(inside)
    cbt_rows, sign_lon, sign_left = windows.cbt_rows, windows.sign_lon, windows.sign_left
    window_rows = cbt_rows[:, None] + np.arange(-half, half + 1)
    sample_offsets = np.arange(1, POINTS + 1) * (2 * half // POINTS)
    point_rows = window_rows[:, sample_offsets]
    origin_rows = window_rows[:, 0]
    windows.lon = sign_lon[:, None] * (x[point_rows] - x[origin_rows, None])
    windows.left = sign_left[:, None] * (y[point_rows] - y[origin_rows, None])
    windows.ratios = speed_ratio(
        sign_left[:, None] * v_lat_all[window_rows], sign_lon[:, None] * v_lon_all[window_rows]
    )
    windows.duration = np.full(len(cbt_rows), 2 * half / recording.frame_rate)


def _dynamic_window(
    windows: _Windows,
    tracks: _Tracks,
    recording: HighDRecording,
    settings: ExtractionSettings,
    skipped: Counter,
) -> None:
    """From where the 1 s mean lateral speed rises above the threshold before each CBT to where it
    falls below it after, within DYNAMIC_MAX_HALF_WIDTH frames; resampled to 15 points."""
    rows = recording.tracks
    x, y = rows["x_center"].to_numpy(), rows["y_center"].to_numpy()
    v_lon_all, v_lat_all = rows["xVelocity"].to_numpy(), rows["yVelocity"].to_numpy()
    n_rows, half = len(rows), DYNAMIC_MAX_HALF_WIDTH
    moving = _centred_moving_mean(
        np.abs(v_lat_all), tracks.start_row, tracks.end_row, settings.dynamic_interval
    )
    cbt_rows = windows.cbt_rows
    offsets = np.arange(0, half + 1)
    ahead_rows = np.minimum(cbt_rows[:, None] + offsets, n_rows - 1)
    behind_rows = np.maximum(cbt_rows[:, None] - offsets, 0)
    ahead = np.where(ahead_rows < tracks.end_row[cbt_rows, None], moving[ahead_rows], np.nan)
    behind = np.where(behind_rows >= tracks.start_row[cbt_rows, None], moving[behind_rows], np.nan)
    end_offset, end_found = _first_below(ahead, settings.dynamic_speed_threshold)
    start_offset, start_found = _first_below(behind, settings.dynamic_speed_threshold)
    no_motion = (end_offset == 0) | (start_offset == 0)
    found = end_found & start_found
    skipped["no_lateral_motion"] += int(np.sum(found & no_motion))
    skipped["window_leaves_track"] += int(np.sum(~found))
    ok = found & ~no_motion
    windows.keep(ok)
    cbt_rows, sign_lon, sign_left = windows.cbt_rows, windows.sign_lon, windows.sign_left
    start_rows, end_rows = cbt_rows - start_offset[ok], cbt_rows + end_offset[ok]
    # Resample the variable-length window to 15 points evenly spaced in time.
    fractions = np.arange(1, POINTS + 1) / POINTS
    point_times = start_rows[:, None] + fractions * (end_rows - start_rows)[:, None]
    below = np.floor(point_times).astype(np.int64)
    above = np.minimum(below + 1, end_rows[:, None])
    weight = point_times - below
    windows.lon = sign_lon[:, None] * ((1 - weight) * x[below] + weight * x[above] - x[start_rows, None])
    windows.left = sign_left[:, None] * ((1 - weight) * y[below] + weight * y[above] - y[start_rows, None])
    lengths = end_rows - start_rows + 1
    longest = int(lengths.max()) if len(lengths) else 1
    window_rows = np.minimum(start_rows[:, None] + np.arange(longest), end_rows[:, None])
    in_window = np.arange(longest) < lengths[:, None]
    v_lat = np.where(in_window, np.abs(v_lat_all[window_rows]), 0.0)
    v_lon = np.where(in_window, sign_lon[:, None] * v_lon_all[window_rows], 0.0)
    windows.ratios = v_lat.sum(axis=1) / np.maximum(v_lon.sum(axis=1), 1e-9)
    windows.duration = (end_rows - start_rows) / recording.frame_rate


def extract_recording(recording: HighDRecording, settings: ExtractionSettings) -> RecordingLaneChanges:
    """Every usable lane change of one recording, in the vehicle frame.

    :param recording: the recording
    :param settings: how lane changes are cut out
    """
    tracks = _Tracks.of(recording)
    skipped: Counter = Counter()
    cbt_rows, lane_step, crossings = _crossings(tracks, settings.half_width, skipped)
    meta = recording.tracks_meta.loc[tracks.vehicle[cbt_rows]]
    sign_lon, sign_left = _vehicle_frame_signs(meta["drivingDirection"].to_numpy())
    windows = _Windows(cbt_rows, lane_step, sign_lon, sign_left, meta)
    if settings.window == "fixed":
        _fixed_window(windows, tracks, recording, settings.half_width, skipped)
    else:
        _dynamic_window(windows, tracks, recording, settings, skipped)

    is_left = windows.left[:, -1] > 0
    # On the upper carriageway laneId grows toward the driver's left (image +y), on the lower
    # toward the right.
    lane_says_left = windows.lane_step * np.where(windows.sign_left > 0, 1, -1) > 0
    agrees = is_left == lane_says_left
    skipped["direction_mismatch"] += int(np.sum(~agrees))
    rows = windows.cbt_rows[agrees]
    return RecordingLaneChanges(
        positions=np.stack([windows.lon, windows.left], axis=-1)[agrees],
        vehicle_type=windows.meta["vehicle_type"].to_numpy()[agrees].astype("<U5"),
        direction=np.where(is_left[agrees], "left", "right"),
        speed_ratio=windows.ratios[agrees],
        vehicle_id=tracks.vehicle[rows],
        cbt_frame=tracks.frame[rows],
        duration=windows.duration[agrees],
        recording_id=recording.recording_id,
        crossings=crossings,
        skipped=skipped,
    )


def extract_lane_changes(
    recordings: Iterable[HighDRecording] | str | Path,
    window: str = "fixed",
    half_width: int = DEFAULT_HALF_WIDTH,
) -> LaneChangeDataset:
    """A labelled LaneChangeDataset from recordings (or a folder / one recording path).

    :param recordings: HighDRecording objects, or a folder of highD files, or one recording
    :param window: 'fixed' or 'dynamic'
    :param half_width: frames either side of the CBT for the fixed window
    """
    settings = ExtractionSettings(window=window, half_width=half_width)
    if isinstance(recordings, (str, Path)):
        recordings = read_recordings(recordings)
    parts, skipped, crossings = [], Counter(), 0
    for recording in recordings:
        part = extract_recording(recording, settings)
        if len(part.positions) == 0:
            warnings.warn(
                f"recording {recording.recording_id} has no usable lane change "
                f"({part.crossings} laneId changes)",
                stacklevel=2,
            )
        parts.append(part)
        skipped.update(part.skipped)
        crossings += part.crossings
    if not parts:
        raise ValueError("no recordings to extract lane changes from")
    extraction = {
        "window": settings.window,
        "half_width": settings.half_width,
        "dynamic_speed_threshold": settings.dynamic_speed_threshold,
        "dynamic_interval": settings.dynamic_interval,
        "recordings": len(parts),
        "crossings": crossings,
        "skipped": {reason: int(skipped[reason]) for reason in SKIP_REASONS},
    }
    return LaneChangeDataset(
        positions=np.concatenate([p.positions.reshape(-1, POINTS, 2) for p in parts]),
        vehicle_type=np.concatenate([p.vehicle_type for p in parts]),
        direction=np.concatenate([p.direction for p in parts]),
        speed_ratio=np.concatenate([p.speed_ratio for p in parts]),
        recording_id=np.concatenate([np.full(len(p.positions), p.recording_id) for p in parts]),
        vehicle_id=np.concatenate([p.vehicle_id for p in parts]),
        cbt_frame=np.concatenate([p.cbt_frame for p in parts]),
        duration=np.concatenate([p.duration for p in parts]),
        window=settings.window,
        extraction=extraction,
    )
