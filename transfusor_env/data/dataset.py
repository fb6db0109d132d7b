"""LaneChangeDataset: labelled lane changes in the vehicle frame, npz save/load, splits.

Positions are (N, 15, 2) in metres in the vehicle frame (origin at the window's first frame,
+x along the driving direction, +y to the driver's left), one point every ``time_step``
seconds after the origin. Increments are point k minus point k-1, the first minus the origin.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from transfusor_env.data.labelling import AggressivenessThresholds, table1_rows
from transfusor_env.files import staged
from transfusor_env.labels import DIRECTIONS, LABELS, VEHICLE_TYPES, Label
from transfusor_env.limits import MAX_SPEED_RATIO, MAX_TRAJECTORY_SPEED, MAX_WINDOW_DURATION

FORMAT_VERSION = 1
WINDOW_KINDS = ("fixed", "dynamic")
# m/s: a recording whose lane changes start slower than this (median) is congested traffic.
CONGESTED_RECORDING_SPEED = 20.0
_ARRAY_FIELDS = (
    "positions",
    "vehicle_type",
    "direction",
    "speed_ratio",
    "recording_id",
    "vehicle_id",
    "cbt_frame",
    "duration",
)
_NUMBER_FIELDS = ("speed_ratio", "recording_id", "vehicle_id", "cbt_frame", "duration")


def _refuse_first(path: Path, name: str, values: np.ndarray, bad: np.ndarray, valid: str) -> None:
    """ValueError naming the file, the array, the first lane change (index) where ``bad`` and its value.

    :param values: (N,) one value per lane change, as shown in the message
    :param bad: (N,) where the value is not valid
    :param valid: what a valid value is
    """
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{path}: array {name} holds {values[index].item()!r} at index {index}; {valid}")


def _check_physical(arrays: dict[str, np.ndarray], path: Path) -> None:
    """A stored dataset's numbers are physically possible: a tampered file's 1e300 speed ratio or
    negative duration would relabel or rescale everything downstream (bounds in limits.py)."""
    try:
        positions = np.asarray(arrays["positions"], dtype=np.float64).reshape(-1, 15, 2)
        numbers = {name: np.asarray(arrays[name], dtype=np.float64).reshape(-1) for name in _NUMBER_FIELDS}
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: an array is not numbers of the expected shape: {error}") from None
    ratio, duration = numbers["speed_ratio"], numbers["duration"]
    valid_ratio = np.isfinite(ratio) & (ratio >= 0) & (ratio <= MAX_SPEED_RATIO)
    _refuse_first(path, "speed_ratio", ratio, ~valid_ratio,
                  f"a speed ratio mean(|v_lat|) / mean(v_lon) is in [0, {MAX_SPEED_RATIO:g}]")  # fmt: skip
    valid_duration = np.isfinite(duration) & (duration > 0) & (duration <= MAX_WINDOW_DURATION)
    _refuse_first(path, "duration", duration, ~valid_duration,
                  f"a window's duration must be > 0 and <= {MAX_WINDOW_DURATION:g} s")  # fmt: skip
    for name in ("recording_id", "vehicle_id", "cbt_frame"):
        stored = np.asarray(arrays[name]).reshape(-1)  # shown as stored: -1, not -1.0
        _refuse_first(path, name, stored, ~(numbers[name] >= 0), "ids and frames must be >= 0")
    # The largest step of each lane change's points (the first from the origin), in m.
    increments = np.diff(positions, axis=1, prepend=np.zeros_like(positions[:, :1]))
    steps = np.abs(increments).max(axis=(1, 2), initial=0.0)
    _refuse_first(path, "positions", steps, ~np.isfinite(steps), "positions must be finite")
    if len(steps) == len(duration):  # else the dataclass reports the mismatch
        too_fast = steps / (duration / 15.0) > MAX_TRAJECTORY_SPEED
        _refuse_first(path, "positions", steps, too_fast,
                      f"a lane change's points are at most {MAX_TRAJECTORY_SPEED:g} m/s x its time step "
                      "apart (its largest step, in m, is shown)")  # fmt: skip


@dataclass
class LaneChangeDataset:
    """Labelled lane changes.

    :param positions: (N, 15, 2) points in metres in the vehicle frame, origin excluded
    :param vehicle_type: (N,) 'car' or 'truck'
    :param direction: (N,) 'left' or 'right'
    :param speed_ratio: (N,) mean(|v_lat|) / mean(v_lon) over the window
    :param recording_id: (N,) highD recording id
    :param vehicle_id: (N,) highD track id
    :param cbt_frame: (N,) frame of the crossing-boundary time
    :param duration: (N,) window length in seconds (6.0 for the default fixed window)
    :param window: 'fixed' or 'dynamic'
    :param thresholds: aggressiveness thresholds; None fits them on this data
    :param extraction: how the lane changes were extracted (settings and skip counts)
    """

    positions: np.ndarray
    vehicle_type: np.ndarray
    direction: np.ndarray
    speed_ratio: np.ndarray
    recording_id: np.ndarray
    vehicle_id: np.ndarray
    cbt_frame: np.ndarray
    duration: np.ndarray
    window: str = "fixed"
    thresholds: AggressivenessThresholds | None = None
    extraction: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.window not in WINDOW_KINDS:
            raise ValueError(f"unknown window kind {self.window!r}; valid: {', '.join(WINDOW_KINDS)}")
        self.positions = np.asarray(self.positions, dtype=np.float32).reshape(-1, 15, 2)
        n = len(self.positions)
        self.vehicle_type = np.asarray(self.vehicle_type, dtype="<U5")
        self.direction = np.asarray(self.direction, dtype="<U5")
        self.speed_ratio = np.asarray(self.speed_ratio, dtype=np.float64)
        self.recording_id = np.asarray(self.recording_id, dtype=np.int64)
        self.vehicle_id = np.asarray(self.vehicle_id, dtype=np.int64)
        self.cbt_frame = np.asarray(self.cbt_frame, dtype=np.int64)
        self.duration = np.asarray(self.duration, dtype=np.float64)
        for name in _ARRAY_FIELDS[1:]:
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries, positions has {n}")
        for name, values, choices in (
            ("vehicle_type", self.vehicle_type, VEHICLE_TYPES),
            ("direction", self.direction, DIRECTIONS),
        ):
            bad = sorted(set(values.tolist()) - set(choices))
            if bad:
                raise ValueError(f"unknown {name} {bad}; valid choices: {', '.join(choices)}")
        if self.thresholds is None and n:
            self.thresholds = AggressivenessThresholds.fit(
                self.speed_ratio, self.vehicle_type, self.direction
            )
        self.aggressiveness = (
            self.thresholds.classify(self.speed_ratio, self.vehicle_type, self.direction)
            if n
            else np.zeros(0, dtype="<U6")
        )
        self.labels = np.array(
            [
                Label(t, d, a).index
                for t, d, a in zip(self.vehicle_type, self.direction, self.aggressiveness, strict=True)
            ],
            dtype=np.int64,
        )

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def time_step(self) -> np.ndarray:
        """(N,) seconds between consecutive points."""
        return self.duration / 15.0

    @property
    def increments(self) -> np.ndarray:
        """(N, 15, 2) point k minus point k-1; the first increment is the first point itself."""
        return np.diff(self.positions, axis=1, prepend=np.zeros_like(self.positions[:, :1]))

    @property
    def initial_speed(self) -> np.ndarray:
        """(N,) longitudinal speed of the first increment in m/s."""
        return self.positions[:, 0, 0] / self.time_step

    @property
    def label_strings(self) -> np.ndarray:
        return np.array(LABELS)[self.labels] if len(self) else np.zeros(0, dtype="<U20")

    def subset(self, mask_or_index: np.ndarray) -> LaneChangeDataset:
        """The lane changes selected by a boolean mask or index array, same thresholds."""
        return replace(self, **{name: getattr(self, name)[mask_or_index] for name in _ARRAY_FIELDS})

    def relabelled(self, thresholds: AggressivenessThresholds) -> LaneChangeDataset:
        """The same lane changes labelled with other thresholds (e.g. a training split's)."""
        return replace(self, thresholds=thresholds)

    def split_by_recording(
        self, test_fraction: float = 0.2, seed: int = 0
    ) -> tuple[LaneChangeDataset, LaneChangeDataset]:
        """(train, test) with no recording on both sides; both labelled with train's thresholds.

        Stratified by traffic: congested recordings (their lane changes' median initial speed
        below :data:`CONGESTED_RECORDING_SPEED`) and free-flowing ones each give ``test_fraction``
        of their recordings to the test split, so both splits hold slow traffic when the data does.
        """
        if not 0 < test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
        recordings = np.unique(self.recording_id)
        if len(recordings) < 2:
            raise ValueError(
                f"a split by recording needs at least 2 recordings, the data has {len(recordings)}"
            )
        rng = np.random.default_rng(seed)
        speed = self.initial_speed
        congested = np.array([np.median(speed[self.recording_id == r]) for r in recordings])
        congested = congested < CONGESTED_RECORDING_SPEED
        strata = [recordings[congested == kind] for kind in (False, True)]
        if min(len(stratum) for stratum in strata) < 2:  # too few to split apart
            strata = [recordings]
        test_recordings = []
        for stratum in strata:
            n_test = min(max(1, round(test_fraction * len(stratum))), len(stratum) - 1)
            test_recordings += rng.choice(stratum, size=n_test, replace=False).tolist()
        is_test = np.isin(self.recording_id, test_recordings)
        train = self.subset(~is_test)
        train = train.relabelled(
            AggressivenessThresholds.fit(train.speed_ratio, train.vehicle_type, train.direction)
        )
        return train, self.subset(is_test).relabelled(train.thresholds)

    def table1(self) -> list[dict]:
        """The paper's Table 1 rows for this data."""
        return table1_rows(self.speed_ratio, self.vehicle_type, self.direction, self.aggressiveness)

    def save(self, path: str | Path) -> Path:
        """Write the dataset as one npz file (to a temporary name, renamed into place); returns ``path``."""
        path = Path(path)
        meta = {
            "format_version": FORMAT_VERSION,
            "window": self.window,
            "labels": list(LABELS),
            "thresholds": self.thresholds.to_json() if self.thresholds else [],
            "extraction": self.extraction,
        }
        with staged(path) as temporary, temporary.open("wb") as handle:
            np.savez_compressed(
                handle,
                meta=np.array(json.dumps(meta)),
                **{name: getattr(self, name) for name in _ARRAY_FIELDS},
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> LaneChangeDataset:
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path} is a folder, not a lane-change dataset npz")
        if not path.is_file():
            raise FileNotFoundError(f"lane-change dataset {path} does not exist")
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path} is not a (complete) lane-change dataset npz: not a zip archive")
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files}
        except PermissionError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as error:
            # A truncated or foreign file: numpy and zipfile raise all of these.
            raise ValueError(f"{path} is not a (complete) lane-change dataset npz: {error}") from None
        missing = [name for name in ("meta", *_ARRAY_FIELDS) if name not in arrays]
        if missing:
            raise ValueError(f"{path} is not a lane-change dataset: missing arrays {missing}")
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: its meta array is not valid JSON: {error}") from None
        if not isinstance(meta, dict) or not {"window", "thresholds", "extraction"} <= set(meta):
            raise ValueError(f"{path}: its meta array lacks window, thresholds or extraction")
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{path} has dataset format version {meta.get('format_version')}, "
                f"this transfusor-env reads version {FORMAT_VERSION}"
            )
        if meta.get("labels") != list(LABELS):
            raise ValueError(f"{path} uses class order {meta.get('labels')}, expected {list(LABELS)}")
        _check_physical(arrays, path)
        try:
            stored = meta["thresholds"]
            thresholds = AggressivenessThresholds.from_json(stored) if stored else None
            dataset = cls(
                **{name: arrays[name] for name in _ARRAY_FIELDS},
                window=meta["window"],
                thresholds=thresholds,
                extraction=meta["extraction"],
            )
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path} holds an invalid lane-change dataset: {error}") from None
        return dataset

    @classmethod
    def concatenate(cls, parts: list[LaneChangeDataset]) -> LaneChangeDataset:
        """Join datasets of one window kind; thresholds are fitted anew on the union."""
        if not parts:
            raise ValueError("nothing to concatenate")
        windows = {part.window for part in parts}
        if len(windows) > 1:
            raise ValueError(f"cannot join datasets of different window kinds {sorted(windows)}")
        arrays = {name: np.concatenate([getattr(part, name) for part in parts]) for name in _ARRAY_FIELDS}
        arrays["positions"] = arrays["positions"].reshape(-1, 15, 2)
        return cls(**arrays, window=windows.pop())
