"""Time and peak memory of `transfusor evaluate` (three models) and `transfusor figures`.

Each command runs in its own Python process, which reports its own peak resident memory, so
the two peaks are measured separately. Prints one JSON document.

Usage: python benchmarks/bench_evaluation.py [--checkpoint A --checkpoint B ...] [--figures-out DIR]
       [--threads N] [--report-out evaluation.json]
Targets: the evaluation of three models in at most 10 minutes and 4 GB on 2 cores,
the figures in at most 2 minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EVALUATION_TARGET_S = 600
EVALUATION_TARGET_MB = 4096
FIGURES_TARGET_S = 120

# Runs one `transfusor` command in this child and writes its peak RSS (MiB) to a file.
RUNNER = """
import resource, sys
from transfusor_env.cli import main
code = main(sys.argv[2:])
with open(sys.argv[1], "w") as handle:
    handle.write(str(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
sys.exit(code)
"""


def run_command(arguments: list[str], stdout_path: Path) -> dict:
    with tempfile.NamedTemporaryFile(suffix=".rss", delete=False) as handle:
        rss_path = Path(handle.name)
    start = time.perf_counter()
    with stdout_path.open("w") as stdout:
        subprocess.run([sys.executable, "-c", RUNNER, str(rss_path), *arguments], check=True, stdout=stdout)
    seconds = time.perf_counter() - start
    peak_mb = float(rss_path.read_text())
    rss_path.unlink()
    return {
        "command": "transfusor " + " ".join(arguments),
        "seconds": round(seconds, 1),
        "peak_rss_mb": round(peak_mb, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", action="append", default=None, help="checkpoint (default: the shipped three)"
    )
    parser.add_argument(
        "--figures-out", default=None, help="folder for the figures (default: a temporary one)"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads of both commands")
    parser.add_argument("--report-out", default=None, help="also keep the evaluation's JSON document here")
    args = parser.parse_args()

    threads = ["--threads", str(args.threads)] if args.threads else []
    checkpoints = [part for path in args.checkpoint or [] for part in ("--checkpoint", path)]
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        # Build (or find) the cached default corpus first, so that neither timing includes it.
        subprocess.run(
            [
                sys.executable,
                "-c",
                "from transfusor_env.data.corpus import build_default_corpus; build_default_corpus()",
            ],
            check=True,
        )
        evaluation = run_command(["evaluate", "--json", *checkpoints, *threads], scratch / "evaluate.json")
        document = json.loads((scratch / "evaluate.json").read_text())
        if args.report_out:
            Path(args.report_out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.report_out).write_text((scratch / "evaluate.json").read_text())
        figures_out = args.figures_out or str(scratch / "figures")
        figures = run_command(["figures", "--out", figures_out, *threads], scratch / "figures.txt")
    evaluation.update(
        models=sorted(document["models"]),
        target_seconds=EVALUATION_TARGET_S,
        target_peak_rss_mb=EVALUATION_TARGET_MB,
        met=evaluation["seconds"] <= EVALUATION_TARGET_S
        and evaluation["peak_rss_mb"] <= EVALUATION_TARGET_MB,
        model_seconds={name: model["seconds"] for name, model in document["models"].items()},
    )
    figures.update(target_seconds=FIGURES_TARGET_S, met=figures["seconds"] <= FIGURES_TARGET_S)
    report = {
        "evaluation": evaluation,
        "figures": figures,
        "machine": {
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
    }
    json.dump(report, sys.stdout, indent=2)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
