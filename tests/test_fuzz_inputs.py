"""Property-based fuzzing of highD files and environment configs.

Every corrupted input must give either a correct result or a ValueError / FileNotFoundError that
names the file or the config key at fault; any other exception (TypeError, IndexError, a
traceback from deep inside) is a failure. The data is one tiny recording written once per module.
"""

from __future__ import annotations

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
        st.fixed_dictionaries({"aggressiveness": st.dictionaries(
            st.sampled_from(["less", "normal", "over", "high"]), st.floats(0, 1e300), min_size=1)}),
    ),  # fmt: skip
}
NESTED_KEYS = {
    "cut_in": {
        "enabled": st.booleans(),
        "probability_per_second": st.floats(0, 2),
        "gap": st.tuples(st.floats(0, 20), st.floats(20, 60)).map(list),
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
