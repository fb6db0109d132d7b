"""The stress test's reports, read from its JSON document: markdown tables, heat maps, minimum-TTC curves."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from transfusor_agents.stress_options import PLAIN_ENV
from transfusor_agents.stress_results import QUANTILES, SLOW_SPEED
from transfusor_env.envs.cut_in import HIGHWAY_ENV_LABEL, LEVELS, label_level
from transfusor_env.files import atomic_savefig
from transfusor_env.labels import AGGRESSIVENESS, level_colour


def format_interval(p: dict) -> str:
    """A proportion and its interval, two decimals: ``0.25 [0.10, 0.47]``.

    :param p: a dict with ``value``, ``low`` and ``high``
    """
    return f"{p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"


def _shown(show: Callable[[dict], str], row: dict | None) -> str:
    try:
        return show(row) if row else "n/a"
    except (TypeError, KeyError):  # a value that is None or missing (outcomes without it, no floor)
        return "n/a"


def _probability(p: dict) -> str:
    # Two decimals hide a naturalistic probability of 1e-3: two significant digits where the
    # interval lies below 0.1.
    return format_interval(p) if p["high"] >= 0.1 else f"{p['value']:.2g} [{p['low']:.2g}, {p['high']:.2g}]"


def _ttc(value: float | None) -> str:
    return "inf" if value is None or not math.isfinite(value) else f"{value:.2f}"


def _pool_lines(document: dict) -> list[str]:
    """The cut-ins pooled per aggressiveness level and per vehicle type, as a markdown table."""
    pools = [(f"aggressiveness: {k}", v) for k, v in document.get("by_aggressiveness", {}).items()]
    pools += [(f"vehicle type: {k}", v) for k, v in document.get("by_vehicle_type", {}).items()]
    if not pools:
        return []
    lines = [
        "| cut-ins | episodes | crash probability [95% CI] | of them with the cutter "
        "| min TTC q10 / q50 / q90 (s) | peak deceleration mean (m/s^2) | time TTC < 1.5 s (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for title, row in pools:
        ttc = " / ".join(_ttc(row["min_ttc"][q]) for q in QUANTILES)
        lines.append(
            f"| {title} | {row['episodes']} | {format_interval(row['crash_probability'])} "
            f"| {row['crashes_with_cutter']} of {row['crashes']} | {ttc} "
            f"| {row['peak_deceleration']['mean']:.1f} | {row['time_ttc_below_1_5']:.2f} |"
        )
    return [*lines, ""]


def _naturalistic_lines(nat: dict) -> list[str]:
    """The naturalistic estimate (the grid's or the naturalistic suite's) in a line or three."""
    per_km = nat["crashes_per_km"]
    factor = nat["acceleration_factor"]
    p = nat["crash_probability_per_cut_in"]
    lines = [
        f"naturalistic{' (' + nat['method'] + ')' if 'method' in nat else ''}: crash probability per "
        f"cut-in {p['value']:.3g} [{p['low']:.3g}, {p['high']:.3g}]; crashes per km "
        f"{per_km['value']:.4g} [{per_km['low']:.4g}, {per_km['high']:.4g}]; acceleration factor "
        + ("n/a (no crash)" if factor is None else f"{factor:.1f}")
    ]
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
    return [*lines, ""]


def _progress_lines(progress: dict) -> list[str]:
    """Each suite's progress, flagged where below the progress floor."""
    lines = []
    for suite, row in progress.items():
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
    return [*lines, ""] if progress else lines


def markdown_tables(name: str, document: dict) -> str:
    """Pooled rows, the naturalistic estimate and plain traffic of one policy as markdown.

    :param name: the policy's name
    :param document: its JSON document (the stress test's ``policies[name]``)
    """
    lines = [f"## {name}", "", *_pool_lines(document)]
    if "naturalistic" in document:
        lines += _naturalistic_lines(document["naturalistic"])
    lines += _progress_lines(document.get("progress", {}))
    if "plain" in document:
        plain = document["plain"]
        lines.append(
            f"plain traffic ({PLAIN_ENV}): {plain['episodes']} episodes, crash probability "
            f"{format_interval(plain['crash_probability'])}, mean speed {plain['mean_speed']:.1f} m/s"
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
