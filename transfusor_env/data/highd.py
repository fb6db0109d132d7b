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
import pyarrow as pa
import pyarrow.csv as pa_csv

FRAME_RATE = 25.0

RECORDING_META_COLUMNS = (
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime", "duration",
    "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars", "numTrucks",
    "upperLaneMarkings", "lowerLaneMarkings",
)  # fmt: skip
TRACKS_META_COLUMNS = (
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
    "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
    "minDHW", "minTHW", "minTTC", "numLaneChanges",
)  # fmt: skip
TRACKS_COLUMNS = (
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
    "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
    "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
    "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId",
)  # fmt: skip
# Columns the pipeline computes with: a NaN in one of these is an error, not a guess.
_TRACKS_NUMERIC_REQUIRED = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "laneId")
VEHICLE_CLASSES = {"Car": "car", "Truck": "truck"}
UPPER, LOWER = 1, 2  # drivingDirection: upper carriageway drives toward -x, lower toward +x

_RECORDING_FILE = re.compile(r"^(\d+)_recordingMeta\.csv$")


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
    if not path.is_file():
        raise FileNotFoundError(f"highD file {path} does not exist")
    try:
        frame = pd.read_csv(path, engine="pyarrow")
    except Exception as error:  # pyarrow raises its own types for malformed CSV
        raise ValueError(f"cannot read {path} as CSV: {error}") from None
    missing = [column for column in columns if column not in frame.columns]
    if missing:
        raise ValueError(f"{path} lacks column(s) {', '.join(missing)}")
    return frame


def _require_no_nan(frame: pd.DataFrame, columns: tuple[str, ...], path: Path) -> None:
    for column in columns:
        values = pd.to_numeric(frame[column], errors="coerce")
        if values.isna().any():
            first_row = int(np.flatnonzero(values.isna().to_numpy())[0])
            raise ValueError(
                f"{path}: column {column} has a missing or non-numeric value "
                f"(first at data row {first_row + 1})"
            )


