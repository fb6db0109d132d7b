"""Property-based fuzzing of environment configs and ``config["cut_in_scenario"]``: an environment
with the settings asked for, or a ValueError naming the config key at fault."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from fuzzing import FUZZ, SMALL
from hypothesis import event, given
from hypothesis import strategies as st

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.labels import LABELS

pytestmark = pytest.mark.slow

# Values of every type a JSON config can carry, valid or not.
ANY_VALUE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 60),
    st.sampled_from([0.0, 0.5, 1.0, 2.5, -1.0, 1e30, 1e308, float("nan"), float("inf"), -float("inf")]),
    st.sampled_from(["", "3", "transfusor", "cvae", "no/such/checkpoint", "car-left-over"]),
    st.lists(st.integers(-10, 60), max_size=3),
    st.just({}),
)


SECTION_KEYS = {
    "share": st.floats(0, 1),
    "truck_share": st.floats(0, 1),
    "lane_change_rate": st.floats(0, 1),
    "mobil": st.booleans(),
    "min_side_gap": st.floats(0, 20),
    "cooldown": st.floats(0, 10),
    "checkpoint": st.sampled_from([None, "transfusor", "transfusor_paper"]),
    "label_mix": st.one_of(
        st.none(),
        st.dictionaries(st.sampled_from(LABELS), st.floats(0, 1e308), min_size=1, max_size=3),
        st.fixed_dictionaries(
            {
                "aggressiveness": st.dictionaries(
                    st.sampled_from(["less", "normal", "over", "high"]), st.floats(0, 1e300), min_size=1
                )
            }
        ),
    ),  # fmt: skip
}


NESTED_KEYS = {
    "cut_in": {
        "enabled": st.booleans(),
        "probability_per_second": st.floats(0, 2),
        "trigger_gap": st.tuples(st.floats(0, 20), st.floats(20, 60)).map(list),
        "measure_after": st.floats(0, 5),
    },
    "sampler": {
        "steps": st.integers(1, 200),
        "guidance": st.one_of(st.none(), st.floats(0, 40)),
        "per_bin": st.integers(1, 2000),
        "speed_bin_width": st.floats(0.05, 30),
        "threads": st.just(1),
    },
}


TOP_KEYS = {
    "lanes_count": st.integers(1, 5),
    "vehicles_count": st.integers(0, 25),
    "simulation_frequency": st.integers(5, 20),
    "policy_frequency": st.integers(1, 5),
    "duration": st.integers(1, 40),
    "initial_lane_id": st.one_of(st.none(), st.integers(0, 2)),
}


def maybe_wrong(values: st.SearchStrategy) -> st.SearchStrategy:
    """Mostly plausible values (which may still be wrong together), sometimes anything at all."""
    return st.one_of(*[values] * 7, ANY_VALUE)


@st.composite
def env_configs(draw):
    """(config, its keys by name) with a random subset of the transfusor knobs and highway settings."""
    section = {}
    for key in draw(st.sets(st.sampled_from(sorted(SECTION_KEYS)), max_size=3)):
        section[key] = draw(maybe_wrong(SECTION_KEYS[key]))
    for key in draw(st.sets(st.sampled_from(sorted(NESTED_KEYS)), max_size=2)):
        inner = NESTED_KEYS[key]
        chosen = draw(st.sets(st.sampled_from(sorted(inner)), min_size=1, max_size=2))
        section[key] = {name: draw(maybe_wrong(inner[name])) for name in chosen}
    if draw(st.integers(0, 9)) == 9:
        section[draw(st.sampled_from(["shares", "sampling"]))] = 1  # a misspelt key
    top = draw(st.sets(st.sampled_from(sorted(TOP_KEYS)), max_size=2))
    config = {key: draw(maybe_wrong(TOP_KEYS[key])) for key in top}
    if section:
        config["transfusor"] = section
    return config


def keys_of(config: dict) -> set[str]:
    keys = set()
    for key, value in config.items():
        keys.add(key)
        if isinstance(value, dict):
            keys |= keys_of(value)
    return keys


@FUZZ
@given(config=env_configs())
def test_random_environment_configs_make_an_environment_or_a_named_error(config):
    try:
        env = gym.make("TransfusorHighwayFast-v0", config=config)
    except (ValueError, FileNotFoundError) as error:
        event("named error")
        assert [key for key in keys_of(config) if key in str(error)], (config, str(error))
        return
    event("environment")
    unwrapped = env.unwrapped
    for key, value in config.get("transfusor", {}).items():
        stored = unwrapped.config["transfusor"][key]
        assert stored == ({**stored, **value} if isinstance(value, dict) else value)
    for key in TOP_KEYS:
        if key in config:
            assert unwrapped.config[key] == config[key]
    env.close()


CUT_IN = "TransfusorCutIn-v0"


SCENARIO_KEYS = ("label", "onset_gap", "relative_speed", "ego_speed", "settle_time", "truck_length")


# Values a scenario key may be given, valid or not ("gaps" is a misspelt key).
SCENARIO_VALUES = {
    "label": st.one_of(
        st.none(),
        st.sampled_from([*LABELS, "highway-env", "car-up-normal", "", 5]),
        st.lists(st.sampled_from([*LABELS[:4], "highway-env"]), min_size=0, max_size=3),
        st.dictionaries(
            st.sampled_from(LABELS[:4]),
            st.sampled_from([0.0, 0.5, 1.0, 1e308, -1.0, float("nan")]),
            max_size=3,
        ),
    ),
    "onset_gap": st.one_of(
        st.floats(0, 200),
        st.tuples(st.floats(0, 100), st.floats(100, 200)).map(list),
        st.sampled_from([-1e9, -1.0, 250.0, float("nan"), float("inf"), "20", [40.0, 5.0], [1, 2, 3], None]),
    ),
    "relative_speed": st.one_of(
        st.floats(-20, 0),
        st.tuples(st.floats(-20, -10), st.floats(-10, 0)).map(list),
        st.sampled_from([1e9, -1e9, float("nan"), "x", [0.0, -5.0], True]),
    ),
    "ego_speed": st.one_of(st.floats(10, 35), st.sampled_from([0.0, -5.0, 1e9, float("nan"), True, "25"])),
    "settle_time": st.one_of(st.floats(0, 10), st.sampled_from([-1.0, 1e9, float("nan")])),
    "truck_length": st.one_of(st.floats(10, 16), st.sampled_from([0.0, -3.0, 1e9, float("nan")])),
    "gaps": st.just(20.0),
}


def _span(value) -> tuple[float, float] | None:
    """(min, max) of a number or [min, max] scenario value; None for anything else."""
    values = value if isinstance(value, list) else [value]
    if len(values) != 2 and isinstance(value, list):
        return None
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) for v in values):
        return None
    return float(min(values)), float(max(values))


def _surely_invalid(scenario: dict) -> bool:
    """Values no correct TransfusorCutIn-v0 accepts (the ranges its docs state, or not numbers at all)."""
    if "gaps" in scenario:
        return True
    checks = {
        "onset_gap": (0, 200),
        "relative_speed": (-40, 20),
        "ego_speed": (1, 40),
        "settle_time": (0, 60),
        "truck_length": (1, 30),
    }
    for key, (low, high) in checks.items():
        if key not in scenario:
            continue
        value = scenario[key]
        if isinstance(value, list) and len(value) == 2 and _span(value) and value[0] > value[1]:
            return True
        span = _span(value)
        if span is None or span[0] < low or span[1] > high:
            return True
    label = scenario.get("label")
    if isinstance(label, (int, float)) and not isinstance(label, bool):
        return True
    if isinstance(label, str) and label not in (*LABELS, "highway-env"):
        return True
    if isinstance(label, (list, dict)) and not label:
        return True
    return isinstance(label, dict) and any(not np.isfinite(w) or w < 0 for w in label.values())


def _allowed_labels(label) -> set[str]:
    if label is None:
        return {*LABELS, "highway-env"}
    if isinstance(label, str):
        return {label}
    if isinstance(label, dict):
        return {name for name, weight in label.items() if weight > 0}
    return set(label)


def _names_scenario_key(error: Exception, scenario: dict) -> bool:
    message = str(error)
    return "cut_in_scenario" in message and (not scenario or any(key in message for key in scenario))


@SMALL
@given(
    scenario=st.dictionaries(
        st.sampled_from([*SCENARIO_KEYS, "gaps"]), st.none(), min_size=1, max_size=3
    ).flatmap(lambda keys: st.fixed_dictionaries({key: SCENARIO_VALUES[key] for key in keys})),
    how=st.sampled_from(["make", "options", "inplace"]),
)
def test_cut_in_scenarios_give_a_named_error_or_the_scenario_asked_for(scenario, how):
    """Given at make, by reset options or edited in place, a scenario is refused by name or used."""
    env = None
    try:
        env = gym.make(CUT_IN, config={"cut_in_scenario": scenario} if how == "make" else {})
        options = {"config": {"cut_in_scenario": scenario}} if how == "options" else None
        if how == "inplace":
            env.unwrapped.config["cut_in_scenario"].update(scenario)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            _, info = env.reset(seed=3, options=options)
    except (ValueError, TypeError) as error:
        event(f"{how}: named error")
        assert _names_scenario_key(error, scenario), (scenario, how, str(error))
        return
    finally:
        if env is not None:
            env.close()
    event(f"{how}: reset")
    assert not _surely_invalid(scenario), f"accepted an invalid scenario {scenario} via {how}"
    cut_in = info["cut_in"]
    assert cut_in["label"] in _allowed_labels(scenario.get("label")), (scenario, cut_in["label"])
    if _span(scenario.get("onset_gap")) is not None:
        low, high = _span(scenario["onset_gap"])
        assert low - 1.0 <= cut_in["gap_at_start"] <= high + 1.0, (how, scenario, cut_in["gap_at_start"])
    if _span(scenario.get("relative_speed")) is not None:
        low, high = _span(scenario["relative_speed"])
        assert low - 0.5 <= cut_in["relative_speed_at_start"] <= high + 0.5, (how, scenario, cut_in)
