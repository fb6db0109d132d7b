"""Hand-made highD recordings for tests: one vehicle per call, every column filled."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from transfusor_env.data.highd import RECORDING_META_COLUMNS, TRACKS_COLUMNS, UPPER, write_recording

UPPER_MARKINGS = (8.5, 12.5, 16.5)
LOWER_MARKINGS = (21.0, 25.0, 29.0)


def lane_id(y_center: np.ndarray) -> np.ndarray:
    """laneId of two-lane carriageways: 1 edge, 2-3 upper lanes, 4 median, 5-6 lower lanes, 7 edge."""
    upper = 1 + np.searchsorted(UPPER_MARKINGS, y_center)
    lower = 4 + np.searchsorted(LOWER_MARKINGS, y_center)
    return np.where(y_center < (UPPER_MARKINGS[-1] + LOWER_MARKINGS[0]) / 2, upper, lower)


def vehicle_track(
    vehicle_id: int,
    lateral: np.ndarray,
    driving_direction: int,
    start_lane_centre: float,
    speed: float = 30.0,
    first_frame: int = 1,
    length: float = 4.5,
    width: float = 1.9,
) -> pd.DataFrame:
    """Rows of one vehicle; ``lateral`` is its offset to the driver's left per frame (m)."""
    n = len(lateral)
    t = np.arange(n) / 25.0
    sign_x = -1.0 if driving_direction == UPPER else 1.0
    sign_left = 1.0 if driving_direction == UPPER else -1.0
    x_center = (400.0 if driving_direction == UPPER else 10.0) + sign_x * speed * t
    y_center = start_lane_centre + sign_left * np.asarray(lateral, dtype=float)
    frame = pd.DataFrame(0.0, index=range(n), columns=list(TRACKS_COLUMNS))
    frame["frame"] = first_frame + np.arange(n)
    frame["id"] = vehicle_id
    frame["x"] = x_center - length / 2
    frame["y"] = y_center - width / 2
    frame["width"] = length
    frame["height"] = width
    frame["xVelocity"] = sign_x * speed
    frame["yVelocity"] = sign_left * np.gradient(np.asarray(lateral, dtype=float), 1 / 25.0)
    frame["laneId"] = lane_id(y_center)
    for column in ("frame", "id", "laneId", "precedingId", "followingId"):
        frame[column] = frame[column].astype(int)
    return frame


def logistic_lane_change(n_frames: int, cbt_frame: int, shift: float, duration: float = 5.0) -> np.ndarray:
    """Lateral offset of a smooth lane change of ``shift`` m crossing half-way at cbt_frame."""
    t = (np.arange(n_frames) - cbt_frame) / 25.0
    return shift / (1 + np.exp(-t * 2 * np.log(9) / duration))


def write_test_recording(
    folder: Path, tracks: list[pd.DataFrame], recording_id: int = 1, classes: dict | None = None
) -> Path:
    """Write the tracks as recording NN in folder, with tracksMeta and recordingMeta derived from them."""
    rows = pd.concat(tracks, ignore_index=True)
    meta = []
    for vehicle_id, group in rows.groupby("id"):
        meta.append(
            {
                "id": vehicle_id,
                "width": group["width"].iloc[0],
                "height": group["height"].iloc[0],
                "initialFrame": group["frame"].min(),
                "finalFrame": group["frame"].max(),
                "numFrames": len(group),
                "class": (classes or {}).get(vehicle_id, "Car"),
                "drivingDirection": 1 if group["xVelocity"].iloc[0] < 0 else 2,
                "traveledDistance": abs(group["x"].iloc[-1] - group["x"].iloc[0]),
                "minXVelocity": group["xVelocity"].abs().min(),
                "maxXVelocity": group["xVelocity"].abs().max(),
                "meanXVelocity": group["xVelocity"].abs().mean(),
                "minDHW": -1.0,
                "minTHW": -1.0,
                "minTTC": -1.0,
                "numLaneChanges": int(np.count_nonzero(np.diff(group["laneId"]))),
            }
        )
    recording = dict.fromkeys(RECORDING_META_COLUMNS, 0)
    recording.update(
        id=recording_id,
        frameRate=25,
        speedLimit=-1.0,
        month="09.2017",
        weekDay="Tue",
        startTime="08:38",
        upperLaneMarkings=";".join(map(str, UPPER_MARKINGS)),
        lowerLaneMarkings=";".join(map(str, LOWER_MARKINGS)),
    )
    return write_recording(
        folder / f"{recording_id:02d}", rows, pd.DataFrame(meta), pd.DataFrame([recording])
    )


def write_tiny_recording(folder: Path, recording_id: int = 1) -> Path:
    """A recording of four lane changes (left and right on both carriageways), 1200 rows."""
    tracks = [
        vehicle_track(1, logistic_lane_change(300, 150, 4.0), UPPER, 10.5),
        vehicle_track(2, logistic_lane_change(300, 140, -4.0), UPPER, 14.5, speed=25.0, first_frame=20),
        vehicle_track(3, logistic_lane_change(300, 160, 4.0), 2, 27.0, speed=33.0, first_frame=5),
        vehicle_track(4, logistic_lane_change(300, 150, -4.0), 2, 23.0, length=12.0, first_frame=40),
    ]
    return write_test_recording(folder, tracks, recording_id=recording_id, classes={4: "Truck"})


def cut_in_pairs_recording(folder: Path, pairs: int = 5, frames: int = 300) -> Path:
    """Recording 01 of ``pairs`` cut-ins one after the other (600 frames apart): a car changes left in
    front of a follower 30 + 10 i m behind it, closing at i m/s.

    :param folder: where the recording's three files are written
    :param pairs: cut-ins
    :param frames: frames of each vehicle, its lane change crossing at frame 150
    """
    tracks = []
    for i in range(pairs):
        first = 1 + 600 * i
        changer = vehicle_track(
            2 * i + 1, logistic_lane_change(frames, 150, 4.0, 4.0), UPPER, 10.5, speed=25.0, first_frame=first
        )
        follower = vehicle_track(2 * i + 2, np.zeros(frames), UPPER, 14.5, speed=25.0 + i, first_frame=first)
        follower["x"] += 30.0 + 10 * i
        tracks += [changer, follower]
    return write_test_recording(folder, tracks)
