"""The cut-in benchmark: ego policies against controlled cut-ins of every label, counted per event.

    python -m agents.stress_test --policy P [--policy Q ...] [--suite cut-in|plain|all]
        [--episodes N] [--plain-episodes M] [--json] [--out DIR] [--video] [--backend local|ray]

``cut-in`` (the default) runs TransfusorCutIn-v0 over a grid of bumper gaps x relative speeds
(cutter minus ego, at the start of the cutter's lateral movement) x the 12 labels and
``highway-env`` (highway-env's own lane-change controller), N episodes per cell, each episode
exactly one cut-in. Per cell: crash probability with a 95 % Wilson interval, minimum-TTC
quantiles, peak deceleration; pooled per aggressiveness level and per vehicle type; a naturalistic
estimate that weights the cells by how often each kind of cut-in happens in TransfusorHighway-v0's
default traffic (importance sampling), per cut-in and per driven kilometre, with NADE's
acceleration factor. ``plain`` runs highway-fast-v0's traffic (its scenes, on the accelerated
core), N episodes, with the benchmark's action space and frequencies: crash probability and mean
speed.

A policy is a policy folder, a shipped policy name, or a reference driver (``idm``, ``constant``).
Every policy meets the same episodes: episode k of cell i has seed + 1000 i + k. Episodes run in
parallel (a process pool, one per core; Ray actors with --backend ray) with a progress bar on
stderr. Writes per policy a JSON document, a markdown table, a heat map of crash probability over
gap x relative speed per aggressiveness level and a plot of minimum TTC, and a comparison table,
into --out.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, norm

from agents.reference_drivers import REFERENCE_DRIVERS
from transfusor_env.envs.cut_in import (
    BENCHMARK_EGO,
    BENCHMARK_GAPS,
    BENCHMARK_RELATIVE_SPEEDS,
    CUT_IN_LABELS,
    HIGHWAY_ENV_LABEL,
    LEVELS,
    TransfusorCutInEnv,
    label_level,
    label_vehicle_type,
)
from transfusor_env.files import atomic_savefig, atomic_write_text
from transfusor_env.labels import AGGRESSIVENESS, VEHICLE_TYPES, level_colour

CUT_IN_ENV = "transfusor_env:TransfusorCutIn-v0"
# highway-fast-v0's scenes, exactly, on the accelerated core (config["transfusor"]["enabled"] False).
PLAIN_ENV = "transfusor_env:TransfusorHighwayFast-v0"
PLAIN_CONFIG: dict = {"transfusor": {"enabled": False}, **BENCHMARK_EGO}
SUITES = ("cut-in", "plain", "all")
BACKENDS = ("local", "ray")
ENGINES = ("episode", "batched")  # the cut-in suite's: TransfusorCutIn-v0 (the reference), or batched
GAPS, RELATIVE_SPEEDS = BENCHMARK_GAPS, BENCHMARK_RELATIVE_SPEEDS
DEFAULT_EPISODES = 2  # per cell (and per plain run: N episodes)
QUANTILES = ("0.1", "0.5", "0.9")
NATURALISTIC_FILE = (
    "naturalistic_cut_ins.json"  # in transfusor_env/envs, by scripts/measure_naturalistic_cut_ins.py
)
PLAIN_SEED_OFFSET = 1_000_000
Z95 = float(norm.ppf(0.975))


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
    from agents.policy_io import load_policy, predict
    from agents.reference_drivers import reference_driver

    if policy in REFERENCE_DRIVERS:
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
    options = None
    if task.suite == "cut-in":
        scenario = {"label": task.label, "gap": task.gap, "relative_speed": task.relative_speed}
        options = {"config": {"cut_in_scenario": scenario}}
    obs, info = env.reset(seed=task.seed, options=options)
    ego = env.unwrapped.vehicle
    start_x, speeds, done = float(ego.position[0]), [], False
    frames = [env.render()] if record_to else []
    while not done:
        obs, _, terminated, truncated, info = env.step(actor(obs))
        speeds.append(float(ego.speed))
        done = terminated or truncated
        if record_to:
            frames.append(env.render())
    if record_to:
        _write_gif(record_to, frames, 1000.0 / env.unwrapped.config["policy_frequency"])
    result = {
        **asdict(task),
        "crashed": bool(ego.crashed),
        "distance_km": (float(ego.position[0]) - start_x) / 1000.0,
        "mean_speed": float(np.mean(speeds)),
        "cpu_s": time.process_time() - started,
    }
    if task.suite == "cut-in":
        event = info["cut_in"]
        result.update(
            {key: event[key] for key in ("min_ttc", "min_gap", "peak_deceleration", "time_ttc_below_1_5",
                                         "collided_with_cutter", "collided_with_other")}
        )  # fmt: skip
    return result


def _write_gif(path: Path, frames: list[np.ndarray], milliseconds: float) -> None:
    # Pillow writes GIFs without a video codec (RecordVideo needs moviepy and ffmpeg).
    from PIL import Image

    from transfusor_env.files import atomic_write

    images = [Image.fromarray(frame) for frame in frames]
    atomic_write(path, lambda temporary: images[0].save(
        temporary, format="GIF", save_all=True, append_images=images[1:], duration=milliseconds, loop=0
    ))  # fmt: skip


def wilson(successes: int, trials: int) -> dict:
    """A proportion with its 95 % Wilson interval."""
    interval = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return {"value": successes / trials, "low": float(interval.low), "high": float(interval.high)}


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
    return document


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
        lines.append(
            f"naturalistic: crash probability per cut-in {_interval(nat['crash_probability_per_cut_in'])}; "
            f"crashes per km {per_km['value']:.4f} [{per_km['low']:.4f}, {per_km['high']:.4f}]; "
            f"acceleration factor {nat['acceleration_factor']:.1f}"
        )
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
    for title, pick in rows:
        cells = [pick(documents[n]) for n in names]
        if any(cells):
            lines.append(f"| {title} | " + " | ".join(_interval(c) if c else "n/a" for c in cells) + " |")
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
    from agents.policy_io import read_policy_config, resolve_policy

    if str(policy) in REFERENCE_DRIVERS:
        return str(policy)
    try:
        folder = resolve_policy(policy)
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{error}, nor a reference driver ({', '.join(REFERENCE_DRIVERS)})") from None
    read_policy_config(folder)  # a missing or foreign policy fails here, before any worker starts
    return str(folder)


def _check_grid(values: Sequence[float], what: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in values)
    if not values or len(set(values)) != len(values) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be distinct finite numbers, got {list(values)}")
    return values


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
    engine: str = "episode",
) -> dict:
    """Run the benchmark for every policy; write the outputs into ``out``; return the JSON document.

    :param policies: policy folders, shipped policy names or reference drivers ('idm', 'constant')
    :param suite: 'cut-in', 'plain' or 'all'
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
    :param engine: the cut-in suite's engine: 'episode' (TransfusorCutIn-v0, the reference) or
        'batched' (agents/batched_stress.py: the same episodes, many at once per worker)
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
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"{name} must be an int >= 1, got {count!r}")
    if not policies:
        raise ValueError("no policy given")
    resolved = {
        str(p) if str(p) in REFERENCE_DRIVERS else Path(str(p)).name: resolve_policy_name(p) for p in policies
    }
    gaps, relative_speeds = _check_grid(gaps, "gaps"), _check_grid(relative_speeds, "relative_speeds")
    unknown = sorted(set(labels) - set(CUT_IN_LABELS))
    if unknown or not labels:
        raise ValueError(f"unknown cut-in label(s) {unknown or labels!r}; valid: {', '.join(CUT_IN_LABELS)}")
    env_overrides = dict(env_overrides or {})
    if env_overrides:  # bad overrides fail here, before any worker starts
        TransfusorCutInEnv(config=env_overrides).close()
    # The naturalistic estimate weighs every label: a grid over a subset of labels has none.
    full_grid = set(labels) == set(CUT_IN_LABELS)
    measurement = load_naturalistic(naturalistic) if suite != "plain" and full_grid else None
    cells = [(label, gap, speed) for label in labels for gap in gaps for speed in relative_speeds]
    tasks = []
    for policy in resolved.values():
        if suite in ("cut-in", "all"):
            tasks += [Task(policy, "cut-in", label, gap, speed, k, seed + 1000 * i + k)
                      for i, (label, gap, speed) in enumerate(cells) for k in range(episodes)]  # fmt: skip
        if suite in ("plain", "all"):
            tasks += [
                Task(policy, "plain", None, None, None, k, seed + PLAIN_SEED_OFFSET + k)
                for k in range(plain_episodes)
            ]
    workers = workers or os.cpu_count() or 1
    started = time.perf_counter()
    results: list[dict] = [{}] * len(tasks)
    with _pool(backend, workers, env_overrides, address) as pool, tqdm(
        total=len(tasks), desc="stress test episodes", file=sys.stderr, disable=not progress, unit="ep"
    ) as bar:  # fmt: skip
        batched = [(i, t) for i, t in enumerate(tasks) if engine == "batched" and t.suite == "cut-in"]
        single = [(i, t) for i, t in enumerate(tasks) if not (engine == "batched" and t.suite == "cut-in")]
        for index, result in pool.imap(_indexed, single):
            results[index] = result
            bar.update()
        if batched:
            from agents.batched_stress import chunks

            for chunk in pool.imap(_indexed_chunk, chunks(batched, workers)):
                for index, result in chunk:
                    results[index] = result
                bar.update(len(chunk))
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
        "timing": {"workers": workers, "engine": engine, "wall_s": round(time.perf_counter() - started, 1),
                   "episode_cpu_s": round(sum(r["cpu_s"] for r in results), 1)},
    }  # fmt: skip
    document = _finite(document)
    if out is not None:
        _write_outputs(Path(out), document, by_policy, resolved, video, seed)
    return document


