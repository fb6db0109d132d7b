"""Learning curves and benchmark results of the ego pairs trained by ``agents.train_egos``.

    python -m agents.ego_report --runs runs/egos --stress-test DIR/stress_test.json [--stress-test ...] \
        [--out docs] [--json]

Reads each run's ``training_episodes.csv``, ``evaluations.csv`` and ``policy.json`` and the
benchmark's JSON document (``agents.stress_test --suite all`` over the runs and the reference
drivers, on seeds no run trained on); draws the learning curves (reward, crash rate and mean speed
against steps, training episodes binned per ``--bin`` steps) into ``OUT/ego_learning_curves.png``,
and prints markdown: the benchmark per policy, mean and spread over seeds per setup, wall time per
run, and each of the targets (plain-traffic safety and speed of the highway-trained policy; per
seed pair, the Transfusor-trained policy's crash probability under ``over`` cut-ins at most half
the highway-trained one's with disjoint 95 % intervals, and no worse in plain traffic) as met or
missed.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from transfusor_agents.command_line import UsageError, run_command
from transfusor_agents.stress_report import format_interval
from transfusor_env.evaluation.results import Target
from transfusor_env.files import atomic_savefig
from transfusor_env.limits import MAX_REPORT_BIN_STEPS

RUN_NAME = re.compile(r"^(?P<setup>[a-z]+)_seed(?P<seed>\d+)$")
LEVELS_SHOWN = ("over", "normal", "less", "highway-env")
SETUP_COLOURS = {"highway": "tab:blue", "transfusor": "tab:red"}
PLAIN_CRASH_TARGET = 0.05  # the highway-trained policy's crash probability in plain traffic, at most
OVER_RATIO_TARGET = 0.5  # Transfusor-trained over highway-trained crash probability under over cut-ins
SPEED_TOLERANCE = 0.10  # the Transfusor-trained policy's plain mean speed within 10 % of the other's


@dataclass(frozen=True)
class Run:
    """One training run: its setup, seed and folder."""

    setup: str
    seed: int
    folder: Path

    @property
    def name(self) -> str:
        return self.folder.name


def find_runs(runs: Path) -> list[Run]:
    """The run folders under ``runs`` named ``{setup}_seed{k}`` that hold a policy."""
    if not runs.is_dir():
        raise FileNotFoundError(f"--runs {runs} is not a folder of agents.train_egos runs")
    found = []
    for folder in sorted(runs.iterdir()):
        match = RUN_NAME.match(folder.name)
        if match and (folder / "policy.json").is_file():
            found.append(Run(match["setup"], int(match["seed"]), folder))
    if not found:
        raise FileNotFoundError(f"{runs} holds no finished run folder named SETUP_seedK")
    return found


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    columns: dict[str, list[float]] = {key: [] for key in (rows[0] if rows else ())}
    for number, row in enumerate(rows, 2):  # line 1 is the header
        for key in columns:
            try:
                columns[key].append(float(row[key]))
            except (TypeError, ValueError):
                raise ValueError(f"line {number}, column {key!r}: not a number: {row[key]!r}") from None
    return {key: np.array(values) for key, values in columns.items()}


def binned_curve(episodes: dict[str, np.ndarray], width: int) -> dict[str, np.ndarray]:
    """Per bin of ``width`` steps: mean reward, crash fraction and mean speed of the episodes ending in it."""
    missing = sorted({"timesteps", "reward", "crashed", "mean_speed"} - set(episodes))
    if missing:
        raise ValueError(f"the training episodes lack the column(s) {missing}")
    bins = (episodes["timesteps"] // width).astype(int)
    kept = np.unique(bins)
    curve = {"timesteps": (kept + 1) * width}
    for key in ("reward", "crashed", "mean_speed"):
        curve[key] = np.array([episodes[key][bins == b].mean() for b in kept])
    return curve


def plot_learning_curves(runs: list[Run], path: Path, width: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    styles = ("-", "--", ":", "-.")
    for run in runs:
        episodes = run.folder / "training_episodes.csv"
        try:
            curve = binned_curve(_read_csv(episodes), width)
        except ValueError as error:
            raise ValueError(f"{episodes}: {error}") from None
        for axis, key in zip(axes, ("reward", "crashed", "mean_speed"), strict=True):
            axis.plot(curve["timesteps"], curve[key], styles[run.seed % len(styles)],
                      color=SETUP_COLOURS.get(run.setup, "black"), label=run.name)  # fmt: skip
    for axis, title in zip(axes, ("episode reward", "crash rate", "mean speed (m/s)"), strict=True):
        axis.set_title(f"training episodes: {title}, per {width:,} steps")
        axis.set_xlabel("environment steps")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    atomic_savefig(figure, path, dpi=110)
    plt.close(figure)


def _policy_row(name: str, document: dict) -> list[str]:
    levels = document.get("by_aggressiveness", {})
    cells = [format_interval(levels[level]["crash_probability"]) if level in levels else "-"
             for level in LEVELS_SHOWN]  # fmt: skip
    plain = document.get("plain")
    if plain:
        cells += [format_interval(plain["crash_probability"]), f"{plain['mean_speed']:.1f}"]
    else:
        cells += ["-", "-"]
    naturalistic = document.get("naturalistic")
    cells.append(format_interval(naturalistic["crash_probability_per_cut_in"]) if naturalistic else "-")
    return [name, *cells]


def benchmark_table(policies: dict) -> str:
    header = ["policy", *(f"{level}: crash p" for level in LEVELS_SHOWN), "plain: crash p", "plain: speed",
              "naturalistic: crash p per cut-in"]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_policy_row(name, document)) + " |" for name, document in policies.items()]
    return "\n".join(lines)


def _level(document: dict, level: str) -> float | None:
    row = document.get("by_aggressiveness", {}).get(level)
    return None if row is None else row["crash_probability"]["value"]


def _spread(values: list[float | None]) -> str:
    # A level (or the plain suite) some seed's grid left out has no spread: "-", as in benchmark_table.
    if any(value is None for value in values):
        return "-"
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1) if len(values) > 1 else 0.0:.2f}"


def spread_table(runs: list[Run], policies: dict) -> str:
    """Mean and standard deviation over seeds, per setup."""
    header = [
        "setup (seeds)",
        *(f"{level}: crash p" for level in LEVELS_SHOWN),
        "plain: crash p",
        "plain: speed",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for setup in sorted({run.setup for run in runs}):
        documents = [policies[run.name] for run in runs if run.setup == setup and run.name in policies]
        if not documents:
            continue
        columns = [[_level(d, level) for d in documents] for level in LEVELS_SHOWN]
        plain = [d.get("plain") for d in documents]
        columns.append([None if p is None else p["crash_probability"]["value"] for p in plain])
        columns.append([None if p is None else p["mean_speed"] for p in plain])
        cells = [_spread(c) for c in columns]
        lines.append(f"| {setup} ({len(documents)}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def training_table(runs: list[Run]) -> str:
    lines = [
        "| run | steps | wall time (min) | last greedy evaluation: reward, crash rate, speed |",
        "|---|---|---|---|",
    ]
    for run in runs:
        training = json.loads((run.folder / "policy.json").read_text())["training"]
        evaluations = _read_csv(run.folder / "evaluations.csv")
        last = (f"{evaluations['mean_reward'][-1]:.1f}, {evaluations['crash_rate'][-1]:.2f}, "
                f"{evaluations['mean_speed'][-1]:.1f}") if evaluations else "-"  # fmt: skip
        lines.append(
            f"| {run.name} | {training['timesteps']:,} | {training['wall_time_s'] / 60:.1f} | {last} |"
        )
    return "\n".join(lines)


def check_targets(runs: list[Run], policies: dict, reference: str = "idm") -> list[Target]:
    """The targets, per highway-trained run and per seed pair."""
    targets = []
    reference_speed = policies[reference]["plain"]["mean_speed"] if reference in policies else None
    by_key = {(run.setup, run.seed): policies.get(run.name) for run in runs}
    for (setup, seed), document in sorted(by_key.items()):
        if setup != "highway" or document is None:
            continue
        plain = document["plain"]
        crash = plain["crash_probability"]["value"]
        fast_enough = reference_speed is None or plain["mean_speed"] >= reference_speed
        targets.append(Target(
            f"highway seed {seed}: plain crash p <= {PLAIN_CRASH_TARGET:.2f}, speed >= {reference}'s",
            f"{format_interval(plain['crash_probability'])}, {plain['mean_speed']:.1f} m/s against "
            f"{reference_speed if reference_speed is None else round(reference_speed, 1)}",
            crash <= PLAIN_CRASH_TARGET and fast_enough,
        ))  # fmt: skip
        other = by_key.get(("transfusor", seed))
        if other is None:
            continue
        ours, theirs = other["by_aggressiveness"]["over"]["crash_probability"], document["by_aggressiveness"][
            "over"]["crash_probability"]  # fmt: skip
        targets.append(Target(
            f"seed {seed}: over cut-ins, transfusor <= {OVER_RATIO_TARGET:g} x highway, disjoint intervals",
            f"{format_interval(ours)} against {format_interval(theirs)}",
            ours["value"] <= OVER_RATIO_TARGET * theirs["value"] and ours["high"] < theirs["low"],
        ))  # fmt: skip
        ours_plain, theirs_plain = other["plain"], plain
        no_worse = ours_plain["crash_probability"]["low"] <= theirs_plain["crash_probability"]["high"]
        speed_ratio = ours_plain["mean_speed"] / theirs_plain["mean_speed"]
        targets.append(Target(
            f"seed {seed}: plain traffic, transfusor no worse, speed within {SPEED_TOLERANCE:.0%}",
            f"{format_interval(ours_plain['crash_probability'])} against "
            f"{format_interval(theirs_plain['crash_probability'])}; speed ratio {speed_ratio:.2f}",
            no_worse and abs(speed_ratio - 1.0) <= SPEED_TOLERANCE,
        ))  # fmt: skip
    return targets


def _plain_crash_probability(document: dict) -> float:
    return document["plain"]["crash_probability"]["value"]


def _cut_in_crash_probability(document: dict) -> float:
    cells = document["cells"]
    return sum(c["crashes"] for c in cells) / sum(c["episodes"] for c in cells)


# What each setup's policy is for decides its best seed: ordinary traffic, or cut-ins of every label.
SHIP_CRITERIA = {
    "highway": ("the lowest crash probability in plain traffic", _plain_crash_probability),
    "transfusor": ("the lowest crash probability over all the cut-ins", _cut_in_crash_probability),
}


def best_seeds(runs: list[Run], policies: dict) -> dict[str, tuple[Run, str]]:
    """Per setup, the run to ship and why (:data:`SHIP_CRITERIA`)."""
    chosen = {}
    for setup, (why, score) in SHIP_CRITERIA.items():
        candidates = [run for run in runs if run.setup == setup and run.name in policies]
        if candidates:
            chosen[setup] = (min(candidates, key=lambda run: score(policies[run.name])), why)
    return chosen


def targets_table(targets: list[Target]) -> str:
    lines = ["| target | measured | |", "|---|---|---|"]
    lines += [f"| {t.target} | {t.value} | {'met' if t.met else 'missed'} |" for t in targets]
    return "\n".join(lines)


def read_document(path: Path) -> dict:
    """A stress test's top-level ``stress_test.json``, its shape checked (the file named on error)."""
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"--stress-test {path}: cannot read it as JSON ({error})") from None
    if (
        not isinstance(document, dict)
        or not {"grid", "suite", "policies"} <= set(document)
        or not isinstance(document["policies"], dict)
        or not all(isinstance(policy, dict) for policy in document["policies"].values())
    ):
        raise ValueError(
            f"--stress-test {path} is not a stress test's stress_test.json (a dict with grid, suite and "
            "policies); give the one agents.stress_test writes at the top of its --out"
        )
    return document


