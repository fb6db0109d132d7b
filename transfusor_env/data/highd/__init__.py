"""The highD format: its columns (:mod:`.columns`), reading (:mod:`.read`) and writing
(:mod:`.write`, :mod:`.neighbours`) of recordings (NN_tracks.csv, NN_tracksMeta.csv,
NN_recordingMeta.csv)."""

from transfusor_env.data.highd.columns import (
    FRAME_RATE,
    HIGHD_FILE,
    LOWER,
    RECORDING_META_COLUMNS,
    TEXT_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    UPPER,
    VEHICLE_CLASSES,
    recording_paths,
)
from transfusor_env.data.highd.neighbours import compute_neighbours
from transfusor_env.data.highd.read import (
    HighDRecording,
    find_recordings,
    read_recording,
    read_recordings,
    recording_files,
)
from transfusor_env.data.highd.write import RecordingFacts, recording_meta, tracks_meta, write_recording

__all__ = [
    "FRAME_RATE",
    "HIGHD_FILE",
    "LOWER",
    "RECORDING_META_COLUMNS",
    "TEXT_COLUMNS",
    "TRACKS_COLUMNS",
    "TRACKS_META_COLUMNS",
    "UPPER",
    "VEHICLE_CLASSES",
    "HighDRecording",
    "RecordingFacts",
    "compute_neighbours",
    "find_recordings",
    "read_recording",
    "read_recordings",
    "recording_files",
    "recording_meta",
    "recording_paths",
    "tracks_meta",
    "write_recording",
]
