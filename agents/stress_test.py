"""The cut-in benchmark: ego policies against controlled cut-ins of every label, counted per event.

    python -m agents.stress_test --policy P [--policy Q ...] [--suite cut-in|plain|all|naturalistic]
        [--episodes N] [--plain-episodes M] [--budget B] [--method adaptive|crude] [--exposure FILE]
        [--json] [--out DIR] [--video] [--backend local|ray]
    transfusor stress-test ...   (the same options)

``cut-in`` (the default) runs TransfusorCutIn-v0 over a grid of bumper gaps x relative speeds
(cutter minus ego, at the start of the cutter's lateral movement) x the 12 labels and
``highway-env`` (highway-env's own lane-change controller), N episodes per cell, each episode
exactly one cut-in. Per cell: crash probability with a 95 % Wilson interval, minimum-TTC
quantiles, peak deceleration; pooled per aggressiveness level and per vehicle type; a naturalistic
estimate that weights the cells by how often each kind of cut-in happens in TransfusorHighway-v0's
default traffic (importance sampling), per cut-in and per driven kilometre, with NADE's
acceleration factor. ``plain`` runs highway-fast-v0's traffic (its scenes, on the accelerated
core), N episodes, with the benchmark's action space and frequencies: crash probability and mean
speed. ``naturalistic`` draws the cut-ins (label, gap, relative speed and the ego's speed) from the
naturalistic exposure (transfusor_env/evaluation/exposure.py) and estimates each policy's crash
probability per naturalistic cut-in and per km with its 95 % interval, by cross-entropy importance
sampling (``--method adaptive``, B episodes in all stages) or crude Monte Carlo (transfusor_env/
evaluation/accelerated.py), with the acceleration factor, the effective sample size and the failures
it found, most naturalistic first, each with the ``cut_in_scenario`` and seed that replay it. (The
grid suite's ``naturalistic`` estimate, the grid's cells weighted by the measured cut-ins, stays as
it was.) Every suite reports each policy's progress beside its crash rate: mean speed, share of time
below SLOW_SPEED, distance; a policy slower than PROGRESS_FLOOR of idm's mean speed is marked "not
comparable" in the comparison table (see :func:`apply_progress_floor`).

A policy is a policy folder, a shipped policy name, or a reference driver (``idm``, ``constant``).
Every policy meets the same episodes: episode k of cell i has seed + 1000 i + k. Episodes run in
parallel (a process pool, one per core; Ray actors with --backend ray) with a progress bar on
stderr. Writes per policy a JSON document, a markdown table, a heat map of crash probability over
gap x relative speed per aggressiveness level and a plot of minimum TTC, and a comparison table,
into --out. Every argument, and whether --out can be written, is checked before any episode runs;
one stress test at a time writes a folder (a second one is refused), and a previous stress test
there is moved aside whole, to OUT.replaced-N, so that the folder holds one run's files. Policies
are named after their folders; two folders of one name after their parents too (a/ego, b/ego).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import itertools
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from transfusor_agents.command_line import run_command
from transfusor_agents.cut_in_render import paint_ego, with_legend
from transfusor_agents.reference_drivers import DRIVERS, REFERENCE_DRIVERS, SAFE_DRIVERS
from transfusor_agents.stress_options import (
    BACKENDS,
    CUT_IN_ENV,
    DEFAULT_BUDGET,
    DEFAULT_EPISODES,
    ENGINES,
    GAPS,
    NATURALISTIC_METHODS,
    PLAIN_CONFIG,
    PLAIN_ENV,
    RELATIVE_SPEEDS,
    SUITES,
    StressTestOptions,
    option_label,
)
from transfusor_agents.stress_report import comparison_table, markdown_tables, plot_heat_maps, plot_min_ttc
from transfusor_agents.stress_results import (
    PROGRESS_FLOOR,
    QUANTILES,
    SLOW_SPEED,
    apply_progress_floor,
    naturalistic_document,
    naturalistic_estimate,
    policy_document,
    progress,
    summarise,
    summarise_plain,
)
from transfusor_env.envs.cut_in import BENCHMARK_EGO, CUT_IN_LABELS, LEVELS, label_level
from transfusor_env.evaluation.accelerated import (
    EpisodeRunner,
    adaptive_importance_sampling,
    crude_monte_carlo,
)
from transfusor_env.evaluation.exposure import DEFAULT_PATH as DEFAULT_EXPOSURE
from transfusor_env.evaluation.exposure import CutInExposure, load_exposure
from transfusor_env.files import (
    FolderBusyError,
    atomic_write_text,
    move_aside,
    run_folder_lock,
    temporary_path,
)
from transfusor_env.limits import MAX_STRESS_TEST_EPISODES, MAX_STRESS_TEST_POLICIES

__all__ = [
    "BACKENDS", "CUT_IN_ENV", "DEFAULT_BUDGET", "DEFAULT_EPISODES", "ENGINES", "GAPS", "NATURALISTIC_METHODS",
    "PLAIN_CONFIG", "PLAIN_ENV", "PROGRESS_FLOOR", "QUANTILES", "RELATIVE_SPEEDS", "SLOW_SPEED", "SUITES",
    "StressTestOptions", "Task", "apply_progress_floor", "benchmark_action_space", "comparison_table",
    "episode_result", "load_naturalistic", "main", "make_actor", "markdown_tables", "naturalistic_document",
    "naturalistic_estimate", "plot_heat_maps", "plot_min_ttc", "policy_document", "policy_names",
    "pool_runner", "progress", "resolve_policy_name", "run_episode", "stress_test", "summarise",
    "summarise_plain", "task_scenario",
]  # fmt: skip

# What an episode reports of its info["cut_in"], in every engine.
CUT_IN_FIELDS = ("min_ttc", "min_gap", "peak_deceleration", "time_ttc_below_1_5", "collided_with_cutter",
                 "collided_with_other")  # fmt: skip
NATURALISTIC_FILE = (
    "naturalistic_cut_ins.json"  # in transfusor_env/envs, by scripts/measure_naturalistic_cut_ins.py
)
PLAIN_SEED_OFFSET = 1_000_000
# The top-level outputs in --out, beside one sub-folder per policy.
TOP_LEVEL_OUTPUTS = ("stress_test.json", "comparison.md", "min_ttc.png")
# Tasks handed to the pool at a time, per worker: the task list is never built whole (a million
# episodes would be gigabytes of tasks), and a chunk this long keeps the workers idle at its end
# for under 2 % of it.
TASKS_PER_WORKER_PER_CHUNK = 64


def benchmark_action_space() -> dict:
    """The ego's action space and frequencies, in both suites."""
    return {
        **BENCHMARK_EGO["action"],
        "policy_frequency": BENCHMARK_EGO["policy_frequency"],
        "simulation_frequency": BENCHMARK_EGO["simulation_frequency"],
    }


