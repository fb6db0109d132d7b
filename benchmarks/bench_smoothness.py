"""Where the generated lane changes' wiggles come from: one measurement per candidate cause.

Each variant samples the protocol's trajectories (the test split's classes and initial speeds,
seed 0) from one checkpoint, changing one sampler setting, and reports the class-mean
Wasserstein-1 distance to the test split of the peak jerk and the peak lateral acceleration,
the median peak jerk split into its longitudinal and lateral parts, and how the jerk of the
denoised estimate evolves over the sampler's steps (does it appear late?). Prints one JSON
document.

    python benchmarks/bench_smoothness.py [--checkpoint transfusor] [--extra CHECKPOINT ...]
        [--variants shipped ddim ...] [--no-steps] [--corpus data/default]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from transfusor_env.data.corpus import build_default_corpus
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.evaluation.protocol import Protocol, _protocol_speeds
from transfusor_env.evaluation.realism import derivatives, wasserstein_by_class
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.labels import LABELS


def summary(positions: np.ndarray, classes: np.ndarray, reference: LaneChangeDataset) -> dict:
    """Class-mean W1 of peak jerk and peak lateral acceleration; median peak jerk per axis."""
    rows = wasserstein_by_class(positions, classes, reference.positions, reference.labels)

    def mean(feature: str) -> float:
        return round(float(np.mean([row[feature] for row in rows if row[feature] is not None])), 3)

    _, _, jerk = derivatives(positions)
    return {
        "w1_peak_jerk": mean("peak_jerk"),
        "w1_peak_lateral_acceleration": mean("peak_lateral_acceleration"),
        "median_peak_jerk_longitudinal": round(float(np.median(np.abs(jerk[..., 0]).max(axis=1))), 3),
        "median_peak_jerk_lateral": round(float(np.median(np.abs(jerk[..., 1]).max(axis=1))), 3),
    }


def denoised_jerk_by_step(sampler: TrajectorySampler, classes, speeds, steps: int) -> list[dict]:
    """Median peak jerk (lon, lat) of the denoised estimate x0 after each DDIM step."""
    diffusion, model = sampler.diffusion, sampler.model
    plan = diffusion.plan("ddim", steps)
    generator = torch.Generator().manual_seed(0)
    normalised_speed = torch.from_numpy(
        (speeds - sampler.normalisation.speed_mean) / sampler.normalisation.speed_std
    ).float()
    class_tensor = torch.from_numpy(classes)
    x = torch.randn((len(classes), 15, 2), generator=generator)
    guidance = sampler.default_guidance
    out = []
    with torch.inference_mode():
        for i, t in enumerate(plan.timesteps):
            step = torch.full((len(classes),), t, dtype=torch.long)
            noise = diffusion.guided_noise(model, x, step, class_tensor, normalised_speed, guidance)
            denoised = (x - plan.noise[i] * noise) / plan.signal[i]
            x = plan.keep[i] * x + plan.denoised[i] * denoised
            _, _, jerk = derivatives(sampler.to_positions(denoised))
            out.append(
                {
                    "timestep": t,
                    "median_peak_jerk_longitudinal": round(
                        float(np.median(np.abs(jerk[..., 0]).max(axis=1))), 3
                    ),
                    "median_peak_jerk_lateral": round(float(np.median(np.abs(jerk[..., 1]).max(axis=1))), 3),
                }
            )
    return out


# The DPM-Solver++ variants name their grid: left out, they would take the checkpoint's.
LINSPACE = {"spacing": "linspace"}
VARIANTS = {
    "shipped": ("shipped settings", {}),
    "ddim": ("solver order: ddim (first order) 10 steps", {"sampler": "ddim", "steps": 10}),
    "dpm10": ("deterministic: dpmsolver++ 10 steps", {"sampler": "dpmsolver++", "steps": 10} | LINSPACE),
    "steps20": ("more steps: dpmsolver++ 20 steps", {"sampler": "dpmsolver++", "steps": 20} | LINSPACE),
    "steps5": ("fewer steps: dpmsolver++ 5 steps", {"sampler": "dpmsolver++", "steps": 5} | LINSPACE),
    "ddpm": ("ancestral: ddpm 100 steps", {"sampler": "ddpm"}),
    "guidance1": ("guidance 1 (no guidance), shipped otherwise", {"guidance": 1.0}),
    "sde10": ("stochastic: sde-dpmsolver++ 10 steps", {"sampler": "sde-dpmsolver++", "steps": 10} | LINSPACE),
    "sde20": ("stochastic: sde-dpmsolver++ 20 steps", {"sampler": "sde-dpmsolver++", "steps": 20} | LINSPACE),
    "karras10": (
        "noise-level grid: sde-dpmsolver++ 10 steps, Karras",
        {"sampler": "sde-dpmsolver++", "steps": 10, "spacing": "karras"},
    ),
    "karras20": (
        "noise-level grid: sde-dpmsolver++ 20 steps, Karras",
        {"sampler": "sde-dpmsolver++", "steps": 20, "spacing": "karras"},
    ),
    "karras_ode10": (
        "noise-level grid: dpmsolver++ 10 steps, Karras",
        {"sampler": "dpmsolver++", "steps": 10, "spacing": "karras"},
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--checkpoint", default="transfusor", help="the checkpoint whose sampler settings vary"
    )
    parser.add_argument("--extra", nargs="*", default=[], help="more checkpoints, at their own settings")
    parser.add_argument("--corpus", default=None, help="default corpus folder (None: the cache)")
    parser.add_argument(
        "--variants",
        nargs="*",
        choices=list(VARIANTS),
        default=list(VARIANTS),
        help="sampler variants to run",
    )
    parser.add_argument(
        "--no-steps", action="store_true", help="skip the denoised-estimate-by-step measurement"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    splits = build_default_corpus(args.corpus)
    reference, train = LaneChangeDataset.load(splits["test"]), LaneChangeDataset.load(splits["train"])
    classes, speeds = _protocol_speeds(reference, Protocol())
    labels = [LABELS[c] for c in classes]
    report: dict = {"reference": "default corpus, test split", "n": len(classes)}
    chosen = np.random.default_rng(0).choice(len(train), len(reference), replace=False)
    report["data ceiling (training split)"] = summary(
        train.positions[chosen], train.labels[chosen], reference
    )
    # torch: it drives the torch denoiser step by step, and the README's figures are torch's stream
    sampler = TrajectorySampler.from_checkpoint(args.checkpoint, backend="torch")
    results = {}
    for name in args.variants:
        label, options = VARIANTS[name]
        started = time.perf_counter()
        positions = sampler.sample(labels, initial_speed=speeds, seed=0, **options)
        results[label] = {
            **summary(positions, classes, reference),
            "seconds": round(time.perf_counter() - started, 1),
        }
    report[args.checkpoint] = results
    if not args.no_steps:
        report["denoised estimate by ddim step (10 steps)"] = denoised_jerk_by_step(
            sampler, classes, speeds, 10
        )
    for extra in args.extra:
        other = TrajectorySampler.from_checkpoint(extra, backend="torch")
        positions = other.sample(labels, initial_speed=speeds if other.speed_conditioned else None, seed=0)
        report[extra] = summary(positions, classes, reference)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
