"""Naturalistic cut-in exposure: cut-ins found in recordings, the fitted density, its files and CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from highd_builders import UPPER, logistic_lane_change, vehicle_track, write_test_recording

from transfusor_env.data.cut_ins import CutInEvents, find_cut_ins, lateral_onset_index
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.envs.cut_in import CUT_IN_SCENARIO_DEFAULTS, from_lateral_onset, merge_cut_in_scenario
from transfusor_env.evaluation.exposure import (
    CUTTER_SPEED_RANGE,
    SCENARIO_LIMITS,
    CutInExposure,
    fit_exposure,
)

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


def _pairs_recording(folder: Path, pairs: int = 5) -> Path:
    """``pairs`` cut-ins one after the other (600 frames apart): a car changes left in front of a
    follower 30 + 10 i m behind it, closing at i m/s."""
    tracks = []
    for i in range(pairs):
        first = 1 + 600 * i
        changer = vehicle_track(
            2 * i + 1, logistic_lane_change(FRAMES, 150, 4.0, 4.0), UPPER, 10.5, speed=25.0, first_frame=first
        )
        follower = vehicle_track(2 * i + 2, np.zeros(FRAMES), UPPER, 14.5, speed=25.0 + i, first_frame=first)
        follower["x"] += 30.0 + 10 * i
        tracks += [changer, follower]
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


def _events(n: int = 600, seed: int = 0) -> CutInEvents:
    rng = np.random.default_rng(seed)
    labels = rng.choice(
        ["car-left-normal", "car-right-over", "truck-right-normal"], size=n, p=[0.6, 0.37, 0.03]
    )
    gap = rng.gamma(2.0, 10.0, n)
    gap[:5] = -3.0  # beside the follower at the onset: the environment cannot play these
    return CutInEvents(
        label=labels,
        gap=gap,
        relative_speed=rng.normal(-2.0, 3.0, n),
        ego_speed=rng.normal(28.0, 4.0, n),
        recording_id=np.zeros(n),
        vehicle_id=np.arange(n),
        follower_id=np.arange(n) + n,
        frame=np.zeros(n),
        cbt_frame=np.zeros(n),
        follower_km=150.0,
    )


@pytest.fixture(scope="module")
def exposure() -> CutInExposure:
    return fit_exposure(_events(), 150.0, components=3, seed=0, normaliser_samples=200_000)


def test_the_fit_counts_shares_and_excludes_what_the_environment_cannot_play(exposure):
    assert exposure.excluded["gap_below_0_m"] == 5
    assert exposure.cut_ins == 595 and exposure.cut_ins_per_km == pytest.approx(595 / 150.0)
    assert exposure.label_probabilities.sum() == pytest.approx(1.0)
    assert exposure.labels == ("car-left-normal", "car-right-over", "truck-right-normal")
    truck = exposure.density("truck-right-normal")
    assert truck.cut_ins < 30 and len(truck.fitted_on) > 1  # too few: pooled
    assert exposure.density("car-left-normal").fitted_on == ("car-left-normal",)
    assert exposure.bounds[0, 0] == 0.0  # the data's box, cut at the environment's gap >= 0


def test_each_label_density_is_normalised_on_its_box(exposure):
    rng = np.random.default_rng(1)
    low, high = exposure.bounds[:, 0], exposure.bounds[:, 1]
    volume = float(np.prod(high - low))
    x = rng.uniform(low, high, size=(400_000, 3))
    for label in exposure.labels:
        integral = volume * np.mean(np.exp(exposure.conditional_log_density([label] * len(x), x)))
        assert integral == pytest.approx(1.0, abs=0.03), label
    joint = volume * np.mean(
        sum(np.exp(exposure.log_density([label] * len(x), x)) for label in exposure.labels)
    )
    assert joint == pytest.approx(1.0, abs=0.03)


def test_samples_lie_in_the_support_and_follow_the_density(exposure):
    rng = np.random.default_rng(2)
    draws = exposure.sample(40_000, rng)
    assert draws.x.shape == (40_000, 3) and draws.labels.shape == (40_000,)
    assert np.all(draws.x >= exposure.bounds[:, 0]) and np.all(draws.x <= exposure.bounds[:, 1])
    cutter = draws.x[:, 1] + draws.x[:, 2]
    assert np.all((cutter >= CUTTER_SPEED_RANGE[0]) & (cutter <= CUTTER_SPEED_RANGE[1]))
    assert np.all(np.isfinite(exposure.log_density(draws.labels, draws.x)))
    shares = [np.mean(draws.labels == label) for label in exposure.labels]
    np.testing.assert_allclose(shares, exposure.label_probabilities, atol=0.01)
    # The share of draws in a sub-box agrees with the density's integral over it.
    low, high = exposure.bounds[:, 0], exposure.bounds[:, 1]
    corner = np.array([15.0, -2.0, high[2]])
    label = "car-left-normal"
    mine = draws.x[draws.labels == label]
    frequency = np.mean(np.all((mine >= low) & (mine <= corner), axis=1))
    x = rng.uniform(low, corner, size=(400_000, 3))
    integral = float(np.prod(corner - low)) * np.mean(np.exp(exposure.conditional_log_density(label, x)))
    assert frequency == pytest.approx(integral, abs=0.02)
    assert 0.1 < frequency < 0.9


def test_log_density_outside_the_support_and_for_absent_labels_is_minus_infinity(exposure):
    inside = exposure.sample(3, np.random.default_rng(3)).x
    outside = inside.copy()
    outside[:, 0] = exposure.bounds[0, 1] + 1.0
    assert np.all(exposure.log_density(["car-left-normal"] * 3, outside) == -np.inf)
    assert np.all(exposure.log_density(["truck-left-over"] * 3, inside) == -np.inf)
    assert np.all(exposure.log_density(["highway-env"] * 3, inside) == -np.inf)
    with pytest.raises(ValueError, match="not a class"):
        exposure.log_density(["bicycle-left-over"] * 3, inside)
    with pytest.raises(ValueError, match="entries"):
        exposure.log_density(["car-left-normal"] * 2, inside)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        exposure.log_density(["car-left-normal"], np.zeros((1, 2)))
    with pytest.raises(ValueError, match="finite"):
        exposure.log_density(["car-left-normal"], [[np.nan, 0.0, 20.0]])
    with pytest.raises(ValueError, match="Generator"):
        exposure.sample(3, 0)
    with pytest.raises(ValueError, match="integer"):
        exposure.sample(-1, np.random.default_rng())


def test_json_round_trip(exposure, tmp_path):
    path = exposure.save(tmp_path / "exposure.json")
    loaded = CutInExposure.load(path)
    assert loaded.to_json() == exposure.to_json()
    draws = exposure.sample(500, np.random.default_rng(4))
    np.testing.assert_allclose(
        loaded.log_density(draws.labels, draws.x), exposure.log_density(draws.labels, draws.x)
    )
    again = loaded.sample(500, np.random.default_rng(4))
    np.testing.assert_array_equal(again.x, draws.x)


def _tampered(exposure, tmp_path, change) -> Path:
    document = json.loads(json.dumps(exposure.to_json()))
    change(document)
    path = tmp_path / "tampered.json"
    path.write_text(json.dumps(document))
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["labels"][0].update(probability=0.9), r"labels\[\*\]\.probability: must sum to 1"),
        (
            lambda d: d["labels"][0].update(
                covariances=[[[1, 2, 0], [2, 1, 0], [0, 0, 1]]] * len(d["labels"][0]["weights"])
            ),
            r"labels\[0\]\.covariances: must be positive definite",
        ),
        (
            lambda d: d["labels"][1]["means"][0].__setitem__(0, float("nan")),
            r"labels\[1\]\.means: must be finite",
        ),
        (lambda d: d["labels"][1].update(means=[[0.0, 1.0]]), r"labels\[1\]\.means: must have shape"),
        (lambda d: d.pop("bounds"), "key bounds: is missing"),
        (lambda d: d.update(follower_km=0), "key follower_km"),
        (lambda d: d["labels"][0].update(normaliser=1.5), r"labels\[0\]\.normaliser"),
        (lambda d: d["labels"][0].update(label="car-left-fast"), r"labels\[0\]\.label"),
        (lambda d: d.update(format="something"), "key format"),
        (lambda d: d["labels"][2].update(normaliser=0.5), r"labels\[2\]\.normaliser: .* mass in the support"),
        (lambda d: d["labels"][0].update(weights=[1.0]), r"labels\[0\]\.means: must have shape"),
        (lambda d: d.update(cut_ins=d["cut_ins"] + 1), "key cut_ins"),
    ],
)
def test_load_refuses_a_broken_file_naming_it_and_the_key(exposure, tmp_path, change, message):
    path = _tampered(exposure, tmp_path, change)
    with pytest.raises(ValueError, match=message) as error:
        CutInExposure.load(path)
    assert str(path) in str(error.value)


def test_load_refuses_a_file_that_is_not_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": ')
    with pytest.raises(ValueError, match="not valid JSON"):
        CutInExposure.load(path)


def test_several_cut_ins_in_a_row(tmp_path):
    _pairs_recording(tmp_path)
    events = find_cut_ins(tmp_path)
    assert events.follower_id.tolist() == [2, 4, 6, 8, 10]
    np.testing.assert_allclose(events.relative_speed, -np.arange(5.0), atol=1e-6)
    t = (events.frame - (1 + 600 * np.arange(5))) / 25.0
    np.testing.assert_allclose(events.gap, 30.0 + 10 * np.arange(5) - 4.5 - np.arange(5) * t, atol=0.02)


def test_fit_refuses_bad_inputs():
    events = _events(100)
    with pytest.raises(ValueError, match="at least 4"):
        fit_exposure(_events(8), 1.0, components=2, seed=0)  # 3 with a gap >= 0
    with pytest.raises(ValueError, match="events must be CutInEvents"):
        fit_exposure({"gap": []}, 1.0, components=2, seed=0)
    with pytest.raises(ValueError, match="follower_km"):
        fit_exposure(events, float("nan"), components=2, seed=0)
    with pytest.raises(ValueError, match="components"):
        fit_exposure(events, 1.0, components=0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        fit_exposure(events, 1.0, components=2, seed=-1)


def test_the_support_is_what_the_cut_in_environment_accepts():
    """SCENARIO_LIMITS and CUTTER_SPEED_RANGE agree with TransfusorCutIn-v0's own checks."""
    (gap_low, gap_high), (rel_low, rel_high), (ego_low, ego_high) = SCENARIO_LIMITS
    accept = [(gap_low, -10.0, 25.0), (gap_high, 0.0, 25.0),
              (10.0, CUTTER_SPEED_RANGE[0] - ego_high, ego_high), (10.0, rel_high, 25.0),
              (10.0, 0.0, ego_low),
              (10.0, CUTTER_SPEED_RANGE[1] - ego_high, ego_high)]  # fmt: skip
    for gap, relative_speed, ego_speed in accept:
        scenario = {"onset_gap": gap, "relative_speed": relative_speed, "ego_speed": ego_speed}
        merge_cut_in_scenario(CUT_IN_SCENARIO_DEFAULTS, scenario)
    refuse = [(gap_low - 0.1, 0.0, 25.0), (gap_high + 0.1, 0.0, 25.0), (10.0, rel_low - 0.1, 25.0),
              (10.0, rel_high + 0.1, 30.0), (10.0, 0.0, ego_low - 0.1), (10.0, 0.0, ego_high + 0.1),
              (10.0, -5.0, 5.9), (10.0, 5.1, 40.0)]  # fmt: skip
    for gap, relative_speed, ego_speed in refuse:
        with pytest.raises(ValueError):
            merge_cut_in_scenario(
                CUT_IN_SCENARIO_DEFAULTS,
                {"onset_gap": gap, "relative_speed": relative_speed, "ego_speed": ego_speed},
            )


