"""Write recordings in the real highD format, and the columns highD derives from a vehicle's rows.

:func:`write_recording` writes the three files (floats with 2 decimals, as highD);
:func:`tracks_meta` and :func:`recording_meta` compute the per-vehicle and per-recording
summaries highD stores beside the tracks; :mod:`transfusor_env.data.highd.neighbours` computes
the neighbour columns of the tracks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv

from transfusor_env.data.highd.columns import (
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    VEHICLE_CLASSES,
    recording_paths,
)
from transfusor_env.files import staged

CLASS_NAMES = {vehicle_type: name for name, vehicle_type in VEHICLE_CLASSES.items()}  # "car" -> "Car"


@dataclass(frozen=True)
class RecordingFacts:
    """What a recordingMeta row states that the tracks do not imply.

    :param location_id: highD's location of the recording (1-6)
    :param speed_limit: m/s, -1 where the road has none
    :param month: ``MM.YYYY``
    :param week_day: ``Mon`` .. ``Sun``
    :param start_time: ``HH:MM``
    """

    location_id: int
    speed_limit: float
    month: str
    week_day: str
    start_time: str


def tracks_meta(tracks: pd.DataFrame, vehicle_type: pd.Series, driving_direction: pd.Series) -> pd.DataFrame:
    """The tracksMeta rows (one per vehicle, by id) of a recording's tracks.

    :param tracks: the recording's tracks (highD's columns)
    :param vehicle_type: 'car' or 'truck' per vehicle, indexed by id
    :param driving_direction: highD's drivingDirection (UPPER or LOWER) per vehicle, indexed by id
    """
    grouped = tracks.groupby("id", sort=True)
    speed = tracks["xVelocity"].abs()
    lane_changes = grouped["laneId"].agg(lambda lanes: int(np.count_nonzero(np.diff(lanes.to_numpy()))))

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
            "class": vehicle_type.map(CLASS_NAMES),
            "drivingDirection": driving_direction,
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


def recording_meta(
    recording_id: int,
    frame_rate: float,
    tracks: pd.DataFrame,
    meta: pd.DataFrame,
    markings: tuple[np.ndarray, np.ndarray],
    facts: RecordingFacts,
) -> pd.DataFrame:
    """The single recordingMeta row of a recording.

    :param recording_id: the recording's id
    :param frame_rate: frames per second of the tracks
    :param tracks: the recording's tracks
    :param meta: its tracksMeta rows
    :param markings: y of the (upper, lower) carriageway's lane markings, top to bottom
    :param facts: what the tracks do not imply (location, speed limit, date and time)
    """
    is_truck = meta["class"] == CLASS_NAMES["truck"]
    upper, lower = markings
    row = {
        "id": recording_id,
        "frameRate": frame_rate,
        "locationId": facts.location_id,
        "speedLimit": facts.speed_limit,
        "month": facts.month,
        "weekDay": facts.week_day,
        "startTime": facts.start_time,
        "duration": (tracks["frame"].max() - tracks["frame"].min() + 1) / frame_rate,
        "totalDrivenDistance": float(meta["traveledDistance"].sum()),
        "totalDrivenTime": float(meta["numFrames"].sum() / frame_rate),
        "numVehicles": len(meta),
        "numCars": int((~is_truck).sum()),
        "numTrucks": int(is_truck.sum()),
        "upperLaneMarkings": ";".join(f"{m:.2f}" for m in upper),
        "lowerLaneMarkings": ";".join(f"{m:.2f}" for m in lower),
    }
    return pd.DataFrame([row])[list(RECORDING_META_COLUMNS)]


def _write_csv(frame: pd.DataFrame, path: Path) -> None:
    floats = frame.select_dtypes("float").columns
    frame = frame.copy()
    frame[floats] = frame[floats].round(2)
    # highD's files quote nothing, header included.
    options = pa_csv.WriteOptions(include_header=False, quoting_style="none")
    with staged(path) as temporary, temporary.open("wb") as handle:
        handle.write((",".join(frame.columns) + "\n").encode())
        pa_csv.write_csv(pa.Table.from_pandas(frame, preserve_index=False), handle, options)


def write_recording(
    prefix: str | Path, tracks: pd.DataFrame, tracks_meta: pd.DataFrame, recording_meta: pd.DataFrame
) -> Path:
    """Write the three files of recording ``DIR/NN`` (floats with 2 decimals, as highD); returns DIR/NN.

    :param prefix: ``DIR/NN``
    :param tracks: the tracks rows
    :param tracks_meta: the tracksMeta rows
    :param recording_meta: the recordingMeta row
    """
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
