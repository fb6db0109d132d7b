"""Property-based fuzzing of ``python -m agents.stress_test``'s arguments: a bad value is named
before any episode runs."""

from __future__ import annotations

import pytest
from fuzzing import SMALL
from hypothesis import event, given
from hypothesis import strategies as st

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.labels import LABELS


class _PoolReached(Exception):
    """Every argument was accepted: the stress test got as far as starting its pool."""


@pytest.fixture
def no_pool(monkeypatch):
    """The stress test's pool replaced by a sentinel, so that valid arguments cost no episode."""
    from transfusor_agents import stress_test as module

    def pool(*args, **kwargs):
        raise _PoolReached

    monkeypatch.setattr(module, "_pool", pool)
    return module


STRESS_OPTIONS = {
    "--episodes": st.one_of(st.integers(1, 3), st.sampled_from(["0", "-1", "1000000000", "2.5", "x"])),
    "--plain-episodes": st.one_of(st.integers(1, 3), st.sampled_from(["0", "-5", "100000000000"])),
    "--workers": st.one_of(st.integers(1, 2), st.sampled_from(["0", "-1", "1000000", "x"])),
    "--seed": st.one_of(st.integers(0, 10**6), st.sampled_from(["-1", "1.5", "x", str(2**70)])),
    "--gaps": st.one_of(
        st.lists(st.sampled_from(["5", "10", "20", "40", "60"]), min_size=1, max_size=3, unique=True),
        st.sampled_from([["nan"], ["-5"], ["1e9"], ["5", "5"], ["inf"], []]),
    ),
    "--relative-speeds": st.one_of(
        st.lists(st.sampled_from(["-20", "-10", "-5", "0"]), min_size=1, max_size=3, unique=True),
        st.sampled_from([["nan"], ["1e9"], ["-1e9"], ["0", "0"]]),
    ),
    "--labels": st.one_of(
        st.lists(st.sampled_from([*LABELS[:3], "highway-env"]), min_size=1, max_size=2, unique=True),
        st.sampled_from([["car-up-normal"], ["car-left-normal", "car-left-normal"]]),
    ),
    "--suite": st.sampled_from(["cut-in", "plain", "all", "city", ""]),
    "--backend": st.sampled_from(["local", "mpi"]),
    "--address": st.sampled_from(["auto"]),
}


STRESS_VALID = {
    "--episodes": lambda v: isinstance(v, int),
    "--plain-episodes": lambda v: isinstance(v, int),
    "--workers": lambda v: isinstance(v, int),
    "--seed": lambda v: isinstance(v, int),
    "--gaps": lambda v: v and all(x in ("5", "10", "20", "40", "60") for x in v) and len(set(v)) == len(v),
    "--relative-speeds": lambda v: (
        v and all(x in ("-20", "-10", "-5", "0") for x in v) and len(set(v)) == len(v)
    ),
    "--labels": lambda v: all(x in (*LABELS, "highway-env") for x in v) and len(set(v)) == len(v),
    "--suite": lambda v: v in ("cut-in", "plain", "all"),
    "--backend": lambda v: v == "local",
    "--address": lambda v: False,  # only with --backend ray
}


@SMALL
@given(
    chosen=st.dictionaries(st.sampled_from(sorted(STRESS_OPTIONS)), st.none(), max_size=4).flatmap(
        lambda keys: st.fixed_dictionaries({key: STRESS_OPTIONS[key] for key in keys})
    )
)
def test_stress_test_arguments_give_a_named_error_or_reach_the_episodes(chosen, no_pool, tmp_path, capsys):
    """``python -m agents.stress_test``'s argument checks: a bad value is named before any episode runs."""
    argv = ["--policy", "idm", "--no-progress", "--out", str(tmp_path / "out")]
    if "--labels" not in chosen:
        argv += ["--labels", "car-left-normal"]
    for option, value in chosen.items():
        argv += [option, *map(str, value)] if isinstance(value, list) else [option, str(value)]
    valid = all(STRESS_VALID[option](value) for option, value in chosen.items())
    try:
        rc = no_pool.main(argv)
    except _PoolReached:
        event("reached the episodes")
        assert valid, f"accepted {chosen}"
        return
    except SystemExit as exit_:  # argparse: a value of the wrong type
        rc = exit_.code
    event("named error")
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err, (chosen, rc, err)
    named = [option for option in chosen if option.lstrip("-").replace("-", "_") in err.replace("-", "_")]
    assert named, (chosen, err)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir()), "wrote before refusing"
