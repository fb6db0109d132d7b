"""Impossible highD values, truncated datasets, the corpus cache, atomic writes, inputs kept."""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import threading
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from highd_builders import write_tiny_recording

from transfusor_env.cli import main
from transfusor_env.data import corpus
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.data.highd import read_recording
from transfusor_env.data.synthetic import generate


@pytest.fixture
def recording(tiny_recording, tmp_path) -> Path:
    """A fresh copy of the tiny recording to corrupt."""
    for path in tiny_recording.iterdir():
        shutil.copy(path, tmp_path / path.name)
    return tmp_path


def set_cells(path: Path, column: str, value, rows=slice(None)) -> None:
    """Write ``value`` into ``column`` at data rows ``rows`` (0-based) of a CSV file."""
    frame = pd.read_csv(path)
    frame[column] = frame[column].astype(object)
    frame.loc[frame.index[rows], column] = value
    frame.to_csv(path, index=False)


@pytest.mark.parametrize(
    "file, column, value, message",
    [
        ("tracks", "yVelocity", np.inf, r"01_tracks.csv: column yVelocity .*inf.*data row 11\)"),
        ("tracks", "x", 1e39, r"01_tracks.csv: column x .*too large.*data row 11\)"),
        ("tracks", "dhw", -np.inf, r"01_tracks.csv: column dhw .*data row 11\)"),
        ("tracksMeta", "width", np.inf, r"01_tracksMeta.csv: column width .*data row 3\)"),
    ],
)
def test_non_finite_values_name_file_column_and_row(recording, file, column, value, message):
    set_cells(recording / f"01_{file}.csv", column, value, rows=10 if file == "tracks" else 2)
    with pytest.raises(ValueError, match=message):
        read_recording(recording / "01")


@pytest.mark.parametrize("rate", [0, -25, 0.5, 1e9])
def test_frame_rate_must_be_physical(recording, rate):
    """A frame rate of 1e9 gave 1.5e-7 s windows and 1.5e9 m/s (#7)."""
    set_cells(recording / "01_recordingMeta.csv", "frameRate", rate)
    with pytest.raises(ValueError, match=r"01_recordingMeta.csv: column frameRate must be in \[1, 1000\]"):
        extract_lane_changes(recording)


@pytest.mark.slow
@pytest.mark.parametrize(
    "file, column, value, row, message",
    [
        # One yVelocity of 1e30 relabelled its whole (type, direction) group (#7).
        ("tracks", "yVelocity", 1e30, 10,
         r"01_tracks.csv: column yVelocity has 1e\+30 \(first at data row 11\); a physical value must be in "
         r"\[-100, 100\] m/s"),
        ("tracks", "xVelocity", -150.0, 4, r"column xVelocity has -150.0 \(first at data row 5"),
        ("tracks", "xAcceleration", 50.0, 7, r"column xAcceleration has 50.0 .*in \[-30, 30\] m/s\^2"),
        ("tracks", "x", 1e30, 10, r"01_tracks.csv: column x has 1e\+30 .*in \[-10000, 10000\] m"),
        ("tracks", "width", -4.5, 3, r"_tracks.csv: column width has -4.5 \(first at data row 4\); .*> 0"),
        ("tracks", "height", 0.0, 3, r"column height has 0.0 .*> 0 and <= 30 m"),
        ("tracksMeta", "width", 45.0, 1, r"01_tracksMeta.csv: column width has 45.0 \(first at data row 2\)"),
        ("tracksMeta", "meanXVelocity", 1e6, 0, r"01_tracksMeta.csv: column meanXVelocity has 1000000.0"),
    ],
)  # fmt: skip
def test_absurd_finite_values_name_file_column_and_row(recording, file, column, value, row, message):
    set_cells(recording / f"01_{file}.csv", column, value, rows=row)
    with pytest.raises(ValueError, match=message):
        read_recording(recording / "01")


def test_lane_markings_beyond_the_physical_range(recording):
    set_cells(recording / "01_recordingMeta.csv", "upperLaneMarkings", "8.5;12.5;1e12")
    with pytest.raises(ValueError, match=r"upperLaneMarkings has a marking beyond .*: '8.5;12.5;1e12'"):
        read_recording(recording / "01")


