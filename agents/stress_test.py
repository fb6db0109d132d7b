"""Stress-test an ego policy against each kind of human-like cut-in on TransfusorHighwayFast-v0.

    python -m agents.stress_test --policy ego_dqn_highway --policy ego_dqn_transfusor [--episodes 10] [--json]

Scenarios: plain traffic (no Transfusor-driven vehicles), and one per lane-change class (vehicle
type x direction x aggressiveness) in which Transfusor-driven vehicles next to the ego cut in
with that label only. Per scenario: episodes, crash rate with a 95 % Wilson interval, crashes
per cut-in, mean speed, the distribution of the cut-ins' minimum TTC, mean reward. Beyond the
anchors, the per-label crash rates weighted by the paper's Table 1 label frequencies estimate
the crash rate of a cut-in episode under naturalistic labels, with its interval, and how many
naturalistic episodes would have been needed for an interval of the same width (NADE's
acceleration factor). Episodes run in parallel on all cores; seeds make the run reproducible.
Writes markdown, CSV and JSON tables and a plot of crash rate by label (and optionally a video
of the worst episode) into --out.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, norm

from transfusor_env.envs.label_mix import NATURALISTIC_WEIGHTS
from transfusor_env.labels import AGGRESSIVENESS, LABELS

ENV_ID = "transfusor_env:TransfusorHighwayFast-v0"
PLAIN = "plain"
CUT_IN = {"probability_per_second": 1.0}


def scenario_config(scenario: str) -> dict:
    """The env config of a scenario: 'plain' or a class string such as 'car-left-over'."""
    if scenario == PLAIN:
        return {"transfusor": {"share": 0.0, "truck_share": 0.1}}
    if scenario not in LABELS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {PLAIN}, {', '.join(LABELS)}")
    # Trucks must be on the road for truck cut-ins; only vehicles of the label's type cut in.
    truck_share = 0.5 if scenario.startswith("truck") else 0.1
    return {
        "transfusor": {
            "share": 0.5,
            "truck_share": truck_share,
            "label_mix": {scenario: 1.0},
            "lane_change_rate": 0.0,
            "mobil": False,
            "cut_in": CUT_IN,
        }
    }


@dataclass(frozen=True)
class Task:
    scenario: str
    episode: int
    seed: int


_worker: dict = {}


def _init_worker(policy: str) -> None:
    import torch

    torch.set_num_threads(1)
    _worker["policy"] = policy
    _worker["envs"] = {}
    _worker["model"] = None


def _env(scenario: str, render_mode: str | None = None):
    import gymnasium as gym

    key = (scenario, render_mode)
    if key not in _worker["envs"]:
        _worker["envs"][key] = gym.make(ENV_ID, config=scenario_config(scenario), render_mode=render_mode)
    return _worker["envs"][key]


def run_episode(task: Task, record_to: str | None = None) -> dict:
    """One seeded episode of a scenario with the worker's policy."""
    from agents.policy_io import load_policy, predict

    env = _env(task.scenario, "rgb_array" if record_to else None)
    if record_to:
        from gymnasium.wrappers import RecordVideo

        env = RecordVideo(
            env, record_to, episode_trigger=lambda _: True, name_prefix=f"worst-{task.scenario}"
        )
    if _worker["model"] is None:
        _worker["model"] = load_policy(_worker["policy"], env)
    obs, info = env.reset(seed=task.seed)
    total_reward, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(predict(_worker["model"], obs))
        total_reward += float(reward)
        done = terminated or truncated
    if record_to:
        env.close()
    summary = info["episode_summary"]
    ttcs = [event["min_ttc"] for event in info.get("cut_ins", [])]
    return {
        "scenario": task.scenario,
        "episode": task.episode,
        "seed": task.seed,
        "crashed": bool(summary["crashed"]),
        "cut_ins": int(summary["cut_ins"]),
        "cut_in_crashes": int(summary["cut_in_crashes"]),
        "mean_speed": float(summary["mean_speed"]),
        "reward": total_reward,
        "min_ttc": [float(t) for t in ttcs],
    }


def wilson(successes: int, trials: int) -> tuple[float, float]:
    interval = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return float(interval.low), float(interval.high)


def summarise(scenario: str, episodes: list[dict]) -> dict:
    n = len(episodes)
    crashes = sum(e["crashed"] for e in episodes)
    cut_ins = sum(e["cut_ins"] for e in episodes)
    ttcs = np.array([t for e in episodes for t in e["min_ttc"]])
    finite = ttcs[np.isfinite(ttcs)]
    low, high = wilson(crashes, n)
    return {
        "scenario": scenario,
        "episodes": n,
        "crashes": crashes,
        "crash_rate": crashes / n,
        "crash_rate_ci95": [low, high],
        "cut_ins": cut_ins,
        "crashes_per_cut_in": (sum(e["cut_in_crashes"] for e in episodes) / cut_ins) if cut_ins else None,
        "mean_speed": float(np.mean([e["mean_speed"] for e in episodes])),
        "mean_reward": float(np.mean([e["reward"] for e in episodes])),
        "min_ttc_quantiles": {
            q: (float(np.quantile(finite, float(q))) if finite.size else None) for q in ("0.1", "0.25", "0.5")
        },
        "min_ttc_never_on_collision_course": int(np.sum(~np.isfinite(ttcs))),
    }


