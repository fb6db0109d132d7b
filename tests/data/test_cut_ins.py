"""Cut-ins found in highD recordings (transfusor_env.data.cut_ins): gaps, speeds, the onset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from highd_builders import (
    UPPER,
    cut_in_pairs_recording,
    logistic_lane_change,
    vehicle_track,
    write_test_recording,
)

from transfusor_env.data.cut_ins import find_cut_ins, lateral_onset_index
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.envs.cut_in import from_lateral_onset

FRAMES = 300


def _recording(folder: Path, with_follower: bool = True) -> Path:
    """Vehicle 1 (car, 25 m/s) changes left into the lane of vehicle 2 (30 m/s, 40 m further back
    at the first frame); vehicle 3 drives ahead in the target lane, vehicle 4 behind vehicle 2."""
    changer = vehicle_track(1, logistic_lane_change(FRAMES, 150, 4.0, duration=4.0), UPPER, 10.5, speed=25.0)
    tracks = [changer]
    if with_follower:
        follower = vehicle_track(2, np.zeros(FRAMES), UPPER, 14.5, speed=30.0)
        follower["x"] += 40.0  # the upper carriageway drives toward -x: +x is behind
        farther = vehicle_track(4, np.zeros(FRAMES), UPPER, 14.5, speed=30.0)
        farther["x"] += 90.0
        tracks += [follower, farther]
    ahead = vehicle_track(3, np.zeros(FRAMES), UPPER, 14.5, speed=25.0)
    ahead["x"] -= 60.0
    tracks.append(ahead)
    return write_test_recording(folder, tracks)


def test_a_known_cut_in_is_found_with_its_exact_gap_and_speeds(tmp_path):
    _recording(tmp_path)
    events = find_cut_ins(tmp_path)
    assert len(events) == 1
    assert events.label.tolist() == ["car-left-normal"]
    assert events.vehicle_id.tolist() == [1] and events.follower_id.tolist() == [2]
    # The onset is the benchmark's: from_lateral_onset drops the sample's points before it.
    lane_change = extract_lane_changes(tmp_path)
    start = 15 - len(from_lateral_onset(lane_change.positions[0], "left"))
    assert start == lateral_onset_index(lane_change.positions[0], "left") == 1  # 0.4 s after the origin
    onset = int(lane_change.cbt_frame[0]) - 75 + 10 * start
    assert events.frame.tolist() == [onset]
    # Centres 40 m apart at frame 1, closing at 5 m/s; 4.5 m cars.
    t = (onset - 1) / 25.0
    assert events.gap[0] == pytest.approx(40.0 - 4.5 - 5.0 * t, abs=0.02)
    assert events.relative_speed[0] == pytest.approx(-5.0, abs=1e-6)
    assert events.ego_speed[0] == pytest.approx(30.0, abs=1e-6)
    # Every vehicle's travel from 3 s after its first frame to 3 s before its last (149 frames).
    assert events.follower_km == pytest.approx((25 + 30 + 30 + 25) * 149 / 25 / 1000, rel=1e-3)
    assert events.total_km == pytest.approx((25 + 30 + 30 + 25) * 299 / 25 / 1000, rel=1e-3)


def test_a_follower_entering_the_view_after_the_onset_is_traced_back_to_it(tmp_path):
    tracked = find_cut_ins(_recording(tmp_path / "tracked"))
    onset, cbt = int(tracked.frame[0]), int(tracked.cbt_frame[0])
    first = (onset + cbt) // 2  # the follower is first seen between the onset and the CBT
    changer = vehicle_track(1, logistic_lane_change(FRAMES, 150, 4.0, 4.0), UPPER, 10.5, speed=25.0)
    follower = vehicle_track(2, np.zeros(FRAMES - first + 1), UPPER, 14.5, speed=30.0, first_frame=first)
    follower["x"] += 40.0 - 30.0 * (first - 1) / 25.0  # on the same line as in _recording
    write_test_recording(tmp_path / "late", [changer, follower])
    late = find_cut_ins(tmp_path / "late")
    assert late.extrapolated.tolist() == [True] and tracked.extrapolated.tolist() == [False]
    assert late.frame.tolist() == [onset] and late.follower_id.tolist() == [2]
    assert late.gap[0] == pytest.approx(tracked.gap[0], abs=0.02)
    assert late.relative_speed[0] == pytest.approx(-5.0, abs=1e-6)


def test_a_lane_change_into_an_empty_lane_is_no_cut_in(tmp_path):
    _recording(tmp_path, with_follower=False)
    with pytest.warns(UserWarning, match="no cut-in"):
        events = find_cut_ins(tmp_path)
    assert len(events) == 0 and events.skipped["no_follower"] == 1 and events.lane_changes == 1


def test_several_cut_ins_in_a_row(tmp_path):
    cut_in_pairs_recording(tmp_path)
    events = find_cut_ins(tmp_path)
    assert events.follower_id.tolist() == [2, 4, 6, 8, 10]
    np.testing.assert_allclose(events.relative_speed, -np.arange(5.0), atol=1e-6)
    t = (events.frame - (1 + 600 * np.arange(5))) / 25.0
    np.testing.assert_allclose(events.gap, 30.0 + 10 * np.arange(5) - 4.5 - np.arange(5) * t, atol=0.02)
