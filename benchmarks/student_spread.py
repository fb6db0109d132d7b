"""How widely a one-pass student's draws spread at one condition, against its teacher's, per speed band.

    python benchmarks/student_spread.py --bank OUT/teacher_samples.npz --checkpoint STUDENT [...] \
        [--draws 4] [--seed 0] [--json FILE]

A student distilled by ``energy_distill`` matches the teacher's distribution at each condition of
its bank. This script draws as many student samples as the bank holds teacher ones at every bank
condition and prints, per initial-speed band, the spread across draws of the positions (the
standard deviation over the draws at one condition, averaged over the 15 tokens and the band's
conditions), longitudinal and lateral, in metres: a student narrower than its teacher (ratio
below 1) covers fewer of the reference trajectories there, one as wide but with lower coverage
puts its draws in the wrong places instead.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from transfusor_env.files import atomic_write_text
from transfusor_env.generation.checkpoint import load_checkpoint
from transfusor_env.generation.diffusion import Diffusion
from transfusor_env.generation.energy_distill import OnePassStudent, read_bank

BANDS = ((0.0, 15.0), (15.0, 25.0), (25.0, 35.0), (35.0, np.inf))  # m/s, as the evaluation's speed bands


def position_spread(increments: torch.Tensor, normalisation) -> np.ndarray:
    """(conditions, 2) mean over tokens of the across-draw standard deviation of the positions, m.

    :param increments: (conditions, draws, tokens, 2) normalised increments, draws >= 2
    """
    metres = increments.numpy() * np.asarray(normalisation.increment_std) + np.asarray(
        normalisation.increment_mean
    )
    return np.cumsum(metres, axis=2).std(axis=1, ddof=1).mean(axis=1)


def student_draws(checkpoint, classes: torch.Tensor, speed: torch.Tensor | None, draws: int, seed: int):
    """(conditions, draws, tokens, 2) the student's one-pass samples at each condition."""
    generator = torch.Generator().manual_seed(seed)
    one_pass = OnePassStudent(Diffusion(checkpoint.diffusion).alphas_cumprod)
    network = checkpoint.model.eval()
    tokens, channels = network.config.tokens, network.config.channels
    out = []
    with torch.no_grad():
        for start in range(0, len(classes), 1024):
            chunk = slice(start, start + 1024)
            asked = classes[chunk].repeat_interleave(draws)
            speeds = None if speed is None else speed[chunk].repeat_interleave(draws)
            noise = torch.randn((len(asked), tokens, channels), generator=generator)
            out.append(one_pass(network, noise, asked, speeds).view(-1, draws, tokens, channels))
    return torch.cat(out)


def band_name(low: float, high: float) -> str:
    return f"<{high:g}" if low == 0 else (f">{low:g}" if np.isinf(high) else f"{low:g}-{high:g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bank", required=True, help="an energy_distill run's teacher_samples.npz")
    parser.add_argument("--checkpoint", action="append", required=True, help="a student, repeatable")
    parser.add_argument("--draws", type=int, default=None, help="draws per condition (default: the bank's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the table as JSON")
    args = parser.parse_args()
    settings, bank = read_bank(args.bank)
    if bank.speed is None:
        parser.error(f"{args.bank} holds no speeds: the bands need a speed-conditioned student")
    draws = args.draws or bank.samples.shape[1]
    if draws < 2:
        parser.error(f"--draws must be >= 2, got {draws}")
    torch.set_num_threads(1)
    # A student keeps its teacher's normalisation, the bank's model space.
    normalisation = load_checkpoint(args.checkpoint[0]).normalisation
    speed = bank.speed.numpy() * normalisation.speed_std + normalisation.speed_mean
    rows = {"teacher bank": position_spread(bank.samples, normalisation)}
    for name in args.checkpoint:
        checkpoint = load_checkpoint(name)
        drawn = student_draws(checkpoint, bank.classes, bank.speed, draws, args.seed)
        rows[Path(name).name] = position_spread(drawn, checkpoint.normalisation)
    students = " ".join(f"--checkpoint {name}" for name in args.checkpoint)
    command = f"python benchmarks/student_spread.py --bank {args.bank} {students}"
    print(f"`{command}` ({draws} draws per condition)\n")
    header = [band_name(low, high) + " m/s" for low, high in BANDS]
    print("| spread of positions across draws, m (longitudinal / lateral) | " + " | ".join(header) + " |")
    print("|---|" + "---:|" * len(BANDS))
    table = {}
    for name, spread in rows.items():
        cells, table[name] = [], {}
        for (low, high), band in zip(BANDS, header, strict=True):
            inside = (speed >= low) & (speed < high)
            longitudinal, lateral = spread[inside].mean(axis=0)
            table[name][band] = {"conditions": int(inside.sum()), "longitudinal": float(longitudinal),
                                 "lateral": float(lateral)}  # fmt: skip
            cells.append(f"{longitudinal:.2f} / {lateral:.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.json:
        record = {"bank": settings, "draws": draws, "spread": table}
        atomic_write_text(args.json, json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