def test_the_shipped_exposure_loads_and_its_draws_are_playable():
    exposure = CutInExposure.load()
    assert exposure.cut_ins > 100 and exposure.cut_ins_per_km > 0
    assert math.isclose(float(exposure.label_probabilities.sum()), 1.0)
    draws = exposure.sample(50, np.random.default_rng(5))
    for i in range(len(draws)):
        merge_cut_in_scenario(CUT_IN_SCENARIO_DEFAULTS, draws.scenario(i))


def test_cli_writes_an_exposure_from_a_highd_folder(tmp_path):
    _pairs_recording(tmp_path / "highd")
    out = tmp_path / "exposure.json"
    done = subprocess.run(
        [sys.executable, "-m", "transfusor_env.cli", "exposure", "--highd", str(tmp_path / "highd"),
         "--out", str(out), "--normaliser-samples", "10000"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    exposure = CutInExposure.load(out)
    assert exposure.cut_ins == 5 and exposure.labels == ("car-left-normal",)
    assert exposure.cut_ins_per_km == pytest.approx(5 / exposure.follower_km)
    assert "cut-ins per km" in done.stdout
    refused = subprocess.run(
        [sys.executable, "-m", "transfusor_env.cli", "exposure", "--highd", str(tmp_path / "nowhere"),
         "--out", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert refused.returncode == 2 and "does not exist" in refused.stderr
    for bad, message in (
        (["--components", "0"], "--components must be"),
        (["--out", str(out.parent)], "folder"),
    ):
        refused = subprocess.run(
            [sys.executable, "-m", "transfusor_env.cli", "exposure", "--highd", str(tmp_path / "highd"),
             "--out", str(out), *bad],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