def test_a_flipped_x_velocity_names_file_column_row_and_direction(recording):
    """A sign disagreeing with the driving direction named no file (#24)."""
    tracks = pd.read_csv(recording / "01_tracks.csv")
    row = int(np.flatnonzero(tracks["xVelocity"].abs() > 1)[5])
    set_cells(recording / "01_tracks.csv", "xVelocity", -tracks["xVelocity"].iloc[row], rows=row)
    vehicle = tracks["id"].iloc[row]
    with pytest.raises(
        ValueError,
        match=rf"01_tracks.csv: column xVelocity is .* \(first at data row {row + 1}\), but vehicle {vehicle}"
        r" drives toward [-+]x \(drivingDirection [12] in 01_tracksMeta.csv\); its sign is flipped",
    ):
        extract_lane_changes(recording)


def test_standstill_noise_against_the_driving_direction_is_accepted(recording):
    tracks = pd.read_csv(recording / "01_tracks.csv")
    row = int(np.flatnonzero(tracks["xVelocity"].abs() > 1)[5])
    noise = -0.2 * np.sign(tracks["xVelocity"].iloc[row])  # 0.2 m/s backwards
    set_cells(recording / "01_tracks.csv", "xVelocity", noise, rows=row)
    read_recording(recording / "01")


@pytest.mark.parametrize("file", ["tracks", "tracksMeta"])
def test_header_only_file_is_named(recording, file):
    path = recording / f"01_{file}.csv"
    path.write_text(path.read_text().splitlines()[0] + "\n")
    with pytest.raises(ValueError, match=f"01_{file}.csv has a header but no data rows"):
        read_recording(recording / "01")


@pytest.mark.parametrize("column, shift", [("numFrames", 1), ("initialFrame", -3), ("finalFrame", 2)])
def test_frame_counts_must_match_the_tracks(recording, column, shift):
    path = recording / "01_tracksMeta.csv"
    set_cells(path, column, int(pd.read_csv(path)[column][2]) + shift, rows=2)
    with pytest.raises(ValueError, match=f"01_tracksMeta.csv: column {column} of vehicle 3 .*data row 3"):
        read_recording(recording / "01")


def test_recording_id_must_match_the_file_name(recording):
    set_cells(recording / "01_recordingMeta.csv", "id", 7)
    with pytest.raises(ValueError, match="01_recordingMeta.csv: column id is 7 .*file name says recording 1"):
        read_recording(recording / "01_tracks.csv")


def test_truncated_dataset_is_a_value_error_naming_the_file(tiny_recording, tmp_path):
    path = extract_lane_changes(tiny_recording).save(tmp_path / "lane_changes.npz")
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(ValueError, match=r"lane_changes.npz is not a \(complete\) lane-change dataset"):
        LaneChangeDataset.load(path)


