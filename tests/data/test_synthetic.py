from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.data.highd import (
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    read_recordings,
)
from transfusor_env.data.synthetic import DEFAULT_SETTINGS, PROFILES, fixed_window_speed_ratio, write_corpus
from transfusor_env.paper import TABLE1_COUNTS

SMALL = replace(DEFAULT_SETTINGS, recordings=2)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic")
    write_corpus(folder, SMALL, seed=3)
    return folder


@pytest.mark.slow
def test_every_file_and_column(corpus):
    for recording in ("01", "02"):
        assert list(pd.read_csv(corpus / f"{recording}_tracks.csv", nrows=1).columns) == list(TRACKS_COLUMNS)
        assert list(pd.read_csv(corpus / f"{recording}_tracksMeta.csv").columns) == list(TRACKS_META_COLUMNS)
        assert list(pd.read_csv(corpus / f"{recording}_recordingMeta.csv").columns) == list(
            RECORDING_META_COLUMNS
        )
    assert (corpus / "01_tracks.csv").read_text()[:6] == "frame,"  # no quoting, as in highD


@pytest.mark.slow
def test_two_and_three_lane_recordings_with_both_carriageways(tmp_path):
    for share, lanes in ((0.0, 2), (1.0, 3)):
        folder = tmp_path / str(lanes)
        write_corpus(folder, replace(SMALL, recordings=1, three_lane_share=share), seed=1)
        recording = next(read_recordings(folder))
        assert recording.lanes_per_carriageway == (lanes, lanes)
        assert set(recording.tracks_meta["drivingDirection"]) == {1, 2}
        upper_x_velocity = recording.tracks["xVelocity"][
            recording.tracks["id"].map(recording.tracks_meta["drivingDirection"]) == 1
        ]
        assert (upper_x_velocity < 0).all()


@pytest.mark.slow
def test_realistic_vehicles_and_no_overlap(corpus):
    for recording in read_recordings(corpus):
        meta = recording.tracks_meta
        cars, trucks = meta[meta["vehicle_type"] == "car"], meta[meta["vehicle_type"] == "truck"]
        assert cars["width"].between(3.8, 5.6).all() and trucks["width"].between(8.0, 18.75).all()
        assert cars["meanXVelocity"].median() == pytest.approx(31, abs=4)
        assert trucks["meanXVelocity"].median() == pytest.approx(23, abs=3)
        tracks = recording.tracks.sort_values(["frame", "laneId", "x_center"])
        same_lane = (tracks["frame"].diff() == 0) & (tracks["laneId"].diff() == 0)
        gap = tracks["x_center"].diff() - (tracks["width"] + tracks["width"].shift()) / 2
        assert gap[same_lane].min() > 0
        # Followers use the Intelligent Driver Model: no one drives into the vehicle ahead.
        ttc = tracks["ttc"][tracks["ttc"] > 0]
        assert ttc.min() > 0.5


@pytest.mark.slow
def test_measurement_noise_is_a_few_centimetres(corpus):
    recording = next(read_recordings(corpus))
    keepers = recording.tracks_meta.index[recording.tracks_meta["numLaneChanges"] == 0]
    tracks = recording.tracks[recording.tracks["id"].isin(keepers)]
    jitter = tracks.groupby("id")["y_center"].transform(
        lambda y: y - y.rolling(25, center=True, min_periods=1).mean()
    )
    assert 0.01 < jitter.std() < 0.06


@pytest.mark.slow
def test_every_planned_lane_change_is_extracted(corpus):
    data = extract_lane_changes(corpus)
    planned = sum(round(p.count * SMALL.recordings / 60) for p in PROFILES.values())
    assert len(data) == planned
    skipped = data.extraction["skipped"]
    assert skipped["window_leaves_track"] > 0  # the few lane changes at the edge of the view
    assert skipped["direction_mismatch"] == 0 and skipped["across_two_lanes"] == 0


@pytest.mark.slow
def test_same_seed_same_corpus(tmp_path):
    settings = replace(SMALL, recordings=1)
    write_corpus(tmp_path / "a", settings, seed=5)
    write_corpus(tmp_path / "b", settings, seed=5)
    assert (tmp_path / "a/01_tracks.csv").read_bytes() == (tmp_path / "b/01_tracks.csv").read_bytes()


def test_lane_change_model_matches_table1_speed_ratios():
    """The calibration of the lane-change model itself (the full pipeline: benchmarks/bench_data.py):
    the shares of less and over aggressive lane changes of the paper's Table 1, per profile."""
    for (vehicle_type, direction), (less, normal, over) in TABLE1_COUNTS.items():
        profile = PROFILES[vehicle_type, direction]
        ratios = fixed_window_speed_ratio(profile, 20000, DEFAULT_SETTINGS, np.random.default_rng(0))
        mean, std = ratios.mean(), ratios.std()
        count = less + normal + over
        assert np.mean(ratios < mean - std) == pytest.approx(less / count, abs=0.03)
        assert np.mean(ratios > mean + std) == pytest.approx(over / count, abs=0.03)


def _speed_swing(recording) -> float:
    """Median over lane keepers of (fastest - slowest) / mean speed."""
    keepers = recording.tracks_meta.index[recording.tracks_meta["numLaneChanges"] == 0]
    speed = recording.tracks[recording.tracks["id"].isin(keepers)].groupby("id")["xVelocity"]
    return ((speed.max().abs() - speed.min().abs()).abs() / speed.mean().abs()).median()


@pytest.mark.slow
def test_congested_recordings_hold_slow_lane_changes_in_stop_and_go_traffic(tmp_path, corpus):
    settings = replace(DEFAULT_SETTINGS, recordings=1, congested_share=1.0)
    write_corpus(tmp_path, settings, seed=2)
    data = extract_lane_changes(tmp_path)
    planned = sum(round(p.count / 60) for p in PROFILES.values())
    assert len(data) == planned  # a single recording holds them all, congested or not
    initial_speed = data.positions[:, 0, 0] / 0.4
    assert np.median(initial_speed) == pytest.approx(settings.congested_speed[0], rel=0.3)
    assert np.mean((initial_speed >= 3) & (initial_speed <= 15)) > 0.8
    recording = next(read_recordings(tmp_path))
    # stop-and-go: the lane keepers' speeds swing by a third or more, against a few % in free flow
    assert _speed_swing(recording) > 0.3
    assert _speed_swing(next(read_recordings(corpus))) < 0.1
    tracks = recording.tracks.sort_values(["frame", "laneId", "x_center"])
    same_lane = (tracks["frame"].diff() == 0) & (tracks["laneId"].diff() == 0)
    gap = tracks["x_center"].diff() - (tracks["width"] + tracks["width"].shift()) / 2
    assert gap[same_lane].min() > 0
