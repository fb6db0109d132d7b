"""Bad-input probes over every entry point (issue 26): what a hostile or careless user meets.

    python benchmarks/probe_inputs.py [--quick] [--json] [--jobs 2] [--only PATTERN] [--work DIR]

Each probe feeds one bad (or, as a control, one good) input to one entry point: the highD reader
and extraction, the dataset loader, diffusion checkpoints, SB3 policies, the resume states of
``agents.train`` and ``transfusor train``, the environments' configs (every env id, in-place edits
of ``config["cut_in_scenario"]`` included), the TrajectorySampler API, every command line and the
stress test's arguments. Probes are named after the issue's defect they cover (``d07_...``) or
``gen_...`` for the general surface.

A probe's outcome is what the program did, judged against what a *correct* program does:

- ``error``: a clear error: an exception of an expected type, or exit status 2 with a one-line
  message, that names the problem (the file, column, key or option at fault);
- ``correct``: a result that passes the probe's check;
- ``unclear``: an error of an expected type whose message does not name the problem (defect 24);
- ``refused``: a valid input refused with an error;
- ``traceback``: an unexpected exception type, or a Python traceback on stderr;
- ``silent``: a wrong result accepted without a word (NaN output, values silently changed, work
  deleted, garbage accepted);
- ``bomb``: memory or CPU exhausted: the probe ran out of its address-space limit or its timeout.

Probes run in-process where the entry point is a Python API (fast) and as subprocesses where it
is a command line (``transfusor ...``, ``python -m agents....``, run from a scratch folder as users
run them). Risky probes (a possible memory or CPU bomb) run in a subprocess under
``resource.setrlimit(RLIMIT_AS)`` and a timeout. The exit status is 1 when any probe ends in
unclear, refused, traceback, silent or bomb.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the hand-made highD builders and the tiny model sizes

OUTCOMES = ("error", "correct", "unclear", "refused", "traceback", "silent", "bomb")
FAILING = frozenset({"unclear", "refused", "traceback", "silent", "bomb"})
GOOD = frozenset({"error", "correct"})
# Exceptions a correct program raises at a bad input (with a message naming the problem).
CLEAR_TYPES: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    FileNotFoundError,
    FileExistsError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
    KeyError,
)
GIB = 1024**3
DEFAULT_MEMORY_GB = 6.0
RESULT_TAG = "PROBE_RESULT "
BIN = Path(sys.executable).parent
Pattern = str | tuple[str, ...]


# --- verdicts -------------------------------------------------------------------------------------


@dataclass
class Verdict:
    """What one probe found: an outcome of :data:`OUTCOMES` and a one-line detail."""

    outcome: str
    detail: str = ""


@dataclass
class Probe:
    """One bad (or control) input to one entry point.

    :param name: ``dNN_what`` after the issue's defect number, or ``gen_what``
    :param entry: the entry point, e.g. ``highd.extract`` or ``cli.agents.train``
    :param call: the exact call, for the report
    :param run: does the probe with the fixtures; returns its verdict
    :param isolate: run in a subprocess under a memory limit and a timeout (a possible bomb)
    :param subprocess: the probe runs a command line itself (it may run in a thread)
    :param slow: skipped by --quick
    :param timeout: seconds (isolated and command-line probes)
    :param memory_gb: address-space limit of the subprocess (isolated and command-line probes)
    :param needs: fixtures to build before the probe runs (in the parent process)
    :param in_process_ok: a command-line probe that --quick may run in-process through main(argv)
    """

    name: str
    entry: str
    call: str
    run: Callable[[Fixtures], Verdict]
    isolate: bool = False
    subprocess: bool = False
    slow: bool = False
    timeout: float = 120.0
    memory_gb: float = DEFAULT_MEMORY_GB
    needs: tuple[str, ...] = ()
    in_process_ok: bool = False


PROBES: list[Probe] = []
# --quick runs the command lines' argument probes in-process, through the same main(argv).
IN_PROCESS_CLI = [False]


def add(name: str, entry: str, call: str, run: Callable[[Fixtures], Verdict], **options: Any) -> None:
    """Register a probe (names are unique)."""
    if any(p.name == name for p in PROBES):
        raise AssertionError(f"duplicate probe name {name}")
    PROBES.append(Probe(name, entry, call, run, **options))


def _short(value: object, limit: int = 160) -> str:
    text = " ".join(str(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def matches(text: str, patterns: Sequence[Pattern]) -> bool:
    """Every pattern (a regex, or a tuple of alternatives) is found in text, case-insensitively."""
    for pattern in patterns:
        options = pattern if isinstance(pattern, tuple) else (pattern,)
        if not any(re.search(option, text, re.IGNORECASE) for option in options):
            return False
    return True


def _judge_exception(error: BaseException, mentions: Sequence[Pattern], types=CLEAR_TYPES) -> Verdict:
    if isinstance(error, MemoryError):
        return Verdict("bomb", f"MemoryError {_short(error)}")
    message = f"{type(error).__name__}: {error}"
    if isinstance(error, types):
        if matches(str(error), mentions):
            return Verdict("error", _short(message))
        return Verdict("unclear", f"{_short(message)} (does not name {list(mentions)})")
    where = traceback.extract_tb(error.__traceback__)[-1] if error.__traceback__ else None
    at = f" at {Path(where.filename).name}:{where.lineno}" if where else ""
    return Verdict("traceback", _short(message) + at)


Check = Callable[[Any], "str | None"]  # None: the result is correct; a string says what is wrong


def expect_error(
    fn: Callable[[], Any], *mentions: Pattern, types: tuple = CLEAR_TYPES, accepted: str = ""
) -> Verdict:
    """A correct program raises one of ``types`` naming every mention; anything returned is garbage."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fn()
    except BaseException as error:  # noqa: BLE001  (every exception is judged)
        if isinstance(error, (KeyboardInterrupt, SystemExit, ProbeTimeout)):
            raise
        return _judge_exception(error, mentions, types)
    return Verdict("silent", accepted or f"accepted; returned {_short(_describe(result))}")


def expect_ok(fn: Callable[[], Any], check: Check | None = None) -> Verdict:
    """A correct program returns a result that passes ``check``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fn()
    except BaseException as error:  # noqa: BLE001
        if isinstance(error, (KeyboardInterrupt, SystemExit, ProbeTimeout)):
            raise
        verdict = _judge_exception(error, ())
        return Verdict("refused", verdict.detail) if verdict.outcome in ("error", "unclear") else verdict
    problem = check(result) if check else None
    return Verdict("silent", problem) if problem else Verdict("correct", _short(_describe(result)))


def expect_either(
    fn: Callable[[], Any], check: Check, *mentions: Pattern, types: tuple = CLEAR_TYPES
) -> Verdict:
    """A clear error naming the mentions, or a result that passes ``check``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fn()
    except BaseException as error:  # noqa: BLE001
        if isinstance(error, (KeyboardInterrupt, SystemExit, ProbeTimeout)):
            raise
        return _judge_exception(error, mentions, types)
    problem = check(result)
    return Verdict("silent", problem) if problem else Verdict("correct", _short(_describe(result)))


def _describe(result: object) -> str:
    if isinstance(result, np.ndarray):
        finite = bool(np.isfinite(result).all()) if result.dtype.kind == "f" else True
        return f"array {result.shape} {result.dtype} finite={finite}"
    if hasattr(result, "positions") and hasattr(result, "speed_ratio"):
        return f"dataset of {len(result)} lane changes"
    return repr(result)


@dataclass
class Ran:
    """A command line's result, in-process or as a subprocess."""

    rc: int | None
    out: str
    err: str
    exception: BaseException | None = None
    timed_out: bool = False
    seconds: float = 0.0


def judge_command(
    ran: Ran,
    *mentions: Pattern,
    expect: str = "error",
    check: Callable[[Ran], str | None] | None = None,
    codes: tuple[int, ...] = (2,),
) -> Verdict:
    """Judge a command: ``expect`` 'error' (exit 2, or one of ``codes``, naming the mentions), 'ok' or
    'either'."""
    if ran.timed_out:
        return Verdict("bomb", f"ran past its timeout ({ran.seconds:.0f} s)")
    if ran.exception is not None:
        return _judge_exception(ran.exception, ())
    if "MemoryError" in ran.err or ran.rc in (-9, 137, -11):
        return Verdict("bomb", f"rc {ran.rc}: {_short(ran.err[-300:])}")
    if "Traceback (most recent call last)" in ran.err:
        last = [line for line in ran.err.strip().splitlines() if line.strip()][-1]
        return Verdict("traceback", f"rc {ran.rc}: {_short(last)}")
    if ran.rc == 0:
        if expect == "error":
            return Verdict("silent", f"rc 0: {_short((ran.out + ran.err)[-200:])}")
        problem = check(ran) if check else None
        return Verdict("silent", f"rc 0 but {problem}") if problem else Verdict("correct", "rc 0")
    message = _short(ran.err.strip().splitlines()[-1] if ran.err.strip() else f"rc {ran.rc}, no message")
    if expect == "ok":
        return Verdict("refused", f"rc {ran.rc}: {message}")
    if ran.rc in codes and matches(ran.err, mentions):
        return Verdict("error", message)
    return Verdict("unclear", f"rc {ran.rc}: {message} (does not name {list(mentions)})")


def call_main(main: Callable[[list[str]], int | None], argv: list[str]) -> Ran:
    """A ``main(argv)`` called in-process, its stdout and stderr captured; an escaping exception kept."""
    out, err = io.StringIO(), io.StringIO()
    started, rc, caught = time.perf_counter(), None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rc = int(main(argv) or 0)
        except SystemExit as error:
            rc = error.code if isinstance(error.code, int) else (0 if error.code is None else 2)
            if not isinstance(error.code, int) and error.code is not None:
                err.write(f"{error.code}\n")
        except MemoryError as error:
            caught = error
        except Exception as error:  # noqa: BLE001  (judged: a traceback a user would see)
            caught = error
    return Ran(rc, out.getvalue(), err.getvalue(), caught, seconds=time.perf_counter() - started)


def _limits(memory_gb: float, file_bytes: int | None) -> Callable[[], None]:
    def apply() -> None:
        limit = int(memory_gb * GIB)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        if file_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (file_bytes, file_bytes))
        os.nice(5)

    return apply


def run_command(
    argv: Sequence[str],
    cwd: Path,
    timeout: float = 120.0,
    memory_gb: float = DEFAULT_MEMORY_GB,
    file_bytes: int | None = None,
    env: dict | None = None,
) -> Ran:
    """A command as users run it: a subprocess in its own session, limited in memory and time."""
    started = time.perf_counter()
    environment = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", **(env or {})}
    environment.setdefault("OMP_NUM_THREADS", "1")
    process = subprocess.Popen(
        [str(a) for a in argv],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_limits(memory_gb, file_bytes),
        start_new_session=True,
        env=environment,
    )
    try:
        out, err = process.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
        timed_out = True
    return Ran(process.returncode, out, err, timed_out=timed_out, seconds=time.perf_counter() - started)


def transfusor(*args: object) -> list[str]:
    """``transfusor ARGS`` as the console script users run."""
    return [str(BIN / "transfusor"), *map(str, args)]


def module(name: str, *args: object) -> list[str]:
    """``python -m NAME ARGS``."""
    return [sys.executable, "-m", name, *map(str, args)]


# --- fixtures -------------------------------------------------------------------------------------


