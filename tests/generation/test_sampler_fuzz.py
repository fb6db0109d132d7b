"""Property-based fuzzing of TrajectorySampler.sample's arguments: an error naming the bad
argument, or finite trajectories."""

from __future__ import annotations

import numpy as np
import pytest
from fuzzing import SMALL
from hypothesis import event, given, settings
from hypothesis import strategies as st

from transfusor_env.labels import LABELS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sampler():
    from transfusor_env.generation.sampler import TrajectorySampler

    return TrajectorySampler.from_checkpoint("transfusor")


def _mostly(valid: st.SearchStrategy, bad: st.SearchStrategy) -> st.SearchStrategy:
    """Valid values four times in five, so that calls with every argument valid come up too."""
    return st.one_of(valid, valid, valid, valid, bad)


SAMPLE_ARGUMENTS = {
    "labels": _mostly(
        st.one_of(st.sampled_from(LABELS), st.lists(st.sampled_from(LABELS), min_size=1, max_size=3)),
        st.one_of(
            st.sampled_from(["car-up-normal", "", 5, None, b"car-left-normal", 1.5]),
            st.lists(st.sampled_from([*LABELS[:3], 5, "nope"]), min_size=0, max_size=3),
        ),
    ),
    "n": _mostly(
        st.one_of(st.none(), st.integers(1, 4)), st.sampled_from([0, -2, 1.7, float("nan"), "2", True, 2.0])
    ),
    "seed": _mostly(
        st.one_of(st.none(), st.integers(0, 2**32)), st.sampled_from([-1, 1.5, "7", float("nan"), 2**70])
    ),
    "steps": _mostly(
        st.one_of(st.none(), st.integers(2, 12)), st.sampled_from([0, -1, 2.5, float("nan"), "3"])
    ),
    "guidance": _mostly(
        st.one_of(st.none(), st.floats(0, 5)), st.sampled_from([float("nan"), float("inf"), -1.0, 1e30, "2"])
    ),
    "initial_speed": _mostly(
        st.one_of(st.none(), st.floats(5, 40)), st.sampled_from([-1.0, float("nan"), 1e9, "fast"])
    ),
    "batch_size": _mostly(st.integers(1, 4), st.sampled_from([0, -1, 2.5])),
}


def _is_int(value, low: int, high: int | None = None) -> bool:
    return (
        isinstance(value, int)
        and not isinstance(value, bool)
        and value >= low
        and (high is None or value <= high)
    )


def _valid_sample_call(kw: dict) -> bool:
    labels, n = kw["labels"], kw["n"]
    if isinstance(labels, str):
        if labels not in LABELS or not (n is None or _is_int(n, 1)):
            return False
    elif isinstance(labels, list):
        if not labels or any(label not in LABELS for label in labels) or not (n is None or n == len(labels)):
            return False
        if n is not None and not _is_int(n, 1):
            return False
    else:
        return False
    seed, steps, guidance, speed = kw["seed"], kw["steps"], kw["guidance"], kw["initial_speed"]
    return (
        (seed is None or _is_int(seed, 0, 2**63))
        and (steps is None or _is_int(steps, 1))
        and (guidance is None or (isinstance(guidance, float) and 0 <= guidance <= 20))
        and (speed is None or (isinstance(speed, float) and 0 <= speed <= 70))
        and _is_int(kw["batch_size"], 1)
    )


ARGUMENT_WORDS = {
    "labels": "label",
    "n": r"\bn\b",
    "seed": r"\bseed\b",
    "steps": "steps",
    "guidance": "guidance",
    "initial_speed": "initial_speed",
    "batch_size": "batch_size",
}


@settings(SMALL, max_examples=50)
@given(kw=st.fixed_dictionaries(SAMPLE_ARGUMENTS))
def test_sampler_arguments_give_a_named_error_or_finite_trajectories(sampler, kw):
    """TrajectorySampler.sample: a ValueError/TypeError naming a bad argument, or (n, 15, 2) finite metres."""
    import re

    try:
        positions = sampler.sample(**kw)
    except (ValueError, TypeError) as error:
        event("named error")
        bad = [
            name for name, pattern in ARGUMENT_WORDS.items() if re.search(pattern, str(error), re.IGNORECASE)
        ]
        assert bad, (kw, str(error))
        assert not _valid_sample_call(kw) or "speed-conditioned" in str(error), (kw, str(error))
        return
    event("trajectories")
    assert _valid_sample_call(kw), f"accepted {kw}"
    expected = len(kw["labels"]) if isinstance(kw["labels"], list) else (kw["n"] or 1)
    assert positions.shape == (expected, 15, 2) and np.isfinite(positions).all()
    assert np.abs(positions).max() < 1000