def _parse_markings(text: object, path: Path, column: str) -> np.ndarray:
    try:
        markings = np.array([float(part) for part in str(text).split(";")], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: column {column} must be ';'-separated numbers, got {text!r}") from None
    if len(markings) < 2 or np.any(np.diff(markings) <= 0):
        raise ValueError(f"{path}: column {column} needs >= 2 increasing markings, got {text!r}")
    return markings


def recording_paths(prefix: Path) -> tuple[Path, Path, Path]:
    """(tracks, tracksMeta, recordingMeta) paths of the recording NN at ``DIR/NN``."""
    return (
        prefix.with_name(f"{prefix.name}_tracks.csv"),
        prefix.with_name(f"{prefix.name}_tracksMeta.csv"),
        prefix.with_name(f"{prefix.name}_recordingMeta.csv"),
    )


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
    """Read one recording, given as ``DIR/NN`` or the path of one of its three files."""
    prefix = _recording_prefix(Path(path))
    tracks_path, tracks_meta_path, recording_meta_path = recording_paths(prefix)

    recording_meta_frame = _read_csv(recording_meta_path, RECORDING_META_COLUMNS)
    if len(recording_meta_frame) != 1:
        raise ValueError(f"{recording_meta_path} must have one data row, has {len(recording_meta_frame)}")
    _require_no_nan(recording_meta_frame, ("id", "frameRate"), recording_meta_path)
    recording_meta = recording_meta_frame.iloc[0]
    upper = _parse_markings(recording_meta["upperLaneMarkings"], recording_meta_path, "upperLaneMarkings")
    lower = _parse_markings(recording_meta["lowerLaneMarkings"], recording_meta_path, "lowerLaneMarkings")

    tracks_meta = _read_csv(tracks_meta_path, TRACKS_META_COLUMNS)
    _require_no_nan(tracks_meta, ("id", "width", "height", "drivingDirection"), tracks_meta_path)
    if tracks_meta["id"].duplicated().any():
        duplicate = int(tracks_meta.loc[tracks_meta["id"].duplicated(), "id"].iloc[0])
        raise ValueError(f"{tracks_meta_path}: column id repeats vehicle {duplicate}")
    unknown_classes = sorted(set(tracks_meta["class"].astype(str)) - set(VEHICLE_CLASSES))
    if unknown_classes:
        raise ValueError(
            f"{tracks_meta_path}: column class has unknown value(s) {unknown_classes}; "
            f"valid: {', '.join(VEHICLE_CLASSES)}"
        )
    unknown_directions = sorted(set(tracks_meta["drivingDirection"].astype(int)) - {UPPER, LOWER})
    if unknown_directions:
        raise ValueError(
            f"{tracks_meta_path}: column drivingDirection has unknown value(s) {unknown_directions}; "
            f"valid: {UPPER} (upper, toward -x), {LOWER} (lower, toward +x)"
        )
    tracks_meta = tracks_meta.set_index("id", drop=False)
    tracks_meta["vehicle_type"] = tracks_meta["class"].map(VEHICLE_CLASSES)

    tracks = _read_csv(tracks_path, TRACKS_COLUMNS)
    _require_no_nan(tracks, _TRACKS_NUMERIC_REQUIRED, tracks_path)
    track_ids = pd.unique(tracks["id"])
    not_in_meta = np.setdiff1d(track_ids, tracks_meta.index.to_numpy())
    if not_in_meta.size:
        raise ValueError(
            f"{tracks_path}: column id has vehicle(s) {not_in_meta[:5].tolist()} "
            f"that {tracks_meta_path.name} does not list"
        )
    without_rows = np.setdiff1d(tracks_meta.index.to_numpy(), track_ids)
    if without_rows.size:
        raise ValueError(
            f"{tracks_meta_path}: column id lists vehicle(s) {without_rows[:5].tolist()} "
            f"that have no rows in {tracks_path.name}"
        )
    tracks = tracks.sort_values(["id", "frame"], kind="stable", ignore_index=True)
    tracks["x_center"] = tracks["x"] + tracks["width"] / 2
    tracks["y_center"] = tracks["y"] + tracks["height"] / 2
    return HighDRecording(
        recording_id=int(recording_meta["id"]),
        frame_rate=float(recording_meta["frameRate"]),
        tracks=tracks,
        tracks_meta=tracks_meta,
        recording_meta=recording_meta,
        upper_markings=upper,
        lower_markings=lower,
    )


def find_recordings(folder: str | Path) -> list[Path]:
    """Sorted ``DIR/NN`` prefixes of the recordings in a folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"highD folder {folder} does not exist")
    prefixes = sorted(
        folder / match.group(1)
        for match in (_RECORDING_FILE.match(p.name) for p in folder.iterdir())
        if match
    )
    if not prefixes:
        raise ValueError(f"{folder} holds no highD recording (no NN_recordingMeta.csv file)")
    return prefixes


def read_recordings(path: str | Path) -> Iterator[HighDRecording]:
    """Yield the recordings of a folder one at a time (memory stays at one recording), or one recording."""
    path = Path(path)
    if not path.exists() and not path.with_name(f"{path.name}_recordingMeta.csv").exists():
        raise FileNotFoundError(f"highD folder or recording {path} does not exist")
    prefixes = find_recordings(path) if path.is_dir() else [_recording_prefix(path)]
    for prefix in prefixes:
        yield read_recording(prefix)


def _write_csv(frame: pd.DataFrame, path: Path) -> None:
    floats = frame.select_dtypes("float").columns
    frame = frame.copy()
    frame[floats] = frame[floats].round(2)
    # highD's files quote nothing, header included.
    options = pa_csv.WriteOptions(include_header=False, quoting_style="none")
    with path.open("wb") as handle:
        handle.write((",".join(frame.columns) + "\n").encode())
        pa_csv.write_csv(pa.Table.from_pandas(frame, preserve_index=False), handle, options)


def write_recording(
    prefix: str | Path, tracks: pd.DataFrame, tracks_meta: pd.DataFrame, recording_meta: pd.DataFrame
) -> Path:
    """Write the three files of recording ``DIR/NN`` (floats with 2 decimals, as highD); returns DIR/NN."""
    prefix = Path(prefix)
    for frame, columns, path in zip(
        (tracks, tracks_meta, recording_meta),
        (TRACKS_COLUMNS, TRACKS_META_COLUMNS, RECORDING_META_COLUMNS),
        recording_paths(prefix),
        strict=True,
    ):
        missing = [column for column in columns if column not in frame.columns]
        if missing:
            raise ValueError(f"cannot write {path.name}: missing column(s) {', '.join(missing)}")
        _write_csv(frame[list(columns)], path)
    return prefix