@dataclass(frozen=True)
class Task:
    policy: str
    suite: str  # "cut-in" or "plain"
    label: str | None
    gap: float | None
    relative_speed: float | None
    episode: int
    seed: int
    ego_speed: float | None = None  # the naturalistic suite's draw; None: the scenario's (25 m/s)


_worker: dict = {}


def _init_worker(env_overrides: dict) -> None:
    import torch

    torch.set_num_threads(1)
    _worker.update(overrides=env_overrides, envs={}, actors={})


def _env(suite: str, render_mode: str | None = None):
    import gymnasium as gym

    import transfusor_env  # noqa: F401  (registers the environments in a fresh process)

    key = (suite, render_mode)
    if key not in _worker["envs"]:
        if suite == "cut-in":
            env = gym.make(CUT_IN_ENV, config=dict(_worker["overrides"]), render_mode=render_mode)
        else:
            env = gym.make(PLAIN_ENV, config=copy.deepcopy(PLAIN_CONFIG), render_mode=render_mode)
        _worker["envs"][key] = env
    return _worker["envs"][key]


def make_actor(policy: str, env) -> Callable[[np.ndarray], int]:
    """observation -> action for a reference driver name or a policy folder, acting on ``env``."""
    from transfusor_agents.policy_io import load_policy, predict
    from transfusor_agents.reference_drivers import reference_driver

    if policy in DRIVERS:
        return reference_driver(policy, env)
    model = load_policy(policy, env)
    return lambda observation: predict(model, observation)


def run_episode(task: Task, record_to: Path | None = None) -> dict:
    """One seeded episode of a task with the worker's policy; its outcome as a flat dict.

    :param task: what to run
    :param record_to: also write the episode as an animated GIF there (a frame per decision, the ego
        in agents/cut_in_render.py's colour, with its legend)
    """
    started = time.process_time()
    env = _env(task.suite, "rgb_array" if record_to else None)
    key = (task.policy, task.suite, record_to is not None)
    if key not in _worker["actors"]:
        _worker["actors"][key] = make_actor(task.policy, env)
    actor = _worker["actors"][key]
    options = {"config": {"cut_in_scenario": task_scenario(task)}} if task.suite == "cut-in" else None
    obs, info = env.reset(seed=task.seed, options=options)
    ego = env.unwrapped.vehicle
    start_x, start_speed, speeds, done = float(ego.position[0]), float(ego.speed), [], False
    if record_to:
        paint_ego(env)
    frames = [with_legend(env.render())] if record_to else []
    while not done:
        obs, _, terminated, truncated, info = env.step(actor(obs))
        speeds.append(float(ego.speed))
        done = terminated or truncated
        if record_to:
            frames.append(with_legend(env.render()))
    if record_to:
        _write_gif(record_to, frames, 1000.0 / env.unwrapped.config["policy_frequency"])
    return episode_result(
        task, crashed=bool(ego.crashed), start_x=start_x, end_x=float(ego.position[0]),
        start_speed=start_speed, speeds=speeds, cpu_s=time.process_time() - started,
        cut_in=info["cut_in"] if task.suite == "cut-in" else None,
    )  # fmt: skip


