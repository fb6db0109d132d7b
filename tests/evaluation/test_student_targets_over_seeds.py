"""The over-seeds summary of benchmarks/student_targets_over_seeds.py: targets grouped across seeds
whose bounds differ (by their keys), margins averaged, verdicts by two standard errors."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from transfusor_env.evaluation.results import Target

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "student_targets_over_seeds.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("student_targets_over_seeds", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _target(words: str, value: float, margin: float | None) -> dict:
    """A target as ``transfusor evaluate --json`` writes it: its key is its words without the bound."""
    key = words.rsplit(" (", 1)[0] if words.endswith(")") else None
    return Target(words, value, margin is None or margin >= 0, margin, key).to_dict()


def test_targets_are_grouped_across_seeds_and_judged_by_their_mean_margin(script):
    seeds = [
        {"s": [_target("band c1 >= teacher's - 0.02 (0.591)", 0.58, -0.011),
               _target("W1 of peak jerk <= 2 x ceiling (0.590)", 0.50, 0.09),
               _target("no memorisation", 1.0, None)]},
        {"s": [_target("band c1 >= teacher's - 0.02 (0.550)", 0.56, 0.010),
               _target("W1 of peak jerk <= 2 x ceiling (0.640)", 0.70, -0.06),
               _target("no memorisation", 1.0, None)]},
        {"s": [_target("band c1 >= teacher's - 0.02 (0.600)", 0.52, -0.080),
               _target("W1 of peak jerk <= 2 x ceiling (0.610)", 0.55, 0.06),
               _target("no memorisation", 1.0, None)]},
    ]  # fmt: skip
    rows = {row["target"]: row for row in script.summarise(seeds)["s"]}
    assert set(rows) == {"band c1 >= teacher's - 0.02", "W1 of peak jerk <= 2 x ceiling", "no memorisation"}
    band, jerk = rows["band c1 >= teacher's - 0.02"], rows["W1 of peak jerk <= 2 x ceiling"]
    assert band["met"] == 1 and band["margin_mean"] == pytest.approx(-0.027)
    assert band["verdict"] == "open"  # -0.027 +- 0.028: within two standard errors of 0
    assert jerk["met"] == 2 and jerk["verdict"] == "met"
    assert rows["no memorisation"]["verdict"] == "met" and "margin_mean" not in rows["no memorisation"]
    assert script._verdict(-0.05, 0.01) == "missed" and script._verdict(0.0, 0.5) == "met"
    table = script.markdown(script.summarise(seeds), [0, 1, 2], "cmd")
    assert "| band c1 >= teacher's - 0.02 | 1/3 |" in table
