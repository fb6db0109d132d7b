"""Read recordings in the real highD format (NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv).

Everything is read in whole columns with pandas (pyarrow engine); nothing loops over frames.
The bounding-box corner (x, y) becomes the centre (x + width/2, y + height/2); ``width`` is
the extent along x (the vehicle's length) and ``height`` the extent along y.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from transfusor_env.data.highd.columns import (
    LOWER,
    RECORDING_FILE,
    RECORDING_META_COLUMNS,
    TEXT_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    UPPER,
    VEHICLE_CLASSES,
    recording_paths,
)
from transfusor_env.limits import (
    HIGHD_FRAME_RATE_RANGE,
    MAX_HIGHD_ACCELERATION,
    MAX_HIGHD_POSITION,
    MAX_HIGHD_REVERSE_SPEED,
    MAX_HIGHD_SPEED,
    MAX_HIGHD_VEHICLE_SIZE,
)

# Physical ranges of numeric columns, column -> (low, high, unit, low excluded); the bounds and
# their reasons are in transfusor_env/limits.py. A finite but absurd cell (a yVelocity of 1e30
# relabels its whole (type, direction) group; a negative width moves the centre) is an error
# naming the file, the column and the row. Columns left out (distances, headways, TTC, frame
# numbers, counts) are only required to be finite.
_SPEED = (-MAX_HIGHD_SPEED, MAX_HIGHD_SPEED, "m/s", False)
_POSITION = (-MAX_HIGHD_POSITION, MAX_HIGHD_POSITION, "m", False)
_SIZE = (0.0, MAX_HIGHD_VEHICLE_SIZE, "m", True)
_ACCELERATION = (-MAX_HIGHD_ACCELERATION, MAX_HIGHD_ACCELERATION, "m/s^2", False)
TRACKS_RANGES: dict[str, tuple[float, float, str, bool]] = {  # (low, high, unit, low excluded)
    "x": _POSITION,
    "y": _POSITION,
    "width": _SIZE,
    "height": _SIZE,
    "xVelocity": _SPEED,
    "yVelocity": _SPEED,
    "xAcceleration": _ACCELERATION,
    "yAcceleration": _ACCELERATION,
    "precedingXVelocity": _SPEED,
}
TRACKS_META_RANGES: dict[str, tuple[float, float, str, bool]] = {
    "width": _SIZE,
    "height": _SIZE,
    "minXVelocity": _SPEED,
    "maxXVelocity": _SPEED,
    "meanXVelocity": _SPEED,
}


@dataclass
class HighDRecording:
    """One highD recording.

    :param recording_id: the recording's id (the NN of its file names)
    :param frame_rate: frames per second (25 in highD)
    :param tracks: one row per vehicle per frame, sorted by (id, frame), with x_center/y_center added
    :param tracks_meta: one row per vehicle, indexed by id, with vehicle_type ('car'/'truck')
    :param recording_meta: the single row of NN_recordingMeta.csv
    :param upper_markings: y of the upper carriageway's lane markings, top to bottom
    :param lower_markings: y of the lower carriageway's lane markings, top to bottom
    """

    recording_id: int
    frame_rate: float
    tracks: pd.DataFrame
    tracks_meta: pd.DataFrame
    recording_meta: pd.Series
    upper_markings: np.ndarray
    lower_markings: np.ndarray

    @property
    def lanes_per_carriageway(self) -> tuple[int, int]:
        return len(self.upper_markings) - 1, len(self.lower_markings) - 1


def _read_csv(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """The file's columns, numeric ones as numbers; a file without data rows is an error."""
    if not path.is_file():
        raise FileNotFoundError(f"highD file {path} does not exist")
    try:
        frame = pd.read_csv(path, engine="pyarrow")
    except Exception as error:  # pyarrow raises its own types for malformed CSV
        raise ValueError(f"cannot read {path} as CSV: {error}") from None
    missing = [column for column in columns if column not in frame.columns]
    if missing:
        raise ValueError(f"{path} lacks column(s) {', '.join(missing)}")
    if frame.empty:
        raise ValueError(f"{path} has a header but no data rows")
    _require_finite(frame, [column for column in columns if column not in TEXT_COLUMNS], path)
    return frame