def task_scenario(task: Task) -> dict:
    """The ``config["cut_in_scenario"]`` of a cut-in task."""
    scenario = {"label": task.label, "onset_gap": task.gap, "relative_speed": task.relative_speed}
    if task.ego_speed is not None:
        scenario["ego_speed"] = task.ego_speed
    return scenario


def episode_result(
    task: Task, *, crashed: bool, start_x: float, end_x: float, start_speed: float, speeds: Sequence[float],
    cpu_s: float, cut_in: dict | None,
) -> dict:  # fmt: skip
    """An episode's outcome as the flat dict every engine reports.

    :param task: what ran
    :param crashed: whether the ego crashed
    :param start_x: the ego's longitudinal position at the start, m
    :param end_x: and at the end, m
    :param start_speed: the ego's speed at the start, m/s
    :param speeds: the ego's speed after each decision, m/s
    :param cpu_s: CPU seconds the episode took
    :param cut_in: ``info["cut_in"]`` at the end (cut-in suite), else None
    """
    result = {
        **asdict(task),
        "crashed": bool(crashed),
        "distance_km": (end_x - start_x) / 1000.0,
        "mean_speed": float(np.mean(speeds)),
        "start_speed": start_speed,
        "share_below_slow_speed": float(np.mean(np.asarray(speeds) < SLOW_SPEED)),
        "cpu_s": cpu_s,
    }
    if cut_in is not None:
        result.update({key: cut_in[key] for key in CUT_IN_FIELDS})
    return result


def _write_gif(path: Path, frames: list[np.ndarray], milliseconds: float) -> None:
    # Pillow writes GIFs without a video codec (RecordVideo needs moviepy and ffmpeg).
    from PIL import Image

    from transfusor_env.files import atomic_write

    images = [Image.fromarray(frame) for frame in frames]
    atomic_write(path, lambda temporary: images[0].save(
        temporary, format="GIF", save_all=True, append_images=images[1:], duration=milliseconds, loop=0
    ))  # fmt: skip


def load_naturalistic(path: str | Path | None = None) -> dict:
    """The naturalistic cut-in measurement (scripts/measure_naturalistic_cut_ins.py's output)."""
    path = Path(path) if path is not None else Path(str(files("transfusor_env.envs") / NATURALISTIC_FILE))
    if not path.is_file():
        raise FileNotFoundError(
            f"no naturalistic cut-in measurement at {path}: run scripts/measure_naturalistic_cut_ins.py"
        )
    return json.loads(path.read_text())


def pool_runner(pool, policy: str, bar, workers: int, engine: str = "episode") -> EpisodeRunner:
    """The accelerated estimators' episode runner on the stress test's pool (one policy).

    A list of (cut_in_scenario, seed) becomes Tasks run in order by ``engine`` (run_episode, or the
    batched engine's chunks); each outcome is the dict both engines report (crashed, min_ttc,
    min_gap, progress...).

    :param pool: the stress test's pool (:func:`_pool`)
    :param policy: a reference driver's name or a policy folder
    :param bar: a tqdm bar advanced per episode
    :param workers: the pool's workers
    :param engine: one of :data:`ENGINES`
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")

    def run(items: Sequence[tuple[dict, int]]) -> list[dict]:
        tasks = enumerate(
            Task(policy, "cut-in", s["label"], s["onset_gap"], s["relative_speed"], k, seed, s["ego_speed"])
            for k, (s, seed) in enumerate(items)
        )
        outcomes: list[dict] = [{}] * len(items)
        for chunk in _chunks(tasks, _chunk_length(engine) * workers):
            for index, result in _run_chunk(pool, chunk, engine, workers):
                outcomes[index] = result
                bar.update()
        return outcomes

    return run


def _finite(value):
    """JSON has no infinity: a TTC that never came is null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def resolve_policy_name(policy: str | Path) -> str:
    """A reference driver name as it is, or a checked policy folder (shipped names resolve)."""
    from transfusor_agents.policy_io import read_policy_config, resolve_policy

    if str(policy) in DRIVERS:
        return str(policy)
    try:
        folder = resolve_policy(policy)
    except FileNotFoundError as error:
        raise FileNotFoundError(
            f"{error}, nor a reference driver ({', '.join(REFERENCE_DRIVERS)}) or {', '.join(SAFE_DRIVERS)}"
        ) from None
    read_policy_config(folder)  # a missing or foreign policy fails here, before any worker starts
    return str(folder)