class Fixtures:
    """Inputs the probes tamper with, built once into the work folder (reused by isolated probes).

    :param work: the work folder
    """

    def __init__(self, work: Path) -> None:
        self.work = work
        self.work.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._sampler = None

    def tmp(self, name: str) -> Path:
        """A fresh, empty folder for one probe."""
        folder = self.work / "probes" / name
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        return folder

    def _built(self, name: str, build: Callable[[Path], None]) -> Path:
        folder = self.work / "fixtures" / name
        with self._lock:
            if not (folder / ".done").is_file():
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir(parents=True)
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    build(folder)
                (folder / ".done").write_text("")
        return folder

    def build(self, names: Iterable[str]) -> None:
        """Build the named fixtures (``tiny_recording``, ``synth_recording``, ...)."""
        for name in names:
            getattr(self, name)()

    def tiny_recording(self) -> Path:
        """tests/highd_builders.py's four-lane-change recording (1200 rows)."""
        from highd_builders import write_tiny_recording

        return self._built("tiny_recording", write_tiny_recording)

    def synth_recording(self) -> Path:
        """``transfusor synth --recordings 1``'s recording."""

        def build(folder: Path) -> None:
            from dataclasses import replace

            from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus

            write_corpus(folder / "REC", replace(DEFAULT_SETTINGS, recordings=1), seed=0)

        return self._built("synth_recording", build) / "REC"

    def synth_dataset(self) -> Path:
        """``transfusor extract`` of the synthetic recording (about 126 lane changes)."""

        def build(folder: Path) -> None:
            from transfusor_env.data.extract import extract_lane_changes

            extract_lane_changes(self.synth_recording()).save(folder / "lc.npz")

        return self._built("synth_dataset", build) / "lc.npz"

    def agents_run(self) -> Path:
        """RUN: ``python -m agents.train --env highway-fast-v0 --timesteps 30 --eval-freq 30
        --eval-episodes 1 --checkpoint-freq 10`` (in-process)."""

        def build(folder: Path) -> None:
            from transfusor_agents.train import main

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
                str(folder / "RUN"),
            ]
            if main(argv) != 0:
                raise RuntimeError("the agents.train fixture failed")

        return self._built("agents_run", build) / "RUN"

    def tiny_train_run(self) -> Path:
        """TR: a tiny Transfusor trained 2 epochs, a checkpoint every epoch (transfusor train's files)."""

        def build(folder: Path) -> None:
            from tiny_models import TINY

            from transfusor_env.generation.train import TrainOptions, train

            options = TrainOptions(epochs=2, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
            train(self.synth_dataset(), folder / "TR", options, progress=False, command="probe fixture")

        return self._built("tiny_train_run", build) / "TR"

    def copy(self, source: Path, name: str, as_name: str | None = None) -> Path:
        """A copy of a fixture or shipped folder in a fresh probe folder."""
        target = self.tmp(name) / (as_name or source.name)
        shutil.copytree(source, target, ignore=shutil.ignore_patterns(".done"))
        return target

    def sampler(self):
        """The shipped ``transfusor`` checkpoint's sampler (numpy backend), loaded once."""
        if self._sampler is None:
            from transfusor_env.generation.sampler import TrajectorySampler

            self._sampler = TrajectorySampler.from_checkpoint("transfusor")
        return self._sampler


SHIPPED_CHECKPOINT = ROOT / "checkpoints" / "transfusor"
SHIPPED_POLICY = ROOT / "checkpoints" / "agents" / "ego_highway"


# --- checks shared by probes ----------------------------------------------------------------------


def sane_dataset(data) -> str | None:
    """None when a dataset's values are physically plausible; else what is wrong."""
    if not np.isfinite(data.positions).all():
        return "non-finite positions"
    if np.abs(data.positions).max(initial=0) > 1000:
        return f"positions up to {np.abs(data.positions).max():.3g} m"
    if not (
        np.isfinite(data.speed_ratio).all() and (data.speed_ratio >= 0).all() and (data.speed_ratio < 1).all()
    ):
        return f"speed_ratio outside [0, 1): max {np.nanmax(data.speed_ratio) if len(data) else 0:.3g}"
    if not ((data.duration > 0).all() and (data.duration < 60).all()):
        return "durations outside (0, 60) s"
    return None


def same_as(clean) -> Check:
    """The dataset equals the clean extraction (a change nothing is computed from)."""

    def check(data) -> str | None:
        problem = sane_dataset(data)
        if problem:
            return problem
        if len(data) != len(clean) or not np.array_equal(data.positions, clean.positions):
            return f"{len(data)} lane changes differ from the clean {len(clean)}"
        if not np.array_equal(data.labels, clean.labels):
            return "labels differ from the clean extraction"
        return None

    return check


def finite_positions(n: int) -> Check:
    def check(positions) -> str | None:
        positions = np.asarray(positions)
        if positions.shape != (n, 15, 2):
            return f"shape {positions.shape}, expected {(n, 15, 2)}"
        if not np.isfinite(positions).all():
            return "non-finite positions"
        if np.abs(positions).max() > 1000:
            return f"positions up to {np.abs(positions).max():.3g} m"
        return None

    return check


# --- highD reader and extraction ------------------------------------------------------------------

TRACKS, TRACKS_META, RECORDING_META = "01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv"


def _tampered_recording(fx: Fixtures, name: str, file: str, edit: Callable) -> Path:
    """A copy of the tiny recording with ``edit(frame)`` applied to one of its files (pandas)."""
    import pandas as pd

    folder = fx.copy(fx.tiny_recording(), name, "rec")
    path = folder / file
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    edited = edit(frame)
    (frame if edited is None else edited).to_csv(path, index=False)
    return folder


def _set_cell(
    column: str, value: object, rows: Callable | None = None, scale: float | None = None
) -> Callable:
    def edit(frame):
        mask = rows(frame) if rows else np.ones(len(frame), dtype=bool)
        if scale is not None:
            frame.loc[mask, column] = (frame.loc[mask, column].astype(float) * scale).map(repr)
        else:
            frame.loc[mask, column] = str(value)
        return frame

    return edit


def _vehicle(vehicle_id: int) -> Callable:
    return lambda frame: frame["id"].astype(int) == vehicle_id


def _one_row(index: int = 100) -> Callable:
    return lambda frame: np.arange(len(frame)) == index


def _extract(folder: Path):
    from transfusor_env.data.extract import extract_lane_changes

    return extract_lane_changes(folder)


def highd_probe(
    name: str,
    file: str,
    edit: Callable,
    *mentions: Pattern,
    either: bool = False,
    same: bool = False,
    call: str = "",
) -> None:
    """Register a highD probe: tamper one file of the tiny recording, extract its lane changes."""

    def run(fx: Fixtures) -> Verdict:
        folder = _tampered_recording(fx, name, file, edit)
        if same:
            clean = _extract(fx.tiny_recording())
            return expect_either(lambda: _extract(folder), same_as(clean), file, *mentions)
        if either:
            return expect_either(lambda: _extract(folder), sane_dataset, file, *mentions)
        return expect_error(lambda: _extract(folder), file, *mentions)

    add(
        name,
        "highd.extract",
        call or f"extract_lane_changes(tiny recording with {file} tampered: {name})",
        run,
        needs=("tiny_recording",),
    )


def add_highd_probes() -> None:
    # Defect 7: absurd finite values are accepted.
    highd_probe(
        "d07_yvelocity_1e30",
        TRACKS,
        _set_cell("yVelocity", "1e30", _vehicle(2)),
        "yVelocity",
        call="tracks.loc[id==2, 'yVelocity'] = 1e30; extract_lane_changes(REC)",
    )
    highd_probe("d07_yvelocity_1e30_one_row", TRACKS, _set_cell("yVelocity", "1e30", _one_row()), "yVelocity")
    highd_probe("d07_xvelocity_1e30", TRACKS, _set_cell("xVelocity", "1e30", _vehicle(3)), "xVelocity")
    highd_probe("d07_xvelocity_1e6", TRACKS, _set_cell("xVelocity", "1e6", _one_row()), "xVelocity")
    highd_probe("d07_x_times_1e30", TRACKS, _set_cell("x", None, _vehicle(1), scale=1e30), r"\bx\b")
    highd_probe("d07_y_1e30", TRACKS, _set_cell("y", "1e30", _one_row()), r"\by\b")
    highd_probe("d07_negative_width", TRACKS, _set_cell("width", None, _vehicle(1), scale=-1.0), "width")
    highd_probe("d07_negative_height", TRACKS, _set_cell("height", None, _vehicle(2), scale=-1.0), "height")
    highd_probe("d07_width_1e6", TRACKS, _set_cell("width", "1e6", _vehicle(3)), "width")
    highd_probe("d07_height_zero", TRACKS, _set_cell("height", "0", _vehicle(4)), "height")
    highd_probe(
        "d07_frame_rate_1e9",
        RECORDING_META,
        _set_cell("frameRate", "1e9"),
        "frameRate",
        call="recordingMeta frameRate = 1e9; extract_lane_changes(REC)",
    )
    highd_probe("d07_frame_rate_1e5", RECORDING_META, _set_cell("frameRate", "100000"), "frameRate")
    highd_probe("d07_frame_rate_0_001", RECORDING_META, _set_cell("frameRate", "0.001"), "frameRate")
    highd_probe(
        "d07_markings_1e30",
        RECORDING_META,
        _set_cell("upperLaneMarkings", "1e30;2e30;3e30"),
        "upperLaneMarkings",
    )
    highd_probe(
        "d24_xvelocity_flipped", TRACKS, _set_cell("xVelocity", None, _vehicle(3), scale=-1.0), "xVelocity"
    )
    # The general surface: unreadable cells, dropped columns, broken files.
    cells = {"nan": "nan", "inf": "inf", "abc": "abc", "empty": "", "1e39": "1e39"}
    for column in ("x", "y", "width", "height", "xVelocity", "yVelocity", "laneId", "frame", "id"):
        for tag, value in cells.items():
            if column in ("laneId", "frame", "id") and tag in ("1e39",):
                continue
            highd_probe(f"gen_tracks_{column}_{tag}", TRACKS, _set_cell(column, value, _one_row()), column)
    for column in ("class", "drivingDirection", "initialFrame", "finalFrame", "numFrames", "id"):
        highd_probe(
            f"gen_tracksmeta_{column}_abc", TRACKS_META, _set_cell(column, "abc", _one_row(1)), column
        )
    for column in ("frameRate", "upperLaneMarkings", "lowerLaneMarkings"):
        highd_probe(
            f"gen_recordingmeta_{column}_abc", RECORDING_META, _set_cell(column, "abc", _one_row(0)), column
        )
    for column in ("frameRate",):
        for tag, value in {"zero": "0", "negative": "-25", "nan": "nan"}.items():
            highd_probe(f"gen_recordingmeta_{column}_{tag}", RECORDING_META, _set_cell(column, value), column)
    highd_probe("gen_tracksmeta_class_bus", TRACKS_META, _set_cell("class", "Bus", _one_row(0)), "class")
    highd_probe(
        "gen_tracksmeta_direction_3",
        TRACKS_META,
        _set_cell("drivingDirection", "3", _one_row(0)),
        "drivingDirection",
    )
    highd_probe(
        "gen_tracksmeta_initial_after_final",
        TRACKS_META,
        _set_cell("initialFrame", "100000", _one_row(0)),
        ("initialFrame", "finalFrame"),
    )
    highd_probe("gen_tracksmeta_duplicate_id", TRACKS_META, _set_cell("id", "1", _one_row(1)), r"\bid\b")
    highd_probe(
        "gen_markings_descending",
        RECORDING_META,
        _set_cell("upperLaneMarkings", "16.5;12.5;8.5"),
        "upperLaneMarkings",
        same=True,
    )
    highd_probe("gen_tracks_unknown_vehicle", TRACKS, _set_cell("id", "99", _vehicle(4)), r"\bid\b|99")
    for file, columns in (
        (TRACKS, ("x", "xVelocity", "laneId", "frame")),
        (TRACKS_META, ("class", "drivingDirection")),
        (RECORDING_META, ("frameRate", "lowerLaneMarkings")),
    ):
        for column in columns:
            highd_probe(
                f"gen_drop_{Path(file).stem[3:]}_{column}",
                file,
                lambda f, c=column: f.drop(columns=[c]),
                column,
            )
    for file in (TRACKS, TRACKS_META, RECORDING_META):
        stem = Path(file).stem[3:]
        highd_probe(f"gen_empty_{stem}", file, lambda f: f.iloc[:0], either=True)
        add_broken_file(f"gen_truncated_{stem}", file, lambda text: text[: len(text) // 2 - 7])
        add_broken_file(f"gen_zero_bytes_{stem}", file, lambda text: "")
        add_broken_file(f"gen_binary_{stem}", file, lambda text: "\x00\xff\xfe" * 100)
    # A change nothing is computed from: the same lane changes, or a clear error.
    highd_probe(
        "gen_unused_column_changed",
        TRACKS,
        _set_cell("precedingId", "3", _one_row()),
        "precedingId",
        same=True,
    )
    highd_probe(
        "gen_unused_column_traveled",
        TRACKS_META,
        _set_cell("traveledDistance", "5", _one_row(1)),
        "traveledDistance",
        same=True,
    )
    add(
        "gen_missing_folder",
        "highd.extract",
        "extract_lane_changes('no/such/folder')",
        lambda fx: expect_error(lambda: _extract(fx.tmp("gen_missing_folder") / "no/such"), "no/such"),
    )


def add_broken_file(name: str, file: str, cut: Callable[[str], str]) -> None:
    def run(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.tiny_recording(), name, "rec")
        path = folder / file
        path.write_text(cut(path.read_text()), errors="surrogateescape")
        return expect_error(lambda: _extract(folder), file)

    add(
        name,
        "highd.extract",
        f"extract_lane_changes(rec with {file} {name.split('_')[1]})",
        run,
        needs=("tiny_recording",),
    )


# --- the dataset loader ---------------------------------------------------------------------------


def _tampered_dataset(fx: Fixtures, name: str, edit: Callable[[dict], None]) -> Path:
    with np.load(fx.synth_dataset(), allow_pickle=False) as saved:
        arrays = {key: saved[key].copy() for key in saved.files}
    edit(arrays)
    path = fx.tmp(name) / "lc.npz"
    np.savez(path, **arrays)
    return path


def dataset_probe(name: str, edit: Callable[[dict], None], *mentions: Pattern, either: bool = False) -> None:
    def run(fx: Fixtures) -> Verdict:
        from transfusor_env.data.dataset import LaneChangeDataset

        path = _tampered_dataset(fx, name, edit)
        if either:
            return expect_either(lambda: LaneChangeDataset.load(path), sane_dataset, "lc.npz", *mentions)
        return expect_error(lambda: LaneChangeDataset.load(path), "lc.npz", *mentions)

    add(
        name,
        "dataset.load",
        f"LaneChangeDataset.load(lc.npz tampered: {name})",
        run,
        needs=("synth_dataset",),
    )


def _set_array(key: str, value: object, index: int | slice = 0) -> Callable[[dict], None]:
    def edit(arrays: dict) -> None:
        arrays[key] = arrays[key].copy()
        arrays[key][index] = value

    return edit


def add_dataset_probes() -> None:
    dataset_probe("d26_speed_ratio_1e300", _set_array("speed_ratio", 1e300), "speed_ratio")
    dataset_probe("d26_negative_duration", _set_array("duration", -6.0), "duration")
    dataset_probe("d26_duration_1e9", _set_array("duration", 1e9), "duration")
    dataset_probe("d26_positions_1e30", _set_array("positions", 1e30, (0, 3, 0)), "positions")
    dataset_probe("d26_speed_ratio_negative", _set_array("speed_ratio", -0.5), "speed_ratio")
    dataset_probe("gen_positions_nan", _set_array("positions", np.nan, (0, 3, 0)), "positions")
    dataset_probe("gen_duration_nan", _set_array("duration", np.nan), "duration")
    dataset_probe("gen_speed_ratio_inf", _set_array("speed_ratio", np.inf), "speed_ratio")
    dataset_probe("gen_vehicle_type_bus", _set_array("vehicle_type", "bus"), "vehicle_type")
    dataset_probe("gen_direction_up", _set_array("direction", "up"), "direction")
    dataset_probe("gen_missing_positions", lambda a: a.pop("positions"), "positions")
    dataset_probe(
        "gen_positions_wrong_shape", lambda a: a.update(positions=a["positions"][:, :7]), "positions"
    )
    dataset_probe("gen_meta_not_json", lambda a: a.update(meta=np.array("{not json")), "meta")
    dataset_probe(
        "gen_lengths_disagree", lambda a: a.update(duration=a["duration"][:-1]), ("duration", "length")
    )

    def truncated(fx: Fixtures) -> Verdict:
        from transfusor_env.data.dataset import LaneChangeDataset

        path = fx.tmp("gen_dataset_truncated") / "lc.npz"
        data = fx.synth_dataset().read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return expect_error(lambda: LaneChangeDataset.load(path), "lc.npz")

    add(
        "gen_dataset_truncated",
        "dataset.load",
        "LaneChangeDataset.load(half of lc.npz)",
        truncated,
        needs=("synth_dataset",),
    )

    def good(fx: Fixtures) -> Verdict:
        from transfusor_env.data.dataset import LaneChangeDataset

        return expect_ok(lambda: LaneChangeDataset.load(fx.synth_dataset()), sane_dataset)

    add(
        "gen_dataset_control",
        "dataset.load",
        "LaneChangeDataset.load(lc.npz)",
        good,
        needs=("synth_dataset",),
    )


# --- diffusion checkpoints ------------------------------------------------------------------------


def _tampered_checkpoint(
    fx: Fixtures,
    name: str,
    config_edit: Callable[[dict], Any] | None = None,
    weights_edit: Callable[[dict], dict] | None = None,
    source: Path = SHIPPED_CHECKPOINT,
) -> Path:
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    folder = fx.copy(source, name, "C")
    if config_edit is not None:
        config = json.loads((folder / "config.json").read_text())
        edited = config_edit(config)
        (folder / "config.json").write_text(json.dumps(config if edited is None else edited))
    if weights_edit is not None:
        path = folder / "model.safetensors"
        with safe_open(str(path), "np") as handle:
            metadata = handle.metadata()
        save_file(weights_edit(load_file(path)), path, metadata=metadata)
    return folder


def _sample_from(folder: Path, n: int = 2) -> np.ndarray:
    from transfusor_env.generation.sampler import TrajectorySampler

    return TrajectorySampler.from_checkpoint(folder).sample("car-left-normal", n=n, seed=0)


def checkpoint_probe(
    name: str,
    *mentions: Pattern,
    config_edit: Callable | None = None,
    weights_edit: Callable | None = None,
    source: Path = SHIPPED_CHECKPOINT,
    call: str = "",
    either: bool = False,
) -> None:
    def run(fx: Fixtures) -> Verdict:
        folder = _tampered_checkpoint(fx, name, config_edit, weights_edit, source)
        if either:
            return expect_either(lambda: _sample_from(folder), finite_positions(2), *mentions)
        return expect_error(lambda: _sample_from(folder), *mentions)

    add(
        name,
        "checkpoint.load+sample",
        call or f"TrajectorySampler.from_checkpoint(C: {name}).sample(...)",
        run,
    )


def _normalisation(key: str, value: object) -> Callable[[dict], None]:
    def edit(config: dict) -> None:
        current = config["normalisation"][key]
        config["normalisation"][key] = [value] * len(current) if isinstance(current, list) else value

    return edit


def _all_weights(value: float) -> Callable[[dict], dict]:
    return lambda state: {k: np.full_like(v, value) for k, v in state.items()}


def add_checkpoint_probes() -> None:
    checkpoint_probe(
        "d08_weights_1e30",
        "model.safetensors",
        weights_edit=_all_weights(1e30),
        call="save_file({k: full_like(v, 1e30)}, C/model.safetensors, metadata=weights_id); "
        "TrajectorySampler.from_checkpoint(C).sample('car-left-normal', n=2)",
    )
    checkpoint_probe("d08_weights_1e10", "model.safetensors", weights_edit=_all_weights(1e10))
    checkpoint_probe(
        "d08_one_tensor_1e30",
        "model.safetensors",
        weights_edit=lambda s: {**s, sorted(s)[0]: np.full_like(s[sorted(s)[0]], 1e30)},
    )
    checkpoint_probe(
        "d08_increment_std_1e30", "increment_std", config_edit=_normalisation("increment_std", 1e30)
    )
    checkpoint_probe(
        "d08_increment_std_1e-30", "increment_std", config_edit=_normalisation("increment_std", 1e-30)
    )
    checkpoint_probe(
        "d08_increment_mean_1e30", "increment_mean", config_edit=_normalisation("increment_mean", 1e30)
    )
    checkpoint_probe("d08_speed_std_1e30", "speed_std", config_edit=_normalisation("speed_std", 1e30))
    checkpoint_probe("d08_speed_mean_negative", "speed_mean", config_edit=_normalisation("speed_mean", -30.0))

    def quantiles(config: dict) -> None:
        config["normalisation"]["speed_quantiles"] = [
            [1e30] * len(q) for q in config["normalisation"]["speed_quantiles"]
        ]

    checkpoint_probe("d08_speed_quantiles_1e30", "speed_quantiles", config_edit=quantiles)

    def without_weights_id(config: dict) -> None:
        config.pop("weights_id", None)

    def other_model(fx: Fixtures) -> Verdict:
        # transfusor_paper's weights under transfusor's config, which lost its weights_id.
        folder = _tampered_checkpoint(fx, "d08_no_weights_id_other_weights", without_weights_id)
        other = ROOT / "checkpoints" / "transfusor_paper" / "model.safetensors"
        shutil.copy(other, folder / "model.safetensors")
        return expect_error(lambda: _sample_from(folder), ("weights_id", "model.safetensors"))

    add(
        "d08_no_weights_id_other_weights",
        "checkpoint.load+sample",
        "config.json without weights_id + transfusor_paper's model.safetensors; from_checkpoint(C).sample()",
        other_model,
    )
    checkpoint_probe("gen_weights_nan", "model.safetensors", weights_edit=_all_weights(np.nan))
    checkpoint_probe(
        "gen_weights_wrong_shape",
        "model.safetensors",
        weights_edit=lambda s: {**s, sorted(s)[0]: np.zeros((3, 3), np.float32)},
    )
    checkpoint_probe(
        "gen_weights_missing_tensor", "model.safetensors", weights_edit=lambda s: dict(list(s.items())[1:])
    )
    checkpoint_probe("gen_config_not_json", "config.json", config_edit=lambda c: "{not json")

    def write_raw(name: str, file: str, text: Callable[[bytes], bytes], *mentions: Pattern) -> None:
        def run(fx: Fixtures) -> Verdict:
            folder = fx.copy(SHIPPED_CHECKPOINT, name, "C")
            path = folder / file
            path.write_bytes(text(path.read_bytes()))
            return expect_error(lambda: _sample_from(folder), *mentions)

        add(name, "checkpoint.load+sample", f"from_checkpoint(C with {file} {name}).sample()", run)

    write_raw("gen_config_invalid_json", "config.json", lambda b: b[:-20], "config.json")
    write_raw("gen_config_list", "config.json", lambda b: b"[1, 2]", "config.json")
    write_raw("gen_weights_truncated", "model.safetensors", lambda b: b[: len(b) // 2], "model.safetensors")
    write_raw("gen_weights_empty", "model.safetensors", lambda b: b"", "model.safetensors")
    write_raw("gen_weights_garbage", "model.safetensors", lambda b: b"\xff" * 4096, "model.safetensors")

    def hyper(key: str, value: object) -> Callable[[dict], None]:
        return lambda config: config["hyperparameters"].__setitem__(key, value)

    def diffusion(key: str, value: object) -> Callable[[dict], None]:
        return lambda config: config["diffusion"].__setitem__(key, value)

    checkpoint_probe("d24_heads_zero", "heads", config_edit=hyper("heads", 0))
    checkpoint_probe("d24_heads_3", "heads", config_edit=hyper("heads", 3))
    checkpoint_probe("d24_layers_negative", "layers", config_edit=hyper("layers", -1))
    checkpoint_probe("d24_layers_1e9", "layers", config_edit=hyper("layers", 10**9))
    checkpoint_probe("d24_beta_start_negative", "beta_start", config_edit=diffusion("beta_start", -0.1))
    checkpoint_probe("d24_beta_end_2", "beta_end", config_edit=diffusion("beta_end", 2.0))
    checkpoint_probe("d24_beta_start_after_end", "beta", config_edit=diffusion("beta_start", 0.5))
    checkpoint_probe("gen_num_steps_zero", "num_steps", config_edit=diffusion("num_steps", 0))
    checkpoint_probe("gen_kind_unknown", "kind", config_edit=lambda c: c.__setitem__("kind", "gan"))
    checkpoint_probe(
        "gen_format_version_99", "format.version", config_edit=lambda c: c.__setitem__("format_version", 99)
    )
    checkpoint_probe(
        "gen_sampling_steps_zero",
        "steps",
        config_edit=lambda c: c.setdefault("sampling", {}).__setitem__("steps", 0),
    )
    checkpoint_probe(
        "gen_sampling_guidance_1e30",
        "guidance",
        config_edit=lambda c: c.setdefault("sampling", {}).__setitem__("guidance", 1e30),
    )
    checkpoint_probe(
        "gen_missing_hyperparameters", "hyperparameters", config_edit=lambda c: c.pop("hyperparameters")
    )

    def missing_weights(fx: Fixtures) -> Verdict:
        folder = fx.copy(SHIPPED_CHECKPOINT, "gen_weights_missing_file", "C")
        (folder / "model.safetensors").unlink()
        return expect_error(lambda: _sample_from(folder), "model.safetensors")

    add(
        "gen_weights_missing_file",
        "checkpoint.load+sample",
        "from_checkpoint(C without model.safetensors)",
        missing_weights,
    )
    add(
        "gen_checkpoint_no_such_name",
        "checkpoint.load+sample",
        "from_checkpoint('no_such_checkpoint')",
        lambda fx: expect_error(lambda: _sample_from(Path("no_such_checkpoint")), "no_such_checkpoint"),
    )
    checkpoint_probe("gen_checkpoint_control", either=True)

    # Defect 8 through the environment: a garbage checkpoint must not drive a vehicle.
    def env_with_checkpoint(name: str, edit: dict) -> None:
        def run(fx: Fixtures) -> Verdict:
            folder = _tampered_checkpoint(fx, name, edit.get("config"), edit.get("weights"))
            return expect_error(
                lambda: _run_env(
                    "TransfusorHighwayFast-v0",
                    {"transfusor": {"checkpoint": str(folder), "share": 1.0, "lane_change_rate": 1.0}},
                    steps=40,
                ),
                ("checkpoint", "model.safetensors", "increment_std", "config.json"),
            )

        add(
            name,
            "env.TransfusorHighwayFast-v0",
            f"env with checkpoint C ({name}), 40 steps, share 1",
            run,
            isolate=True,
            timeout=120,
        )

    env_with_checkpoint("d08_env_checkpoint_weights_1e30", {"weights": _all_weights(1e30)})
    env_with_checkpoint("d08_env_checkpoint_std_1e30", {"config": _normalisation("increment_std", 1e30)})


# --- SB3 policies ---------------------------------------------------------------------------------


def _policy_env():
    import gymnasium as gym
    import highway_env  # noqa: F401

    return gym.make("highway-fast-v0")


def _load_and_act(folder: Path) -> int:
    from transfusor_agents.policy_io import load_policy, predict

    env = _policy_env()
    model = load_policy(folder, env)
    observation, _ = env.reset(seed=0)
    return predict(model, observation)


def policy_probe(
    name: str,
    *mentions: Pattern,
    weights_edit: Callable | None = None,
    config_edit: Callable | None = None,
    raw: tuple[str, Callable[[bytes], bytes]] | None = None,
) -> None:
    def run(fx: Fixtures) -> Verdict:
        from safetensors import safe_open
        from safetensors.numpy import load_file, save_file

        folder = fx.copy(SHIPPED_POLICY, name, "P")
        if weights_edit is not None:
            path = folder / "policy.safetensors"
            with safe_open(str(path), "np") as handle:
                metadata = handle.metadata()
            save_file(weights_edit(load_file(path)), path, metadata=metadata)
        if config_edit is not None:
            config = json.loads((folder / "policy.json").read_text())
            edited = config_edit(config)
            (folder / "policy.json").write_text(json.dumps(config if edited is None else edited))
        if raw is not None:
            path = folder / raw[0]
            path.write_bytes(raw[1](path.read_bytes()))
        return expect_error(lambda: _load_and_act(folder), *mentions)

    add(name, "policy.load", f"load_policy(P: ego_highway copy, {name}, highway-fast-v0)", run)


def add_policy_probes() -> None:
    policy_probe("d26_policy_weights_1e30", "policy.safetensors", weights_edit=_all_weights(1e30))
    policy_probe("d26_policy_weights_1e12", "policy.safetensors", weights_edit=_all_weights(1e12))
    policy_probe("gen_policy_weights_nan", "policy.safetensors", weights_edit=_all_weights(np.nan))
    policy_probe(
        "gen_policy_missing_tensor", "policy.safetensors", weights_edit=lambda s: dict(list(s.items())[1:])
    )
    policy_probe(
        "gen_policy_extra_tensor",
        "policy.safetensors",
        weights_edit=lambda s: {**s, "extra": np.zeros(3, np.float32)},
    )
    policy_probe(
        "gen_policy_int_weights",
        "policy.safetensors",
        weights_edit=lambda s: {k: v.astype(np.int32) for k, v in s.items()},
    )
    policy_probe(
        "gen_policy_truncated", "policy.safetensors", raw=("policy.safetensors", lambda b: b[: len(b) // 2])
    )
    policy_probe("gen_policy_json_invalid", "policy.json", raw=("policy.json", lambda b: b[:-10]))
    policy_probe("gen_policy_json_list", "policy.json", raw=("policy.json", lambda b: b"[]"))
    policy_probe("gen_policy_algo_unknown", "algo", config_edit=lambda c: c.__setitem__("algo", "a2c"))
    policy_probe(
        "gen_policy_format_99", "format.version", config_edit=lambda c: c.__setitem__("format_version", 99)
    )
    policy_probe(
        "gen_policy_net_arch_huge",
        "net_arch",
        config_edit=lambda c: c.__setitem__("policy_kwargs", {"net_arch": [10**9]}),
    )
    policy_probe(
        "gen_policy_obs_space_mismatch",
        "observation_space",
        config_edit=lambda c: c["observation_space"].__setitem__("shape", [7, 5]),
    )
    policy_probe(
        "gen_policy_weights_id_mismatch",
        ("weights_id", "policy.safetensors"),
        config_edit=lambda c: c.__setitem__("weights_id", "0" * 32),
    )

    def control(fx: Fixtures) -> Verdict:
        folder = fx.copy(SHIPPED_POLICY, "gen_policy_control", "P")
        return expect_ok(lambda: _load_and_act(folder), lambda a: None if a in range(5) else f"action {a}")

    add("gen_policy_control", "policy.load", "load_policy(ego_highway copy, highway-fast-v0)", control)


# --- agents.train resume states -------------------------------------------------------------------

AGENTS_RESUME = [
    "--env",
    "highway-fast-v0",
    "--timesteps",
    "40",
    "--eval-freq",
    "30",
    "--eval-episodes",
    "1",
    "--checkpoint-freq",
    "10",
    "--no-progress",
    "--resume",
]


def _agents_main(argv: list[str]) -> Ran:
    from transfusor_agents.train import main

    return call_main(main, argv)


def agents_resume_probe(
    name: str, edit: Callable[[Path], None], *mentions: Pattern, call: str = "", extra: Sequence[str] = ()
) -> None:
    """Tamper a copy of RUN's resume state, then ``python -m agents.train ... --resume`` (in-process)."""

    def run(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.agents_run(), name, "RUN")
        edit(folder)
        before = (folder / "policy.safetensors").read_bytes()
        ran = _agents_main([*AGENTS_RESUME, *extra, "--out", str(folder)])
        verdict = judge_command(ran, *mentions)
        if verdict.outcome == "error" and (folder / "policy.safetensors").read_bytes() != before:
            return Verdict("silent", f"refused ({verdict.detail}) but policy.safetensors was rewritten")
        return verdict

    shown = " ".join([*AGENTS_RESUME, *extra])
    add(
        name,
        "agents.train --resume",
        call or f"python -m agents.train {shown} --out RUN ({name})",
        run,
        needs=("agents_run",),
        slow=True,
    )


def _json_edit(file: str, edit: Callable[[Any], Any]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        path = folder / file
        value = json.loads(path.read_text())
        edited = edit(value)
        path.write_text(json.dumps(value if edited is None else edited))

    return apply


def _bytes_edit(file: str, edit: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        path = folder / file
        path.write_bytes(edit(path.read_bytes()))

    return apply


def _tensors_edit(file: str, edit: Callable[[dict], dict]) -> Callable[[Path], None]:
    def apply(folder: Path) -> None:
        from safetensors.numpy import load_file, save_file

        path = folder / file
        save_file(edit(load_file(path)), path)

    return apply


def _buffer_position(folder: Path) -> None:
    path = folder / "resume" / "replay_buffer.npz"
    with np.load(path) as saved:
        arrays = {k: saved[k] for k in saved.files}
    arrays["position"] = np.array([10**12, 0])
    with path.open("wb") as handle:
        np.savez(handle, **arrays)


def add_agents_resume_probes() -> None:
    state, weights = "resume/state.json", "resume/state.safetensors"
    agents_resume_probe(
        "d11_replay_buffer_truncated",
        _bytes_edit("resume/replay_buffer.npz", lambda b: b[:1000]),
        "replay_buffer.npz",
        call="head -c 1000 RUN/resume/replay_buffer.npz > t && mv t ...; "
        "python -m agents.train --env highway-fast-v0 --timesteps 40 --resume --out RUN",
    )
    agents_resume_probe("d11_state_json_list", _json_edit(state, lambda v: [1, 2]), "state.json")
    agents_resume_probe(
        "d11_state_json_no_num_timesteps",
        _json_edit(state, lambda v: v.pop("num_timesteps") and v),
        ("state.json", "num_timesteps"),
    )
    agents_resume_probe(
        "d11_state_json_bad_param_groups",
        _json_edit(state, lambda v: v.update(param_groups=[{}])),
        ("state.json", "param_groups"),
    )
    agents_resume_probe(
        "d11_missing_policy_tensor",
        _tensors_edit(weights, lambda s: {k: v for k, v in s.items() if not k.endswith("0.bias")}),
        "state.safetensors",
    )
    agents_resume_probe("d11_buffer_position_1e12", _buffer_position, ("replay_buffer.npz", "position"))
    agents_resume_probe("d11_state_json_invalid", _bytes_edit(state, lambda b: b[:-5]), "state.json")
    agents_resume_probe("d11_best_json_corrupt", _bytes_edit("best.json", lambda b: b"{nope"), "best.json")
    agents_resume_probe(
        "d11_csv_corrupt",
        _bytes_edit("training_episodes.csv", lambda b: b + b"abc,1,2\n"),
        "training_episodes.csv",
    )
    agents_resume_probe(
        "d11_num_timesteps_string",
        _json_edit(state, lambda v: v.update(num_timesteps="20")),
        ("state.json", "num_timesteps"),
    )
    agents_resume_probe(
        "d11_num_timesteps_negative",
        _json_edit(state, lambda v: v.update(num_timesteps=-5)),
        ("state.json", "num_timesteps"),
    )
    agents_resume_probe(
        "d09_agents_resume_nan_weights",
        _tensors_edit(
            weights,
            lambda s: {k: np.full_like(v, np.nan) if k.startswith("policy.") else v for k, v in s.items()},
        ),
        "state.safetensors",
        call="RUN/resume/state.safetensors policy tensors := NaN; python -m agents.train ... "
        "--resume --out RUN",
    )
    agents_resume_probe(
        "d09_agents_resume_1e30_weights",
        _tensors_edit(
            weights,
            lambda s: {k: np.full_like(v, 1e30) if k.startswith("policy.") else v for k, v in s.items()},
        ),
        "state.safetensors",
    )
    agents_resume_probe(
        "gen_state_truncated", _bytes_edit(weights, lambda b: b[: len(b) // 3]), "state.safetensors"
    )
    agents_resume_probe("gen_resume_other_seed", lambda f: None, "seed", extra=("--seed", "1"))

    def overwrite_bad_config(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.agents_run(), "d01_overwrite_bad_env_config", "RUN")
        argv = [
            "--env",
            "TransfusorHighwayFast-v0",
            "--timesteps",
            "40",
            "--overwrite",
            "--no-progress",
            "--out",
            str(folder),
            "--env-config",
            '{"transfusor": {"share": 2}}',
        ]
        verdict = judge_command(_agents_main(argv), "share")
        lost = [
            n
            for n in (
                "resume/state.json",
                "training_episodes.csv",
                "evaluations.csv",
                "best.json",
                "best_policy.safetensors",
                "policy.safetensors",
            )
            if not (folder / n).exists()
        ]
        if lost:
            return Verdict("silent", f"{verdict.outcome} ({verdict.detail}) and the old run lost {lost}")
        return verdict

    add(
        "d01_overwrite_bad_env_config",
        "agents.train --overwrite",
        "python -m agents.train --env TransfusorHighwayFast-v0 --timesteps 40 --overwrite --out RUN "
        '--env-config \'{"transfusor": {"share": 2}}\'; ls RUN',
        overwrite_bad_config,
        needs=("agents_run",),
        slow=True,
    )

    def overwrite_unknown_env(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.agents_run(), "d01_overwrite_unknown_env", "RUN")
        verdict = judge_command(
            _agents_main(
                [
                    "--env",
                    "highway-fats-v0",
                    "--timesteps",
                    "40",
                    "--overwrite",
                    "--no-progress",
                    "--out",
                    str(folder),
                ]
            ),
            "highway-fats-v0",
        )
        if (
            not (folder / "resume" / "state.json").is_file()
            or not (folder / "training_episodes.csv").is_file()
        ):
            return Verdict("silent", f"{verdict.outcome} and the old run's resume state or CSV is gone")
        return verdict

    add(
        "d01_overwrite_unknown_env",
        "agents.train --overwrite",
        "python -m agents.train --env highway-fats-v0 --overwrite --out RUN",
        overwrite_unknown_env,
        needs=("agents_run",),
    )

    def resume_replays(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.agents_run(), "d02_resume_meets_new_episodes", "RUN")
        import csv

        def rows() -> list[list[str]]:
            with (folder / "training_episodes.csv").open() as handle:
                return list(csv.reader(handle))[1:]

        before = rows()
        ran = _agents_main(
            [
                "--env",
                "highway-fast-v0",
                "--timesteps",
                "60",
                "--eval-freq",
                "30",
                "--eval-episodes",
                "1",
                "--checkpoint-freq",
                "10",
                "--no-progress",
                "--resume",
                "--out",
                str(folder),
            ]
        )
        verdict = judge_command(ran, expect="ok")
        if verdict.outcome != "correct":
            return verdict
        new = [row[1:] for row in rows()[len(before) :]]
        repeated = [row for row in new if row in [b[1:] for b in before]]
        if repeated:
            return Verdict("silent", f"the resumed run replays episodes already logged: {repeated[0]}")
        if not new:
            return Verdict("correct", "no new episode finished (nothing replayed)")
        return Verdict("correct", f"{len(new)} new episodes, none replayed")

    add(
        "d02_resume_meets_new_episodes",
        "agents.train --resume",
        "python -m agents.train --env highway-fast-v0 --timesteps 60 --resume --out RUN; compare "
        "training_episodes.csv rows",
        resume_replays,
        needs=("agents_run",),
        slow=True,
    )

    def modes(fx: Fixtures) -> Verdict:
        expected = 0o666 & ~_umask()
        files = [
            fx.agents_run() / n
            for n in ("policy.safetensors", "best_policy.safetensors", "resume/state.safetensors")
        ]
        files += [fx.tiny_train_run() / n for n in ("model.safetensors", "training_state.safetensors")]
        wrong = {
            f"{p.parent.name}/{p.name}": oct(p.stat().st_mode & 0o777)
            for p in files
            if p.stat().st_mode & 0o777 != expected
        }
        if wrong:
            return Verdict("silent", f"weights files ignore the umask ({oct(expected)} expected): {wrong}")
        return Verdict("correct", f"all {oct(expected)}")

    add(
        "d23_weights_file_mode",
        "files.weights",
        "stat RUN/*.safetensors, TR/*.safetensors (umask 022)",
        modes,
        needs=("agents_run", "tiny_train_run"),
    )


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


# --- transfusor train resume states ---------------------------------------------------------------


def _transfusor_main(argv: list[str]) -> Ran:
    from transfusor_env.cli import main

    return call_main(main, argv)


def train_resume_probe(
    name: str,
    edit: Callable[[Path], None],
    *mentions: Pattern,
    extra: Sequence[str] = ("--epochs", "3"),
    call: str = "",
    expect: str = "error",
    check: Callable[[Ran, Path], str | None] | None = None,
) -> None:
    """Tamper a copy of TR's training state, then ``transfusor train --resume`` (in-process)."""

    def run(fx: Fixtures) -> Verdict:
        folder = fx.copy(fx.tiny_train_run(), name, "TR")
        edit(folder)
        before = (folder / "model.safetensors").read_bytes()
        argv = [
            "train",
            "--data",
            str(fx.synth_dataset()),
            "--out",
            str(folder),
            "--resume",
            "--no-progress",
            *extra,
        ]
        ran = _transfusor_main(argv)
        verdict = judge_command(
            ran, *mentions, expect=expect, check=(lambda r: check(r, folder)) if check else None
        )
        if verdict.outcome == "error" and (folder / "model.safetensors").read_bytes() != before:
            return Verdict("silent", f"refused ({verdict.detail}) but model.safetensors was rewritten")
        return verdict

    add(
        name,
        "transfusor train --resume",
        call or f"transfusor train --data lc.npz --out TR --resume {' '.join(extra)} ({name})",
        run,
        needs=("synth_dataset", "tiny_train_run"),
    )


def add_train_resume_probes() -> None:
    state, weights = "training_state.json", "training_state.safetensors"
    train_resume_probe(
        "d10_state_json_list",
        _bytes_edit(state, lambda b: b"[]"),
        "training_state.json",
        call="echo '[]' > TR/training_state.json; transfusor train --data lc1.npz --out TR --resume",
    )
    train_resume_probe(
        "d10_state_json_no_epoch",
        _json_edit(state, lambda v: v.pop("epoch") and v),
        ("training_state.json", "epoch"),
    )
    train_resume_probe(
        "d10_epoch_string", _json_edit(state, lambda v: v.update(epoch="2")), ("training_state.json", "epoch")
    )
    train_resume_probe(
        "d10_unknown_option",
        _json_edit(state, lambda v: v["options"].update(foo=1)),
        ("training_state.json", "foo"),
    )
    train_resume_probe("d10_state_truncated", _bytes_edit(weights, lambda b: b[: len(b) // 2]), weights)
    train_resume_probe("d10_state_empty", _bytes_edit(weights, lambda b: b""), weights)
    train_resume_probe(
        "d10_no_rng",
        _tensors_edit(weights, lambda s: {k: v for k, v in s.items() if k != "rng"}),
        (weights, "rng"),
    )
    train_resume_probe(
        "d10_invalid_json_names_file", _bytes_edit(state, lambda b: b[:-9]), "training_state.json"
    )
    train_resume_probe(
        "d10_global_step_negative",
        _json_edit(state, lambda v: v.update(global_step=-1)),
        ("training_state.json", "global_step"),
    )

    def other_model(folder: Path) -> None:
        # A state of another (wider) tiny model under this run's name.
        from safetensors.numpy import load_file, save_file

        state_tensors = load_file(folder / weights)
        save_file(
            {
                k: (
                    np.zeros((v.shape[0] + 1, *v.shape[1:]), v.dtype)
                    if v.ndim and k.startswith("model.")
                    else v
                )
                for k, v in state_tensors.items()
            },
            folder / weights,
        )

    train_resume_probe("d10_other_model_state", other_model, weights)
    train_resume_probe(
        "d09_train_resume_nan_ema",
        _tensors_edit(
            weights,
            lambda s: {
                k: np.full_like(v, np.nan) if k.startswith("ema.module.") else v for k, v in s.items()
            },
        ),
        (weights, "finite", "nan"),
        call="TR/training_state.safetensors ema.* := NaN; transfusor train --data lc.npz --out TR "
        "--resume --epochs 3",
    )
    train_resume_probe(
        "d09_train_resume_nan_model",
        _tensors_edit(
            weights,
            lambda s: {k: np.full_like(v, np.nan) if k.startswith("model.") else v for k, v in s.items()},
        ),
        (weights, "finite", "nan"),
    )

    def nothing_written(ran: Ran, folder: Path) -> str | None:
        return (
            "it says 'checkpoint written' though it wrote nothing"
            if "checkpoint written" in ran.out
            else None
        )

    def said_kept(option: str) -> Callable[[Ran, Path], str | None]:
        def check(ran: Ran, folder: Path) -> str | None:
            return (
                None if re.search(option, ran.err, re.IGNORECASE) else f"{option} was ignored without a word"
            )

        return check

    train_resume_probe(
        "d18_resume_fewer_epochs",
        lambda f: None,
        "epoch",
        extra=("--epochs", "1"),
        expect="either",
        check=nothing_written,
        call="transfusor train --data lc.npz --out TR --resume --epochs 1 (a 2-epoch run)",
    )
    train_resume_probe(
        "d18_resume_changed_lr",
        lambda f: None,
        "--lr",
        extra=("--epochs", "3", "--lr", "0.5"),
        expect="either",
        check=said_kept("--lr|learning.rate"),
    )
    train_resume_probe(
        "d18_resume_changed_batch_size",
        lambda f: None,
        "--batch-size",
        extra=("--epochs", "3", "--batch-size", "7"),
        expect="either",
        check=said_kept("--batch-size|batch.size"),
    )
    train_resume_probe(
        "d18_resume_changed_model",
        lambda f: None,
        "--model",
        extra=("--epochs", "3", "--model", "cvae"),
        expect="either",
        check=said_kept("--model|cvae"),
    )

    def diverged(fx: Fixtures) -> Verdict:
        from tiny_models import TINY

        from transfusor_env.generation.train import TrainingDiverged, TrainOptions, train

        out = fx.tmp("d19_nan_stop_message") / "TR"
        options = TrainOptions(
            epochs=2, batch_size=64, learning_rate=1e30, warmup_steps=0, hyperparameters=dict(TINY)
        )
        try:
            with contextlib.redirect_stderr(io.StringIO()):
                train(fx.synth_dataset(), out, options, progress=False)
        except TrainingDiverged as error:
            if "--precision" in str(error):
                return Verdict(
                    "unclear", f"suggests --precision, which transfusor train lacks: {_short(error)}"
                )
            return Verdict("error", _short(error))
        except Exception as error:  # noqa: BLE001
            return _judge_exception(error, ())
        return Verdict("correct", "did not diverge at lr 1e30 (nothing to judge)")

    add(
        "d19_nan_stop_message",
        "transfusor train",
        "train(lc.npz, lr=1e30): the NaN-stop message",
        diverged,
        needs=("synth_dataset",),
        isolate=True,
    )

    def save_fails(fx: Fixtures) -> Verdict:
        import csv

        from safetensors import SafetensorError
        from tiny_models import TINY

        import transfusor_env.generation.checkpoint as checkpoint_module
        from transfusor_env.generation.train import TrainOptions, train

        out = fx.tmp("d17_safetensor_error_on_save") / "TR"
        options = TrainOptions(epochs=3, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
        calls = {"n": 0}
        real = checkpoint_module.save_file if hasattr(checkpoint_module, "save_file") else None
        if real is None:
            return Verdict("traceback", "transfusor_env.generation.checkpoint has no save_file to fail")

        def failing(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == 2:
                raise SafetensorError("Error while serializing: IoError(No space left on device)")
            return real(*args, **kwargs)

        checkpoint_module.save_file = failing
        error: BaseException | None = None
        try:
            with contextlib.redirect_stderr(io.StringIO()):
                train(fx.synth_dataset(), out, options, progress=False)
        except Exception as caught:  # noqa: BLE001
            error = caught
        finally:
            checkpoint_module.save_file = real
        with (out / "loss.csv").open() as handle:
            logged = [int(row[0]) for row in list(csv.reader(handle))[1:]]
        saved = json.loads((out / "training_state.json").read_text())["epoch"]
        if logged and logged[-1] != saved:
            return Verdict(
                "silent",
                f"loss.csv ends at epoch {logged[-1]}, the checkpoint at {saved} "
                f"({type(error).__name__ if error else 'no error'})",
            )
        if error is None:
            return Verdict("silent", "a failed save went unreported")
        if isinstance(error, (OSError, ValueError, SafetensorError)):
            return Verdict(
                "error", f"{type(error).__name__}: {_short(error)}; loss.csv agrees with the checkpoint"
            )
        return _judge_exception(error, ())

    add(
        "d17_safetensor_error_on_save",
        "transfusor train",
        "train(epochs 3) with the 2nd safetensors save raising "
        "SafetensorError: loss.csv vs training_state.json",
        save_fails,
        needs=("synth_dataset",),
        isolate=True,
    )


# --- environment configs --------------------------------------------------------------------------

ENV_IDS = ("TransfusorHighway-v0", "TransfusorHighwayFast-v0", "TransfusorCutIn-v0", "TransfusorCutInMix-v0")


def _make(env_id: str, config: object):
    import gymnasium as gym

    import transfusor_env  # noqa: F401

    return gym.make(env_id, config=config)


def _run_env(env_id: str, config: object, steps: int = 3, seeds: Sequence[int] = (0,)) -> str:
    """make, reset on each seed and step; returns a summary (raises what the env raises)."""
    env = _make(env_id, config)
    try:
        for seed in seeds:
            observation, info = env.reset(seed=seed)
            for _ in range(steps):
                observation, reward, terminated, truncated, info = env.step(1)
                if not np.isfinite(np.asarray(observation, dtype=np.float64)).all() or not np.isfinite(
                    reward
                ):
                    raise AssertionError("non-finite observation or reward")
                if terminated or truncated:
                    break
        return f"{len(seeds)} episodes ok"
    finally:
        env.close()


def env_probe(
    name: str,
    env_id: str,
    config: object,
    *mentions: Pattern,
    either: bool = False,
    isolate: bool = False,
    steps: int = 2,
    seeds: Sequence[int] = (0,),
    timeout: float = 120.0,
    memory_gb: float = DEFAULT_MEMORY_GB,
) -> None:
    def run(fx: Fixtures) -> Verdict:
        fn = lambda: _run_env(env_id, copy.deepcopy(config), steps, seeds)  # noqa: E731
        if either:
            return expect_either(fn, lambda r: None, *mentions)
        return expect_error(fn, *mentions)

    add(
        name,
        f"env.{env_id}",
        f"gym.make({env_id!r}, config={config!r}); reset/step seeds {list(seeds)}",
        run,
        isolate=isolate,
        timeout=timeout,
        memory_gb=memory_gb,
    )


def _short_id(env_id: str) -> str:
    return env_id.removeprefix("Transfusor").removesuffix("-v0").lower()


def add_env_probes(quick: bool) -> None:
    for env_id in ENV_IDS:
        tag = _short_id(env_id)
        mix = env_id == "TransfusorCutInMix-v0"

        def cfg(top: dict, mix: bool = mix) -> dict:
            # CutInMix takes its traffic environment's config under "traffic".
            return {"traffic": top} if mix else top

        env_probe(f"d20_lane_count_typo_{tag}", env_id, cfg({"lane_count": 2}), "lane_count")
        env_probe(f"d20_vehicle_count_typo_{tag}", env_id, cfg({"vehicle_count": 5}), "vehicle_count")
        env_probe(
            f"d21_vehicles_count_1e7_{tag}",
            env_id,
            cfg({"vehicles_count": 10**7}),
            "vehicles_count",
            isolate=True,
            timeout=60,
        )
        env_probe(
            f"d21_duration_1e6_{tag}", env_id, cfg({"duration": 10**6}), "duration", isolate=True, timeout=60
        )
        env_probe(
            f"d21_lanes_count_1000_{tag}",
            env_id,
            cfg({"lanes_count": 1000}),
            "lanes_count",
            isolate=True,
            timeout=60,
        )
        env_probe(
            f"d21_simulation_frequency_1e6_{tag}",
            env_id,
            cfg({"simulation_frequency": 10**6}),
            "simulation_frequency",
            isolate=True,
            timeout=60,
        )
        env_probe(
            f"d21_duration_2000_{tag}",
            env_id,
            cfg({"duration": 2000}),
            "duration",
            either=True,
            isolate=True,
            timeout=60,
        )
        env_probe(
            f"d22_other_vehicles_type_os_system_{tag}",
            env_id,
            cfg({"other_vehicles_type": "os.system"}),
            "other_vehicles_type",
        )
        env_probe(
            f"d22_other_vehicles_type_int_{tag}",
            env_id,
            cfg({"other_vehicles_type": "builtins.int"}),
            "other_vehicles_type",
        )
        env_probe(
            f"d22_other_vehicles_type_missing_{tag}",
            env_id,
            cfg({"other_vehicles_type": "no_such_module.Vehicle"}),
            "other_vehicles_type",
        )
        env_probe(
            f"d15_threads_1e6_{tag}",
            env_id,
            cfg({"transfusor": {"sampler": {"threads": 10**6}}}),
            "threads",
            isolate=True,
            timeout=60,
        )
        env_probe(f"gen_share_2_{tag}", env_id, cfg({"transfusor": {"share": 2}}), "share")
        env_probe(f"gen_share_nan_{tag}", env_id, cfg({"transfusor": {"share": float("nan")}}), "share")
        env_probe(f"gen_transfusor_unknown_key_{tag}", env_id, cfg({"transfusor": {"shares": 1}}), "shares")
        env_probe(f"gen_vehicles_count_negative_{tag}", env_id, cfg({"vehicles_count": -1}), "vehicles_count")
        env_probe(
            f"gen_policy_frequency_zero_{tag}", env_id, cfg({"policy_frequency": 0}), "policy_frequency"
        )
        env_probe(f"gen_lanes_count_zero_{tag}", env_id, cfg({"lanes_count": 0}), "lanes_count")
        env_probe(f"gen_duration_nan_{tag}", env_id, cfg({"duration": float("nan")}), "duration")
        env_probe(f"gen_vehicles_count_string_{tag}", env_id, cfg({"vehicles_count": "12"}), "vehicles_count")
        env_probe(f"gen_config_not_dict_{tag}", env_id, 5, "config")
        env_probe(f"gen_control_{tag}", env_id, {}, either=True)
    mix = "TransfusorCutInMix-v0"
    env_probe("d12_cutinmix_scenario_string", mix, {"cut_in": {"cut_in_scenario": "x"}}, "cut_in_scenario")
    env_probe("d12_cutinmix_traffic_not_dict", mix, {"traffic": 5}, "traffic")
    env_probe("gen_cutinmix_share_2", mix, {"cut_in_share": 2}, "cut_in_share")
    cut_in = "TransfusorCutIn-v0"
    env_probe(
        "d12_label_weights_1e308",
        cut_in,
        {"cut_in_scenario": {"label": {"car-left-normal": 1e308, "car-right-normal": 1e308}}},
        "label",
        either=True,
    )
    env_probe("d12_transfusor_disabled", cut_in, {"transfusor": {"enabled": False}}, "enabled", either=True)
    env_probe(
        "d12_initial_lane_none",
        cut_in,
        {"initial_lane_id": None},
        "initial_lane_id",
        either=True,
        seeds=range(8),
        steps=1,
    )
    env_probe(
        "d12_lanes_count_2", cut_in, {"lanes_count": 2}, "lanes_count", either=True, seeds=range(8), steps=1
    )
    env_probe(
        "d12_initial_lane_0",
        cut_in,
        {"initial_lane_id": 0},
        "initial_lane_id",
        either=True,
        seeds=range(8),
        steps=1,
    )
    add_cut_in_scenario_probes()


def add_cut_in_scenario_probes() -> None:
    cut_in = "TransfusorCutIn-v0"
    bad = {
        "gap_nan": {"onset_gap": float("nan")},
        "gap_reversed": {"onset_gap": [40, 5]},
        "gap_string": {"onset_gap": "20"},
        "gap_negative": {"onset_gap": -1e9},
        "gap_three": {"onset_gap": [1, 2, 3]},
        "label_unknown": {"label": "car-up-normal"},
        "label_empty_list": {"label": []},
        "label_empty_dict": {"label": {}},
        "label_int": {"label": 5},
        "label_weight_negative": {"label": {"car-left-normal": -1}},
        "label_weight_nan": {"label": {"car-left-normal": float("nan")}},
        "label_duplicate": {"label": ["car-left-normal", "car-left-normal"]},
        "relative_speed_1e9": {"relative_speed": 1e9},
        "ego_speed_zero": {"ego_speed": 0},
        "ego_speed_bool": {"ego_speed": True},
        "settle_time_negative": {"settle_time": -1},
        "truck_length_1e9": {"truck_length": 1e9},
        "unknown_key": {"gaps": 20},
    }
    for tag, scenario in bad.items():
        key = next(iter(scenario))
        key = "label" if key == "label" else key
        env_probe(f"gen_cut_in_scenario_{tag}", cut_in, {"cut_in_scenario": scenario}, "cut_in_scenario", key)
    env_probe("gen_cut_in_scenario_not_dict", cut_in, {"cut_in_scenario": "x"}, "cut_in_scenario")
    env_probe("gen_cut_in_scenario_none", cut_in, {"cut_in_scenario": None}, "cut_in_scenario")

    def scenario_used(name: str, scenario: dict, how: str) -> None:
        """A valid scenario, given at make, by reset options or by an in-place edit, must be the one used."""

        def run(fx: Fixtures) -> Verdict:
            def go() -> dict:
                env = _make(cut_in, {"cut_in_scenario": scenario} if how == "make" else {})
                try:
                    if how == "inplace":
                        env.unwrapped.config["cut_in_scenario"].update(copy.deepcopy(scenario))
                    if how == "inplace_replace":
                        env.unwrapped.config["cut_in_scenario"] = {
                            **env.unwrapped.config["cut_in_scenario"],
                            **copy.deepcopy(scenario),
                        }
                    options = {"config": {"cut_in_scenario": scenario}} if how == "options" else None
                    return env.reset(seed=1, options=options)[1]["cut_in"]
                finally:
                    env.close()

            def check(event: dict) -> str | None:
                if event["label"] != scenario["label"]:
                    return f"cut-in label {event['label']}, the config says {scenario['label']}"
                if abs(event["gap_at_start"] - scenario["onset_gap"][0]) > 1.0:
                    said = scenario["onset_gap"]
                    return f"gap at start {event['gap_at_start']:.1f} m, the config says {said}"
                return None

            return expect_ok(go, check)

        add(
            name,
            "env.TransfusorCutIn-v0",
            f"cut_in_scenario {scenario} via {how}; reset(seed=1) info['cut_in']",
            run,
        )

    wanted = {"onset_gap": [150.0, 150.0], "label": "truck-right-over"}
    scenario_used("d06_inplace_edit_used", wanted, "inplace")
    scenario_used("d06_inplace_replace_used", wanted, "inplace_replace")
    scenario_used("gen_scenario_at_make_used", wanted, "make")
    scenario_used(
        "gen_scenario_reset_options_used", {"onset_gap": [30.0, 30.0], "label": "car-left-less"}, "options"
    )

    def inplace_invalid(
        name: str,
        edit: Callable[[dict], None],
        *mentions: Pattern,
        after_reset: bool = False,
        isolate: bool = False,
    ) -> None:
        def run(fx: Fixtures) -> Verdict:
            def go() -> object:
                env = _make(cut_in, {})
                try:
                    if after_reset:
                        env.reset(seed=0)
                    edit(env.unwrapped.config)
                    return env.reset(seed=1)[1]["cut_in"]
                finally:
                    env.close()

            return expect_error(go, *mentions)

        add(
            name,
            "env.TransfusorCutIn-v0",
            f"env.unwrapped.config edited in place ({name}); reset(seed=1)",
            run,
            isolate=isolate,
            timeout=60,
        )

    inplace_invalid(
        "d06_inplace_gap_negative",
        lambda c: c["cut_in_scenario"].update(onset_gap=-1e9),
        "cut_in_scenario",
        "onset_gap",
    )
    inplace_invalid(
        "d06_inplace_gap_negative_after_reset",
        lambda c: c["cut_in_scenario"].update(onset_gap=-1e9),
        "cut_in_scenario",
        "gap",
        after_reset=True,
    )
    inplace_invalid(
        "d06_inplace_label_unknown",
        lambda c: c["cut_in_scenario"].update(label="bus-up-fast"),
        "cut_in_scenario",
        "label",
    )
    inplace_invalid(
        "d06_inplace_unknown_key", lambda c: c["cut_in_scenario"].update(gaps=20), "cut_in_scenario", "gaps"
    )
    inplace_invalid(
        "d06_inplace_not_dict", lambda c: c.__setitem__("cut_in_scenario", "x"), "cut_in_scenario"
    )
    inplace_invalid(
        "d06_inplace_ego_speed_1e9",
        lambda c: c["cut_in_scenario"].update(ego_speed=1e9),
        "cut_in_scenario",
        "ego_speed",
    )
    inplace_invalid("gen_inplace_transfusor_share_2", lambda c: c["transfusor"].update(share=2), "share")
    inplace_invalid("d20_inplace_top_level_typo", lambda c: c.__setitem__("lane_count", 2), "lane_count")
    inplace_invalid(
        "d21_inplace_vehicles_count_1e7",
        lambda c: c.__setitem__("vehicles_count", 10**7),
        "vehicles_count",
        isolate=True,
    )


# --- the TrajectorySampler API --------------------------------------------------------------------


def sampler_probe(
    name: str,
    call: str,
    fn: Callable[[Any], Any],
    *mentions: Pattern,
    ok: Check | None = None,
    isolate: bool = False,
    timeout: float = 60.0,
    memory_gb: float = DEFAULT_MEMORY_GB,
) -> None:
    def run(fx: Fixtures) -> Verdict:
        sampler = fx.sampler()
        if ok is not None:
            return expect_ok(lambda: fn(sampler), ok)
        return expect_error(lambda: fn(sampler), *mentions)

    add(
        name,
        "sampler",
        f"TrajectorySampler.from_checkpoint('transfusor').{call}",
        run,
        isolate=isolate,
        timeout=timeout,
        memory_gb=memory_gb,
    )


LABEL = "car-left-normal"


def add_sampler_probes() -> None:
    sample = lambda **kw: lambda s: s.sample(**{"labels": LABEL, "n": 2, "seed": 0, **kw})  # noqa: E731
    sampler_probe(
        "d16_n_1e10",
        "sample('car-left-normal', n=10**10)",
        sample(n=10**10),
        r"\bn\b",
        isolate=True,
        memory_gb=4,
    )
    sampler_probe(
        "d16_n_2e6",
        "sample('car-left-normal', n=2_000_000)",
        sample(n=2_000_000),
        r"\bn\b",
        isolate=True,
        memory_gb=4,
        timeout=60,
    )
    sampler_probe(
        "d16_bank_per_bin_1e9",
        "bank(np.random.default_rng(0), per_bin=10**9).draw('car-left-normal', 30)",
        lambda s: s.bank(np.random.default_rng(0), per_bin=10**9).draw(LABEL, 30.0),
        "per_bin",
        isolate=True,
        memory_gb=4,
    )
    sampler_probe("d16_label_int", "sample(5, n=2)", sample(labels=5), "label")
    sampler_probe("d16_label_none", "sample(None, n=2)", sample(labels=None), "label")
    sampler_probe(
        "d16_label_bytes", "sample(b'car-left-normal')", sample(labels=b"car-left-normal", n=None), "label"
    )
    sampler_probe(
        "d16_label_list_with_int",
        "sample(['car-left-normal', 5])",
        sample(labels=[LABEL, 5], n=None),
        "label",
    )
    sampler_probe(
        "d16_label_dict", "sample({'car-left-normal': 1})", sample(labels={LABEL: 1}, n=None), "label"
    )
    sampler_probe("d16_n_nan", "sample('car-left-normal', n=nan)", sample(n=float("nan")), r"\bn\b")
    sampler_probe("d16_n_1_7", "sample('car-left-normal', n=1.7)", sample(n=1.7), r"\bn\b")
    sampler_probe("d16_n_string", "sample('car-left-normal', n='2')", sample(n="2"), r"\bn\b")
    sampler_probe("d16_n_bool", "sample('car-left-normal', n=True)", sample(n=True), r"\bn\b")
    sampler_probe("d16_steps_2_5", "sample(..., steps=2.5)", sample(steps=2.5), "steps")
    sampler_probe("d16_steps_nan", "sample(..., steps=nan)", sample(steps=float("nan")), "steps")
    sampler_probe("d16_seed_1_5", "sample(..., seed=1.5)", sample(seed=1.5), r"\bseed\b")
    sampler_probe("d16_seed_string", "sample(..., seed='7')", sample(seed="7"), r"\bseed\b")
    sampler_probe("d16_seed_nan", "sample(..., seed=nan)", sample(seed=float("nan")), r"\bseed\b")
    sampler_probe("d24_seed_negative", "sample(..., seed=-1)", sample(seed=-1), r"\bseed\b")
    sampler_probe("gen_n_zero", "sample(..., n=0)", sample(n=0), r"\bn\b")
    sampler_probe("gen_n_negative", "sample(..., n=-3)", sample(n=-3), r"\bn\b")
    sampler_probe("gen_steps_zero", "sample(..., steps=0)", sample(steps=0), "steps")
    sampler_probe("gen_steps_negative", "sample(..., steps=-1)", sample(steps=-1), "steps")
    sampler_probe(
        "gen_steps_1e6", "sample(..., steps=10**6)", sample(steps=10**6), "steps", isolate=True, timeout=60
    )
    sampler_probe("gen_guidance_nan", "sample(..., guidance=nan)", sample(guidance=float("nan")), "guidance")
    sampler_probe("gen_guidance_inf", "sample(..., guidance=inf)", sample(guidance=float("inf")), "guidance")
    sampler_probe("gen_guidance_1e30", "sample(..., guidance=1e30)", sample(guidance=1e30), "guidance")
    sampler_probe("gen_guidance_negative", "sample(..., guidance=-1)", sample(guidance=-1.0), "guidance")
    sampler_probe("gen_guidance_string", "sample(..., guidance='2')", sample(guidance="2"), "guidance")
    sampler_probe(
        "gen_speed_negative", "sample(..., initial_speed=-1)", sample(initial_speed=-1.0), "initial_speed"
    )
    sampler_probe(
        "gen_speed_nan", "sample(..., initial_speed=nan)", sample(initial_speed=float("nan")), "initial_speed"
    )
    sampler_probe(
        "gen_speed_1e9", "sample(..., initial_speed=1e9)", sample(initial_speed=1e9), "initial_speed"
    )
    sampler_probe(
        "gen_speed_wrong_length",
        "sample(..., n=2, initial_speed=[20, 25, 30])",
        sample(initial_speed=[20.0, 25.0, 30.0]),
        "initial_speed",
    )
    sampler_probe(
        "gen_speed_string", "sample(..., initial_speed='fast')", sample(initial_speed="fast"), "initial_speed"
    )
    sampler_probe("gen_batch_size_zero", "sample(..., batch_size=0)", sample(batch_size=0), "batch_size")
    sampler_probe("gen_batch_size_2_5", "sample(..., batch_size=2.5)", sample(batch_size=2.5), "batch_size")
    sampler_probe("gen_sampler_unknown", "sample(..., sampler='euler')", sample(sampler="euler"), "sampler")
    sampler_probe("gen_spacing_unknown", "sample(..., spacing='log')", sample(spacing="log"), "spacing")
    sampler_probe(
        "gen_precision_unknown", "sample(..., precision='float16')", sample(precision="float16"), "precision"
    )
    sampler_probe(
        "gen_labels_n_disagree", "sample(['car-left-normal'] * 3, n=2)", sample(labels=[LABEL] * 3), r"\bn\b"
    )
    sampler_probe("gen_label_unknown", "sample('car-up-normal')", sample(labels="car-up-normal"), "label")
    sampler_probe(
        "gen_intermediates_bad_step",
        "sample_with_intermediates('car-left-normal', record_steps=[1000])",
        lambda s: s.sample_with_intermediates(LABEL, n=1, seed=0, record_steps=[1000]),
        "record_steps",
    )
    sampler_probe(
        "gen_bank_per_bin_zero",
        "bank(rng, per_bin=0)",
        lambda s: s.bank(np.random.default_rng(0), per_bin=0),
        "per_bin",
    )
    sampler_probe(
        "gen_bank_bin_width_zero",
        "bank(rng, speed_bin_width=0)",
        lambda s: s.bank(np.random.default_rng(0), speed_bin_width=0),
        "speed_bin_width",
    )
    sampler_probe("gen_bank_rng_int", "bank(7)", lambda s: s.bank(7), "rng")
    sampler_probe(
        "gen_bank_draw_bad_label",
        "bank(rng).draw('car-up-normal', 30)",
        lambda s: s.bank(np.random.default_rng(0), per_bin=2).draw("car-up-normal", 30.0),
        "label",
    )
    sampler_probe(
        "gen_bank_draw_speed_nan",
        "bank(rng).draw('car-left-normal', nan)",
        lambda s: s.bank(np.random.default_rng(0), per_bin=2).draw(LABEL, float("nan")),
        "speed",
    )
    sampler_probe("gen_threads_zero", "set_num_threads(0)", lambda s: s.set_num_threads(0), "threads")
    sampler_probe(
        "d15_sampler_threads_1e6",
        "set_num_threads(10**6); sample(n=4)",
        lambda s: (s.set_num_threads(10**6), s.sample(LABEL, n=4, seed=0)),
        "threads",
        isolate=True,
        timeout=30,
    )
    sampler_probe(
        "gen_backend_unknown",
        "from_checkpoint(backend='jax')",
        lambda s: type(s).from_checkpoint("transfusor", backend="jax"),
        "backend",
    )
    sampler_probe(
        "gen_sample_control",
        "sample('car-left-normal', n=3, seed=0)",
        lambda s: s.sample(LABEL, n=3, seed=0),
        ok=finite_positions(3),
    )
    sampler_probe(
        "gen_sample_list_control",
        "sample(['car-left-normal', 'truck-right-over'], seed=0)",
        lambda s: s.sample([LABEL, "truck-right-over"], seed=0),
        ok=finite_positions(2),
    )
    sampler_probe(
        "gen_sample_speed_control",
        "sample('car-left-normal', n=2, initial_speed=25, seed=0)",
        sample(initial_speed=25.0),
        ok=finite_positions(2),
    )

    def batch_identical(s) -> float:
        a = s.sample(LABEL, n=6, seed=3, batch_size=6, sampler="dpmsolver++")
        b = s.sample(LABEL, n=6, seed=3, batch_size=2, sampler="dpmsolver++")
        return float(np.abs(a - b).max())

    sampler_probe(
        "d25_batch_size_bit_identical",
        "sample(n=6, seed=3, sampler='dpmsolver++', batch_size=6) vs batch_size=2",
        batch_identical,
        ok=_identical_or_not_promised,
    )

    def threads_identical(s) -> float:
        s.set_num_threads(1)
        a = s.sample(LABEL, n=64, seed=3, sampler="dpmsolver++")
        s.set_num_threads(2)
        b = s.sample(LABEL, n=64, seed=3, sampler="dpmsolver++")
        s.set_num_threads(1)
        return float(np.abs(a - b).max())

    sampler_probe(
        "d25_threads_bit_identical",
        "set_num_threads(1); sample(n=64, seed=3, sampler='dpmsolver++') vs set_num_threads(2)",
        threads_identical,
        ok=_identical_or_not_promised,
    )


def _identical_or_not_promised(difference: float) -> str | None:
    """Bit-identical trajectories, or float32 rounding that sampler.py no longer promises away (defect 25)."""
    import inspect

    from transfusor_env.generation import sampler

    if difference == 0:
        return None
    promise = r"same trajectories\s+(#\s*)?whatever the batch size(?!,\s*(#\s*)?up to)"
    if re.search(promise, inspect.getsource(sampler)):
        return f"differ by up to {difference:.2g} m, though sampler.py promises the same trajectories"
    if difference > 1e-3:
        return f"differ by up to {difference:.2g} m: more than float32 rounding"
    return None


# --- command lines --------------------------------------------------------------------------------


def cli_probe(
    name: str,
    argv_of: Callable[[Fixtures, Path], list[str]],
    *mentions: Pattern,
    expect: str = "error",
    check: Callable[[Ran, Path], str | None] | None = None,
    timeout: float = 90.0,
    memory_gb: float = DEFAULT_MEMORY_GB,
    needs: tuple[str, ...] = (),
    slow: bool = False,
    call: str = "",
    file_bytes: int | None = None,
    before: Callable[[Fixtures, Path], None] | None = None,
    entry: str = "",
    codes: tuple[int, ...] = (2,),
    in_process_ok: bool = False,
) -> None:
    """A command line as users run it, a subprocess in a scratch folder (or, with --quick and
    ``in_process_ok``, its main(argv) called here in that folder)."""

    def run(fx: Fixtures) -> Verdict:
        folder = fx.tmp(name)
        if before is not None:
            before(fx, folder)
        argv = argv_of(fx, folder)
        if IN_PROCESS_CLI[0] and in_process_ok:
            ran = _main_in(folder, argv)
        else:
            ran = run_command(argv, folder, timeout, memory_gb, file_bytes)
        return judge_command(
            ran, *mentions, expect=expect, check=(lambda r: check(r, folder)) if check else None, codes=codes
        )

    if not entry:
        words = call.split()
        entry = f"cli.{words[2]}" if words[:2] == ["python", "-m"] else f"cli.transfusor {words[1]}"
    add(
        name,
        entry,
        call or name,
        run,
        in_process_ok=in_process_ok,
        subprocess=True,
        timeout=timeout,
        memory_gb=memory_gb,
        needs=needs,
        slow=slow,
    )


def cmd(entry: str, *args: object, mentions: Sequence[Pattern] = (), name: str, **options: Any) -> None:
    """Register ``transfusor ARGS`` (entry 'transfusor') or ``python -m ENTRY ARGS`` with fixed arguments.

    Arguments may hold the placeholders {lc} (the synthetic dataset), {rec} (its recording), {run}
    (a copy of RUN), {tr} (a copy of TR) and {tmp} (the probe's scratch folder).
    """
    needs = set(options.pop("needs", ()))
    text = " ".join(map(str, args))
    for key, fixture in (
        ("{lc}", "synth_dataset"),
        ("{rec}", "synth_recording"),
        ("{run}", "agents_run"),
        ("{tr}", "tiny_train_run"),
    ):
        if key in text:
            needs.add(fixture)

    def argv_of(fx: Fixtures, folder: Path) -> list[str]:
        values = {"{tmp}": str(folder)}
        if "{lc}" in text:
            values["{lc}"] = str(fx.synth_dataset())
        if "{rec}" in text:
            values["{rec}"] = str(fx.synth_recording())
        if "{run}" in text:
            values["{run}"] = str(fx.copy(fx.agents_run(), name + "_run", "RUN"))
        if "{tr}" in text:
            values["{tr}"] = str(fx.copy(fx.tiny_train_run(), name + "_tr", "TR"))
        argv = []
        for arg in map(str, args):
            for key, value in values.items():
                arg = arg.replace(key, value)
            argv.append(arg)
        return transfusor(*argv) if entry == "transfusor" else module(entry, *argv)

    shown = ("transfusor " if entry == "transfusor" else f"python -m {entry} ") + text
    where = f"cli.transfusor {args[0] if args else ''}".strip() if entry == "transfusor" else f"cli.{entry}"
    shown = options.pop("call", shown)
    # Arguments a probe may check in-process under --quick: not the bombs (limits, files, timeouts).
    safe = (
        not {"memory_gb", "file_bytes", "timeout"} & set(options)
        and "{run}" not in text
        and options.get("expect", "error") == "error"  # a run that should finish stays a subprocess
    )
    cli_probe(
        name,
        argv_of,
        *mentions,
        call=shown,
        needs=tuple(sorted(needs)),
        entry=where,
        in_process_ok=safe,
        **options,
    )


def _main_in(folder: Path, argv: list[str]) -> Ran:
    """A command's ``main(argv)`` called in-process, in ``folder`` (what --quick does)."""
    import importlib

    if Path(argv[0]).name == "transfusor":
        main, rest = importlib.import_module("transfusor_env.cli").main, argv[1:]
    else:
        main, rest = importlib.import_module(argv[2]).main, argv[3:]
    before = Path.cwd()
    os.chdir(folder)
    try:
        return call_main(main, rest)
    finally:
        os.chdir(before)


def add_cli_probes() -> None:
    t = "transfusor"
    # transfusor (no command), synth, extract, stats
    cmd(t, name="gen_cli_no_command", mentions=["command"])
    cmd(t, "bogus", name="gen_cli_unknown_command", mentions=["bogus"])
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/R",
        "--recordings",
        "0",
        name="gen_synth_recordings_zero",
        mentions=["recordings"],
    )
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/R",
        "--recordings",
        "-1",
        name="gen_synth_recordings_negative",
        mentions=["recordings"],
    )
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/R",
        "--recordings",
        "1000000000",
        name="gen_synth_recordings_1e9",
        mentions=["recordings"],
        timeout=60,
        memory_gb=4,
    )
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/R",
        "--recordings",
        "x",
        name="gen_synth_recordings_text",
        mentions=["recordings"],
    )
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/file",
        "--recordings",
        "1",
        name="gen_synth_out_is_file",
        mentions=["file|out"],
        before=lambda fx, f: (f / "file").write_text("x"),
    )
    cmd(
        t,
        "synth",
        "--out",
        "{tmp}/R",
        "--recordings",
        "1",
        "--seed",
        "-1",
        name="d24_synth_seed_negative",
        mentions=["seed"],
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{tmp}/no_such",
        "--out",
        "{tmp}/o.npz",
        name="gen_extract_missing_highd",
        mentions=["no_such"],
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        "--half-width",
        "0",
        name="gen_extract_half_width_zero",
        mentions=["half.width"],
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        "--half-width",
        "-5",
        name="gen_extract_half_width_negative",
        mentions=["half.width"],
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        "--half-width",
        "1000000000",
        name="gen_extract_half_width_1e9",
        mentions=["half.width"],
        timeout=60,
        memory_gb=4,
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        "--test-fraction",
        "1.5",
        name="gen_extract_test_fraction_1_5",
        mentions=["test.fraction"],
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        "--test-fraction",
        "nan",
        name="gen_extract_test_fraction_nan",
        mentions=["test.fraction"],
    )
    cmd(
        t, "extract", "--highd", "{rec}", "--out", "{tmp}", name="gen_extract_out_folder", mentions=["folder"]
    )

    def copy_rec(fx: Fixtures, folder: Path) -> None:
        import pandas as pd

        shutil.copytree(fx.synth_recording(), folder / "REC")
        path = folder / "REC" / TRACKS
        tracks = pd.read_csv(path)
        tracks.loc[tracks.id == 2, "yVelocity"] = 1e30
        tracks.to_csv(path, index=False)

    cli_probe(
        "d07_cli_extract_yvelocity_1e30",
        lambda fx, f: transfusor("extract", "--highd", f / "REC", "--out", f / "o.npz"),
        TRACKS,
        "yVelocity",
        before=copy_rec,
        needs=("synth_recording",),
        call="transfusor extract --highd REC --out o.npz (REC/01_tracks.csv id 2 yVelocity = 1e30)",
    )
    cmd(
        t,
        "extract",
        "--highd",
        "{rec}",
        "--out",
        "{tmp}/o.npz",
        name="d17_extract_file_size_limit",
        mentions=["o.npz|File too large|EFBIG"],
        codes=(1, 2),
        file_bytes=8 * 1024,
    )
    cmd(t, "stats", "{tmp}/no_such.npz", name="gen_stats_missing", mentions=["no_such"])
    cmd(t, "stats", "{rec}/01_tracks.csv", name="gen_stats_csv", mentions=["01_tracks.csv"])
    cmd(t, "stats", "{lc}", name="gen_stats_control", expect="ok")
    # transfusor train
    for tag, args, mention in (
        ("epochs_zero", ("--epochs", "0"), "epochs"),
        ("epochs_negative", ("--epochs", "-1"), "epochs"),
        ("batch_size_zero", ("--batch-size", "0"), "batch.size"),
        ("lr_nan", ("--lr", "nan"), "lr|learning.rate"),
        ("lr_negative", ("--lr", "-1"), "lr|learning.rate"),
        ("lr_inf", ("--lr", "inf"), "lr|learning.rate"),
        ("ema_decay_1", ("--ema-decay", "1"), "ema.decay"),
        ("class_balance_2", ("--class-balance", "2"), "class.balance"),
        ("threads_zero", ("--threads", "0"), "threads"),
        ("minutes_negative", ("--minutes", "-1"), "minutes"),
        ("warmup_negative", ("--warmup-steps", "-1"), "warmup"),
        ("checkpoint_every_zero", ("--checkpoint-every", "0"), "checkpoint.every"),
    ):
        cmd(
            t,
            "train",
            "--data",
            "{lc}",
            "--out",
            "{tmp}/T",
            "--no-progress",
            "--epochs",
            "1",
            *args,
            name=f"gen_train_{tag}",
            mentions=[mention],
            timeout=90,
            memory_gb=4,
        )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tmp}/T",
        "--no-progress",
        "--epochs",
        "1",
        "--seed",
        "-1",
        name="d24_train_seed_negative",
        mentions=["seed"],
        expect="either",  # torch takes any integer seed: training with it is a correct result
    )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tmp}/T",
        "--no-progress",
        "--epochs",
        "1",
        "--batch-size",
        "1000000000000",
        name="gen_train_batch_size_1e12",
        mentions=["batch.size"],
        expect="either",  # refused, or one batch of the whole dataset
        timeout=90,
        memory_gb=4,
    )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tmp}/T",
        "--no-progress",
        "--epochs",
        "1",
        "--threads",
        "1000000",
        name="d15_train_threads_1e6",
        mentions=["threads"],
        timeout=60,
    )
    cmd(
        t,
        "train",
        "--data",
        "{tmp}/no.npz",
        "--out",
        "{tmp}/T",
        name="gen_train_missing_data",
        mentions=["no.npz"],
    )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tmp}/T",
        "--resume",
        name="gen_train_resume_nothing",
        mentions=["resume"],
    )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tr}",
        "--resume",
        "--overwrite",
        name="gen_train_resume_and_overwrite",
        mentions=["resume", "overwrite"],
    )
    cmd(
        t,
        "train",
        "--data",
        "{lc}",
        "--out",
        "{tr}",
        "--no-progress",
        name="gen_train_existing_run",
        mentions=["resume|overwrite"],
    )
    # transfusor sample
    sample = ("sample", "--label", LABEL, "--out", "{tmp}/s.npz")
    for tag, args, mention in (
        ("n_zero", ("--n", "0"), "--n"),
        ("n_1e12", ("--n", "1000000000000"), "--n"),
        ("steps_zero", ("--steps", "0"), "steps"),
        ("steps_1e6", ("--steps", "1000000"), "steps"),
        ("guidance_nan", ("--guidance", "nan"), "guidance"),
        ("guidance_1e30", ("--guidance", "1e30"), "guidance"),
        ("label_unknown", ("--label", "car-up-normal"), "label"),
        ("speed_negative", ("--speed", "-5"), "speed"),
        ("speed_nan", ("--speed", "nan"), "speed"),
        ("checkpoint_missing", ("--checkpoint", "no/such"), "no/such"),
        ("sampler_unknown", ("--sampler", "x"), "sampler"),
        ("seed_text", ("--seed", "x"), "seed"),
    ):
        cmd(t, *sample, *args, name=f"gen_sample_{tag}", mentions=[mention], timeout=60, memory_gb=4)
    cmd(t, *sample, "--seed", "-1", "--n", "2", name="d24_sample_seed_negative", mentions=["seed"])
    cmd(
        t,
        *sample,
        "--n",
        "2",
        "--out",
        "{tmp}",
        name="gen_sample_out_folder",
        mentions=["folder|--out"],
        expect="either",
    )  # refused, or FOLDER.npz beside it (as numpy names it: documented)
    cmd(t, *sample, "--n", "2", "--steps", "3", name="gen_cli_sample_control", expect="ok")

    def weights_1e30(fx: Fixtures, folder: Path) -> None:
        from safetensors import safe_open
        from safetensors.numpy import load_file, save_file

        shutil.copytree(SHIPPED_CHECKPOINT, folder / "C")
        path = folder / "C" / "model.safetensors"
        with safe_open(str(path), "np") as handle:
            metadata = handle.metadata()
        save_file({k: np.full_like(v, 1e30) for k, v in load_file(path).items()}, path, metadata=metadata)

    cli_probe(
        "d08_cli_sample_weights_1e30",
        lambda fx, f: transfusor(
            "sample", "--checkpoint", f / "C", "--label", LABEL, "--n", "2", "--out", f / "o.npz"
        ),
        "model.safetensors",
        before=weights_1e30,
        call="transfusor sample --checkpoint C --label car-left-normal --n 2 --out o.npz (weights 1e30)",
    )
    # transfusor evaluate, figures
    evaluate = (
        "evaluate",
        "--data",
        "{lc}",
        "--train",
        "{lc}",
        "--checkpoint",
        "transfusor",
        "--guidance-weights",
    )
    cmd(
        t,
        *evaluate,
        "--min-per-class",
        "0",
        name="gen_evaluate_min_per_class_zero",
        mentions=["min.per.class"],
    )
    cmd(t, *evaluate, "nan", name="gen_evaluate_guidance_nan", mentions=["guidance"])
    cmd(t, *evaluate, "--threads", "0", name="gen_evaluate_threads_zero", mentions=["threads"])
    cmd(
        t,
        "evaluate",
        "--data",
        "{lc}",
        "--train",
        "{lc}",
        "--checkpoint",
        "no/such",
        "--guidance-weights",
        name="gen_evaluate_checkpoint_missing",
        mentions=["no/such"],
    )
    cmd(
        t,
        "evaluate",
        "--data",
        "{tmp}/no.npz",
        "--train",
        "{lc}",
        "--guidance-weights",
        name="gen_evaluate_data_missing",
        mentions=["no.npz"],
    )
    cmd(
        t,
        "figures",
        "--out",
        "{tmp}/F",
        "--data",
        "{lc}",
        "--dpi",
        "1",
        name="gen_figures_dpi_1",
        mentions=["dpi"],
    )
    cmd(
        t,
        "figures",
        "--out",
        "{tmp}/F",
        "--data",
        "{lc}",
        "--label",
        "car-up-normal",
        name="gen_figures_label_unknown",
        mentions=["label"],
        timeout=120,
    )
    cmd(
        t,
        "figures",
        "--out",
        "{tmp}/F",
        "--data",
        "{lc}",
        "--dpi",
        "100000",
        name="gen_figures_dpi_1e5",
        mentions=["dpi"],
        timeout=60,
        memory_gb=4,
    )
    # python -m agents.train
    a = "transfusor_agents.train"
    base = ("--env", "highway-fast-v0", "--out", "{tmp}/P", "--no-progress")
    for tag, args, mention in (
        ("timesteps_zero", ("--timesteps", "0"), "timesteps"),
        ("timesteps_negative", ("--timesteps", "-5"), "timesteps"),
        ("n_envs_zero", ("--n-envs", "0"), "n.envs"),
        ("eval_freq_zero", ("--eval-freq", "0"), "eval.freq"),
        ("eval_episodes_zero", ("--eval-episodes", "0"), "eval.episodes"),
        ("checkpoint_freq_zero", ("--checkpoint-freq", "0"), "checkpoint.freq"),
        ("env_config_not_json", ("--env-config", "{nope"), "env.config"),
        ("env_config_list", ("--env-config", "[1]"), "env.config"),
        ("algo_unknown", ("--algo", "a2c"), "algo"),
    ):
        cmd(a, *base, *args, name=f"gen_agents_train_{tag}", mentions=[mention], timeout=90, memory_gb=4)
    cmd(
        a,
        "--env",
        "highway-fats-v0",
        "--out",
        "{tmp}/P",
        "--timesteps",
        "10",
        name="gen_agents_train_unknown_env",
        mentions=["highway-fats-v0"],
    )
    cmd(
        a,
        "--env",
        "TransfusorHighwayFast-v0",
        "--out",
        "{tmp}/P",
        "--no-progress",
        "--timesteps",
        "10",
        "--env-config",
        '{"lane_count": 2}',
        name="d20_agents_train_lane_count_typo",
        mentions=["lane_count"],
        timeout=90,
    )
    cmd(
        a,
        *base,
        "--timesteps",
        "10",
        "--seed",
        "-1",
        name="d24_agents_train_seed_negative",
        mentions=["seed"],
        timeout=90,
    )
    cmd(
        a,
        *base,
        "--timesteps",
        "10",
        "--n-envs",
        "100000",
        name="gen_agents_train_n_envs_1e5",
        mentions=["n.envs"],
        timeout=60,
        memory_gb=4,
    )
    cmd(
        a,
        "--env",
        "highway-fast-v0",
        "--out",
        "{tmp}/file",
        "--timesteps",
        "10",
        "--no-progress",
        name="gen_agents_train_out_is_file",
        mentions=["file|--out"],
        before=lambda fx, f: (f / "file").write_text("x"),
    )
    cmd(
        a,
        "--env",
        "TransfusorHighwayFast-v0",
        "--out",
        "{tmp}/P",
        "--timesteps",
        "10",
        "--n-envs",
        "2",
        "--env-config",
        '{"transfusor": {"share": 2}}',
        "--no-progress",
        name="d13_agents_train_n_envs_2_bad_config",
        mentions=["share"],
        timeout=120,
    )
    cmd(
        a,
        "--env",
        "highway-fast-v0",
        "--out",
        "{run}",
        "--timesteps",
        "40",
        "--resume",
        "--no-progress",
        "--env-config",
        '{"duration": 5}',
        name="gen_agents_train_resume_other_config",
        mentions=["env_config|config"],
        timeout=90,
    )
    # python -m agents.train_egos, agents.ego_report
    e = "transfusor_agents.train_egos"
    for tag, args, mention in (
        ("jobs_zero", ("--jobs", "0"), "jobs"),
        ("timesteps_zero", ("--timesteps", "0"), "timesteps"),
        ("seeds_negative", ("--seeds", "-1"), "seed"),
        ("eval_episodes_zero", ("--eval-episodes", "0"), "eval.episodes"),
        ("setup_unknown", ("--setup", "city"), "setup"),
        ("jobs_1e6", ("--jobs", "1000000"), "jobs"),
    ):
        cmd(
            e,
            "--out",
            "{tmp}/E",
            *args,
            name=f"gen_train_egos_{tag}",
            mentions=[mention],
            timeout=60,
            memory_gb=4,
        )
    r = "transfusor_agents.ego_report"
    cmd(r, "--runs", "{tmp}/no_such", name="gen_ego_report_runs_missing", mentions=["no_such"])
    cmd(r, "--bin", "0", "--runs", "{tmp}", name="gen_ego_report_bin_zero", mentions=["bin"])
    cmd(
        r,
        "--runs",
        "{tmp}",
        "--stress-test",
        "{tmp}/bad.json",
        name="gen_ego_report_stress_test_bad_json",
        mentions=["bad.json"],
        before=lambda fx, f: (f / "bad.json").write_text("{nope"),
    )
    add_stress_test_cli_probes()


ST = "transfusor_agents.stress_test"
ST_CELL = (
    "--labels",
    LABEL,
    "--gaps",
    "20",
    "--relative-speeds",
    "-5",
    "--episodes",
    "1",
    "--workers",
    "1",
    "--no-progress",
)


def add_stress_test_cli_probes() -> None:
    policy = ("--policy", "idm")
    for tag, args, mention in (
        ("episodes_zero", ("--episodes", "0"), "episodes"),
        ("episodes_negative", ("--episodes", "-1"), "episodes"),
        ("plain_episodes_zero", ("--plain-episodes", "0"), "plain.episodes"),
        ("workers_zero", ("--workers", "0"), "workers"),
        ("gaps_nan", ("--gaps", "nan"), "gaps"),
        ("gaps_negative", ("--gaps", "-5"), "gap"),
        ("gaps_1e9", ("--gaps", "1e9"), "gap"),
        ("relative_speeds_1e9", ("--relative-speeds", "1e9"), "relative"),
        ("labels_unknown", ("--labels", "car-up-normal"), "label"),
        ("suite_unknown", ("--suite", "city"), "suite"),
        ("backend_unknown", ("--backend", "mpi"), "backend"),
        ("address_without_ray", ("--address", "auto"), "address"),
        ("gaps_duplicate", ("--gaps", "5", "5"), "gaps"),
        ("seed_text", ("--seed", "x"), "seed"),
    ):
        cmd(
            ST,
            *policy,
            "--out",
            "{tmp}/S",
            "--no-progress",
            *ST_CELL,
            *args,
            name=f"gen_stress_test_{tag}",
            mentions=[mention],
            timeout=60,
        )
    cmd(
        ST,
        *policy,
        "--out",
        "{tmp}/S",
        *ST_CELL[:-3],
        "--workers",
        "-1",
        "--no-progress",
        name="d24_stress_test_workers_negative",
        mentions=["workers"],
        timeout=60,
    )
    cmd(
        ST,
        *policy,
        "--out",
        "{tmp}/S",
        *ST_CELL,
        "--seed",
        "-1",
        name="d24_stress_test_seed_negative",
        mentions=["seed"],
        timeout=60,
    )
    cmd(
        ST,
        *policy,
        "--out",
        "{tmp}/S",
        "--workers",
        "1000000",
        *ST_CELL[:-3],
        "--no-progress",
        name="gen_stress_test_workers_1e6",
        mentions=["workers"],
        timeout=60,
        memory_gb=4,
    )
    cmd(
        ST,
        "--policy",
        "{tmp}/no_such",
        "--out",
        "{tmp}/S",
        name="gen_stress_test_policy_missing",
        mentions=["no_such"],
    )
    cmd(
        ST,
        *policy,
        "--episodes",
        "1000000000",
        "--out",
        "{tmp}/S",
        "--no-progress",
        name="d05_stress_test_episodes_1e9",
        mentions=["episodes"],
        timeout=60,
        memory_gb=4,
        call="ulimit -v 4000000; python -m agents.stress_test --policy idm --episodes 1000000000",
    )
    cmd(
        ST,
        *policy,
        "--episodes",
        "100000000",
        "--suite",
        "plain",
        "--out",
        "{tmp}/S",
        "--no-progress",
        name="d05_stress_test_plain_episodes_1e8",
        mentions=["episodes"],
        timeout=60,
        memory_gb=4,
    )
    cmd(
        ST,
        *policy,
        *ST_CELL,
        "--out",
        "{tmp}/f",
        name="d04_stress_test_out_is_file",
        mentions=["--out|out", "f"],
        timeout=150,
        before=lambda fx, f: (f / "f").write_text("x"),
        call="echo x > f; python -m agents.stress_test --policy idm --labels car-left-normal --gaps 20 "
        "--relative-speeds -5 --episodes 1 --workers 1 --out f",
    )
    cmd(
        ST,
        *policy,
        *ST_CELL,
        "--out",
        "{tmp}/f/sub",
        name="d04_stress_test_out_under_file",
        mentions=["f"],
        timeout=150,
        before=lambda fx, f: (f / "f").write_text("x"),
    )

    def two_policies(fx: Fixtures, folder: Path) -> None:
        for parent in ("a", "b"):
            shutil.copytree(SHIPPED_POLICY, folder / parent / "ego")

    def both_kept(ran: Ran, folder: Path) -> str | None:
        document = json.loads(ran.out)
        return (
            None
            if len(document["policies"]) == 2
            else f"policies {list(document['policies'])}: one was merged"
        )

    cli_probe(
        "d03_stress_test_same_folder_name",
        lambda fx, f: module(
            ST,
            "--policy",
            f / "a" / "ego",
            "--policy",
            f / "b" / "ego",
            "--suite",
            "plain",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--no-progress",
            "--json",
            "--out",
            f / "S",
        ),
        "ego",
        expect="either",
        check=both_kept,
        before=two_policies,
        timeout=180,
        slow=True,
        call="python -m agents.stress_test --policy a/ego --policy b/ego --suite plain --episodes 1 "
        "--workers 1 --json",
    )

    def dot_policy(fx: Fixtures, folder: Path) -> None:
        shutil.copytree(SHIPPED_POLICY, folder / "ego_highway")

    def named(ran: Ran, folder: Path) -> str | None:
        document = json.loads(ran.out)
        if "" in document["policies"]:
            return "a policy named '' (its files written into --out itself)"
        return None

    cli_probe(
        "d03_stress_test_policy_dot",
        lambda fx, f: [
            *module(
                ST,
                "--policy",
                ".",
                "--suite",
                "plain",
                "--episodes",
                "1",
                "--workers",
                "1",
                "--no-progress",
                "--json",
                "--out",
                f / "S",
            )
        ],
        ".|name",
        expect="either",
        check=named,
        before=lambda fx, f: _policy_here(f),
        timeout=180,
        slow=True,
        call="cd P && python -m agents.stress_test --policy . --suite plain --episodes 1 --workers 1 --json",
    )

    def shipped_twice(ran: Ran, folder: Path) -> str | None:
        document = json.loads(ran.out)
        return (
            None
            if len(document["policies"]) == 2
            else f"policies {list(document['policies'])}: one was merged"
        )

    cli_probe(
        "d03_stress_test_local_and_shipped",
        lambda fx, f: module(
            ST,
            "--policy",
            "./ego_highway",
            "--policy",
            "ego_highway",
            "--suite",
            "plain",
            "--episodes",
            "1",
            "--workers",
            "1",
            "--no-progress",
            "--json",
            "--out",
            f / "S",
        ),
        "ego_highway",
        expect="either",
        check=shipped_twice,
        before=dot_policy,
        timeout=180,
        slow=True,
        call="python -m agents.stress_test --policy ./ego_highway --policy ego_highway --suite plain "
        "--episodes 1 --json",
    )
    cmd(
        ST,
        *policy,
        *ST_CELL,
        "--out",
        "{tmp}/S",
        "--json",
        name="gen_stress_test_control",
        expect="ok",
        timeout=120,
    )


def _policy_here(folder: Path) -> None:
    """``--policy .`` run from inside a copy of the shipped policy: the probe's folder is the policy."""
    for item in SHIPPED_POLICY.iterdir():
        shutil.copy(item, folder / item.name)


# --- concurrent runs (defect 14) ------------------------------------------------------------------


def add_concurrency_probes() -> None:
    def two_trainings(fx: Fixtures) -> Verdict:
        folder = fx.tmp("d14_two_trainings_one_folder")
        argv = module(
            "transfusor_agents.train",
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
            folder / "P",
        )
        results: list[Ran] = []
        threads = [
            threading.Thread(target=lambda: results.append(run_command(argv, folder, 180))) for _ in range(2)
        ]
        for thread in threads:
            thread.start()
            time.sleep(0.3)
        for thread in threads:
            thread.join()
        codes = sorted(r.rc for r in results)
        if any("Traceback (most recent call last)" in r.err for r in results):
            return judge_command(next(r for r in results if "Traceback" in r.err))
        if codes == [0, 0]:
            return Verdict("silent", "both trainings wrote P at once and both report success")
        refused = next((r for r in results if r.rc == 2), None)
        if (
            codes == [0, 2]
            and refused
            and matches(refused.err, [("lock", "another", "in use", "already running", "busy")])
        ):
            return Verdict("error", _short(refused.err.strip().splitlines()[-1]))
        return Verdict("unclear", f"rc {codes}: {_short(' | '.join(r.err.strip()[-150:] for r in results))}")

    add(
        "d14_two_trainings_one_folder",
        "cli.agents.train",
        "two `python -m agents.train ... --out P` at once",
        two_trainings,
        subprocess=True,
        slow=True,
    )

    def egos_twice(fx: Fixtures) -> Verdict:
        folder = fx.tmp("d14_train_egos_seed_twice")
        ran = run_command(
            module(
                "transfusor_agents.train_egos",
                "--setup",
                "highway",
                "--seeds",
                "0",
                "0",
                "--timesteps",
                "30",
                "--jobs",
                "2",
                "--eval-episodes",
                "1",
                "--out",
                folder / "E",
            ),
            folder,
            240,
        )
        if ran.rc == 2:
            return judge_command(ran, "seed")
        verdict = judge_command(ran, expect="ok")
        if verdict.outcome != "correct":
            return verdict
        csvs = list((folder / "E").rglob("training_episodes.csv"))
        for path in csvs:
            rows = path.read_text().splitlines()[1:]
            if len(rows) != len(set(rows)):
                return Verdict("silent", f"{path.relative_to(folder)} has duplicated rows")
        return Verdict("correct", f"{len(csvs)} runs, no duplicated rows")

    add(
        "d14_train_egos_seed_twice",
        "cli.agents.train_egos",
        "python -m agents.train_egos --setup highway --seeds 0 0 --timesteps 30 --jobs 2 --eval-episodes 1",
        egos_twice,
        subprocess=True,
        slow=True,
    )

    def two_stress_tests(fx: Fixtures) -> Verdict:
        folder = fx.tmp("d14_two_stress_tests_one_out")
        runs = [module(ST, "--policy", p, *ST_CELL, "--out", folder / "S") for p in ("idm", "constant")]
        results: list[Ran] = []
        threads = [
            threading.Thread(target=lambda a=argv: results.append(run_command(a, folder, 180)))
            for argv in runs
        ]
        for thread in threads:
            thread.start()
            time.sleep(0.3)
        for thread in threads:
            thread.join()
        if any("Traceback (most recent call last)" in r.err for r in results):
            return judge_command(next(r for r in results if "Traceback" in r.err))
        codes = sorted(r.rc for r in results)
        if codes == [0, 2]:
            refused = next(r for r in results if r.rc == 2)
            return Verdict("error", _short(refused.err.strip().splitlines()[-1]))
        if codes != [0, 0]:
            return Verdict("unclear", f"rc {codes}")
        listed = set(json.loads((folder / "S" / "stress_test.json").read_text())["policies"])
        folders = {p.name for p in (folder / "S").iterdir() if p.is_dir()}
        if folders - listed:
            return Verdict(
                "silent", f"S/ holds {sorted(folders)} but stress_test.json lists {sorted(listed)}"
            )
        return Verdict("correct", f"both listed: {sorted(listed)}")

    add(
        "d14_two_stress_tests_one_out",
        "cli.agents.stress_test",
        "two `python -m agents.stress_test ... --out S` at once (idm, constant)",
        two_stress_tests,
        subprocess=True,
        slow=True,
    )


# --- running --------------------------------------------------------------------------------------


def all_probes(quick: bool = False) -> list[Probe]:
    """Every probe, registered once."""
    if not PROBES:
        add_highd_probes()
        add_dataset_probes()
        add_checkpoint_probes()
        add_policy_probes()
        add_agents_resume_probes()
        add_train_resume_probes()
        add_env_probes(quick)
        add_sampler_probes()
        add_cli_probes()
        add_concurrency_probes()
    return list(PROBES)


class ProbeTimeout(BaseException):
    """An in-process probe ran past its timeout (raised by SIGALRM in the main thread)."""


def execute(probe: Probe, fx: Fixtures) -> Verdict:
    """Run one probe here; an exception escaping the probe itself is a traceback.

    In the main thread an alarm bounds the probe's time: a probe that hangs is a CPU bomb, and
    the run goes on.
    """
    alarm = threading.current_thread() is threading.main_thread() and not probe.subprocess

    def expired(signum, frame) -> None:
        raise ProbeTimeout

    if alarm:
        previous = signal.signal(signal.SIGALRM, expired)
        signal.alarm(int(probe.timeout))
    try:
        return probe.run(fx)
    except ProbeTimeout:
        return Verdict("bomb", f"ran past its {probe.timeout:.0f} s timeout (in-process)")
    except MemoryError as error:
        return Verdict("bomb", f"MemoryError {_short(error)}")
    except Exception as error:  # noqa: BLE001
        return _judge_exception(error, ())
    finally:
        if alarm:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)


