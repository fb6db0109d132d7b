"""Does the cut-in benchmark's 10 Hz simulation give the results of highway-env's 15 Hz?

    python benchmarks/check_cut_in_frequency.py [--policy idm] [--episodes 2] [--json]

Runs the same grid with the same seeds (same traffic, same sampled trajectories) at the
benchmark's simulation frequency and at 15 Hz (the policy still decides every 0.4 s: 4 and 6
simulation steps per decision), and compares per aggressiveness level and per cell the crash
probabilities' 95 % Wilson intervals and the median minimum TTC. Agreement: every pooled pair
of intervals overlaps, and at most the share of cells expected by chance (5 %) has disjoint ones.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from transfusor_agents.stress_test import DEFAULT_EPISODES, benchmark_action_space, stress_test
from transfusor_env.envs.cut_in import LEVELS

REFERENCE_FREQUENCY = 15  # Hz, highway-env's default


def _overlap(a: dict, b: dict) -> bool:
    return a["low"] <= b["high"] and b["low"] <= a["high"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="idm", help="policy or reference driver")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per cell")
    parser.add_argument("--workers", type=int, default=None, help="parallel processes")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args(argv)
    chosen = benchmark_action_space()["simulation_frequency"]
    runs, seconds = {}, {}
    for frequency in (chosen, REFERENCE_FREQUENCY):
        started = time.perf_counter()
        document = stress_test([args.policy], suite="cut-in", episodes=args.episodes, out=None,
                               workers=args.workers,
                               env_overrides={"simulation_frequency": frequency})  # fmt: skip
        seconds[frequency] = {"wall": round(time.perf_counter() - started, 1), **document["timing"]}
        runs[frequency] = next(iter(document["policies"].values()))
    fast, reference = runs[chosen], runs[REFERENCE_FREQUENCY]
    hz, ref = f"{chosen} Hz", f"{REFERENCE_FREQUENCY} Hz"
    pooled = {}
    for level in LEVELS:
        a, b = fast["by_aggressiveness"][level], reference["by_aggressiveness"][level]
        pooled[level] = {
            hz: a["crash_probability"], ref: b["crash_probability"],
            "overlap": _overlap(a["crash_probability"], b["crash_probability"]),
            "median_min_ttc": {hz: a["min_ttc"]["0.5"], ref: b["min_ttc"]["0.5"]},
        }  # fmt: skip
    pairs = list(zip(fast["cells"], reference["cells"], strict=True))
    disjoint = sum(not _overlap(a["crash_probability"], b["crash_probability"]) for a, b in pairs)
    same_outcomes = sum(a["crashes"] == b["crashes"] for a, b in pairs)
    agree = all(p["overlap"] for p in pooled.values()) and disjoint <= 0.05 * len(pairs)
    result = {
        "policy": args.policy, "episodes_per_cell": args.episodes,
        "frequencies": [chosen, REFERENCE_FREQUENCY],
        "pooled": pooled, "cells": len(pairs), "cells_with_disjoint_intervals": disjoint,
        "cells_with_the_same_crash_count": same_outcomes, "agree": agree, "wall_time_s": seconds,
        "naturalistic": {f"{f} Hz": runs[f].get("naturalistic", {}).get("crash_probability_per_cut_in")
                         for f in runs},
    }  # fmt: skip
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"| cut-ins | {hz} crash probability | {ref} | overlap | median min TTC (s), {hz} / {ref} |")
    print("|---|---|---|---|---|")
    for level, row in pooled.items():
        a, b = row[hz], row[ref]
        ttc = row["median_min_ttc"]
        print(
            f"| {level} | {a['value']:.3f} [{a['low']:.3f}, {a['high']:.3f}] | {b['value']:.3f} "
            f"[{b['low']:.3f}, {b['high']:.3f}] | {row['overlap']} | {ttc[hz]} / {ttc[ref]} |"
        )
    print(
        f"cells with disjoint intervals: {disjoint} of {len(pairs)}; same crash count: {same_outcomes}; "
        f"agree: {agree}; wall time {seconds}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