def _require_finite(frame: pd.DataFrame, columns: list[str], path: Path) -> None:
    """Every cell of the numeric columns is a finite number that fits a float32 (positions are
    float32); a column pyarrow read as text becomes numbers, or its first bad cell is named."""
    largest = np.finfo(np.float32).max
    for column in columns:
        values = frame[column]
        if pd.api.types.is_integer_dtype(values) and not pd.api.types.is_bool_dtype(values):
            continue  # integers are finite, and highD's fit a float32
        numbers = values if pd.api.types.is_float_dtype(values) else pd.to_numeric(values, errors="coerce")
        array = numbers.to_numpy(dtype=np.float64, na_value=np.nan)
        if np.isfinite(array).all() and np.abs(array).max() <= largest:
            if numbers is not values:
                frame[column] = numbers
            continue
        row = int(np.flatnonzero(~np.isfinite(array) | (np.abs(array) > largest))[0])
        raise ValueError(
            f"{path}: column {column} has a missing, non-numeric, infinite or too large value "
            f"{_show(values.iloc[row])} (first at data row {row + 1})"
        )


Ranges = dict[str, tuple[float, float, str, bool]]


def _require_ranges(frame: pd.DataFrame, ranges: Ranges, path: Path) -> None:
    """Every cell of the columns in ``ranges`` lies in its physical range (frame's rows in file order)."""
    for column, (low, high, unit, low_excluded) in ranges.items():
        values = frame[column].to_numpy(dtype=np.float64)
        outside = ((values <= low) if low_excluded else (values < low)) | (values > high)
        if outside.any():
            row = _first_row(outside)
            bound = f"> {low:g} and <= {high:g}" if low_excluded else f"in [{low:g}, {high:g}]"
            raise ValueError(
                f"{path}: column {column} has {_show(frame[column].iloc[row - 1])} (first at data row "
                f"{row}); a physical value must be {bound} {unit}"
            )


def _show(value: object) -> str:
    """A cell's value for an error message: 7, not np.int64(7)."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def _first_row(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0]) + 1


def _parse_markings(text: object, path: Path, column: str) -> np.ndarray:
    try:
        markings = np.array([float(part) for part in str(text).split(";")], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: column {column} must be ';'-separated numbers, got {text!r}") from None
    if len(markings) < 2 or not np.isfinite(markings).all() or np.any(np.diff(markings) <= 0):
        raise ValueError(f"{path}: column {column} needs >= 2 increasing finite markings, got {text!r}")
    if np.abs(markings).max() > MAX_HIGHD_POSITION:
        raise ValueError(
            f"{path}: column {column} has a marking beyond the physical range "
            f"[{-MAX_HIGHD_POSITION:g}, {MAX_HIGHD_POSITION:g}] m: {text!r}"
        )
    return markings


def _recording_prefix(path: Path) -> Path:
    """``DIR/NN`` from DIR/NN or any of the recording's three file names."""
    match = re.match(r"^(\d+)(_tracks|_tracksMeta|_recordingMeta)?(\.csv)?$", path.name)
    if match is None:
        raise ValueError(
            f"{path} is not a highD recording: expected DIR/NN or DIR/NN_tracks.csv, "
            "NN_tracksMeta.csv, NN_recordingMeta.csv"
        )
    return path.with_name(match.group(1))


def read_recording(path: str | Path) -> HighDRecording:
    """Read one recording, given as ``DIR/NN`` or the path of one of its three files.

    Every numeric cell must be finite, and speeds, accelerations, sizes, positions and the frame rate
    physically possible (:data:`TRACKS_RANGES`, :data:`TRACKS_META_RANGES`); each xVelocity must go
    the vehicle's drivingDirection; the recordingMeta id must be the NN of the
    file names; each vehicle's initialFrame, finalFrame and numFrames must match its rows, whose
    frames are consecutive. A violation is a ValueError naming the file, the column and the row.

    :param path: ``DIR/NN`` or one of the recording's three files
    """
    prefix = _recording_prefix(Path(path))
    tracks_path, tracks_meta_path, recording_meta_path = recording_paths(prefix)
    recording_meta = _read_recording_meta(recording_meta_path, int(prefix.name))
    upper = _parse_markings(recording_meta["upperLaneMarkings"], recording_meta_path, "upperLaneMarkings")
    lower = _parse_markings(recording_meta["lowerLaneMarkings"], recording_meta_path, "lowerLaneMarkings")
    tracks_meta = _read_tracks_meta(tracks_meta_path)
    tracks = _read_tracks(tracks_path, tracks_meta, tracks_meta_path)
    return HighDRecording(
        recording_id=int(recording_meta["id"]),
        frame_rate=float(recording_meta["frameRate"]),
        tracks=tracks,
        tracks_meta=tracks_meta,
        recording_meta=recording_meta,
        upper_markings=upper,
        lower_markings=lower,
    )


