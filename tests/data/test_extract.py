import numpy as np
import pandas as pd
import pytest
from highd_builders import logistic_lane_change, vehicle_track, write_test_recording

from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.data.highd import LOWER, UPPER, read_recording

# Lane centres of the test road (markings 8.5/12.5/16.5 and 21/25/29).
UPPER_OUTER, UPPER_INNER = 10.5, 14.5  # on the upper carriageway the inner (left) lane has larger y
LOWER_INNER, LOWER_OUTER = 23.0, 27.0  # on the lower carriageway the inner (left) lane has smaller y


def one_change(tmp_path, direction, driving_direction, start_centre, n=300, cbt=150, **kwargs):
    shift = 4.0 if direction == "left" else -4.0
    lateral = logistic_lane_change(n, cbt, shift)
    track = vehicle_track(1, lateral, driving_direction, start_centre, **kwargs)
    write_test_recording(tmp_path, [track])
    return extract_lane_changes(tmp_path, window="fixed")


@pytest.mark.slow
@pytest.mark.parametrize(
    "direction, driving_direction, start_centre",
    [
        ("left", UPPER, UPPER_OUTER),
        ("right", UPPER, UPPER_INNER),
        ("left", LOWER, LOWER_OUTER),
        ("right", LOWER, LOWER_INNER),
    ],
)
def test_vehicle_frame_on_both_carriageways(tmp_path, direction, driving_direction, start_centre):
    data = one_change(tmp_path, direction, driving_direction, start_centre)
    assert len(data) == 1
    assert data.direction[0] == direction
    shift = logistic_lane_change(300, 150, 4.0 if direction == "left" else -4.0)
    assert data.positions[0, -1, 1] == pytest.approx(shift[225] - shift[75], abs=0.02)
    # +x along the driving direction: 0.4 s at 30 m/s is 12 m, 6 s is 180 m.
    assert data.positions[0, 0, 0] == pytest.approx(12.0, abs=0.05)
    assert data.positions[0, -1, 0] == pytest.approx(180.0, abs=0.05)
    assert data.initial_speed[0] == pytest.approx(30.0, rel=0.01)
    assert abs(data.cbt_frame[0] - 151) <= 1  # laneId changes when the centre crosses the marking


def test_speed_ratio_is_mean_lateral_over_mean_longitudinal_speed(tmp_path):
    data = one_change(tmp_path, "left", LOWER, LOWER_OUTER, speed=25.0)
    t = (np.arange(300) - 150) / 25.0
    lateral_speed = np.gradient(logistic_lane_change(300, 150, 4.0), 1 / 25.0)
    window = np.abs(t) <= 3.0 + 1e-9
    assert data.speed_ratio[0] == pytest.approx(np.mean(np.abs(lateral_speed[window])) / 25.0, rel=0.01)


def test_window_leaving_the_track_is_skipped_and_counted(tmp_path):
    data = one_change(tmp_path, "left", LOWER, LOWER_OUTER, n=200, cbt=60)
    assert len(data) == 0
    assert data.extraction["skipped"]["window_leaves_track"] == 1


def test_double_lane_change_within_the_window_is_skipped(tmp_path):
    lateral = logistic_lane_change(400, 150, 4.0, duration=2.0) + logistic_lane_change(
        400, 210, -4.0, duration=2.0
    )
    write_test_recording(tmp_path, [vehicle_track(1, lateral, LOWER, LOWER_OUTER)])
    data = extract_lane_changes(tmp_path)
    assert len(data) == 0
    assert data.extraction["skipped"]["second_cbt_in_window"] == 2


def test_jump_across_two_lanes_is_skipped(tmp_path):
    track = vehicle_track(1, logistic_lane_change(300, 150, 4.0), LOWER, LOWER_OUTER)
    track.loc[150:, "laneId"] = track.loc[0, "laneId"] - 2
    write_test_recording(tmp_path, [track])
    data = extract_lane_changes(tmp_path)
    assert data.extraction["skipped"]["across_two_lanes"] == 1
    assert len(data) == 0


