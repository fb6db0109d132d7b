"""The cut-in benchmark: ego policies against controlled cut-ins of every label, counted per event.

    python -m agents.stress_test --policy P [--policy Q ...] [--suite cut-in|plain|all|naturalistic]
        [--episodes N] [--plain-episodes M] [--budget B] [--method adaptive|crude] [--exposure FILE]
        [--json] [--out DIR] [--video] [--backend local|ray]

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
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np

from transfusor_agents.reference_drivers import DRIVERS, REFERENCE_DRIVERS, SAFE_DRIVERS
from transfusor_env.envs.cut_in import (
    BENCHMARK_EGO,
    BENCHMARK_GAPS,
    BENCHMARK_RELATIVE_SPEEDS,
    CUT_IN_LABELS,
    CUT_IN_SCENARIO_DEFAULTS,
    HIGHWAY_ENV_LABEL,
    LEVELS,
    TransfusorCutInEnv,
    label_level,
    label_vehicle_type,
    merge_cut_in_scenario,
)
from transfusor_env.evaluation.accelerated import (
    Z95,
    EpisodeRunner,
    Estimate,
    adaptive_importance_sampling,
    crude_monte_carlo,
    final_stage,
    wilson,
)
from transfusor_env.evaluation.accelerated import summary as accelerated_summary
from transfusor_env.evaluation.exposure import DEFAULT_PATH as DEFAULT_EXPOSURE
from transfusor_env.evaluation.exposure import CutInExposure, load_exposure
from transfusor_env.files import (
    FolderBusyError,
    atomic_savefig,
    atomic_write_text,
    move_aside,
    run_folder_lock,
    temporary_path,
)
from transfusor_env.labels import AGGRESSIVENESS, VEHICLE_TYPES, level_colour
from transfusor_env.limits import (
    MAX_LOCAL_WORKERS_PER_CORE,
    MAX_SEED,
    MAX_STRESS_TEST_EPISODES,
    MAX_STRESS_TEST_GRID_VALUES,
    MAX_STRESS_TEST_POLICIES,
    MAX_STRESS_TEST_WORKERS,
)

CUT_IN_ENV = "transfusor_env:TransfusorCutIn-v0"
# highway-fast-v0's scenes, exactly, on the accelerated core (config["transfusor"]["enabled"] False).
PLAIN_ENV = "transfusor_env:TransfusorHighwayFast-v0"
PLAIN_CONFIG: dict = {"transfusor": {"enabled": False}, **BENCHMARK_EGO}
SUITES = ("cut-in", "plain", "all", "naturalistic")
BACKENDS = ("local", "ray")
# What an episode reports of its info["cut_in"], in every engine.
CUT_IN_FIELDS = ("min_ttc", "min_gap", "peak_deceleration", "time_ttc_below_1_5", "collided_with_cutter",
                 "collided_with_other")  # fmt: skip
ENGINES = ("episode", "batched")  # the cut-in suite's: TransfusorCutIn-v0 (the reference), or batched
GAPS, RELATIVE_SPEEDS = BENCHMARK_GAPS, BENCHMARK_RELATIVE_SPEEDS
DEFAULT_EPISODES = 2  # per cell (and per plain run: N episodes)
QUANTILES = ("0.1", "0.5", "0.9")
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
# Progress (issue 22 item 6): every suite reports each policy's mean speed, share of time below
# SLOW_SPEED and distance, and a policy whose mean speed is below PROGRESS_FLOOR of the idm
# driver's in the same suite (of the ego's mean starting speed, idm's desired speed, where idm is
# not in the run) is flagged "not comparable" rather than ranked: standing still is no safety.
SLOW_SPEED = 10.0  # m/s (36 km/h)
PROGRESS_FLOOR = 0.5
DEFAULT_BUDGET = 600  # episodes of the naturalistic suite per policy: about 10 minutes on 2 cores
NATURALISTIC_METHODS = ("adaptive", "crude")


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
    :param record_to: also write the episode as an animated GIF there (a frame per decision)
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
    frames = [env.render()] if record_to else []
    while not done:
        obs, _, terminated, truncated, info = env.step(actor(obs))
        speeds.append(float(ego.speed))
        done = terminated or truncated
        if record_to:
            frames.append(env.render())
    if record_to:
        _write_gif(record_to, frames, 1000.0 / env.unwrapped.config["policy_frequency"])
    return episode_result(
        task, crashed=bool(ego.crashed), start_x=start_x, end_x=float(ego.position[0]),
        start_speed=start_speed, speeds=speeds, cpu_s=time.process_time() - started,
        cut_in=info["cut_in"] if task.suite == "cut-in" else None,
    )  # fmt: skip


def task_scenario(task: Task) -> dict:
    """The ``config["cut_in_scenario"]`` of a cut-in task."""
    scenario = {"label": task.label, "gap": task.gap, "relative_speed": task.relative_speed}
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


def _quantiles(values: Sequence[float]) -> dict:
    # Order statistics (inverted CDF): a quantile that falls on "never on a collision course"
    # stays infinite (null in JSON) rather than becoming an interpolated nan.
    values = np.asarray(values, dtype=np.float64)
    return {q: float(np.quantile(values, float(q), method="inverted_cdf")) for q in QUANTILES}


def summarise(episodes: list[dict]) -> dict:
    """Crash probability, minimum-TTC quantiles and peak deceleration over cut-in episodes."""
    n, crashes = len(episodes), sum(e["crashed"] for e in episodes)
    peak = np.array([e["peak_deceleration"] for e in episodes])
    return {
        "episodes": n,
        "crashes": crashes,
        "crashes_with_cutter": sum(e["collided_with_cutter"] for e in episodes),
        "crash_probability": wilson(crashes, n),
        "min_ttc": _quantiles([e["min_ttc"] for e in episodes]),
        "peak_deceleration": {"mean": float(peak.mean()), "0.9": float(np.quantile(peak, 0.9))},
        "time_ttc_below_1_5": float(np.mean([e["time_ttc_below_1_5"] for e in episodes])),
    }


def summarise_plain(episodes: list[dict]) -> dict:
    crashes = sum(e["crashed"] for e in episodes)
    return {
        "episodes": len(episodes),
        "crashes": crashes,
        "crash_probability": wilson(crashes, len(episodes)),
        "mean_speed": float(np.mean([e["mean_speed"] for e in episodes])),
    }


def load_naturalistic(path: str | Path | None = None) -> dict:
    """The naturalistic cut-in measurement (scripts/measure_naturalistic_cut_ins.py's output)."""
    path = Path(path) if path is not None else Path(str(files("transfusor_env.envs") / NATURALISTIC_FILE))
    if not path.is_file():
        raise FileNotFoundError(
            f"no naturalistic cut-in measurement at {path}: run scripts/measure_naturalistic_cut_ins.py"
        )
    return json.loads(path.read_text())


def _nearest(values: Sequence[float], grid: Sequence[float]) -> np.ndarray:
    grid = np.asarray(grid)
    return grid[np.abs(np.asarray(values, dtype=np.float64)[:, None] - grid[None, :]).argmin(axis=1)]


def naturalistic_estimate(
    cells: list[dict], episodes: list[dict], measurement: dict, gaps: Sequence[float], speeds: Sequence[float]
) -> dict:
    """Crash probability per naturalistic cut-in and per km, by importance sampling of the grid.

    Each measured naturalistic cut-in stands for the grid cell of its label and nearest gap and
    relative speed (those beyond the grid take the edge cell); a cell's weight is its share of
    them. The estimate sum_c w_c p_c has the variance of the benchmark's per-cell proportions
    (smoothed, so that cells without a crash still carry uncertainty) plus that of the weights
    (multinomial over the measured cut-ins). Per km it is multiplied by the measured cut-in rate
    (Poisson). The acceleration factor is the naturalistic distance a crash count would need for
    an interval as wide as the benchmark's own sampling error gives (the weights are measured once
    for every policy), divided by the distance the benchmark drove.
    """
    events = measurement["cut_ins"]
    known = [e for e in events if e["label"] in CUT_IN_LABELS]
    if not known:
        raise ValueError("the naturalistic measurement holds no cut-in with a benchmark label")
    index = {(c["label"], c["gap"], c["relative_speed"]): c for c in cells}
    labels_run = {c["label"] for c in cells}
    covered = [e for e in known if e["label"] in labels_run]
    if len(covered) < len(known):
        missing = sorted({e["label"] for e in known} - labels_run)
        raise ValueError(
            f"the naturalistic estimate needs every label with naturalistic cut-ins; missing {missing}"
        )
    near_gap = _nearest([e["gap"] for e in covered], gaps)
    near_speed = _nearest([e["relative_speed"] for e in covered], speeds)
    counts: dict[tuple, int] = {}
    for event, gap, speed in zip(covered, near_gap, near_speed, strict=True):
        key = (event["label"], float(gap), float(speed))
        counts[key] = counts.get(key, 0) + 1
    total = sum(counts.values())
    w = np.array([counts[k] / total for k in counts])
    x = np.array([index[k]["crashes"] for k in counts], dtype=np.float64)
    n = np.array([index[k]["episodes"] for k in counts], dtype=np.float64)
    p = x / n
    estimate = float(w @ p)
    smoothed = (x + 0.5) / (n + 1.0)
    sampling = float(np.sum(w**2 * smoothed * (1 - smoothed) / n))  # the benchmark's proportions
    weighting = max(float(w @ p**2 - estimate**2), 0.0) / total  # the measured weights
    variance = sampling + weighting
    half = Z95 * math.sqrt(variance)
    km = float(measurement["distance_km"])
    rate, rate_var = len(events) / km, len(events) / km**2  # cut-ins per km, Poisson
    per_km = rate * estimate
    per_km_half = Z95 * math.sqrt(rate**2 * variance + estimate**2 * rate_var)
    benchmark_km = float(sum(e["distance_km"] for e in episodes))
    # A naturalistic crash count over K km gives per_km +- z sqrt(per_km / K): solve for the
    # benchmark's sampling half-width. With no crash at all, the smoothed rate stands in.
    sampling_half = Z95 * rate * math.sqrt(sampling)
    naturalistic_rate = per_km if per_km > 0 else rate * float(w @ smoothed)
    naturalistic_km = Z95**2 * naturalistic_rate / sampling_half**2
    beyond = np.mean(
        [not (min(gaps) <= e["gap"] <= max(gaps) and min(speeds) <= e["relative_speed"] <= max(speeds))
         for e in covered]
    )  # fmt: skip
    return {
        "crash_probability_per_cut_in": {
            "value": estimate, "low": max(0.0, estimate - half), "high": min(1.0, estimate + half)
        },
        "crashes_per_km": {
            "value": per_km, "low": max(0.0, per_km - per_km_half), "high": per_km + per_km_half
        },
        "acceleration_factor": naturalistic_km / benchmark_km,
        "naturalistic_km_for_same_interval": naturalistic_km,
        "benchmark_km": benchmark_km,
        "share_of_variance_from_weights": weighting / variance,
        "cut_ins_per_km": rate,
        "cut_ins_measured": len(events),
        "share_beyond_grid": float(beyond),
        "measurement": measurement.get("command", ""),
    }  # fmt: skip


def policy_document(
    results: list[dict], gaps: Sequence[float], speeds: Sequence[float], labels: Sequence[str],
    naturalistic: dict | None,
) -> dict:  # fmt: skip
    """The JSON document of one policy: cells, pools, naturalistic estimate, plain traffic."""
    document: dict = {}
    cut_in = [r for r in results if r["suite"] == "cut-in"]
    if cut_in:
        cells = []
        for label in labels:
            for gap in gaps:
                for speed in speeds:
                    rows = [
                        r
                        for r in cut_in
                        if (r["label"], r["gap"], r["relative_speed"]) == (label, gap, speed)
                    ]
                    cells.append({"label": label, "gap": gap, "relative_speed": speed, **summarise(rows)})
        document["cells"] = cells
        document["by_aggressiveness"] = {
            level: summarise(rows)
            for level in LEVELS
            if (rows := [r for r in cut_in if label_level(r["label"]) == level])
        }
        document["by_vehicle_type"] = {
            kind: summarise(rows)
            for kind in VEHICLE_TYPES
            if (rows := [r for r in cut_in if r["label"] != HIGHWAY_ENV_LABEL
                         and label_vehicle_type(r["label"]) == kind])
        }  # fmt: skip
        if naturalistic is not None:
            document["naturalistic"] = naturalistic_estimate(cells, cut_in, naturalistic, gaps, speeds)
    plain = [r for r in results if r["suite"] == "plain"]
    if plain:
        document["plain"] = summarise_plain(plain)
    document["progress"] = {
        suite: progress(rows)
        for suite in ("cut-in", "plain")
        if (rows := [r for r in results if r["suite"] == suite])
    }
    return document


def progress(episodes: Sequence[dict], weights: Sequence[float] | None = None) -> dict:
    """Mean speed, share of time below SLOW_SPEED, distance (per episode and in all), start speed.

    :param episodes: run_episode's outcomes
    :param weights: importance weights p/q (the naturalistic suite's final stage): naturalistic
        means, self-normalised; None: plain means
    """
    weights = None if weights is None else np.asarray(weights, dtype=np.float64)

    def mean(key: str) -> float | None:  # None where an outcome lacks the key (a stand-in runner's)
        if not episodes or any(key not in e for e in episodes):
            return None
        return float(np.average([e[key] for e in episodes], weights=weights))

    return {
        "episodes": len(episodes),
        "mean_speed": mean("mean_speed"),
        "share_below_slow_speed": mean("share_below_slow_speed"),
        "slow_speed": SLOW_SPEED,
        "distance_km_per_episode": mean("distance_km"),
        "distance_km": float(sum(e.get("distance_km", 0.0) for e in episodes)),
        "start_speed": mean("start_speed"),
        "weighted": weights is not None,
    }


def apply_progress_floor(documents: dict[str, dict]) -> None:
    """Mark each policy's progress per suite against the floor; ``comparable`` False below it.

    The floor is PROGRESS_FLOOR times the ``idm`` driver's mean speed in the same suite where idm
    runs, else times the policy's own mean starting speed (idm's desired speed, which it holds
    where nothing cuts in). A policy below the floor in any suite is not comparable: its crash
    rate is reported, not ranked (comparison_table says so).
    """
    reference = documents.get("idm", {}).get("progress", {})
    for document in documents.values():
        for suite, row in document.get("progress", {}).items():
            if suite in reference and reference[suite]["mean_speed"] is not None:
                row["floor_speed"] = PROGRESS_FLOOR * reference[suite]["mean_speed"]
                row["floor_from"] = f"{PROGRESS_FLOOR:g} x idm's mean speed"
            elif row["start_speed"] is not None:
                row["floor_speed"] = PROGRESS_FLOOR * row["start_speed"]
                row["floor_from"] = f"{PROGRESS_FLOOR:g} x the mean starting speed"
            else:  # outcomes without speeds: nothing to judge, nothing flagged
                row["floor_speed"], row["floor_from"] = None, "unknown"
            row["comparable"] = (
                row["floor_speed"] is None
                or row["mean_speed"] is None
                or row["mean_speed"] >= row["floor_speed"]
            )
        document["comparable"] = all(row["comparable"] for row in document.get("progress", {}).values())


def pool_runner(pool, policy: str, bar, workers: int) -> EpisodeRunner:
    """The accelerated estimators' episode runner on the stress test's pool (one policy).

    A list of (cut_in_scenario, seed) becomes Tasks run by run_episode, in order; each outcome is
    run_episode's dict (crashed, min_ttc, min_gap, progress...).
    """

    def run(items: Sequence[tuple[dict, int]]) -> list[dict]:
        tasks = enumerate(
            Task(policy, "cut-in", s["label"], s["gap"], s["relative_speed"], k, seed, s["ego_speed"])
            for k, (s, seed) in enumerate(items)
        )
        outcomes: list[dict] = [{}] * len(items)
        for chunk in _chunks(tasks, TASKS_PER_WORKER_PER_CHUNK * workers):
            for index, result in pool.imap(_indexed, chunk):
                outcomes[index] = result
                bar.update()
        return outcomes

    return run


def naturalistic_document(estimate: Estimate, exposure: CutInExposure, exposure_path: str) -> dict:
    """A policy's naturalistic suite: the estimate, its failures, its naturalistic progress."""
    outcomes, weights = final_stage(estimate)
    return {
        "naturalistic": {**accelerated_summary(estimate, exposure), "exposure": exposure_path},
        "progress": {"naturalistic": progress(outcomes, weights)} if outcomes else {},
    }


def _finite(value):
    """JSON has no infinity: a TTC that never came is null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _interval(p: dict) -> str:
    return f"{p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"


def _shown(show: Callable[[dict], str], row: dict | None) -> str:
    try:
        return show(row) if row else "n/a"
    except (TypeError, KeyError):  # a value that is None or missing (outcomes without it, no floor)
        return "n/a"


def _probability(p: dict) -> str:
    # Two decimals hide a naturalistic probability of 1e-3: two significant digits where the
    # interval lies below 0.1.
    return _interval(p) if p["high"] >= 0.1 else f"{p['value']:.2g} [{p['low']:.2g}, {p['high']:.2g}]"


def _ttc(value: float | None) -> str:
    return "inf" if value is None or not math.isfinite(value) else f"{value:.2f}"


def markdown_tables(name: str, document: dict) -> str:
    """Pooled rows, the naturalistic estimate and plain traffic of one policy as markdown."""
    lines = [f"## {name}", ""]
    pools = [(f"aggressiveness: {k}", v) for k, v in document.get("by_aggressiveness", {}).items()]
    pools += [(f"vehicle type: {k}", v) for k, v in document.get("by_vehicle_type", {}).items()]
    if pools:
        lines += [
            "| cut-ins | episodes | crash probability [95% CI] | of them with the cutter "
            "| min TTC q10 / q50 / q90 (s) | peak deceleration mean (m/s^2) | time TTC < 1.5 s (s) |",
            "|---|---|---|---|---|---|---|",
        ]
        for title, row in pools:
            ttc = " / ".join(_ttc(row["min_ttc"][q]) for q in QUANTILES)
            lines.append(
                f"| {title} | {row['episodes']} | {_interval(row['crash_probability'])} "
                f"| {row['crashes_with_cutter']} of {row['crashes']} | {ttc} "
                f"| {row['peak_deceleration']['mean']:.1f} | {row['time_ttc_below_1_5']:.2f} |"
            )
        lines.append("")
    if "naturalistic" in document:
        nat = document["naturalistic"]
        per_km = nat["crashes_per_km"]
        factor = nat["acceleration_factor"]
        p = nat["crash_probability_per_cut_in"]
        lines.append(
            f"naturalistic{' (' + nat['method'] + ')' if 'method' in nat else ''}: crash probability per "
            f"cut-in {p['value']:.3g} [{p['low']:.3g}, {p['high']:.3g}]; crashes per km "
            f"{per_km['value']:.4g} [{per_km['low']:.4g}, {per_km['high']:.4g}]; acceleration factor "
            + ("n/a (no crash)" if factor is None else f"{factor:.1f}")
        )
        if "failures" in nat:
            lines.append(
                f"{nat['episodes']} episodes, effective sample size {nat['effective_sample_size']:.1f}, "
                f"{len(nat['failures'])} distinct failures listed"
            )
            if (nat.get("defensive_share_of_estimate") or 0) > 0.5:
                lines.append(
                    f"caution: {100 * nat['defensive_share_of_estimate']:.0f} % of the estimate comes from "
                    "crashes the fitted proposal hardly reaches: it missed a failure region; raise --budget"
                )
        lines.append("")
    for suite, row in document.get("progress", {}).items():
        if row["mean_speed"] is None or row["share_below_slow_speed"] is None:
            continue
        flag = ""
        if not row.get("comparable", True):
            flag = f"; NOT COMPARABLE: below the progress floor {row['floor_speed']:.1f} m/s"
            flag += f" ({row['floor_from']})"
        lines.append(
            f"progress ({suite}{', naturalistic weights' if row['weighted'] else ''}): mean speed "
            f"{row['mean_speed']:.1f} m/s, {100 * row['share_below_slow_speed']:.0f} % of the time below "
            f"{row['slow_speed']:g} m/s, {row['distance_km_per_episode']:.3f} km per episode{flag}"
        )  # fmt: skip
    if document.get("progress"):
        lines.append("")
    if "plain" in document:
        plain = document["plain"]
        lines.append(
            f"plain traffic ({PLAIN_ENV}): {plain['episodes']} episodes, crash probability "
            f"{_interval(plain['crash_probability'])}, mean speed {plain['mean_speed']:.1f} m/s"
        )
        lines.append("")
    return "\n".join(lines)


def comparison_table(documents: dict[str, dict]) -> str:
    """Markdown: each policy's crash probability per aggressiveness level, naturalistic and plain."""
    names = list(documents)
    rows = [(f"cut-in: {level}", lambda d, level=level: d.get("by_aggressiveness", {}).get(level, {})
             .get("crash_probability")) for level in LEVELS]  # fmt: skip
    rows += [
        ("naturalistic, per cut-in", lambda d: d.get("naturalistic", {}).get("crash_probability_per_cut_in")),
        ("plain traffic", lambda d: d.get("plain", {}).get("crash_probability")),
    ]
    lines = ["| crash probability [95% CI] | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    # A policy below the progress floor is reported, not ranked: its crash rates are marked.
    marks = ["" if documents[n].get("comparable", True) else " (not comparable)" for n in names]
    for title, pick in rows:
        cells = [pick(documents[n]) for n in names]
        if any(cells):
            lines.append(
                f"| {title} | "
                + " | ".join(
                    _probability(c) + mark if c else "n/a" for c, mark in zip(cells, marks, strict=True)
                )
                + " |"
            )
    suites = [suite for suite in ("cut-in", "plain", "naturalistic")
              if any(suite in documents[n].get("progress", {}) for n in names)]  # fmt: skip
    for suite in suites:
        rows_of = [documents[n].get("progress", {}).get(suite) for n in names]
        for title, show in (
            (f"mean speed (m/s), {suite}", lambda r: f"{r['mean_speed']:.1f}"),
            (f"time below {SLOW_SPEED:g} m/s, {suite}",
             lambda r: f"{100 * r['share_below_slow_speed']:.0f} %"),
            (f"distance per episode (km), {suite}", lambda r: f"{r['distance_km_per_episode']:.3f}"),
            (f"progress floor (m/s), {suite}", lambda r: f"{r['floor_speed']:.1f} "
             + ("ok" if r["comparable"] else "**not comparable**")),
        ):  # fmt: skip
            lines.append(f"| {title} | " + " | ".join(_shown(show, r) for r in rows_of) + " |")
    medians = [documents[n].get("by_aggressiveness") for n in names]
    if any(medians):
        for level in LEVELS:
            values = [_ttc(m[level]["min_ttc"]["0.5"]) if m and level in m else "n/a" for m in medians]
            lines.append(f"| median min TTC (s), {level} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def plot_heat_maps(name: str, document: dict, gaps, speeds, path: Path) -> None:
    """Crash probability over gap x relative speed, one panel per aggressiveness level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [level for level in LEVELS if level in document["by_aggressiveness"]]
    figure, axes = plt.subplots(
        1, len(levels), figsize=(3.2 * len(levels) + 1, 3.6), squeeze=False, layout="constrained"
    )
    for axis, level in zip(axes[0], levels, strict=True):
        grid = np.zeros((len(gaps), len(speeds)))
        for i, gap in enumerate(gaps):
            for j, speed in enumerate(speeds):
                rows = [c for c in document["cells"] if label_level(c["label"]) == level
                        and c["gap"] == gap and c["relative_speed"] == speed]  # fmt: skip
                grid[i, j] = sum(c["crashes"] for c in rows) / sum(c["episodes"] for c in rows)
        image = axis.imshow(grid, origin="lower", cmap="Reds", vmin=0, vmax=1, aspect="auto")
        for i in range(len(gaps)):
            for j in range(len(speeds)):
                axis.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=8)
        axis.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
        axis.set_yticks(range(len(gaps)), [f"{g:g}" for g in gaps])
        axis.set_xlabel("relative speed (m/s)")
        axis.set_title(level)
    axes[0][0].set_ylabel("gap at start (m)")
    figure.colorbar(image, ax=axes[0].tolist(), label="crash probability")
    figure.suptitle(f"{name}: crash probability per cut-in")
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


def plot_min_ttc(documents: dict[str, list[dict]], path: Path) -> None:
    """Empirical CDF of the cut-ins' minimum TTC per aggressiveness level, one panel per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {**{level: level_colour(level) for level in AGGRESSIVENESS}, HIGHWAY_ENV_LABEL: "tab:gray"}
    figure, axes = plt.subplots(1, len(documents), figsize=(4 * len(documents), 3.2), squeeze=False)
    for axis, (name, results) in zip(axes[0], documents.items(), strict=True):
        for level in LEVELS:
            ttc = np.sort([min(r["min_ttc"], 1e9) for r in results
                           if r["suite"] == "cut-in" and label_level(r["label"]) == level])  # fmt: skip
            if ttc.size:
                axis.step(
                    ttc,
                    np.arange(1, ttc.size + 1) / ttc.size,
                    where="post",
                    color=colours[level],
                    label=level,
                )
        axis.set_xlim(0, 8)
        axis.set_ylim(0, 1)
        axis.set_xlabel("minimum 2D TTC (s)")
        axis.set_title(name)
    axes[0][0].set_ylabel("share of cut-ins")
    axes[0][0].legend(loc="lower right")
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=100)
    plt.close(figure)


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


def _option(name: str) -> str:
    """A parameter with its command-line option, for messages that serve both: 'seed (--seed)'."""
    flag = "policy" if name == "policies" else name.replace("_", "-")
    return f"{name} (--{flag})"


def _check_count(value: object, name: str, high: int, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{_option(name)} must be an int in {low}..{high}, got {value!r}")
    return value


def _check_workers(workers: int | None, backend: str, address: str | None) -> int:
    """The pool's size: all cores by default; a pool on this machine at most a few per core."""
    cores = os.cpu_count() or 1
    if workers is None:
        return cores
    if backend == "local" or address is None:
        # Each worker holds a policy, an environment and the sampler's bank: hundreds of them on
        # one machine exhaust its memory and gain nothing on its cores.
        high = min(MAX_STRESS_TEST_WORKERS, MAX_LOCAL_WORKERS_PER_CORE * cores)
        if isinstance(workers, int) and not isinstance(workers, bool) and workers > high:
            raise ValueError(
                f"{_option('workers')} must be an int in 1..{high} on this machine "
                f"({MAX_LOCAL_WORKERS_PER_CORE} per core, {cores} cores; a Ray cluster given by --address "
                f"may have up to {MAX_STRESS_TEST_WORKERS}), got {workers!r}"
            )
    return _check_count(workers, "workers", MAX_STRESS_TEST_WORKERS)


def _check_grid(values: Sequence[float], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{_option(what)} must be a list of numbers, got {values!r}") from None
    if not values or len(set(values)) != len(values) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{_option(what)} must be distinct finite numbers, got {list(values)}")
    if len(values) > MAX_STRESS_TEST_GRID_VALUES:
        raise ValueError(
            f"{_option(what)} takes at most {MAX_STRESS_TEST_GRID_VALUES} values, got {len(values)}"
        )
    return values


def _check_labels(labels: Sequence[str]) -> tuple[str, ...]:
    labels = (labels,) if isinstance(labels, str) else tuple(labels)
    unknown = sorted({str(label) for label in labels} - set(CUT_IN_LABELS))
    if unknown or not labels:
        raise ValueError(f"unknown cut-in label(s) {unknown or list(labels)!r} in {_option('labels')}; "
                         f"valid: {', '.join(CUT_IN_LABELS)}")  # fmt: skip
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:  # a repeated label would report its cells twice, each with both copies' episodes
        raise ValueError(f"{_option('labels')} repeats {repeated}; give each label once")
    return labels


def _check_scenario_grid(env_overrides: dict, gaps: Sequence[float], speeds: Sequence[float]) -> None:
    """Every cell of the grid is a scenario TransfusorCutIn-v0 accepts, before any worker starts."""
    if env_overrides:  # bad overrides fail here too
        env = TransfusorCutInEnv(config=env_overrides)
        scenario = env.config["cut_in_scenario"]
        env.close()
    else:
        scenario = CUT_IN_SCENARIO_DEFAULTS
    for key, name, values in (("gap", "gaps", gaps), ("relative_speed", "relative_speeds", speeds)):
        try:  # the environment's own ranges (relative speeds depend on the ego's speed)
            merge_cut_in_scenario(scenario, {key: [min(values), max(values)]})
        except ValueError as error:
            raise ValueError(f"{_option(name)} {list(values)} is out of range: {error}") from None


def policy_names(policies: Sequence[str | Path]) -> dict[str, str]:
    """A distinct name per policy -> the policy (a reference driver's name or a checked folder).

    A folder is named after itself (``--policy .`` after the working folder), and where two
    folders share a name, or one shares a reference driver's, after as many of its parent folders
    as tell them apart: ``a/ego`` and ``b/ego`` (their results then lie in ``OUT/a/ego`` and
    ``OUT/b/ego``). A policy given twice is refused rather than run twice under one name.
    """
    if isinstance(policies, (str, Path)) or not policies:
        raise ValueError(f"{_option('policies')} must name at least one policy, got {policies!r}")
    if len(policies) > MAX_STRESS_TEST_POLICIES:
        raise ValueError(
            f"{_option('policies')} compares at most {MAX_STRESS_TEST_POLICIES} policies, got {len(policies)}"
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
                f"{_option('policies')} names one policy twice: {policy!s}{both}; give each policy once"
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


def _tasks(
    policies: Iterable[str], suite: str, cells: Sequence[tuple], episodes: int, plain_episodes: int, seed: int
) -> Iterator[Task]:
    """Every policy's episodes, generated as the pool takes them (episode k of cell i: seed + 1000 i + k)."""
    for policy in policies:
        if suite in ("cut-in", "all"):
            for i, (label, gap, speed) in enumerate(cells):
                for k in range(episodes):
                    yield Task(policy, "cut-in", label, gap, speed, k, seed + 1000 * i + k)
        if suite in ("plain", "all"):
            for k in range(plain_episodes):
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
    policies: Sequence[str | Path],
    suite: str = "cut-in",
    episodes: int = DEFAULT_EPISODES,
    out: str | Path | None = "stress_test",
    seed: int = 0,
    workers: int | None = None,
    gaps: Sequence[float] = GAPS,
    relative_speeds: Sequence[float] = RELATIVE_SPEEDS,
    labels: Sequence[str] = CUT_IN_LABELS,
    video: bool = False,
    progress: bool = True,
    env_overrides: dict | None = None,
    naturalistic: str | Path | None = None,
    backend: str = "local",
    address: str | None = None,
    plain_episodes: int | None = None,
    budget: int = DEFAULT_BUDGET,
    method: str = "adaptive",
    exposure: str | Path | None = None,
    export_failures: int = 0,
    engine: str = "episode",
) -> dict:
    """Run the benchmark for every policy; write the outputs into ``out``; return the JSON document.

    Every argument is checked, and ``out`` is checked writable and locked, before any episode runs.
    A previous stress test in ``out`` is moved aside whole (to ``OUT.replaced-N``) when the new
    results are written, so that ``out`` holds one run's files.

    :param policies: policy folders, shipped policy names or reference drivers ('idm', 'constant');
        each is named after its folder (see :func:`policy_names`)
    :param suite: 'cut-in', 'plain', 'all' (both) or 'naturalistic' (cut-ins drawn from the
        naturalistic exposure, crash probability per cut-in by crude or adaptive Monte Carlo)
    :param episodes: episodes per cell (cut-in), and of the plain suite unless plain_episodes says
    :param out: output folder (one sub-folder per policy); None writes nothing
    :param seed: base seed; episode k of cell i has seed + 1000 i + k, whatever the policy
    :param workers: parallel processes (default: all cores)
    :param gaps: bumper gaps of the grid, m
    :param relative_speeds: cutter-minus-ego speeds of the grid, m/s
    :param labels: cut-in labels of the grid (class strings and 'highway-env')
    :param video: record one cut-in per aggressiveness level per policy into out/<policy>/video
    :param progress: show a progress bar over the episodes on stderr
    :param env_overrides: config for TransfusorCutIn-v0 on top of its defaults (e.g. the simulation frequency)
    :param naturalistic: the naturalistic measurement JSON (default: the one shipped in the package);
        used when the grid holds every label
    :param backend: 'local' (a process pool) or 'ray' (Ray actors, on a cluster too)
    :param address: with backend 'ray', the cluster to join ('auto', 'ray://head:10001'); None starts
        a local Ray with ``workers`` CPUs
    :param plain_episodes: episodes of the plain suite (default: ``episodes``)
    :param budget: the naturalistic suite's episodes per policy (adaptive: about, every stage counted)
    :param method: the naturalistic suite's estimator, 'adaptive' (cross-entropy importance
        sampling) or 'crude' (crude Monte Carlo); transfusor_env/evaluation/accelerated.py
    :param exposure: the naturalistic cut-in exposure JSON of the naturalistic suite (default: the
        shipped one, transfusor_env/envs/cut_in_exposure.json)
    :param export_failures: the naturalistic suite writes each policy's first this many failures as
        OpenSCENARIO (transfusor_env/export/openscenario.py) into out/<policy>/openscenario, their
        ``openscenario`` the .xosc's path relative to ``out``; 0: none (``openscenario`` null)
    :param engine: the cut-in suite's engine: 'episode' (TransfusorCutIn-v0, the reference) or
        'batched' (agents/batched_stress.py: the same episodes, many at once per worker)
    :raises ValueError: for a bad argument or output folder
    :raises FolderBusyError: when another stress test or training writes ``out``
    """
    from tqdm import tqdm

    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid: {', '.join(SUITES)}")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; valid: {', '.join(ENGINES)}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"address {address!r} needs backend 'ray', got backend {backend!r}")
    plain_episodes = episodes if plain_episodes is None else plain_episodes
    for name, count in (("episodes", episodes), ("plain_episodes", plain_episodes)):
        _check_count(count, name, MAX_STRESS_TEST_EPISODES)
    _check_count(seed, "seed", MAX_SEED, low=0)
    if method not in NATURALISTIC_METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(NATURALISTIC_METHODS)}")
    _check_count(budget, "budget", MAX_STRESS_TEST_EPISODES, low=20 if method == "adaptive" else 1)
    workers = _check_workers(workers, backend, address)
    resolved = policy_names(policies)
    gaps, relative_speeds = _check_grid(gaps, "gaps"), _check_grid(relative_speeds, "relative_speeds")
    labels = _check_labels(labels)
    env_overrides = dict(env_overrides or {})
    _check_scenario_grid(env_overrides, gaps, relative_speeds)
    cells = [(label, gap, speed) for label in labels for gap in gaps for speed in relative_speeds]
    grid, plain = suite in ("cut-in", "all"), suite in ("plain", "all")
    per_policy = len(cells) * episodes * grid + plain_episodes * plain + budget * (suite == "naturalistic")
    total = len(resolved) * per_policy
    if total > MAX_STRESS_TEST_EPISODES:
        raise ValueError(
            f"the stress test would run {total} episodes ({len(resolved)} policies x {per_policy}); at most "
            f"{MAX_STRESS_TEST_EPISODES}: lower --episodes, --plain-episodes, the grid or the policies"
        )
    # The naturalistic estimate weighs every label: a grid over a subset of labels has none.
    full_grid = set(labels) == set(CUT_IN_LABELS)
    measurement = load_naturalistic(naturalistic) if suite in ("cut-in", "all") and full_grid else None
    natural = None
    if suite == "naturalistic":
        exposure_path = str(exposure if exposure is not None else DEFAULT_EXPOSURE)
        try:
            natural = load_exposure(exposure_path)
        except FileNotFoundError:
            raise ValueError(
                f"no naturalistic cut-in exposure at {exposure_path}: write one with `transfusor exposure "
                "--out FILE` and pass it (--exposure FILE)"
            ) from None
    _check_count(export_failures, "export_failures", MAX_STRESS_TEST_EPISODES, low=0)
    if export_failures and out is None:
        raise ValueError("export_failures (--export-failures) writes into --out: give one")
    if export_failures:
        from transfusor_env.export.openscenario import _xosc

        _xosc()  # the optional extra is missing: say so before any episode runs
    if out is not None:
        out = Path(os.path.abspath(out))
        if not out.name:  # the run folder's lock lies beside it, in its parent
            raise ValueError(f"--out {out} is the root folder; give a folder inside it")
        _check_out(out, resolved)  # before the lock, which creates out's parent
    with run_folder_lock(out) if out is not None else contextlib.nullcontext():
        previous = out is not None and _check_out(out, resolved)  # again: another run may have written it
        started = time.perf_counter()
        if suite == "naturalistic":
            document = _naturalistic_suite(
                resolved, natural, exposure_path, budget, method, seed, workers, backend, env_overrides,
                address, progress,
            )  # fmt: skip
            if out is not None and previous:  # the exports go into the new run's folder
                print(f"agents.stress_test: the previous stress test in {out} is now {move_aside(out)}",
                      file=sys.stderr)  # fmt: skip
                previous = False
            if export_failures:
                _export_failures(out, document, resolved, export_failures, env_overrides)
            document["timing"]["wall_s"] = round(time.perf_counter() - started, 1)
            document = _finite(document)
            _write_results(out, document, {}, resolved, False, seed, previous)
            return document
        results: list[dict] = [{}] * total
        tasks = enumerate(_tasks(resolved.values(), suite, cells, episodes, plain_episodes, seed))
        with _pool(backend, workers, env_overrides, address) as pool, tqdm(
            total=total, desc="stress test episodes", file=sys.stderr, disable=not progress, unit="ep"
        ) as bar:  # fmt: skip
            for chunk in _chunks(tasks, _chunk_length(engine) * workers):
                for index, result in _run_chunk(pool, chunk, engine, workers):
                    results[index] = result
                    bar.update()
        by_policy = {name: [r for r in results if r["policy"] == folder] for name, folder in resolved.items()}
        document = {
            "suite": suite,
            "grid": {
                "gaps": list(gaps), "relative_speeds": list(relative_speeds), "labels": list(labels),
                "episodes_per_cell": episodes, "plain_episodes": plain_episodes, "seed": seed,
                "env_overrides": env_overrides,
            },
            "action_space": {"cut-in": {**benchmark_action_space(), **{k: env_overrides[k] for k in (
                "simulation_frequency", "policy_frequency") if k in env_overrides}},
                "plain": benchmark_action_space()},
            "policies": {
                name: policy_document(rows, gaps, relative_speeds, labels, measurement)
                for name, rows in by_policy.items()
            },
            # CPU seconds the episodes took, to size runs on a machine that others share.
            "timing": {"workers": workers, "engine": engine,
                       "wall_s": round(time.perf_counter() - started, 1),
                       "episode_cpu_s": round(sum(r["cpu_s"] for r in results), 1)},
        }  # fmt: skip
        apply_progress_floor(document["policies"])
        document = _finite(document)
        _write_results(out, document, by_policy, resolved, video, seed, previous)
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
    resolved: dict[str, str], exposure: CutInExposure, exposure_path: str, budget: int, method: str,
    seed: int, workers: int, backend: str, env_overrides: dict, address: str | None, show_progress: bool,
) -> dict:  # fmt: skip
    """Each policy's crash probability per naturalistic cut-in (accelerated.py), on the pool.

    Policies run one after another (CE's stages are sequential), each stage's episodes in parallel;
    every policy starts from the same seed, so crude Monte Carlo gives each the same cut-ins.
    """
    from tqdm import tqdm

    estimator = adaptive_importance_sampling if method == "adaptive" else crude_monte_carlo
    documents = {}
    cpu_s = 0.0
    with _pool(backend, workers, env_overrides, address) as pool, tqdm(
        total=len(resolved) * budget, desc=f"naturalistic episodes ({method})", file=sys.stderr,
        disable=not show_progress, unit="ep",
    ) as bar:  # fmt: skip
        for name, policy in resolved.items():
            estimate = estimator(exposure, pool_runner(pool, policy, bar, workers), budget, seed)
            documents[name] = naturalistic_document(estimate, exposure, exposure_path)
            cpu_s += sum(r["outcome"]["cpu_s"] for r in estimate.records)
    apply_progress_floor(documents)
    return {
        "suite": "naturalistic",
        "naturalistic": {
            "method": method, "budget": budget, "seed": seed, "exposure": exposure_path,
            "exposure_source": exposure.source, "cut_ins_per_km": exposure.cut_ins_per_km,
            "env_overrides": env_overrides,
        },
        "action_space": {"cut-in": benchmark_action_space()},
        "policies": documents,
        "timing": {"workers": workers, "episode_cpu_s": round(cpu_s, 1)},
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


def main(argv: list[str] | None = None) -> int:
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
                        help=f"cut-in suite's engine: {' | '.join(ENGINES)} (default episode)")  # fmt: skip
    parser.add_argument("--backend", default="local", help=f"{' | '.join(BACKENDS)} (default local)")
    parser.add_argument("--address", default=None, help="with --backend ray: the Ray cluster to join")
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
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true", help="print the JSON document on stdout")
    args = parser.parse_args(argv)
    try:
        document = stress_test(
            args.policy, args.suite, args.episodes, args.out, args.seed, args.workers, args.gaps,
            args.relative_speeds, args.labels, args.video, not args.no_progress, backend=args.backend,
            address=args.address, plain_episodes=args.plain_episodes, budget=args.budget,
            method=args.method, exposure=args.exposure, export_failures=args.export_failures,
            engine=args.engine,
        )  # fmt: skip
    except (ValueError, OSError, ImportError, FolderBusyError) as error:
        # OSError: a full disk or a folder that became unwritable while the episodes ran.
        print(f"agents.stress_test: error: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(document, indent=2))
        return 0
    for name, policy_doc in document["policies"].items():
        print(markdown_tables(name, policy_doc))
    print("## comparison\n")
    print(comparison_table(document["policies"]))
    return 0


if __name__ == "__main__":
    # Run as ``python -m agents.stress_test``, this file is ``__main__``, and the pool would ship
    # its functions from there: Ray pickles ``__main__``'s by value, each with its own copy of
    # the worker's state, so the initializer's state never reached the episodes (KeyError 'envs').
    # Run the importable module's main instead, whose functions every worker imports by name.
    sys.exit(importlib.import_module("transfusor_agents.stress_test").main())
