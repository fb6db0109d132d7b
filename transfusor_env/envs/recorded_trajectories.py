"""Recorded lane changes a TransfusorCutIn-v0 cutter follows: ``config["cut_in_scenario"]["trajectory"]``.

Instead of a sampled Transfusor trajectory, the cutter may follow a lane change its user recorded
(real ones they own, extracted with the highD reader) or one replayed from an episode (the stress
test's failures store their cutter's). A trajectory is in the dataset's frame, as sampled ones and
:class:`~transfusor_env.data.dataset.LaneChangeDataset` hold them: 15 points 0.4 s apart after the
origin (the origin itself excluded), in metres, +x forward, +y to the driver's left; an array of
shape (15, 2) is one, (N, 15, 2) several. The sources:

- an array: numpy, or nested lists (as a JSON document stores one, float for float);
- a ``.npz`` file: a LaneChangeDataset file (its ``positions``, a fixed 6 s window), an npz with a
  ``positions`` array, or an npz of one array;
- a ``.csv`` file with a header and columns ``x`` and ``y`` (and ``trajectory``, an id, for
  several), 15 rows per trajectory in time order (:func:`write_trajectories` writes one).

This module reads and checks them (shape, finite, physically followable: the planner's
:func:`~transfusor_env.envs.vehicles.check_trajectory`); how the cutter follows them (from the
lateral onset, at the cutter's speed) is the environment's (envs/cut_in.py).
"""

from __future__ import annotations

import csv
import zipfile
import zlib
from os import PathLike
from pathlib import Path

import numpy as np

from transfusor_env.envs.vehicles import check_trajectory
from transfusor_env.files import atomic_write
from transfusor_env.labels import TIME_STEP
from transfusor_env.limits import MAX_SAMPLES

POINTS = 15  # per trajectory, TIME_STEP apart
CSV_COLUMNS = ("trajectory", "x", "y")
RECORDED = "a recorded lane change must be one a vehicle can follow"


def load_trajectories(value: object, where: str) -> np.ndarray:
    """The (N, 15, 2) float64 trajectories of a source (array, .npz or .csv path), checked.

    :param value: the source (see the module docstring)
    :param where: the config key, for messages (``config["cut_in_scenario"]["trajectory"]``)
    :raises ValueError: naming ``where``, for a source of the wrong kind, shape or content
    :raises FileNotFoundError: for a missing file
    """
    if isinstance(value, (str, PathLike)):
        path = Path(value)
        suffix = path.suffix.lower()
        if suffix not in (".npz", ".csv"):
            raise ValueError(f"{where} {str(value)!r}: a trajectory file is a .npz or a .csv file")
        if not path.is_file():
            raise FileNotFoundError(f"{where}: trajectory file {path} does not exist")
        points = _read_npz(path, where) if suffix == ".npz" else _read_csv(path, where)
        what = f"{where} {str(path)!r}"
    else:
        if isinstance(value, (bool, int, float, dict)) or value is None:
            raise ValueError(
                f"{where} must be None, an array of shape (15, 2) or (N, 15, 2), or a .npz/.csv file, "
                f"got {value!r}"
            )
        try:
            points = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where} is not an array of numbers: {error}") from None
        what = where
    return check_trajectories(points, what)


def check_trajectories(points: np.ndarray, what: str) -> np.ndarray:
    """``points`` as (N, 15, 2) float64, each one a vehicle can follow; ValueError naming ``what``."""
    points = np.asarray(points, dtype=np.float64)
    shape = points.shape
    if points.ndim == 2:
        points = points[None]
    if points.ndim != 3 or points.shape[1:] != (POINTS, 2) or len(points) == 0:
        raise ValueError(
            f"{what} has shape {shape}; a recorded lane change is ({POINTS}, 2) points "
            f"{TIME_STEP:g} s apart in the dataset's frame (x forward, y to the left, m), several "
            f"(N, {POINTS}, 2)"
        )
    if len(points) > MAX_SAMPLES:  # as many as one `transfusor sample` call may write
        raise ValueError(f"{what} holds {len(points)} trajectories, more than {MAX_SAMPLES}")
    for index, trajectory in enumerate(points):
        name = what if len(points) == 1 else f"{what} trajectory {index}"
        check_trajectory(trajectory, name, cause=RECORDED)
    return points


def _read_npz(path: Path, where: str) -> np.ndarray:
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{where} {str(path)!r} is not a (complete) npz file: not a zip archive")
    try:
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.files)
            if "meta" in names and "duration" in names:  # a LaneChangeDataset
                durations = np.asarray(archive["duration"], dtype=np.float64)
                if not np.all(np.abs(durations - POINTS * TIME_STEP) < 1e-9):
                    raise ValueError(
                        f"{where} {str(path)!r} is a lane-change dataset whose windows are not "
                        f"{POINTS * TIME_STEP:g} s long (a dynamic window): the cutter follows points "
                        f"{TIME_STEP:g} s apart"
                    )
            if "positions" in names:
                return np.asarray(archive["positions"], dtype=np.float64)
            if len(names) != 1:
                raise ValueError(
                    f"{where} {str(path)!r} holds arrays {names}: name the trajectories' array "
                    "'positions' or store only one"
                )
            return np.asarray(archive[names[0]], dtype=np.float64)
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as error:
        raise ValueError(f"{where} {str(path)!r} is not a (complete) npz file: {error}") from None


def _read_csv(path: Path, where: str) -> np.ndarray:
    named = f"{where} {str(path)!r}"
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        if not {"x", "y"} <= set(columns):
            raise ValueError(f"{named} needs a header with columns x and y (and trajectory), got {columns}")
        ids: list[str] = []
        rows: list[tuple[float, float]] = []
        for line, row in enumerate(reader, start=2):
            try:
                rows.append((float(row["x"]), float(row["y"])))  # float() reads a repr back exactly
            except (TypeError, ValueError):
                raise ValueError(f"{named} line {line}: x and y must be numbers, got {row}") from None
            ids.append(row.get("trajectory") or "0")
    if not rows:
        raise ValueError(f"{named} holds no rows")
    trajectories: dict[str, list[tuple[float, float]]] = {}
    for key, point in zip(ids, rows, strict=True):
        trajectories.setdefault(key, []).append(point)
    short = {key: len(points) for key, points in trajectories.items() if len(points) != POINTS}
    if short:
        raise ValueError(f"{named}: a trajectory has {POINTS} rows; these have others: {short}")
    return np.array(list(trajectories.values()), dtype=np.float64)


def write_trajectories(path: str | PathLike, trajectories: np.ndarray) -> Path:
    """Write (15, 2) or (N, 15, 2) trajectories as a .npz (array ``positions``) or a .csv file.

    Both keep every float exactly (the CSV holds each number's shortest repr), so that a replay
    from the file is bit for bit the episode's.
    """
    path = Path(path)
    points = check_trajectories(trajectories, str(path))
    if path.suffix.lower() not in (".npz", ".csv"):
        raise ValueError(f"{path}: trajectories are written as .npz or .csv")

    def write_npz(temporary: Path) -> None:
        with temporary.open("wb") as handle:
            np.savez(handle, positions=points)

    def write_csv(temporary: Path) -> None:
        with temporary.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(CSV_COLUMNS)
            for index, trajectory in enumerate(points):
                writer.writerows([index, repr(float(x)), repr(float(y))] for x, y in trajectory)

    return atomic_write(path, write_npz if path.suffix.lower() == ".npz" else write_csv)