def policy_names(policies: Sequence[str | Path]) -> dict[str, str]:
    """A distinct name per policy -> the policy (a reference driver's name or a checked folder).

    A folder is named after itself (``--policy .`` after the working folder), and where two
    folders share a name, or one shares a reference driver's, after as many of its parent folders
    as tell them apart: ``a/ego`` and ``b/ego`` (their results then lie in ``OUT/a/ego`` and
    ``OUT/b/ego``). A policy given twice is refused rather than run twice under one name.
    """
    if isinstance(policies, (str, Path)) or not policies:
        raise ValueError(f"{option_label('policies')} must name at least one policy, got {policies!r}")
    if len(policies) > MAX_STRESS_TEST_POLICIES:
        raise ValueError(
            f"{option_label('policies')} compares at most {MAX_STRESS_TEST_POLICIES} policies, "
            f"got {len(policies)}"
        )
    given: dict[str, str | Path] = {}
    for policy in policies:
        resolved = resolve_policy_name(policy)
        if resolved in given:
            first = str(given[resolved])
            both = (
                "" if first == str(policy) == resolved else f" ({first} and {policy!s} are both {resolved})"
            )
            raise ValueError(
                f"{option_label('policies')} names one policy twice: {policy!s}{both}; give each policy once"
            )
        given[resolved] = policy
    parts = {p: (p,) if p in DRIVERS else Path(os.path.normpath(p)).parts[1:] for p in given}
    depth = dict.fromkeys(given, 1)

    def name(policy: str) -> str:
        return "/".join(parts[policy][-depth[policy] :])

    while True:
        by_name: dict[str, list[str]] = {}
        for policy in given:
            by_name.setdefault(name(policy), []).append(policy)
        clashes = [policy for group in by_name.values() if len(group) > 1 for policy in group]
        longer = [policy for policy in clashes if depth[policy] < len(parts[policy])]
        if not longer:
            break
        for policy in longer:
            depth[policy] += 1
    if clashes:  # distinct folders always part somewhere; kept as a guard against silent merging
        raise ValueError(f"policies {sorted(clashes)} cannot be told apart by their folders' names")
    names = {name(policy): policy for policy in given}
    for policy_name in names:
        if policy_name.split("/")[0] in TOP_LEVEL_OUTPUTS:
            raise ValueError(
                f"policy folder {names[policy_name]} is named like the stress test's own output "
                f"{policy_name.split('/')[0]}; rename the folder"
            )
    return names


def _tasks(policies: Iterable[str], options: StressTestOptions) -> Iterator[Task]:
    """Every policy's episodes, generated as the pool takes them (episode k of cell i: seed + 1000 i + k)."""
    seed = options.seed
    for policy in policies:
        if options.runs_grid:
            for i, (label, gap, speed) in enumerate(options.cells):
                for k in range(options.episodes):
                    yield Task(policy, "cut-in", label, gap, speed, k, seed + 1000 * i + k)
        if options.runs_plain:
            for k in range(options.plain_episodes):
                yield Task(policy, "plain", None, None, None, k, seed + PLAIN_SEED_OFFSET + k)


def _chunks(items: Iterable, size: int) -> Iterator[list]:
    iterator = iter(items)
    while chunk := list(itertools.islice(iterator, size)):
        yield chunk


def _is_within(folder: Path, inner: Path) -> bool:
    return inner == folder or folder in inner.parents


def _check_out(out: Path, names: dict[str, str]) -> bool:
    """Refuse an output folder the results cannot be written to, before any episode runs.

    :param out: the output folder (absolute)
    :param names: policy name -> policy, as :func:`policy_names` gives them

    :returns: whether ``out`` holds a previous stress test, which is moved aside whole when the
        new results are written (so that it lists every sub-folder there)
    """
    existing = next(folder for folder in (out, *out.parents) if folder.exists())
    if not existing.is_dir():
        raise ValueError(f"--out {out}: {existing} is a file, not a folder")
    previous = (out / "stress_test.json").is_file()
    if previous:
        if _is_within(out.resolve(), Path.cwd().resolve()):
            raise ValueError(
                f"--out {out} holds a previous stress test, which would be moved aside, but it is the "
                "working folder or holds it; choose another --out"
            )
        inside = [policy for policy in names.values() if policy not in DRIVERS
                  and _is_within(out.resolve(), Path(policy).resolve())]  # fmt: skip
        if inside:  # the videos, recorded after the move, would find the policy gone
            raise ValueError(
                f"--out {out} holds a previous stress test, which would be moved aside, and the policy "
                f"folder(s) {', '.join(inside)}; choose another --out"
            )
    else:
        # Each policy's sub-folder (a/ego: both levels) must be a folder where it exists.
        folders = {out.joinpath(*name.split("/")[:depth]) for name in names
                   for depth in range(1, name.count("/") + 2)}  # fmt: skip
        blocking = sorted(folder for folder in folders if folder.exists() and not folder.is_dir())
        blocking += [out / file for file in TOP_LEVEL_OUTPUTS if (out / file).is_dir()]
        if blocking:
            raise ValueError(f"--out {out}: {', '.join(map(str, blocking))} block the results; remove them")
    # Write permission, probed with a file (root or a read-only mount defeat os.access); the
    # parent too where the previous stress test is renamed in it.
    for folder in (out, out.parent) if previous else (out,):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            temporary_path(folder / "stress_test.json").unlink()
        except OSError as error:
            raise ValueError(f"--out {out}: cannot write in {folder} ({error.strerror or error})") from None
    return previous


