"""A distilled student's quality targets over several evaluation seeds, beside its teacher.

One `transfusor evaluate` run draws each model's trajectories and the data ceiling with one seed,
and a class or speed band of 60-100 test trajectories moves its coverage by about 0.05 from one
seed to the next: more than the 0.02 a student may lose against its teacher. So one seed says
little about a student within a few trajectories of a bar. This script evaluates the teacher,
the baseline and each student with every ``--seeds`` seed (the same protocol as
``transfusor evaluate`` without the guidance sweep, the default corpus's splits) and prints, per
student and target, in how many seeds it was met and its margin (how far the value lies on the
passing side of its bound) as mean +- standard error over the seeds. A target is "missed" where the
mean margin is below 0 by more than two standard errors, "open" where the interval holds 0.

    python benchmarks/student_targets_over_seeds.py --checkpoint transfusor_distilled \
        --seeds 0 1 2 3 4 --jobs 2 --out benchmarks/results/student_targets_over_seeds
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from transfusor_env.files import atomic_write_text
from transfusor_env.generation.checkpoint import TEACHER_CHECKPOINT

BASELINE = "cvae"


def evaluate_seed(seed: int, students: list[str], teacher: str, threads: int) -> dict[str, list[dict]]:
    """Per student, its targets (as dicts) under one seed."""
    import torch

    from transfusor_env.data.corpus import build_default_corpus
    from transfusor_env.data.dataset import LaneChangeDataset
    from transfusor_env.evaluation.protocol import Protocol, evaluate
    from transfusor_env.evaluation.targets import targets

    torch.set_num_threads(threads)
    paths = build_default_corpus()
    report = evaluate(
        [teacher, BASELINE, *students],
        LaneChangeDataset.load(paths["test"]),
        LaneChangeDataset.load(paths["train"]),
        Protocol(seed=seed),
        sweep=False,
    )
    teacher_name, _, *names = report.models  # as evaluate names them (a folder by its name)
    return {name: [t.to_dict() for t in targets(report, model=name, teacher=teacher_name)] for name in names}


def summarise(per_seed: list[dict[str, list[dict]]]) -> dict[str, list[dict]]:
    """Per student and target: seeds met, mean value, mean margin and its standard error."""
    summary: dict[str, list[dict]] = {}
    for student in per_seed[0]:
        rows: dict[str, list[dict]] = {}
        for seed_targets in per_seed:
            for target in seed_targets[student]:
                # The key leaves out the bound's value, which moves with the seed.
                rows.setdefault(target.get("key", target["target"]), []).append(target)
        out = []
        for name, seen in rows.items():
            margins = [t["margin"] for t in seen if t.get("margin") is not None]
            values = [t["value"] for t in seen if isinstance(t["value"], (int, float))]
            row = {"target": name, "seeds": len(seen), "met": sum(t["met"] for t in seen)}
            if values:
                row["value_mean"] = float(np.mean(values))
            if margins:
                mean = float(np.mean(margins))
                error = (
                    float(np.std(margins, ddof=1) / math.sqrt(len(margins))) if len(margins) > 1 else math.nan
                )
                row.update(margin_mean=mean, margin_standard_error=error, verdict=_verdict(mean, error))
            else:
                row["verdict"] = "met" if row["met"] == row["seeds"] else "missed"
            out.append(row)
        summary[student] = out
    return summary


def _verdict(mean: float, error: float) -> str:
    if mean >= 0:
        return "met"
    return "missed" if mean + 2 * error < 0 else "open"


def markdown(summary: dict[str, list[dict]], seeds: list[int], command: str) -> str:
    lines = [f"`{command}`", ""]
    for student, rows in summary.items():
        verdicts = [row["verdict"] for row in rows]
        lines += [
            f"**{student}** over seeds {', '.join(map(str, seeds))}: {verdicts.count('met')} of {len(rows)} "
            f"targets met on the mean, {verdicts.count('open')} open, {verdicts.count('missed')} missed "
            "(margin = value's distance to its bound on the passing side; mean +- standard error).",
            "",
            "| target | met in seeds | mean value | mean margin | verdict |",
            "|---|---:|---:|---:|---|",
        ]
        shown = [row for row in rows if row["met"] < row["seeds"] or row["verdict"] != "met"]
        for row in shown:
            margin = (
                f"{row['margin_mean']:+.3f} +- {row['margin_standard_error']:.3f}"
                if "margin_mean" in row
                else "-"
            )
            value = f"{row['value_mean']:.3f}" if "value_mean" in row else "-"
            lines.append(
                f"| {row['target']} | {row['met']}/{row['seeds']} | {value} | {margin} | {row['verdict']} |"
            )
        lines += ["", f"The other {len(rows) - len(shown)} targets were met in every seed.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", action="append", required=True, help="a student, repeatable")
    parser.add_argument("--teacher", default=TEACHER_CHECKPOINT, help="the students' teacher")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="evaluation seeds")
    parser.add_argument("--jobs", type=int, default=1, help="seeds evaluated at once (one process each)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--out", default=None, help="also write OUT.json and OUT.md")
    args = parser.parse_args()
    if len(args.seeds) < 2 or len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds needs two or more distinct seeds, got {args.seeds}")
    if args.jobs < 1 or args.threads < 1:
        parser.error("--jobs and --threads must be >= 1")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [
            pool.submit(evaluate_seed, seed, args.checkpoint, args.teacher, args.threads)
            for seed in args.seeds
        ]
        per_seed = [future.result() for future in futures]
    summary = summarise(per_seed)
    command = "python benchmarks/student_targets_over_seeds.py " + " ".join(
        [*(f"--checkpoint {c}" for c in args.checkpoint), "--seeds", *map(str, args.seeds)]
    )
    document = {"command": command, "teacher": args.teacher, "seeds": args.seeds, "students": summary}
    text = markdown(summary, args.seeds, command)
    print(text)
    if args.out:
        atomic_write_text(Path(f"{args.out}.json"), json.dumps(document, indent=2) + "\n")
        atomic_write_text(Path(f"{args.out}.md"), text)


if __name__ == "__main__":
    main()