def naturalistic_estimate(rows: dict[str, dict]) -> dict:
    """Crash rate of a cut-in episode under the paper's label frequencies, and NADE's acceleration factor."""
    weights = NATURALISTIC_WEIGHTS / NATURALISTIC_WEIGHTS.sum()
    rates = np.array([rows[label]["crash_rate"] for label in LABELS])
    counts = np.array([rows[label]["episodes"] for label in LABELS])
    estimate = float(weights @ rates)
    # Laplace-smoothed per-label variances, so that labels with no crash still carry uncertainty.
    smoothed = (rates * counts + 0.5) / (counts + 1)
    variance = float(np.sum(weights**2 * smoothed * (1 - smoothed) / counts))
    half_width = float(norm.ppf(0.975) * np.sqrt(variance))
    p = min(max(estimate, 0.5 / counts.sum()), 1 - 0.5 / counts.sum())
    naturalistic_episodes = float(norm.ppf(0.975) ** 2 * p * (1 - p) / half_width**2)
    return {
        "crash_rate": estimate,
        "ci95": [max(0.0, estimate - half_width), min(1.0, estimate + half_width)],
        "episodes_used": int(counts.sum()),
        "naturalistic_episodes_for_same_width": round(naturalistic_episodes, 1),
        "acceleration_factor": round(naturalistic_episodes / counts.sum(), 3),
        "weights": "paper Table 1 (real highD) label frequencies",
    }


def by_aggressiveness(episodes: list[dict]) -> dict[str, dict]:
    """Pooled rows per aggressiveness level over all labels of that level."""
    pooled = {level: [e for e in episodes if e["scenario"].endswith(f"-{level}")] for level in AGGRESSIVENESS}
    return {level: summarise(f"cut-in: {level}", rows) for level, rows in pooled.items() if rows}