def stress_test(
    policies: Sequence[str | Path], *, options: StressTestOptions | None = None, **fields: Any
) -> dict:
    """Run the benchmark for every policy; write the outputs into ``out``; return the JSON document.

    Every argument is checked, and ``out`` is checked writable and locked, before any episode runs.
    A previous stress test in ``out`` is moved aside whole (to ``OUT.replaced-N``) when the new
    results are written, so that ``out`` holds one run's files.

    :param policies: policy folders, shipped policy names or reference drivers ('idm', 'constant');
        each is named after its folder (see :func:`policy_names`)
    :param options: how it runs (:class:`StressTestOptions`); or give its fields as keywords instead
    :param fields: :class:`StressTestOptions`' fields (suite, episodes, out, seed, workers, ...)
    :raises ValueError: for a bad argument or output folder
    :raises FolderBusyError: when another stress test or training writes ``out``
    """
    if options is not None and fields:
        raise ValueError(f"give the options either as options= or as keywords, not both ({sorted(fields)})")
    if options is not None and not isinstance(options, StressTestOptions):
        raise TypeError(f"options must be a StressTestOptions, got {type(options).__name__}")
    options = options if options is not None else StressTestOptions(**fields)
    with _converted_zips(policies, options) as policies:
        return _stress_test(policies, options)


@contextlib.contextmanager
def _converted_zips(policies: Sequence[str | Path], options: StressTestOptions) -> Iterator[list]:
    """The policies with each SB3 ``.zip`` converted once into a temporary folder named after it.

    Only with ``options.trust_pickle`` (unpickling runs the file's code); without it a ``.zip`` is
    refused by :func:`resolve_policy_name` with the ways to use it. Workers then load safetensors.
    """
    from transfusor_agents.convert_policy import ConvertOptions, convert
    from transfusor_agents.policy_io import is_sb3_zip

    if not options.trust_pickle or isinstance(policies, (str, Path)):
        yield policies
        return
    with tempfile.TemporaryDirectory(prefix="transfusor-zip-") as folder:
        converted = []
        for policy in policies:
            if is_sb3_zip(policy):
                out = Path(folder) / str(len(converted)) / Path(policy).stem
                given = ConvertOptions(model=Path(policy), out=out, env_config=options.env_overrides)
                policy = convert(given)
            converted.append(policy)
        yield converted


def _stress_test(policies: Sequence[str | Path], options: StressTestOptions) -> dict:
    resolved = policy_names(policies)
    _check_total(options, len(resolved))
    # The grid's naturalistic estimate weighs every label: a grid over a subset of labels has none.
    full_grid = set(options.labels) == set(CUT_IN_LABELS)
    measurement = load_naturalistic(options.naturalistic) if options.runs_grid and full_grid else None
    exposure = _load_exposure(options) if options.suite == "naturalistic" else None
    out = options.out
    if out is not None:
        _check_out(out, resolved)  # before the lock, which creates out's parent
    with run_folder_lock(out) if out is not None else contextlib.nullcontext():
        previous = out is not None and _check_out(out, resolved)  # again: another run may have written it
        if exposure is not None:
            return _naturalistic_stress_test(resolved, options, exposure, previous)
        document, by_policy = _grid_stress_test(resolved, options, measurement)
        _write_results(out, document, by_policy, resolved, options.video, options.seed, previous)
    return document


def _check_total(options: StressTestOptions, policies: int) -> None:
    per_policy = options.episodes_per_policy()
    total = policies * per_policy
    if total > MAX_STRESS_TEST_EPISODES:
        raise ValueError(
            f"the stress test would run {total} episodes ({policies} policies x {per_policy}); at most "
            f"{MAX_STRESS_TEST_EPISODES}: lower --episodes, --plain-episodes, the grid or the policies"
        )


def _load_exposure(options: StressTestOptions) -> tuple[CutInExposure, str]:
    """The naturalistic suite's exposure and the path it was read from."""
    path = str(options.exposure if options.exposure is not None else DEFAULT_EXPOSURE)
    try:
        return load_exposure(path), path
    except FileNotFoundError:
        raise ValueError(
            f"no naturalistic cut-in exposure at {path}: write one with `transfusor exposure "
            "--out FILE` and pass it (--exposure FILE)"
        ) from None


