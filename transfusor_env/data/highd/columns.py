"""highD's file layout: the three files of a recording, their columns, and the format's constants."""

from __future__ import annotations

import re
from pathlib import Path

FRAME_RATE = 25  # frames per second of every highD recording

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
# Columns that hold text; every other column of the three files is numeric, and a missing,
# non-numeric or non-finite cell there is an error naming the file, the column and the row.
TEXT_COLUMNS = {"month", "weekDay", "startTime", "upperLaneMarkings", "lowerLaneMarkings", "class"}
VEHICLE_CLASSES = {"Car": "car", "Truck": "truck"}
UPPER, LOWER = 1, 2  # drivingDirection: upper carriageway drives toward -x, lower toward +x

RECORDING_FILE = re.compile(r"^(\d+)_recordingMeta\.csv$")
HIGHD_FILE = re.compile(r"^\d+_(tracks|tracksMeta|recordingMeta)\.csv$")


def recording_paths(prefix: Path) -> tuple[Path, Path, Path]:
    """(tracks, tracksMeta, recordingMeta) paths of the recording NN at ``DIR/NN``.

    :param prefix: ``DIR/NN``
    """
    return (
        prefix.with_name(f"{prefix.name}_tracks.csv"),
        prefix.with_name(f"{prefix.name}_tracksMeta.csv"),
        prefix.with_name(f"{prefix.name}_recordingMeta.csv"),
    )