def execute_isolated(probe: Probe, work: Path) -> Verdict:
    """Run one probe in a subprocess under its memory limit and timeout."""
    argv = [sys.executable, str(Path(__file__).resolve()), "--one", probe.name, "--work", str(work)]
    ran = run_command(argv, ROOT, probe.timeout, probe.memory_gb)
    if ran.timed_out:
        return Verdict("bomb", f"ran past its {probe.timeout:.0f} s timeout")
    for line in reversed(ran.out.splitlines()):
        if line.startswith(RESULT_TAG):
            document = json.loads(line[len(RESULT_TAG) :])
            return Verdict(document["outcome"], document["detail"])
    if "MemoryError" in ran.err or ran.rc in (-9, -11, 137):
        return Verdict("bomb", f"rc {ran.rc} under {probe.memory_gb:g} GiB: {_short(ran.err[-200:])}")
    return Verdict("traceback", f"rc {ran.rc}: {_short(ran.err.strip()[-300:])}")


def _run_one(name: str, work: Path) -> int:
    probe = next(p for p in all_probes() if p.name == name)
    fx = Fixtures(work)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    verdict = execute(probe, fx)
    print(RESULT_TAG + json.dumps({"outcome": verdict.outcome, "detail": verdict.detail}), flush=True)
    return 0