def _grid_stress_test(
    resolved: dict[str, str], options: StressTestOptions, measurement: dict | None
) -> tuple[dict, dict[str, list[dict]]]:
    """The cut-in and plain suites on the pool: the JSON document and each policy's episodes."""
    from tqdm import tqdm

    started = time.perf_counter()
    total = len(resolved) * options.episodes_per_policy()
    results: list[dict] = [{}] * total
    tasks = enumerate(_tasks(resolved.values(), options))
    with _pool(options.backend, options.workers, options.env_overrides, options.address) as pool, tqdm(
        total=total, desc="stress test episodes", file=sys.stderr, disable=not options.progress, unit="ep"
    ) as bar:  # fmt: skip
        for chunk in _chunks(tasks, _chunk_length(options.engine) * options.workers):
            for index, result in _run_chunk(pool, chunk, options.engine, options.workers):
                results[index] = result
                bar.update()
    by_policy = {name: [r for r in results if r["policy"] == folder] for name, folder in resolved.items()}
    policies = {
        name: policy_document(rows, options.gaps, options.relative_speeds, options.labels, measurement)
        for name, rows in by_policy.items()
    }
    apply_progress_floor(policies)
    timing = {"workers": options.workers, "engine": options.engine,
              "wall_s": round(time.perf_counter() - started, 1),
              "episode_cpu_s": round(sum(r["cpu_s"] for r in results), 1)}  # fmt: skip
    return _finite(_grid_document(options, policies, timing)), by_policy


def _grid_document(options: StressTestOptions, policies: dict, timing: dict) -> dict:
    """The grid suites' JSON document: the grid, the action spaces, the policies, the timing."""
    overrides = options.env_overrides
    return {
        "suite": options.suite,
        "grid": {
            "gaps": list(options.gaps), "relative_speeds": list(options.relative_speeds),
            "labels": list(options.labels), "episodes_per_cell": options.episodes,
            "plain_episodes": options.plain_episodes, "seed": options.seed, "env_overrides": overrides,
        },
        "action_space": {"cut-in": {**benchmark_action_space(), **{k: overrides[k] for k in (
            "simulation_frequency", "policy_frequency") if k in overrides}},
            "plain": benchmark_action_space()},
        "policies": policies,
        # CPU seconds the episodes took, to size runs on a machine that others share.
        "timing": timing,
    }  # fmt: skip


def _naturalistic_stress_test(
    resolved: dict[str, str], options: StressTestOptions, exposure: tuple[CutInExposure, str], previous: bool
) -> dict:
    """The naturalistic suite, its failures exported, its results written: the JSON document."""
    started, out = time.perf_counter(), options.out
    document = _naturalistic_suite(resolved, options, *exposure)
    if out is not None and previous:  # the exports go into the new run's folder
        aside = move_aside(out)
        print(f"agents.stress_test: the previous stress test in {out} is now {aside}", file=sys.stderr)
        previous = False
    if options.export_failures:
        _export_failures(out, document, resolved, options.export_failures, options.env_overrides)
    document["timing"]["wall_s"] = round(time.perf_counter() - started, 1)
    document = _finite(document)
    _write_results(out, document, {}, resolved, False, options.seed, previous)
    return document


def _write_results(
    out: Path | None, document: dict, by_policy: dict, resolved: dict, video: bool, seed: int, previous: bool
) -> None:
    if out is None:
        return
    if previous:
        aside = move_aside(out)
        print(f"agents.stress_test: the previous stress test in {out} is now {aside}", file=sys.stderr)
    try:
        _write_outputs(out, document, by_policy, resolved, video, seed)
    except OSError as error:  # a full disk: name the folder, not a temporary file in it
        message = f"writing the results into {out} failed: {error.strerror or error}"
        raise OSError(error.errno, message) from error


def _export_failures(out: Path, document: dict, resolved: dict, count: int, env_overrides: dict) -> None:
    """Each policy's first ``count`` failures as OpenSCENARIO + OpenDRIVE, replayed with the policy."""
    from transfusor_env.export.openscenario import export_cut_in

    _init_worker(env_overrides)  # make_actor's torch threads, as in the pool
    for name, policy in resolved.items():
        folder = out.joinpath(*name.split("/")) / "openscenario"
        for failure in document["policies"][name]["naturalistic"]["failures"][:count]:
            path = export_cut_in(
                failure["cut_in_scenario"], failure["seed"], folder, env_config=env_overrides or None,
                make_actor=lambda env, policy=policy: make_actor(policy, env),
            )  # fmt: skip
            failure["openscenario"] = str(Path(path).relative_to(out))


