"""Property-based fuzzing of highD files and environment configs.

Every corrupted input must give either a correct result or a ValueError / FileNotFoundError that
names the file or the config key at fault; any other exception (TypeError, IndexError, a
traceback from deep inside) is a failure. The data is one tiny recording written once per module.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from highd_builders import write_tiny_recording
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.labels import LABELS

FILES = ("tracks", "tracksMeta", "recordingMeta")
# Columns lane changes are computed from; a finite change elsewhere must not change the result.
USED = {
    "tracks": {"frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "laneId"},
    "tracksMeta": {"id", "class", "drivingDirection", "initialFrame", "finalFrame", "numFrames"},
    "recordingMeta": {"id", "frameRate", "upperLaneMarkings", "lowerLaneMarkings"},
}
CELL_VALUES = ("", "nan", "NaN", "inf", "-inf", "abc", "1e39", "-1e39", "0", "-1", "2", "3.5", "1e6",
               "Car", "Truck", "8.5;12.5", "1;1", "nan;nan")  # fmt: skip
# derandomize: CI explores the same 200 cases every run, so a failure reproduces (and needs no
# example database in the checkout).
FUZZ = settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
    database=None,
)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """The tiny recording's file texts (as lines of fields) and its clean extraction."""
    folder = tmp_path_factory.mktemp("pristine")
    write_tiny_recording(folder)
    texts = {name: (folder / f"01_{name}.csv").read_text() for name in FILES}
    return texts, extract_lane_changes(folder)


def split(text: str) -> list[list[str]]:
    return [line.split(",") for line in text.splitlines()]


def join(rows: list[list[str]]) -> str:
    return "".join(",".join(row) + "\n" for row in rows)


@st.composite
def corruptions(draw, texts: dict[str, str]):
    """(file, how, touched column or None, new file text)."""
    name = draw(st.sampled_from(FILES))
    rows = split(texts[name])
    kind = draw(st.sampled_from(("drop_column", "cell", "cell", "truncate", "shuffle_ids")))
    if kind == "truncate":
        cut = draw(st.integers(0, len(texts[name]) - 1))
        return name, kind, None, texts[name][:cut]
    if kind == "shuffle_ids":
        seed = draw(st.integers(0, 2**32 - 1))
        rng = np.random.default_rng(seed)
        column = rows[0].index("id")
        ids = [row[column] for row in rows[1:]]
        if draw(st.booleans()):  # permute the id cells across rows
            ids = list(rng.permutation(ids))
        else:  # rename the vehicles consistently within this file only
            unique = sorted(set(ids))
            renamed = dict(zip(unique, rng.permutation(unique), strict=True))
            ids = [renamed[i] for i in ids]
        for row, value in zip(rows[1:], ids, strict=True):
            row[column] = str(value)
        return name, kind, "id", join(rows)
    column = draw(st.integers(0, len(rows[0]) - 1))
    header = rows[0][column]
    if kind == "drop_column":
        return name, kind, header, join([row[:column] + row[column + 1 :] for row in rows])
    row = draw(st.integers(1, len(rows) - 1))
    rows[row][column] = draw(st.sampled_from(CELL_VALUES) | st.floats(-1e4, 1e4).map(lambda x: f"{x:.3f}"))
    return name, kind, header, join(rows)


def names_the_file(error: Exception, folder: Path) -> bool:
    message = str(error)
    return any(f"01_{other}.csv" in message for other in FILES) or str(folder) in message


@FUZZ
@given(draws=st.data())
def test_corrupted_highd_files_give_a_correct_result_or_a_named_error(pristine, draws):
    texts, clean = pristine
    name, kind, column, text = draws.draw(corruptions(texts))
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for other, content in texts.items():
            (folder / f"01_{other}.csv").write_text(text if other == name else content)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "no usable lane change"
                data = extract_lane_changes(folder)
        except (ValueError, FileNotFoundError) as error:
            event(f"{kind}: named error")
            assert names_the_file(error, folder), (kind, column, str(error))
            return
    event(f"{kind}: result")
    assert np.isfinite(data.positions).all() and np.isfinite(data.speed_ratio).all()
    assert (data.speed_ratio >= 0).all() and set(data.labels) <= set(range(len(LABELS)))
    assert set(data.vehicle_id) <= {1, 2, 3, 4} and (data.duration > 0).all()
    if kind == "cell" and column not in USED[name]:  # nothing is computed from that column
        np.testing.assert_array_equal(data.positions, clean.positions)
        np.testing.assert_array_equal(data.labels, clean.labels)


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


# --- issue 26: config["cut_in_scenario"], the stress test's arguments, resume states, the sampler ---

SMALL = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    derandomize=True,
    database=None,
)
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


def _apply(how: str, what, json_path: Path, files: list[Path], seed: int) -> None:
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