def test_interrupted_save_keeps_the_previous_dataset(tiny_recording, tmp_path, monkeypatch):
    dataset = extract_lane_changes(tiny_recording)
    path = dataset.save(tmp_path / "lane_changes.npz")
    before = path.read_bytes()

    def disk_full(handle, **arrays):
        handle.write(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", disk_full)
    with pytest.raises(OSError, match="No space"):
        dataset.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lane_changes.npz"]  # no temporary left


def _tiny_corpus(calls: list, barrier: threading.Barrier | None = None):
    """Stand-in for the 60-recording synth: two tiny recordings, optionally meeting a second builder."""

    def write_corpus(out, settings, seed):
        calls.append(out)
        write_tiny_recording(Path(out), recording_id=1)
        write_tiny_recording(Path(out), recording_id=2)
        if barrier is not None:
            with contextlib.suppress(threading.BrokenBarrierError):
                barrier.wait(timeout=1.0)  # two unlocked builders both get here and race

    return write_corpus


@pytest.mark.slow
def test_two_builders_at_once_both_get_the_corpus(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(corpus, "write_corpus", _tiny_corpus(calls, threading.Barrier(2)))
    folder, results, errors = tmp_path / "default-corpus", [], []

    def build():
        try:
            results.append(corpus.build_default_corpus(folder))
        except Exception as error:  # noqa: BLE001 (the test reports any failure of either builder)
            errors.append(error)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == [] and len(results) == 2
    assert len(calls) == 1  # the second one waited for the first and reused its corpus
    assert len(LaneChangeDataset.load(results[1]["all"])) == 8
    assert sorted(p.name for p in folder.iterdir()) == ["all.npz", "corpus.json", "test.npz", "train.npz"]


@pytest.mark.slow
def test_corrupt_cached_corpus_is_rebuilt_with_a_warning(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(corpus, "write_corpus", _tiny_corpus(calls))
    paths = corpus.build_default_corpus(tmp_path / "default-corpus")
    good = paths["train"].read_bytes()
    paths["train"].write_bytes(good[: len(good) // 2])
    with pytest.warns(UserWarning, match="train.npz.*rebuilding it"):
        again = corpus.build_default_corpus(tmp_path / "default-corpus")
    assert len(calls) == 2 and again["train"].read_bytes() == good
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        corpus.build_default_corpus(tmp_path / "default-corpus")  # a good cache: no build, no warning
    assert len(calls) == 2
    stamp = tmp_path / "default-corpus" / corpus.STAMP_FILE
    stamp.write_text(
        stamp.read_text().replace(f'"corpus_version": {corpus.CORPUS_VERSION}', '"corpus_version": 1')
    )
    with pytest.warns(UserWarning, match="built by another version.*rebuilding it"):
        corpus.build_default_corpus(tmp_path / "default-corpus")  # an earlier generator's cache
    assert len(calls) == 3


def test_extract_refuses_to_overwrite_its_input(recording, capsys):
    tracks = recording / "01_tracks.csv"
    before = tracks.read_bytes()
    assert main(["extract", "--highd", str(recording), "--out", str(tracks)]) == 2
    assert tracks.read_bytes() == before
    assert "would overwrite the input" in capsys.readouterr().err
    stem = recording / "01_tracksMeta"  # OUT_train.npz / OUT_test.npz are not inputs, but OUT is
    assert main(["extract", "--highd", str(recording), "--out", f"{stem}.csv", "--test-fraction", "0.5"]) == 2


def test_synth_refuses_a_folder_that_holds_recordings(recording, capsys):
    before = sorted(recording.iterdir())
    assert main(["synth", "--out", str(recording), "--recordings", "1"]) == 2
    assert "already holds 3 highD file(s)" in capsys.readouterr().err
    assert sorted(recording.iterdir()) == before


def test_atomically_written_files_get_ordinary_permissions(tiny_recording, tmp_path):
    path = extract_lane_changes(tiny_recording).save(tmp_path / "lane_changes.npz")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not tempfile's private 0600


def test_extract_writes_nothing_when_its_split_fails(recording, tmp_path, capsys):
    out = tmp_path / "out" / "lane_changes.npz"
    assert main(["extract", "--highd", str(recording), "--out", str(out), "--test-fraction", "0.2"]) == 2
    assert "needs at least 2 recordings" in capsys.readouterr().err and not out.exists()


def test_synth_overwrite_replaces_the_old_recordings_only(recording, tiny_recording, monkeypatch):
    kinds = ("tracks", "tracksMeta", "recordingMeta")
    frames = tuple(pd.read_csv(tiny_recording / f"01_{kind}.csv") for kind in kinds)
    monkeypatch.setattr(generate, "generate_recording", lambda *args: frames)  # the slow part, stubbed
    for path in recording.glob("01_*.csv"):
        path.rename(recording / path.name.replace("01_", "07_"))  # an old recording 07
    (recording / "notes.txt").write_text("mine")
    assert main(["synth", "--out", str(recording), "--recordings", "1", "--overwrite"]) == 0
    assert sorted(p.name for p in recording.iterdir()) == [
        "01_recordingMeta.csv", "01_tracks.csv", "01_tracksMeta.csv", "notes.txt"
    ]  # fmt: skip