def _naturalistic_suite(
    resolved: dict[str, str], options: StressTestOptions, exposure: CutInExposure, exposure_path: str
) -> dict:
    """Each policy's crash probability per naturalistic cut-in (accelerated.py), on the pool.

    Policies run one after another (CE's stages are sequential), each stage's episodes in parallel;
    every policy starts from the same seed, so crude Monte Carlo gives each the same cut-ins.
    """
    from tqdm import tqdm

    method, budget, seed, workers = options.method, options.budget, options.seed, options.workers
    estimator = adaptive_importance_sampling if method == "adaptive" else crude_monte_carlo
    documents = {}
    cpu_s = 0.0
    with _pool(options.backend, workers, options.env_overrides, options.address) as pool, tqdm(
        total=len(resolved) * budget, desc=f"naturalistic episodes ({method})", file=sys.stderr,
        disable=not options.progress, unit="ep",
    ) as bar:  # fmt: skip
        for name, policy in resolved.items():
            runner = pool_runner(pool, policy, bar, workers, options.engine)
            estimate = estimator(exposure, runner, budget, seed)
            documents[name] = naturalistic_document(estimate, exposure, exposure_path)
            cpu_s += sum(r["outcome"]["cpu_s"] for r in estimate.records)
    apply_progress_floor(documents)
    return {
        "suite": "naturalistic",
        "naturalistic": {
            "method": method, "budget": budget, "seed": seed, "exposure": exposure_path,
            "exposure_source": exposure.source, "cut_ins_per_km": exposure.cut_ins_per_km,
            "env_overrides": options.env_overrides,
        },
        "action_space": {"cut-in": benchmark_action_space()},
        "policies": documents,
        "timing": {"workers": workers, "engine": options.engine, "episode_cpu_s": round(cpu_s, 1)},
    }  # fmt: skip


def _pool(backend: str, workers: int, env_overrides: dict, address: str | None):
    """A pool whose ``imap`` runs episodes: processes on this machine, or Ray actors."""
    if backend == "ray":
        from transfusor_agents.ray_pool import RayPool

        return RayPool(workers, _init_worker, (env_overrides,), address=address)
    context = multiprocessing.get_context("forkserver")
    return context.Pool(workers, initializer=_init_worker, initargs=(env_overrides,))


def _indexed(item: tuple[int, Task]) -> tuple[int, dict]:
    index, task = item
    return index, run_episode(task)


def _chunk_length(engine: str) -> int:
    """Tasks read at a time per worker: the batched engine's batch needs at least its own length."""
    if engine == "batched":
        from transfusor_agents.batched_stress import BATCH

        return max(TASKS_PER_WORKER_PER_CHUNK, BATCH)
    return TASKS_PER_WORKER_PER_CHUNK


def _run_chunk(pool, chunk: list[tuple[int, Task]], engine: str, workers: int) -> Iterator[tuple[int, dict]]:
    """(index, result) of each (index, task) of a chunk; cut-in tasks on the batched engine if asked."""
    if engine == "batched":
        from transfusor_agents.batched_stress import chunks

        batched = [item for item in chunk if item[1].suite == "cut-in"]
        chunk = [item for item in chunk if item[1].suite != "cut-in"]
        for results in pool.imap(_indexed_chunk, chunks(batched, workers)):
            yield from results
    yield from pool.imap(_indexed, chunk)


def _indexed_chunk(chunk: list[tuple[int, Task]]) -> list[tuple[int, dict]]:
    from transfusor_agents.batched_stress import run_chunk

    return run_chunk(chunk, _worker["overrides"])


def _write_outputs(
    out: Path, document: dict, by_policy: dict, resolved: dict, video: bool, seed: int
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    grid = document.get("grid")
    for name, policy_doc in document["policies"].items():
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "stress_test.json", json.dumps(policy_doc, indent=2))
        atomic_write_text(folder / "stress_test.md", markdown_tables(name, policy_doc))
        if "cells" in policy_doc:
            plot_heat_maps(
                name, policy_doc, grid["gaps"], grid["relative_speeds"], folder / "crash_heat_map.png"
            )
    if any("cells" in d for d in document["policies"].values()):
        plot_min_ttc(by_policy, out / "min_ttc.png")
        if video:
            _record_videos(out, resolved, grid, seed)
    atomic_write_text(out / "stress_test.json", json.dumps(document, indent=2))
    atomic_write_text(out / "comparison.md", comparison_table(document["policies"]) + "\n")


