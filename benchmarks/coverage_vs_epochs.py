"""Coverage against training epochs: snapshots of one training run, each sampler, one protocol.

    python benchmarks/coverage_vs_epochs.py --checkpoints RUN/e25 RUN/e50 ... \
        [--samplers dpmsolver++ ddpm] [--reference transfusor_paper] --json OUT.json --figure OUT.png

Every snapshot (a checkpoint folder; its epoch count is read from its config.json) is sampled
with each sampler at the checkpoint's guidance and evaluated with the fixed protocol (the default
corpus's test split, seed 0): mean c1 and c2 at ADE 1.0 m over the 12 classes, the data ceiling as
the bound. Results are kept in the JSON, keyed by checkpoint and sampler, so a rerun with more
snapshots evaluates only the new ones.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from transfusor_env.data.corpus import build_default_corpus
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.evaluation.protocol import Protocol, data_ceiling, evaluate_sampler
from transfusor_env.files import atomic_savefig, atomic_write_text
from transfusor_env.generation.sampler import TrajectorySampler

THRESHOLD = "1.0"


def evaluate_snapshot(checkpoint: str, sampler_name: str, steps: int, test, protocol: Protocol) -> dict:
    """Mean c1/c2 at 1.0 m, control and realism of one snapshot sampled with one sampler."""
    sampler = TrajectorySampler.from_checkpoint(checkpoint)
    # The snapshot keeps its weights and guidance; only the sampling algorithm (and, but for
    # ddpm, which takes all K, its step count) changes.
    sampler.default_sampler = sampler_name
    sampler.default_steps = steps
    result = evaluate_sampler(sampler, test, None, protocol, sweep=False)
    return {
        "checkpoint": checkpoint,
        "sampler": sampler_name,
        "epochs": int(sampler.checkpoint.config["training"]["epochs"]),
        "c1": result.measures.coverage.mean_c1(THRESHOLD),
        "c2": result.measures.coverage.mean_c2(THRESHOLD),
        "aggressiveness_accuracy": result.measures.aggressiveness_accuracy,
        "seconds": result.seconds,
    }


def plot(results: list[dict], ceiling: dict, references: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samplers = sorted({r["sampler"] for r in results + references})
    colours = {sampler: f"C{i}" for i, sampler in enumerate(samplers)}
    figure, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for axis, key in zip(axes, ("c1", "c2"), strict=True):
        for sampler in samplers:
            rows = sorted((r for r in results if r["sampler"] == sampler), key=lambda r: r["epochs"])
            axis.plot([r["epochs"] for r in rows], [r[key] for r in rows], marker="o", label=sampler,
                      color=colours[sampler])  # fmt: skip
        for reference in references:
            axis.scatter([reference["epochs"]], [reference[key]], marker="*", s=140, zorder=3,
                         color=colours[reference["sampler"]],
                         label=f"shipped ({reference['sampler']})")  # fmt: skip
        axis.axhline(ceiling[key], color="gray", linestyle="--", label="data ceiling")
        axis.set(xlabel="epochs", title=f"mean {key} at ADE {THRESHOLD} m", ylim=(0, 1))
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    atomic_savefig(figure, path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, help="snapshot folders of one run")
    parser.add_argument("--samplers", nargs="+", default=["dpmsolver++", "ddpm"], help="samplers to compare")
    parser.add_argument("--reference", default="transfusor_paper", help="a shipped checkpoint to mark")
    parser.add_argument("--json", required=True, help="results file (read first: known results are kept)")
    parser.add_argument("--figure", default=None, help="coverage-vs-epochs plot")
    parser.add_argument("--steps", type=int, default=10, help="steps of the samplers but ddpm")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    paths = build_default_corpus()
    test, train = LaneChangeDataset.load(paths["test"]), LaneChangeDataset.load(paths["train"])
    protocol = Protocol()
    path = Path(args.json)
    document = json.loads(path.read_text()) if path.is_file() else {"results": [], "references": []}
    known = {(r["checkpoint"], r["sampler"]) for r in document["results"] + document["references"]}
    for checkpoint in [*args.checkpoints, args.reference]:
        for sampler_name in args.samplers:
            if (checkpoint, sampler_name) in known:
                continue
            row = evaluate_snapshot(checkpoint, sampler_name, args.steps, test, protocol)
            document["references" if checkpoint == args.reference else "results"].append(row)
            print(json.dumps(row), flush=True)
            atomic_write_text(path, json.dumps(document, indent=2) + "\n")
    if "ceiling" not in document:
        coverage = data_ceiling(test, train, protocol).measures.coverage
        document["ceiling"] = {"c1": coverage.mean_c1(THRESHOLD), "c2": coverage.mean_c2(THRESHOLD)}
        atomic_write_text(path, json.dumps(document, indent=2) + "\n")
    if args.figure:
        plot(document["results"], document["ceiling"], document["references"], Path(args.figure))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
