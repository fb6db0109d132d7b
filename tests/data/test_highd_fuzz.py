"""Property-based fuzzing of highD files.

Every corrupted input must give either a correct result or a ValueError / FileNotFoundError that
names the file at fault; any other exception (TypeError, IndexError, a traceback from deep inside)
is a failure. The data is one tiny recording written once per session.
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
from fuzzing import FUZZ
from hypothesis import event, given
from hypothesis import strategies as st

from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.labels import LABELS

pytestmark = pytest.mark.slow

FILES = ("tracks", "tracksMeta", "recordingMeta")


# Columns lane changes are computed from; a finite change elsewhere must not change the result.
USED = {
    "tracks": {"frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "laneId"},
    "tracksMeta": {"id", "class", "drivingDirection", "initialFrame", "finalFrame", "numFrames"},
    "recordingMeta": {"id", "frameRate", "upperLaneMarkings", "lowerLaneMarkings"},
}


CELL_VALUES = ("", "nan", "NaN", "inf", "-inf", "abc", "1e39", "-1e39", "0", "-1", "2", "3.5", "1e6",
               "Car", "Truck", "8.5;12.5", "1;1", "nan;nan")  # fmt: skip


@pytest.fixture(scope="module")
def pristine(tiny_recording):
    """The tiny recording's file texts (as lines of fields) and its clean extraction."""
    folder = tiny_recording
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