def _read_recording_meta(path: Path, recording_id: int) -> pd.Series:
    """The recordingMeta row: one row, the file name's id, a positive frame rate."""
    frame = _read_csv(path, RECORDING_META_COLUMNS)
    if len(frame) != 1:
        raise ValueError(f"{path} must have one data row, has {len(frame)}")
    recording_meta = frame.iloc[0]
    if recording_meta["id"] != recording_id:
        raise ValueError(
            f"{path}: column id is {_show(recording_meta['id'])} (data row 1), but the file "
            f"name says recording {recording_id}"
        )
    low, high = HIGHD_FRAME_RATE_RANGE
    if not low <= recording_meta["frameRate"] <= high:
        raise ValueError(
            f"{path}: column frameRate must be in [{low:g}, {high:g}] frames per second (highD records "
            f"25), got {_show(recording_meta['frameRate'])} (data row 1)"
        )
    return recording_meta


def _read_tracks_meta(path: Path) -> pd.DataFrame:
    """The tracksMeta rows indexed by id, with vehicle_type: unique ids, known classes and directions."""
    tracks_meta = _read_csv(path, TRACKS_META_COLUMNS)
    _require_ranges(tracks_meta, TRACKS_META_RANGES, path)
    if tracks_meta["id"].duplicated().any():
        row = _first_row(tracks_meta["id"].duplicated().to_numpy())
        raise ValueError(
            f"{path}: column id repeats vehicle {_show(tracks_meta['id'].iloc[row - 1])} (data row {row})"
        )
    classes = tracks_meta["class"].astype(str)
    unknown_classes = ~classes.isin(list(VEHICLE_CLASSES)).to_numpy()
    if unknown_classes.any():
        row = _first_row(unknown_classes)
        raise ValueError(
            f"{path}: column class has unknown value {_show(classes.iloc[row - 1])} "
            f"(first at data row {row}); valid: {', '.join(VEHICLE_CLASSES)}"
        )
    unknown_directions = ~tracks_meta["drivingDirection"].isin([UPPER, LOWER]).to_numpy()
    if unknown_directions.any():
        row = _first_row(unknown_directions)
        raise ValueError(
            f"{path}: column drivingDirection has unknown value "
            f"{_show(tracks_meta['drivingDirection'].iloc[row - 1])} (first at data row {row}); "
            f"valid: {UPPER} (upper, toward -x), {LOWER} (lower, toward +x)"
        )
    tracks_meta["drivingDirection"] = tracks_meta["drivingDirection"].astype(np.int64)
    tracks_meta = tracks_meta.set_index("id", drop=False)
    tracks_meta["vehicle_type"] = tracks_meta["class"].map(VEHICLE_CLASSES)
    return tracks_meta


def _read_tracks(path: Path, tracks_meta: pd.DataFrame, tracks_meta_path: Path) -> pd.DataFrame:
    """The tracks rows sorted by (id, frame), with x_center and y_center: integer frames, ids and
    lanes, the same vehicles as tracksMeta, frames that agree with it."""
    tracks = _read_csv(path, TRACKS_COLUMNS)
    _require_ranges(tracks, TRACKS_RANGES, path)
    for column in ("frame", "id", "laneId"):
        fractional = (tracks[column] % 1 != 0).to_numpy()
        if fractional.any():
            row = _first_row(fractional)
            raise ValueError(
                f"{path}: column {column} must hold integers, got "
                f"{_show(tracks[column].iloc[row - 1])} (first at data row {row})"
            )
    track_ids = pd.unique(tracks["id"])
    not_in_meta = ~np.isin(tracks["id"].to_numpy(), tracks_meta.index.to_numpy())
    if not_in_meta.any():
        row = _first_row(not_in_meta)
        unlisted = pd.unique(tracks["id"].to_numpy()[not_in_meta])[:5].tolist()
        raise ValueError(
            f"{path}: column id has vehicle(s) {unlisted} (first at data row {row}) "
            f"that {tracks_meta_path.name} does not list"
        )
    without_rows = ~np.isin(tracks_meta.index.to_numpy(), track_ids)
    if without_rows.any():
        row = _first_row(without_rows)
        raise ValueError(
            f"{tracks_meta_path}: column id lists vehicle(s) {tracks_meta.index[without_rows][:5].tolist()} "
            f"(first at data row {row}) that have no rows in {path.name}"
        )
    _check_driving_direction(tracks, tracks_meta, path, tracks_meta_path)
    tracks = tracks.sort_values(["id", "frame"], kind="stable")
    _check_track_frames(tracks, tracks_meta, path, tracks_meta_path)
    tracks = tracks.reset_index(drop=True)
    tracks["x_center"] = tracks["x"] + tracks["width"] / 2
    tracks["y_center"] = tracks["y"] + tracks["height"] / 2
    return tracks