def _record_videos(out: Path, resolved: dict, grid: dict, seed: int) -> None:
    """One cut-in per aggressiveness level, at the grid's middle cell, for every policy."""
    gap = grid["gaps"][len(grid["gaps"]) // 2]
    speed = grid["relative_speeds"][len(grid["relative_speeds"]) // 2]
    _init_worker(grid["env_overrides"])
    for name, policy in resolved.items():
        for level in LEVELS:
            label = next((lab for lab in grid["labels"] if label_level(lab) == level), None)
            if label is not None:
                task = Task(policy, "cut-in", label, gap, speed, 0, seed)
                run_episode(task, record_to=out / name / "video" / f"{label}.gif")


def build_parser() -> argparse.ArgumentParser:
    """``python -m agents.stress_test``'s options (``transfusor stress-test`` takes the same)."""
    parser = argparse.ArgumentParser(prog="python -m agents.stress_test", description=__doc__.splitlines()[0])
    drivers = ", ".join(DRIVERS)
    parser.add_argument(
        "--policy", required=True, action="append",
        help=f"policy folder, shipped name or reference driver ({drivers}); repeat to compare",
    )  # fmt: skip
    parser.add_argument("--suite", default="cut-in", help=f"{' | '.join(SUITES)} (default cut-in)")
    parser.add_argument(
        "--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per cell and per plain run"
    )
    parser.add_argument("--plain-episodes", type=int, default=None,
                        help="episodes of the plain suite (default: --episodes)")  # fmt: skip
    parser.add_argument("--out", default="stress_test",
                        help="output folder (one sub-folder per policy; a previous stress test there "
                             "is moved aside to OUT.replaced-N)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    parser.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    parser.add_argument("--gaps", type=float, nargs="+", default=list(GAPS), help="grid gaps, m")
    parser.add_argument("--relative-speeds", type=float, nargs="+", default=list(RELATIVE_SPEEDS),
                        help="grid relative speeds (cutter minus ego), m/s")  # fmt: skip
    parser.add_argument("--labels", nargs="+", default=list(CUT_IN_LABELS), help="grid labels")
    parser.add_argument("--video", action="store_true", help="record one cut-in per aggressiveness level")
    parser.add_argument("--engine", default="episode",
                        help=f"cut-in and naturalistic suites' engine: {' | '.join(ENGINES)} "
                             "(default episode)")  # fmt: skip
    parser.add_argument("--backend", default="local", help=f"{' | '.join(BACKENDS)} (default local)")
    parser.add_argument("--address", default=None, help="with --backend ray: the Ray cluster to join")
    _add_naturalistic_options(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true", help="print the JSON document on stdout")
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="accept SB3 .zip policies given to --policy: unpickling runs code from the file, only for "
        "files you trust (or convert once: transfusor convert-policy)",
    )
    return parser


def _add_naturalistic_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--budget",
        type=int,
        default=DEFAULT_BUDGET,
        help=f"episodes per policy of the naturalistic suite (default {DEFAULT_BUDGET})",
    )
    parser.add_argument(
        "--method",
        default="adaptive",
        help=f"the naturalistic suite's estimator: {' | '.join(NATURALISTIC_METHODS)} "
        "(default adaptive: cross-entropy importance sampling)",
    )
    parser.add_argument("--exposure", default=None,
                        help="naturalistic cut-in exposure JSON (default: the shipped one; "
                             "`transfusor exposure --out FILE` writes one)")  # fmt: skip
    parser.add_argument("--export-failures", type=int, default=0,
                        help="naturalistic suite: write each policy's first N failures as OpenSCENARIO "
                             "into OUT/<policy>/openscenario (the export extra; default 0)")  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    options = StressTestOptions(
        suite=args.suite, episodes=args.episodes, out=args.out, seed=args.seed, workers=args.workers,
        gaps=args.gaps, relative_speeds=args.relative_speeds, labels=args.labels, video=args.video,
        progress=not args.no_progress, backend=args.backend, address=args.address,
        plain_episodes=args.plain_episodes, budget=args.budget, method=args.method, exposure=args.exposure,
        export_failures=args.export_failures, engine=args.engine, trust_pickle=args.trust_pickle,
    )  # fmt: skip
    document = stress_test(args.policy, options=options)
    if args.json:
        print(json.dumps(document, indent=2))
        return 0
    for name, policy_doc in document["policies"].items():
        print(markdown_tables(name, policy_doc))
    print("## comparison\n")
    print(comparison_table(document["policies"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.stress_test``: exit 0, or 2 with one line on stderr for a user's error.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    # OSError: a full disk or a folder that became unwritable while the episodes ran.
    user_errors = (ValueError, OSError, ImportError, FolderBusyError)
    return run_command("agents.stress_test", build_parser(), _run, argv, user_errors=user_errors)


if __name__ == "__main__":
    # Run as ``python -m agents.stress_test``, this file is ``__main__``, and the pool would ship
    # its functions from there: Ray pickles ``__main__``'s by value, each with its own copy of
    # the worker's state, so the initializer's state never reached the episodes (KeyError 'envs').
    # Run the importable module's main instead, whose functions every worker imports by name.
    sys.exit(importlib.import_module("transfusor_agents.stress_test").main())
