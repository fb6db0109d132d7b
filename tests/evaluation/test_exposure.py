"""Naturalistic cut-in exposure: the fitted density, its files and CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from highd_builders import (
    cut_in_pairs_recording,
)

from transfusor_env.envs.cut_in import CUT_IN_SCENARIO_DEFAULTS, merge_cut_in_scenario
from transfusor_env.evaluation.exposure import (
    CUTTER_SPEED_RANGE,
    SCENARIO_LIMITS,
    CutInExposure,
    fit_exposure,
)


@pytest.fixture(scope="module")
def exposure(cut_in_events) -> CutInExposure:
    return fit_exposure(cut_in_events(unplayable=5), 150.0, components=3, seed=0, normaliser_samples=200_000)


@pytest.mark.slow
def test_the_fit_counts_shares_and_excludes_what_the_environment_cannot_play(exposure):
    assert exposure.excluded["gap_below_0_m"] == 5
    assert exposure.cut_ins == 595 and exposure.cut_ins_per_km == pytest.approx(595 / 150.0)
    assert exposure.label_probabilities.sum() == pytest.approx(1.0)
    assert exposure.labels == ("car-left-normal", "car-right-over", "truck-right-normal")
    truck = exposure.density("truck-right-normal")
    assert truck.cut_ins < 30 and len(truck.fitted_on) > 1  # too few: pooled
    assert exposure.density("car-left-normal").fitted_on == ("car-left-normal",)
    assert exposure.bounds[0, 0] == 0.0  # the data's box, cut at the environment's gap >= 0


@pytest.mark.slow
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


def test_fit_refuses_bad_inputs(cut_in_events):
    events = cut_in_events(100, unplayable=5)
    with pytest.raises(ValueError, match="at least 4"):
        fit_exposure(cut_in_events(8, unplayable=5), 1.0, components=2, seed=0)  # 3 with a gap >= 0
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


@pytest.mark.slow
def test_cli_writes_an_exposure_from_a_highd_folder(tmp_path):
    cut_in_pairs_recording(tmp_path / "highd")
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
