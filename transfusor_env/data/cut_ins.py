"""Cut-ins in highD-format recordings: every extracted lane change that moves in front of a follower.

A lane change (a crossing-boundary time, CBT, kept by :mod:`transfusor_env.data.extract`'s fixed
window) is a cut-in for the vehicle it moves in front of: the nearest vehicle of the target lane
wholly behind the lane changer at the CBT (highD's ``followingId`` rule: its front at or behind the
changer's rear). Each cut-in is measured where TransfusorCutIn-v0 measures its own: at the start of
the cutter's lateral movement, defined exactly as the benchmark defines it for a sampled trajectory
(:func:`transfusor_env.envs.cut_in.from_lateral_onset`): the window's 15 points, 0.4 s apart from
the window's origin 3 s before the CBT, and the onset is the last of them (the origin included)
before the lateral offset toward the target lane first exceeds
:data:`~transfusor_env.envs.cut_in.LATERAL_ONSET` (0.1 m). At that frame:

- ``gap``: bumper to bumper, the cutter's rear minus the follower's front along the driving
  direction, m (negative: the cutter was not yet ahead of the follower);
- ``relative_speed``: cutter minus follower, longitudinal, m/s;
- ``ego_speed``: the follower's longitudinal speed, m/s.

The label is the lane changer's class as the dataset labels it: vehicle type, direction, and
aggressiveness from the speed ratio with thresholds fitted on every extracted lane change of the
recordings (as :class:`~transfusor_env.data.dataset.LaneChangeDataset` fits them), or given.

A lane change is no cut-in (counted in ``skipped``) when the target lane holds nobody behind the
changer at the CBT (``no_follower``), when the follower is not tracked at the onset frame
(``follower_not_tracked_at_onset``), or when it drove in another lane then
(``follower_not_in_target_lane_at_onset``); the extraction's own skips are counted too. A follower
that entered the view between the onset and the CBT (far behind: dropping it would bias the gaps
toward small ones) is traced back to the onset at its first frame's speed, and flagged in
``extrapolated``.

Exposure denominator: ``follower_km`` is the vehicles' travel over the frames at which a cut-in in
front of them could be counted. A lane change is only extracted when its 6 s window lies inside
its track, and the follower drives next to the changer, so each vehicle's travel is counted from
``half_width`` frames after its first frame to ``half_width`` frames before its last (a drone's
420 m view holds a vehicle for about 14 s: counting all of it would halve the rate).
``total_km`` is all of it.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from transfusor_env.data.extract import DEFAULT_HALF_WIDTH, POINTS, ExtractionSettings, extract_recording
from transfusor_env.data.highd import UPPER, HighDRecording, read_recordings
from transfusor_env.data.labelling import AggressivenessThresholds
from transfusor_env.envs.cut_in import LATERAL_ONSET
from transfusor_env.labels import LABELS

CUT_IN_SKIP_REASONS = ("no_follower", "follower_not_tracked_at_onset", "follower_not_in_target_lane_at_onset")
DIMENSIONS: tuple[str, ...] = ("gap", "relative_speed", "ego_speed")
# s a follower first seen after the onset is traced back at its first speed (the onset lies at most
# the window's 3 s before the CBT, where the follower is seen).
MAX_EXTRAPOLATION = 3.0


def lateral_onset_index(positions: np.ndarray, direction: str) -> int:
    """Index (0 = the window's origin, k = its k-th point) of the start of the lateral movement.

    The rule of :func:`transfusor_env.envs.cut_in.from_lateral_onset`: the last point, the origin
    included, before the offset toward the target side first exceeds LATERAL_ONSET.

    :param positions: (15, 2) points in the vehicle frame, origin excluded
    :param direction: 'left' or 'right'
    """
    toward = np.asarray(positions, dtype=np.float64)[:, 1] * (1.0 if direction == "left" else -1.0)
    beyond = np.flatnonzero(toward > LATERAL_ONSET)
    # Point k of ``positions`` is index k + 1 of the origin-led list, whose onset is one before it.
    return int(beyond[0]) if beyond.size else 0


@dataclass
class CutInEvents:
    """The cut-ins of a corpus, one entry per cut-in, and the travel they happened in.

    :param label: (N,) class strings of the lane changers (``"car-left-normal"``)
    :param gap: (N,) m, bumper gap at the lateral onset (cutter's rear minus follower's front)
    :param relative_speed: (N,) m/s, cutter minus follower, at the lateral onset
    :param ego_speed: (N,) m/s, the follower's speed at the lateral onset
    :param recording_id: (N,) the recording
    :param vehicle_id: (N,) the lane changer's track id
    :param follower_id: (N,) the follower's track id
    :param extrapolated: (N,) the follower entered the view after the onset: its position and speed
        there are traced back from its first frame at its first speed
    :param frame: (N,) the lateral onset's frame
    :param cbt_frame: (N,) the lane change's crossing-boundary frame
    :param follower_km: km of vehicle travel a cut-in could be counted in (the rate's denominator)
    :param total_km: km of all vehicle travel in the recordings
    :param lane_changes: extracted lane changes, cut-ins or not
    :param skipped: why lane changes are no cut-in, and the extraction's skips
    :param thresholds: the aggressiveness thresholds the labels come from
    """

    label: np.ndarray
    gap: np.ndarray
    relative_speed: np.ndarray
    ego_speed: np.ndarray
    recording_id: np.ndarray
    vehicle_id: np.ndarray
    follower_id: np.ndarray
    frame: np.ndarray
    cbt_frame: np.ndarray
    follower_km: float
    extrapolated: np.ndarray | None = None
    total_km: float = float("nan")
    lane_changes: int = 0
    skipped: dict = field(default_factory=dict)
    thresholds: AggressivenessThresholds | None = None

    def __post_init__(self) -> None:
        self.label = np.asarray(self.label, dtype=str).reshape(-1)
        n = len(self.label)
        for name in ("gap", "relative_speed", "ego_speed"):
            values = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if len(values) != n:
                raise ValueError(f"CutInEvents: {name} has {len(values)} entries, label has {n}")
            if not np.isfinite(values).all():
                raise ValueError(f"CutInEvents: {name} must be finite")
            setattr(self, name, values)
        for name in ("recording_id", "vehicle_id", "follower_id", "frame", "cbt_frame"):
            values = np.asarray(getattr(self, name)).reshape(-1)
            if len(values) != n:
                raise ValueError(f"CutInEvents: {name} has {len(values)} entries, label has {n}")
            setattr(self, name, values.astype(np.int64))
        extrapolated = np.zeros(n, dtype=bool) if self.extrapolated is None else np.asarray(self.extrapolated)
        if extrapolated.shape != (n,):
            raise ValueError(
                f"CutInEvents: extrapolated has shape {extrapolated.shape}, label has {n} entries"
            )
        self.extrapolated = extrapolated.astype(bool)
        unknown = sorted(set(self.label.tolist()) - set(LABELS))
        if unknown:
            raise ValueError(f"CutInEvents: unknown label(s) {unknown}; valid: {', '.join(LABELS)}")
        follower_km = float(self.follower_km)
        if not np.isfinite(follower_km) or follower_km < 0:
            raise ValueError(
                f"CutInEvents: follower_km must be a finite number >= 0, got {self.follower_km!r}"
            )
        self.follower_km = follower_km

    def __len__(self) -> int:
        return len(self.label)

    @property
    def x(self) -> np.ndarray:
        """(N, 3) (gap, relative_speed, ego_speed)."""
        return np.stack([self.gap, self.relative_speed, self.ego_speed], axis=1)

    def counts(self) -> dict[str, int]:
        """Cut-ins per label, in LABELS order, labels without any left out."""
        return {label: int(np.sum(self.label == label)) for label in LABELS if np.any(self.label == label)}


@dataclass
class _RecordingCutIns:
    rows: dict  # name -> array, one entry per cut-in
    vehicle_type: np.ndarray  # of every extracted lane change (for the thresholds)
    direction: np.ndarray
    speed_ratio: np.ndarray
    cut_in_of: np.ndarray  # index into the extracted lane changes of each cut-in
    follower_m: float
    total_m: float
    skipped: Counter


def _recording_cut_ins(recording: HighDRecording, settings: ExtractionSettings) -> _RecordingCutIns:
    part = extract_recording(recording, settings)
    skipped = Counter(part.skipped)
    tracks = recording.tracks
    vehicle = tracks["id"].to_numpy()
    frame = tracks["frame"].to_numpy().astype(np.int64)
    lane = tracks["laneId"].to_numpy().astype(np.int64)
    x_center = tracks["x_center"].to_numpy(dtype=np.float64)
    x_velocity = tracks["xVelocity"].to_numpy(dtype=np.float64)
    length = tracks["width"].to_numpy(dtype=np.float64)
    meta = recording.tracks_meta
    sign = np.where(meta["drivingDirection"].reindex(vehicle).to_numpy() == UPPER, -1.0, 1.0)
    along, speed = sign * x_center, sign * x_velocity

    # Rows are sorted by (id, frame) with consecutive frames: a vehicle's row at a frame is arithmetic.
    ids, first_row, rows_per_id = np.unique(vehicle, return_index=True, return_counts=True)
    first_frame = frame[first_row]

    def row_of(vehicle_id: int, at: int) -> int | None:
        k = int(np.searchsorted(ids, vehicle_id))
        if k == len(ids) or ids[k] != vehicle_id or not 0 <= at - first_frame[k] < rows_per_id[k]:
            return None
        return int(first_row[k] + at - first_frame[k])

    by_frame = np.argsort(frame, kind="stable")
    sorted_frames = frame[by_frame]
    step = 2 * settings.half_width // POINTS
    names = (
        "gap",
        "relative_speed",
        "ego_speed",
        "extrapolated",
        "vehicle_id",
        "follower_id",
        "frame",
        "cbt_frame",
    )
    rows: dict[str, list] = {name: [] for name in names}
    cut_in_of = []
    for index, (changer, cbt) in enumerate(zip(part.vehicle_id, part.cbt_frame, strict=True)):
        cbt_row = row_of(int(changer), int(cbt))
        target = lane[cbt_row]
        low, high = np.searchsorted(sorted_frames, [cbt, cbt + 1])
        candidates = by_frame[low:high]
        rear = along[cbt_row] - length[cbt_row] / 2
        fronts = along[candidates] + length[candidates] / 2
        behind = candidates[
            (lane[candidates] == target) & (vehicle[candidates] != changer) & (fronts <= rear)
        ]
        if behind.size == 0:
            skipped["no_follower"] += 1
            continue
        follower = int(vehicle[behind[np.argmax(along[behind] + length[behind] / 2)]])
        onset = (
            int(cbt)
            - settings.half_width
            + step * lateral_onset_index(part.positions[index], part.direction[index])
        )
        cutter_row, follower_row = row_of(int(changer), onset), row_of(follower, onset)
        extrapolated = False
        if follower_row is None:
            # Not yet in view at the onset: back from its first frame at its first speed.
            k = int(np.searchsorted(ids, follower))
            first, seconds = int(first_row[k]), (first_frame[k] - onset) / recording.frame_rate
            if seconds <= 0 or seconds > MAX_EXTRAPOLATION:
                skipped["follower_not_tracked_at_onset"] += 1
                continue
            follower_along, follower_speed = along[first] - speed[first] * seconds, speed[first]
            follower_length, extrapolated = length[first], True
            if lane[first] != target:
                skipped["follower_not_in_target_lane_at_onset"] += 1
                continue
        else:
            follower_along, follower_speed = along[follower_row], speed[follower_row]
            follower_length = length[follower_row]
            if lane[follower_row] != target:
                skipped["follower_not_in_target_lane_at_onset"] += 1
                continue
        gap = (along[cutter_row] - length[cutter_row] / 2) - (follower_along + follower_length / 2)
        for name, value in (
            ("gap", gap),
            ("relative_speed", speed[cutter_row] - follower_speed),
            ("ego_speed", follower_speed),
            ("extrapolated", extrapolated),
            ("vehicle_id", int(changer)),
            ("follower_id", follower),
            ("frame", onset),
            ("cbt_frame", int(cbt)),
        ):
            rows[name].append(value)
        cut_in_of.append(index)

    # Travel: each track's whole extent, and the part at least half_width frames from both its ends.
    last_row = first_row + rows_per_id - 1
    total_m = float(np.sum(np.abs(along[last_row] - along[first_row])))
    half = settings.half_width
    long_enough = rows_per_id > 2 * half
    follower_m = float(
        np.sum(np.abs(along[(last_row - half)[long_enough]] - along[(first_row + half)[long_enough]]))
    )
    return _RecordingCutIns(
        rows={name: np.asarray(values) for name, values in rows.items()},
        vehicle_type=part.vehicle_type,
        direction=part.direction,
        speed_ratio=part.speed_ratio,
        cut_in_of=np.asarray(cut_in_of, dtype=np.int64),
        follower_m=follower_m,
        total_m=total_m,
        skipped=skipped,
    )


def find_cut_ins(
    recordings: Iterable[HighDRecording] | str | Path,
    *,
    half_width: int = DEFAULT_HALF_WIDTH,
    thresholds: AggressivenessThresholds | None = None,
) -> CutInEvents:
    """Every cut-in of the recordings (see the module's docstring), and the follower travel.

    :param recordings: HighDRecording objects, or a folder of highD files, or one recording
    :param half_width: frames either side of the CBT of the fixed extraction window (75: the
        benchmark's 6 s, 15 points 0.4 s apart)
    :param thresholds: aggressiveness thresholds of the labels; None fits them on every lane change
        extracted from these recordings
    """
    if thresholds is not None and not isinstance(thresholds, AggressivenessThresholds):
        raise ValueError(
            f"thresholds must be AggressivenessThresholds or None, got {type(thresholds).__name__}"
        )
    settings = ExtractionSettings(window="fixed", half_width=half_width)
    if isinstance(recordings, (str, Path)):
        recordings = read_recordings(recordings)
    parts = []
    for recording in recordings:
        if not isinstance(recording, HighDRecording):
            raise ValueError(
                f"recordings must be HighDRecording objects or a path, got {type(recording).__name__}"
            )
        parts.append((recording.recording_id, _recording_cut_ins(recording, settings)))
    if not parts:
        raise ValueError("no recordings to find cut-ins in")
    vehicle_type = np.concatenate([p.vehicle_type for _, p in parts])
    direction = np.concatenate([p.direction for _, p in parts])
    ratio = np.concatenate([p.speed_ratio for _, p in parts])
    if len(ratio) == 0:
        raise ValueError(f"the {len(parts)} recording(s) hold no usable lane change, so no cut-in")
    if thresholds is None:
        thresholds = AggressivenessThresholds.fit(ratio, vehicle_type, direction)
    offsets = np.cumsum([0] + [len(p.speed_ratio) for _, p in parts])
    levels = thresholds.classify(ratio, vehicle_type, direction)
    classes = np.char.add(np.char.add(np.char.add(vehicle_type, "-"), np.char.add(direction, "-")), levels)
    chosen = np.concatenate([offset + p.cut_in_of for offset, (_, p) in zip(offsets, parts, strict=False)])
    skipped: Counter = Counter()
    for _, p in parts:
        skipped.update(p.skipped)

    def column(name: str, dtype) -> np.ndarray:
        return np.concatenate([np.asarray(p.rows[name], dtype=dtype).reshape(-1) for _, p in parts])

    events = CutInEvents(
        label=classes[chosen],
        gap=column("gap", np.float64),
        relative_speed=column("relative_speed", np.float64),
        ego_speed=column("ego_speed", np.float64),
        recording_id=np.concatenate([np.full(len(p.cut_in_of), rid) for rid, p in parts]),
        vehicle_id=column("vehicle_id", np.int64),
        follower_id=column("follower_id", np.int64),
        frame=column("frame", np.int64),
        cbt_frame=column("cbt_frame", np.int64),
        extrapolated=column("extrapolated", bool),
        follower_km=sum(p.follower_m for _, p in parts) / 1000.0,
        total_km=sum(p.total_m for _, p in parts) / 1000.0,
        lane_changes=len(ratio),
        skipped={reason: int(count) for reason, count in sorted(skipped.items())},
        thresholds=thresholds,
    )
    if len(events) == 0:
        warnings.warn(f"no cut-in in {len(parts)} recording(s) ({len(ratio)} lane changes)", stacklevel=2)
    return events