def markdown_table(rows: list[dict]) -> str:
    lines = [
        "| scenario | episodes | crash rate [95% CI] | crashes / cut-in | mean speed (m/s) "
        "| median min TTC (s) | mean reward |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per_cut = "n/a" if r["crashes_per_cut_in"] is None else f"{r['crashes_per_cut_in']:.3f}"
        ttc = r["min_ttc_quantiles"]["0.5"]
        lines.append(
            f"| {r['scenario']} | {r['episodes']} | {r['crash_rate']:.2f} "
            f"[{r['crash_rate_ci95'][0]:.2f}, {r['crash_rate_ci95'][1]:.2f}] | {per_cut} "
            f"| {r['mean_speed']:.1f} | {'n/a' if ttc is None else f'{ttc:.2f}'} | {r['mean_reward']:.2f} |"
        )
    return "\n".join(lines)


def plot_crash_rates(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["scenario"] for r in rows]
    rates = np.array([r["crash_rate"] for r in rows])
    low = rates - np.array([r["crash_rate_ci95"][0] for r in rows])
    high = np.array([r["crash_rate_ci95"][1] for r in rows]) - rates
    colours = [
        {"less": "tab:green", "normal": "tab:blue", "over": "tab:red"}.get(n.split("-")[-1], "tab:gray")
        for n in names
    ]
    figure, axes = plt.subplots(figsize=(10, 4))
    axes.bar(range(len(rows)), rates, yerr=[low, high], color=colours, capsize=3)
    axes.set_xticks(range(len(rows)), names, rotation=60, ha="right")
    axes.set_ylabel("crash rate per episode (95% Wilson CI)")
    axes.set_ylim(0, 1)
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def stress_test(
    policy: str | Path,
    episodes: int = 10,
    out: str | Path = "stress_test",
    seed: int = 0,
    workers: int | None = None,
    scenarios: list[str] | None = None,
    video: bool = False,
) -> dict:
    """Run every scenario, write the outputs into ``out``, return the JSON document.

    :param policy: a policy folder (agents.policy_io)
    :param episodes: episodes per scenario
    :param out: output folder
    :param seed: base seed; episode k of scenario i uses seed + 1000 * i + k
    :param workers: parallel processes (default: all cores)
    :param scenarios: subset of scenarios (default: plain and the 12 classes)
    :param video: also record the worst episode (lowest reward among crashed ones)
    """
    from agents.policy_io import read_policy_config, resolve_policy

    policy = resolve_policy(policy)
    read_policy_config(policy)  # a missing or foreign policy fails here, before any worker starts
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    scenarios = scenarios or [PLAIN, *LABELS]
    for scenario in scenarios:
        scenario_config(scenario)
    tasks = [Task(s, k, seed + 1000 * i + k) for i, s in enumerate(scenarios) for k in range(episodes)]
    workers = workers or os.cpu_count() or 1
    context = multiprocessing.get_context("forkserver")
    with context.Pool(workers, initializer=_init_worker, initargs=(str(policy),)) as pool:
        results = pool.map(run_episode, tasks, chunksize=max(1, len(tasks) // (4 * workers)))
    rows = {s: summarise(s, [r for r in results if r["scenario"] == s]) for s in scenarios}
    document = {
        "policy": str(policy),
        "env_id": ENV_ID,
        "episodes_per_scenario": episodes,
        "seed": seed,
        "scenarios": rows,
    }
    document["by_aggressiveness"] = by_aggressiveness(results)
    if all(label in rows for label in LABELS):
        document["naturalistic"] = naturalistic_estimate(rows)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table_rows = list(rows.values()) + list(document.get("by_aggressiveness", {}).values())
    (out / "stress_test.json").write_text(json.dumps(document, indent=2))
    (out / "stress_test.md").write_text(markdown_table(table_rows) + "\n")
    with (out / "stress_test.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["scenario", "episodes", "crashes", "crash_rate", "ci95_low", "ci95_high", "cut_ins",
                         "crashes_per_cut_in", "mean_speed", "median_min_ttc", "mean_reward"])  # fmt: skip
        for r in table_rows:
            writer.writerow(
                [r["scenario"], r["episodes"], r["crashes"], r["crash_rate"], *r["crash_rate_ci95"],
                 r["cut_ins"], r["crashes_per_cut_in"], r["mean_speed"], r["min_ttc_quantiles"]["0.5"],
                 r["mean_reward"]]
            )  # fmt: skip
    plot_crash_rates(
        list(rows.values()), out / "crash_rate_by_label.png", f"{Path(policy).name}: crash rate by scenario"
    )
    if video:
        crashed = [r for r in results if r["crashed"]] or results
        worst = min(crashed, key=lambda r: r["reward"])
        _init_worker(str(policy))
        run_episode(Task(worst["scenario"], worst["episode"], worst["seed"]), record_to=str(out / "video"))
        document["worst_episode"] = {k: worst[k] for k in ("scenario", "episode", "seed", "reward")}
        (out / "stress_test.json").write_text(json.dumps(document, indent=2))
    return document


def comparison_table(documents: dict[str, dict]) -> str:
    """Markdown: each policy against plain traffic and less, normal and over cut-ins."""
    names = list(documents)
    lines = [
        "| traffic | "
        + " | ".join(f"{n}: crash rate [95% CI] | {n}: mean speed (m/s)" for n in names)
        + " |",
        "|---|" + "---|---|" * len(names),
    ]
    groups = [("plain", lambda d: d["scenarios"].get(PLAIN))] + [
        (f"cut-in: {level}", lambda d, level=level: d.get("by_aggressiveness", {}).get(level))
        for level in AGGRESSIVENESS
    ]
    for title, pick in groups:
        cells = []
        for name in names:
            row = pick(documents[name])
            if row is None:
                cells += ["n/a", "n/a"]
            else:
                low, high = row["crash_rate_ci95"]
                cells += [f"{row['crash_rate']:.2f} [{low:.2f}, {high:.2f}]", f"{row['mean_speed']:.1f}"]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    naturalistic = [documents[n].get("naturalistic") for n in names]
    if all(naturalistic):
        cells = []
        for nat in naturalistic:
            cells += [f"{nat['crash_rate']:.2f} [{nat['ci95'][0]:.2f}, {nat['ci95'][1]:.2f}]", "-"]
        lines.append("| naturalistic label mix (estimate) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.stress_test", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy",
        required=True,
        action="append",
        help="policy folder or shipped name; repeat to compare policies",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes per scenario")
    parser.add_argument("--out", default="stress_test", help="output folder (one sub-folder per policy)")
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    parser.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    parser.add_argument("--scenarios", nargs="*", default=None, help=f"subset: {PLAIN} and class strings")
    parser.add_argument("--video", action="store_true", help="record the worst episode")
    parser.add_argument("--json", action="store_true", help="print the JSON document(s)")
    args = parser.parse_args(argv)
    documents = {}
    try:
        for policy in args.policy:
            name = Path(policy).name
            out = Path(args.out) / name
            documents[name] = stress_test(
                policy, args.episodes, out, args.seed, args.workers, args.scenarios, args.video
            )
    except (ValueError, FileNotFoundError) as error:
        print(f"agents.stress_test: error: {error}", file=sys.stderr)
        return 2
    comparison = comparison_table(documents)
    (Path(args.out) / "comparison.md").write_text(comparison + "\n")
    if args.json:
        print(json.dumps(documents if len(documents) > 1 else next(iter(documents.values())), indent=2))
        return 0
    for name, document in documents.items():
        print(f"## {name}\n")
        print((Path(args.out) / name / "stress_test.md").read_text())
        if "naturalistic" in document:
            nat = document["naturalistic"]
            print(
                f"naturalistic cut-in crash rate {nat['crash_rate']:.3f} "
                f"[{nat['ci95'][0]:.3f}, {nat['ci95'][1]:.3f}]; "
                f"acceleration factor {nat['acceleration_factor']}\n"
            )
    print("## comparison\n")
    print(comparison)
    return 0


if __name__ == "__main__":
    sys.exit(main())
