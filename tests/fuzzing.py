"""Hypothesis settings and resume-state tampering shared by the property-based tests.

Every setting is derandomized: CI explores the same cases every run, so that a failure
reproduces (and needs no example database in the checkout).
"""

from __future__ import annotations

import json
from pathlib import Path

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# 200 cases: the fuzzing of files and configs, cheap per case.
FUZZ = settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    database=None,
)


# 25 cases (fewer where a case runs an entry point): arguments, scenarios and resume states.
SMALL = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    derandomize=True,
    database=None,
)


# Values a resume state's JSON may be tampered with.
JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 10**12),
    st.sampled_from([0.5, -1.0, 1e300, "2", "", [], {}, [1, 2]]),
)


@st.composite
def tampered_state(draw, keys: list[str]):
    """(how, what): set or drop a key of the state JSON, replace it, or truncate one of the files."""
    how = draw(st.sampled_from(["set", "set", "drop", "replace", "truncate"]))
    if how in ("set", "drop"):
        return how, (draw(st.sampled_from(keys)), draw(JSON_VALUES))
    if how == "replace":
        return how, draw(st.sampled_from(["[]", "{}", "null", "{nope", "", "7"]))
    return how, draw(st.floats(0, 0.99))


def apply_tampering(how: str, what, json_path: Path, files: list[Path], seed: int) -> None:
    """Apply a ``tampered_state`` draw to a run's resume state.

    :param how: 'set', 'drop', 'replace' or 'truncate'
    :param what: what the draw gave for ``how``
    :param json_path: the state's JSON file
    :param files: the state's files, one of which 'truncate' cuts short
    :param seed: picks the file to truncate
    """
    if how in ("set", "drop"):
        state = json.loads(json_path.read_text())
        key, value = what
        if how == "drop":
            state.pop(key, None)
        else:
            state[key] = value
        json_path.write_text(json.dumps(state))
    elif how == "replace":
        json_path.write_text(what)
    else:
        path = files[seed % len(files)]
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * what)])