def test_dynamic_window_spans_the_lateral_motion(tmp_path):
    lateral = logistic_lane_change(600, 300, 4.0, duration=5.0)
    write_test_recording(tmp_path, [vehicle_track(1, lateral, LOWER, LOWER_OUTER)])
    data = extract_lane_changes(tmp_path, window="dynamic")
    assert len(data) == 1
    # This logistic's lateral speed falls below 0.2 m/s about 3.1 s either side of the CBT.
    assert 5.8 < data.duration[0] < 6.8
    assert data.positions[0, -1, 1] == pytest.approx(4.0, abs=0.5)


def test_half_width_option(tmp_path):
    lateral = logistic_lane_change(500, 250, 4.0)
    write_test_recording(tmp_path, [vehicle_track(1, lateral, LOWER, LOWER_OUTER)])
    data = extract_lane_changes(tmp_path, half_width=150)
    assert data.duration[0] == pytest.approx(12.0)
    assert data.positions[0, -1, 0] == pytest.approx(360.0, abs=0.1)
    with pytest.raises(ValueError, match="half_width"):
        extract_lane_changes(tmp_path, half_width=70)


def test_recording_without_lane_change_warns_and_is_empty(tmp_path):
    write_test_recording(tmp_path, [vehicle_track(1, np.zeros(300), LOWER, LOWER_OUTER)])
    with pytest.warns(UserWarning, match="no usable lane change"):
        data = extract_lane_changes(tmp_path)
    assert len(data) == 0


def test_reader_centres_and_markings(tmp_path):
    write_test_recording(tmp_path, [vehicle_track(1, np.zeros(50), UPPER, UPPER_OUTER, length=16.0)])
    recording = read_recording(tmp_path / "01_tracks.csv")
    assert recording.lanes_per_carriageway == (2, 2)
    assert recording.tracks["y_center"].iloc[0] == pytest.approx(UPPER_OUTER)
    assert recording.tracks["x_center"].iloc[0] == pytest.approx(400.0)
    assert recording.tracks_meta.loc[1, "vehicle_type"] == "car"


# --- bad input ------------------------------------------------------------------------------


@pytest.fixture
def recording_folder(tmp_path):
    write_test_recording(
        tmp_path, [vehicle_track(1, logistic_lane_change(300, 150, 4.0), LOWER, LOWER_OUTER)]
    )
    return tmp_path


def test_missing_file_is_named(recording_folder):
    (recording_folder / "01_tracksMeta.csv").unlink()
    with pytest.raises(FileNotFoundError, match="01_tracksMeta.csv"):
        extract_lane_changes(recording_folder)


def test_missing_column_is_named(recording_folder):
    path = recording_folder / "01_tracks.csv"
    pd.read_csv(path).drop(columns=["laneId"]).to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"01_tracks.csv lacks column\(s\) laneId"):
        extract_lane_changes(recording_folder)


def test_nan_is_named_with_file_and_column(recording_folder):
    path = recording_folder / "01_tracks.csv"
    tracks = pd.read_csv(path)
    tracks.loc[10, "yVelocity"] = np.nan
    tracks.to_csv(path, index=False)
    with pytest.raises(ValueError, match="01_tracks.csv: column yVelocity"):
        extract_lane_changes(recording_folder)


def test_ids_missing_from_tracks_meta_are_named(recording_folder):
    path = recording_folder / "01_tracks.csv"
    tracks = pd.read_csv(path)
    tracks.loc[tracks.index[-5:], "id"] = 99
    tracks.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"\[99\].*01_tracksMeta.csv"):
        extract_lane_changes(recording_folder)


def test_unknown_class_is_named(recording_folder):
    path = recording_folder / "01_tracksMeta.csv"
    meta = pd.read_csv(path)
    meta["class"] = "Tractor"
    meta.to_csv(path, index=False)
    with pytest.raises(ValueError, match="column class.*Tractor.*Car, Truck"):
        extract_lane_changes(recording_folder)


def test_folder_without_recordings(tmp_path):
    with pytest.raises(ValueError, match="no highD recording"):
        extract_lane_changes(tmp_path)
    with pytest.raises(FileNotFoundError):
        extract_lane_changes(tmp_path / "nowhere")