def merge_policies(documents: list[dict]) -> dict:
    """The policies of several benchmark documents run with the same grid, seed and episodes."""
    policies: dict = {}
    for document in documents:
        if document["grid"] != documents[0]["grid"] or document["suite"] != documents[0]["suite"]:
            raise ValueError("the stress-test documents were run with different grids, seeds or suites")
        policies.update(document["policies"])
    return policies


def build_parser() -> argparse.ArgumentParser:
    """``python -m agents.ego_report``'s options (``transfusor ego-report`` takes the same)."""
    parser = argparse.ArgumentParser(prog="python -m agents.ego_report", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--runs", type=Path, default=Path("runs/egos"), help="folder of agents.train_egos runs"
    )
    parser.add_argument(
        "--stress-test",
        type=Path,
        action="append",
        default=[],
        help="stress_test.json of runs (--suite all); repeat to merge documents",
    )
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for ego_learning_curves.png")
    parser.add_argument("--bin", type=int, default=5000, help="steps per bin of the learning curves")
    parser.add_argument("--json", action="store_true", help="print the targets as JSON")
    return parser


def _run(args: argparse.Namespace) -> int:
    if not 1 <= args.bin <= MAX_REPORT_BIN_STEPS:
        raise UsageError(f"argument --bin: must be an int in 1..{MAX_REPORT_BIN_STEPS}, got {args.bin}")
    try:
        runs = find_runs(args.runs)
        policies = merge_policies([read_document(path) for path in args.stress_test])
        if args.out.exists() and not args.out.is_dir():
            raise ValueError(f"--out {args.out} is a file, not a folder")
        plot_learning_curves(runs, args.out / "ego_learning_curves.png", args.bin)
        targets = check_targets(runs, policies) if policies else []
        report = _report(runs, policies, targets)
    except KeyError as error:  # a document of another suite: the targets need --suite all's results
        raise ValueError(f"a stress-test document lacks {error}: run agents.stress_test --suite all over the "
                         "runs and idm") from None  # fmt: skip
    print(json.dumps([t.to_dict() for t in targets], indent=2) if args.json else report)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.ego_report``: exit 0, or 2 with one line on stderr for a user's error.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    return run_command("agents.ego_report", build_parser(), _run, argv, user_errors=(OSError, ValueError))


def _report(runs: list[Run], policies: dict, targets: list[Target]) -> str:
    """The markdown report, built whole before any of it is printed (a bad document fails first)."""
    parts = ["## training\n\n" + training_table(runs) + "\n"]
    if policies:
        parts.append("## benchmark (held-out seeds)\n\n" + benchmark_table(policies) + "\n")
        parts.append("## mean ± standard deviation over seeds\n\n" + spread_table(runs, policies) + "\n")
        parts.append("## targets\n\n" + targets_table(targets) + "\n")
        best = best_seeds(runs, policies)
        parts += [f"best {setup} run, by {why}: {run.name}" for setup, (run, why) in best.items()]
    return "\n".join(parts)


if __name__ == "__main__":
    # From a checkout, ``python -m agents.ego_report`` runs this file as ``__main__``: run the
    # installed module instead, so that worker processes and pickles name one module.
    sys.exit(importlib.import_module("transfusor_agents.ego_report").main())