@pytest.fixture(scope="module")
def agents_run(tmp_path_factory):
    """RUN: a finished 30-step agents.train run (resume state, CSVs, best policy)."""
    from transfusor_agents import train as agents_train

    out = tmp_path_factory.mktemp("agents") / "RUN"
    argv = [
        "--env",
        "highway-fast-v0",
        "--timesteps",
        "30",
        "--eval-freq",
        "30",
        "--eval-episodes",
        "1",
        "--checkpoint-freq",
        "10",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert agents_train.main(argv) == 0
    return out


AGENTS_STATE_KEYS = [
    "num_timesteps",
    "n_updates",
    "episode_num",
    "n_calls",
    "param_groups",
    "seed",
    "algo",
    "env_id",
    "timesteps",
    "wall_time_s",
    "hyperparameters",
    "n_envs",
]


@settings(SMALL, max_examples=12)
@given(change=tampered_state(AGENTS_STATE_KEYS), seed=st.integers(0, 2))
def test_agents_train_resume_states_give_a_named_error_or_resume(
    agents_run, change, seed, tmp_path_factory, capsys
):
    """``python -m agents.train --resume`` on a tampered state: exit 2 naming the file, or a sane policy."""
    from safetensors.numpy import load_file

    from transfusor_agents import train as agents_train

    run = tmp_path_factory.mktemp("resume") / "RUN"
    shutil.copytree(agents_run, run)
    resume = run / "resume"
    files = [resume / "state.safetensors", resume / "replay_buffer.npz", resume / "state.json"]
    _apply(*change, resume / "state.json", files, seed)
    before = (run / "policy.safetensors").read_bytes()
    argv = [
        "--env",
        "highway-fast-v0",
        "--timesteps",
        "32",
        "--eval-freq",
        "30",
        "--eval-episodes",
        "1",
        "--checkpoint-freq",
        "10",
        "--no-progress",
        "--resume",
        "--out",
        str(run),
    ]
    capsys.readouterr()
    rc = agents_train.main(argv)
    err = capsys.readouterr().err
    if rc == 2:
        event(f"{change[0]}: named error")
        assert "Traceback" not in err and any(
            name in err for name in ("state.json", "state.safetensors", "replay_buffer.npz", str(resume))
        ), err
        assert (run / "policy.safetensors").read_bytes() == before, "a refused resume rewrote the policy"
        return
    event(f"{change[0]}: resumed")
    assert rc == 0, (change, rc, err)
    weights = load_file(run / "policy.safetensors")
    assert all(np.isfinite(w).all() and np.abs(w).max() < 1e6 for w in weights.values())


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """(dataset npz, TR): a tiny Transfusor trained 2 epochs on `transfusor synth --recordings 1` data."""
    from dataclasses import replace

    from tiny_models import TINY

    from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus
    from transfusor_env.generation.train import TrainOptions, train

    folder = tmp_path_factory.mktemp("tiny_train")
    write_corpus(folder / "REC", replace(DEFAULT_SETTINGS, recordings=1), seed=0)
    data = extract_lane_changes(folder / "REC").save(folder / "lc.npz")
    options = TrainOptions(epochs=2, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
    out = train(data, folder / "TR", options, progress=False, command="test")
    return Path(data), Path(out)


TRAIN_STATE_KEYS = ["epoch", "global_step", "wall_time_s", "param_groups", "options", "normalisation"]


@settings(SMALL, max_examples=15)
@given(change=tampered_state(TRAIN_STATE_KEYS), seed=st.integers(0, 2))
def test_transfusor_train_resume_states_give_a_named_error_or_resume(
    tiny_run, change, seed, tmp_path_factory, capsys
):
    """``transfusor train --resume`` on a tampered state: exit 2 naming the file, or a loadable checkpoint."""
    from transfusor_env.cli import main
    from transfusor_env.generation.checkpoint_files import load_numpy_checkpoint

    data, trained = tiny_run
    run = tmp_path_factory.mktemp("resume") / "TR"
    shutil.copytree(trained, run)
    files = [run / "training_state.safetensors", run / "training_state.json"]
    _apply(*change, run / "training_state.json", files, seed)
    before = (run / "model.safetensors").read_bytes()
    capsys.readouterr()
    rc = main(["train", "--data", str(data), "--out", str(run), "--resume", "--epochs", "3", "--no-progress"])
    captured = capsys.readouterr()
    if rc == 2:
        event(f"{change[0]}: named error")
        assert "Traceback" not in captured.err
        assert "training_state" in captured.err or str(run) in captured.err, captured.err
        assert (run / "model.safetensors").read_bytes() == before, "a refused resume rewrote the checkpoint"
        return
    event(f"{change[0]}: resumed")
    assert rc == 0, (change, rc, captured.err)
    load_numpy_checkpoint(run)  # what was written is a checkpoint the sampler accepts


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