def _check_driving_direction(
    tracks: pd.DataFrame, tracks_meta: pd.DataFrame, tracks_path: Path, tracks_meta_path: Path
) -> None:
    """Each row's xVelocity goes the way of its vehicle's drivingDirection (upper: toward -x, lower:
    toward +x), to within standstill noise: a flipped sign would turn the lane change around."""
    direction = tracks_meta["drivingDirection"].reindex(tracks["id"].to_numpy()).to_numpy()
    along = tracks["xVelocity"].to_numpy(dtype=np.float64) * np.where(direction == UPPER, -1.0, 1.0)
    backward = along < -MAX_HIGHD_REVERSE_SPEED
    if backward.any():
        row = _first_row(backward)
        vehicle = tracks["id"].iloc[row - 1]
        toward = "-x" if direction[row - 1] == UPPER else "+x"
        raise ValueError(
            f"{tracks_path}: column xVelocity is {_show(tracks['xVelocity'].iloc[row - 1])} (first at data "
            f"row {row}), but vehicle {_show(vehicle)} drives toward {toward} (drivingDirection "
            f"{_show(direction[row - 1])} in {tracks_meta_path.name}); its sign is flipped"
        )


def _check_track_frames(
    tracks: pd.DataFrame, tracks_meta: pd.DataFrame, tracks_path: Path, tracks_meta_path: Path
) -> None:
    """Each vehicle's rows (sorted by id, frame; index = data row - 1) have consecutive frames that
    agree with its initialFrame, finalFrame and numFrames."""
    vehicle = tracks["id"].to_numpy()
    frame = tracks["frame"].to_numpy()
    same_vehicle = vehicle[1:] == vehicle[:-1]
    gap = same_vehicle & (np.diff(frame) != 1)
    if gap.any():
        position = int(np.flatnonzero(gap)[0]) + 1
        row = int(tracks.index[position]) + 1
        raise ValueError(
            f"{tracks_path}: column frame of vehicle {_show(vehicle[position])} jumps from "
            f"{_show(frame[position - 1])} to {_show(frame[position])} (data row {row}); a vehicle's frames "
            "must be consecutive"
        )
    extent = tracks.groupby("id")["frame"].agg(["min", "max", "size"])
    for column, statistic in (("initialFrame", "min"), ("finalFrame", "max"), ("numFrames", "size")):
        stated = tracks_meta[column].to_numpy()
        actual = extent[statistic].reindex(tracks_meta.index).to_numpy()
        wrong = stated != actual
        if wrong.any():
            row = _first_row(wrong)
            raise ValueError(
                f"{tracks_meta_path}: column {column} of vehicle {_show(tracks_meta.index[row - 1])} is "
                f"{_show(stated[row - 1])} (data row {row}), but {tracks_path.name} has "
                f"{_show(actual[row - 1])}"
            )


def find_recordings(folder: str | Path) -> list[Path]:
    """Sorted ``DIR/NN`` prefixes of the recordings in a folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"highD folder {folder} does not exist")
    prefixes = sorted(
        folder / match.group(1) for match in (RECORDING_FILE.match(p.name) for p in folder.iterdir()) if match
    )
    if not prefixes:
        raise ValueError(f"{folder} holds no highD recording (no NN_recordingMeta.csv file)")
    return prefixes


def recording_files(path: str | Path) -> list[Path]:
    """The files :func:`read_recordings` reads for a folder or one recording (e.g. to protect them)."""
    path = Path(path)
    prefixes = find_recordings(path) if path.is_dir() else [_recording_prefix(path)]
    return [file for prefix in prefixes for file in recording_paths(prefix)]


def read_recordings(path: str | Path) -> Iterator[HighDRecording]:
    """Yield the recordings of a folder one at a time (memory stays at one recording), or one recording."""
    path = Path(path)
    if not path.exists() and not path.with_name(f"{path.name}_recordingMeta.csv").exists():
        raise FileNotFoundError(f"highD folder or recording {path} does not exist")
    prefixes = find_recordings(path) if path.is_dir() else [_recording_prefix(path)]
    for prefix in prefixes:
        yield read_recording(prefix)
