"""Time synth + extract + stats of the default synthetic corpus; report peak memory and size on disk.

Each stage runs as its own `transfusor` command (as a user would run it), so its peak resident
memory is measured on its own. Prints one JSON document, then the fixed- and dynamic-window
Table 1, beside the paper's with --reference (its Table 1 of real highD as JSON).

Usage: python benchmarks/bench_data.py [--out DIR] [--recordings 60] [--seed 0] [--reference TABLE1.json]
Targets: at most 5 minutes and 2 GB of memory on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.labelling import format_table1

TOLERANCE = {"count": 0.10, "mean": 0.10, "std": 0.25, "share_points": 0.03}


def run_stage(command: list[str]) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - start
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    # ru_maxrss of children is the largest child so far: report it only when this stage raised it.
    return {
        "seconds": round(seconds, 2),
        "peak_rss_mb": round(peak_kib / 1024, 1),
        "raised_peak": peak_kib > before,
    }


def compare(rows: list[dict], reference: list[dict]) -> list[dict]:
    out = []
    for ref in reference:
        ours = next(
            r for r in rows if r["direction"] == ref["direction"] and r["vehicle_type"] == ref["vehicle_type"]
        )
        checks = {
            "count": abs(ours["count"] - ref["count"]) <= TOLERANCE["count"] * ref["count"],
            "mean": abs(ours["mean"] - ref["mean"]) <= TOLERANCE["mean"] * ref["mean"],
            "std": abs(ours["std"] - ref["std"]) <= TOLERANCE["std"] * ref["std"],
        }
        for level in ("less", "normal", "over"):
            share, ref_share = ours[level] / max(ours["count"], 1), ref[level] / ref["count"]
            checks[level] = abs(share - ref_share) <= TOLERANCE["share_points"]
        out.append({"direction": ref["direction"], "vehicle_type": ref["vehicle_type"], "ok": checks})
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="work folder (default: a temporary one)")
    parser.add_argument("--recordings", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--reference", type=Path, default=None,
        help="the paper's Table 1 as JSON (fixed_window / dynamic_window rows), printed beside",
    )  # fmt: skip
    args = parser.parse_args()
    work = Path(args.out or tempfile.mkdtemp(prefix="transfusor-bench-"))
    highd, fixed, dynamic = work / "highd", work / "fixed.npz", work / "dynamic.npz"
    exe = [sys.executable, "-m", "transfusor_env.cli"]
    stages = {
        "synth": run_stage(
            [
                *exe,
                "synth",
                "--out",
                str(highd),
                "--recordings",
                str(args.recordings),
                "--seed",
                str(args.seed),
            ]
        ),
        "extract_fixed": run_stage(
            [*exe, "extract", "--highd", str(highd), "--window", "fixed", "--out", str(fixed)]
        ),
        "extract_dynamic": run_stage(
            [*exe, "extract", "--highd", str(highd), "--window", "dynamic", "--out", str(dynamic)]
        ),
        "stats": run_stage([*exe, "stats", str(fixed), "--json"]),
    }
    files = list(highd.glob("*.csv"))
    tracks_rows = sum(sum(1 for _ in path.open()) - 1 for path in highd.glob("*_tracks.csv"))
    fixed_data, dynamic_data = LaneChangeDataset.load(fixed), LaneChangeDataset.load(dynamic)
    report = {
        "machine": {"cpus": __import__("os").cpu_count(), "python": sys.version.split()[0]},
        "recordings": args.recordings,
        "stages": stages,
        "total_seconds": round(sum(s["seconds"] for s in stages.values()), 1),
        "peak_rss_mb": max(s["peak_rss_mb"] for s in stages.values()),
        "corpus": {
            "csv_files": len(files),
            "size_mb": round(sum(p.stat().st_size for p in files) / 1e6, 1),
            "track_rows": tracks_rows,
            "vehicles": sum(sum(1 for _ in p.open()) - 1 for p in highd.glob("*_tracksMeta.csv")),
        },
        "lane_changes": {"fixed": len(fixed_data), "dynamic": len(dynamic_data)},
        "skipped": {"fixed": fixed_data.extraction["skipped"], "dynamic": dynamic_data.extraction["skipped"]},
        "fixed_rows": fixed_data.table1(),
        "dynamic_rows": dynamic_data.table1(),
    }
    reference = json.loads(args.reference.read_text()) if args.reference else None
    if reference:
        report["fixed_vs_paper"] = compare(report["fixed_rows"], reference["fixed_window"]["rows"])
        report["fixed_within_tolerance"] = all(all(r["ok"].values()) for r in report["fixed_vs_paper"])
    print(json.dumps(report, indent=2))
    print(format_table1(report["fixed_rows"], "synthetic corpus, fixed window"), file=sys.stderr)
    print(format_table1(report["dynamic_rows"], "synthetic corpus, dynamic window"), file=sys.stderr)
    if reference:
        print(
            format_table1(reference["fixed_window"]["rows"], "paper (real highD), fixed window"),
            file=sys.stderr,
        )
        print(
            format_table1(reference["dynamic_window"]["rows"], "paper (real highD), dynamic window"),
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