def _table(results: list[dict]) -> str:
    entries = sorted({r["entry"] for r in results})
    width = max(len(e) for e in [*entries, "entry point"])
    lines = [f"{'entry point':<{width}} " + " ".join(f"{o:>9}" for o in (*OUTCOMES, "total"))]
    for entry in [*entries, "ALL"]:
        rows = results if entry == "ALL" else [r for r in results if r["entry"] == entry]
        counts = Counter(r["outcome"] for r in rows)
        if entry == "ALL":
            lines.append("-" * len(lines[0]))
        lines.append(
            f"{entry:<{width}} " + " ".join(f"{counts.get(o, 0):>9}" for o in OUTCOMES) + f" {len(rows):>9}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="skip the slow probes (trainings, resumes, long runs)"
    )
    parser.add_argument("--json", action="store_true", help="print every probe's result as JSON on stdout")
    parser.add_argument("--jobs", type=int, default=2, help="command-line probes at a time")
    parser.add_argument("--only", default=None, help="run the probes whose name matches this regex")
    parser.add_argument("--work", default=None, help="work folder (default: a temporary one, removed)")
    parser.add_argument("--list", action="store_true", help="list the probes and exit")
    parser.add_argument("--quiet", action="store_true", help="no line per probe on stderr as it ends")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    os.umask(0o022)
    if args.one:
        return _run_one(args.one, Path(args.work))
    probes = all_probes(args.quick)
    if args.only:
        probes = [p for p in probes if re.search(args.only, p.name)]
    if args.quick:
        probes = [p for p in probes if not p.slow]
        IN_PROCESS_CLI[0] = True
        for probe in probes:
            if probe.in_process_ok:
                probe.subprocess = False  # in the main thread, one at a time
    if args.list:
        for p in probes:
            print(f"{p.name:<48} {p.entry:<32} {p.call}")
        return 0
    keep = args.work is not None
    work = Path(args.work) if keep else Path(tempfile.mkdtemp(prefix="probe_inputs_"))
    fx = Fixtures(work)
    started = time.perf_counter()
    results: list[dict] = []

    def record(probe: Probe, verdict: Verdict, seconds: float) -> None:
        results.append(
            {
                "name": probe.name,
                "entry": probe.entry,
                "outcome": verdict.outcome,
                "detail": verdict.detail,
                "call": probe.call,
                "seconds": round(seconds, 2),
            }
        )
        if not args.quiet:
            mark = "  " if verdict.outcome in GOOD else "!!"
            print(
                f"{mark} {verdict.outcome:<9} {probe.name:<48} {seconds:6.1f}s {verdict.detail[:110]}",
                file=sys.stderr,
                flush=True,
            )

    try:
        needed = sorted({n for p in probes for n in p.needs})
        print(f"building fixtures {needed} in {work}", file=sys.stderr, flush=True)
        fx.build(needed)
        in_process = [p for p in probes if not (p.isolate or p.subprocess)]
        outside = [p for p in probes if p.isolate or p.subprocess]
        for probe in in_process:
            t0 = time.perf_counter()
            record(probe, execute(probe, fx), time.perf_counter() - t0)

        def outside_one(probe: Probe) -> None:
            t0 = time.perf_counter()
            verdict = execute_isolated(probe, work) if probe.isolate else execute(probe, fx)
            record(probe, verdict, time.perf_counter() - t0)

        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            list(pool.map(outside_one, outside))
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    order = {p.name: i for i, p in enumerate(probes)}
    results.sort(key=lambda r: order[r["name"]])
    failing = [r for r in results if r["outcome"] in FAILING]
    if args.json:
        print(
            json.dumps(
                {
                    "counts": dict(Counter(r["outcome"] for r in results)),
                    "probes": results,
                    "seconds": round(time.perf_counter() - started, 1),
                },
                indent=2,
            )
        )
    else:
        print(_table(results))
        print(f"\n{len(results)} probes in {time.perf_counter() - started:.0f} s; {len(failing)} not OK")
        for r in failing:
            print(f"  {r['outcome']:<9} {r['name']}: {r['detail']}\n            call: {r['call']}")
    return 1 if failing else 0


if __name__ == "__main__":
    sys.exit(main())