def _pool(backend: str, workers: int, env_overrides: dict, address: str | None):
    """A pool whose ``imap`` runs episodes: processes on this machine, or Ray actors."""
    if backend == "ray":
        from agents.ray_pool import RayPool

        return RayPool(workers, _init_worker, (env_overrides,), address=address)
    context = multiprocessing.get_context("forkserver")
    return context.Pool(workers, initializer=_init_worker, initargs=(env_overrides,))


def _indexed(item: tuple[int, Task]) -> tuple[int, dict]:
    index, task = item
    return index, run_episode(task)


def _indexed_chunk(chunk: list[tuple[int, Task]]) -> list[tuple[int, dict]]:
    from agents.batched_stress import run_chunk

    return run_chunk(chunk, _worker["overrides"])


def _write_outputs(
    out: Path, document: dict, by_policy: dict, resolved: dict, video: bool, seed: int
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    grid = document["grid"]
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
    drivers = ", ".join(REFERENCE_DRIVERS)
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
    parser.add_argument("--out", default="stress_test", help="output folder (one sub-folder per policy)")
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
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--json", action="store_true", help="print the JSON document on stdout")
    args = parser.parse_args(argv)
    try:
        document = stress_test(
            args.policy, args.suite, args.episodes, args.out, args.seed, args.workers, args.gaps,
            args.relative_speeds, args.labels, args.video, not args.no_progress, backend=args.backend,
            address=args.address, plain_episodes=args.plain_episodes, engine=args.engine,
        )  # fmt: skip
    except (ValueError, FileNotFoundError, ImportError) as error:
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
    sys.exit(main())
