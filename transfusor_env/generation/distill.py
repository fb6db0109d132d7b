"""Distil the guided Transfusor sampler into a few-step student that takes one pass per step.

After Meng et al., "On Distillation of Guided Diffusion Models" (CVPR 2023): guidance
distillation (one network pass of the student replaces the teacher's conditional and
unconditional passes at guidance weight w) and progressive distillation (Salimans and Ho,
"Progressive Distillation for Fast Sampling of Diffusion Models", ICLR 2022: one DDIM step of
the student matches two DDIM steps of its teacher, so each round halves the steps). The first
round does both at once: its teacher is the given checkpoint with classifier-free guidance on a
DDIM grid of ``start_steps``; each later round's teacher is the previous round's student (its
EMA weights). Every student starts from its teacher's weights and keeps its architecture, so a
student is an ordinary ``transfusor`` checkpoint whose config samples with DDIM, its step count
and guidance 1, and records the built-in guidance under ``training.distillation``.

Training pairs come from the data: ``x_t = alpha_t x0 + sigma_t eps`` at a step t of the
student's grid, with the trajectory's class and initial speed. The target is the clean sample
x~ for which one DDIM step from x_t to the student's next step t'' lands where the teacher's two
steps t -> t' -> t'' land:

    x~ = (x_t'' - (sigma_t'' / sigma_t) x_t) / (alpha_t'' - (sigma_t'' / sigma_t) alpha_t)

and the loss is ``max(SNR_t, 1) |x^ - x~|^2`` (Salimans and Ho's "truncated SNR" weighting) on
the student's denoised estimate x^.

    python -m transfusor_env.generation.distill --teacher transfusor --data data/default/train.npz \
        --out runs/distilled --start-steps 16 --final-steps 4
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import io
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from transfusor_env.files import atomic_write_text
from transfusor_env.generation.checkpoint import (
    TEACHER_CHECKPOINT,
    Checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from transfusor_env.generation.diffusion import Diffusion
from transfusor_env.generation.numpy_diffusion import check_threads, run_threads
from transfusor_env.generation.schedule import trailing_timesteps
from transfusor_env.generation.train import ema_average, file_sha256, learning_rate_factor, machine_info


@dataclass
class DistillOptions:
    """What to distil and how.

    :param start_steps: DDIM steps of the guided teacher in the first round (a power of two
        times ``final_steps``)
    :param final_steps: DDIM steps of the last student
    :param guidance: guidance weight built into the student (None: the teacher's default)
    :param iterations: optimiser steps per round (at most)
    :param minutes: time budget per round in minutes (None: none); the learning rate follows
        whichever of iterations and minutes ends first, as in training
    :param batch_size: trajectories per step
    :param learning_rate: peak Adam learning rate
    :param warmup_steps: linear warm-up steps of each round's cosine schedule
    :param ema_decay: decay of the EMA of the student's weights (what a round saves)
    :param class_balance: sampling weight of a trajectory is count(class) ** -class_balance
    :param checkpoint_every: optimiser steps between saves of the round's student
    :param seed: seed of the batches, the steps and the noise
    """

    start_steps: int = 16
    final_steps: int = 4
    guidance: float | None = None
    iterations: int = 1500
    minutes: float | None = None
    batch_size: int = 128
    learning_rate: float = 2e-4
    warmup_steps: int = 50
    ema_decay: float = 0.995
    class_balance: float = 0.5
    checkpoint_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("start_steps", "final_steps", "iterations", "batch_size", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        ratio = self.start_steps / self.final_steps
        if ratio < 2 or ratio != 2 ** round(math.log2(ratio)):
            raise ValueError(
                f"start_steps ({self.start_steps}) must be final_steps ({self.final_steps}) "
                "times a power of two >= 2: each round halves the steps"
            )
        if self.guidance is not None and not (math.isfinite(self.guidance) and self.guidance >= 0):
            raise ValueError(f"guidance must be a finite weight >= 0, got {self.guidance}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")
        if not self.learning_rate > 0 or self.warmup_steps < 0:
            raise ValueError("learning_rate must be > 0 and warmup_steps >= 0")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0 <= self.class_balance <= 1:
            raise ValueError(f"class_balance must be in [0, 1], got {self.class_balance}")


@dataclass(frozen=True)
class LogRow:
    """One row of a round's loss log (``loss.csv``).

    :param iteration: optimiser steps taken in the round
    :param loss: mean loss of the steps since the previous row
    :param learning_rate: the last step's learning rate
    :param wall_time_s: seconds since the round started
    """

    iteration: int
    loss: float
    learning_rate: float
    wall_time_s: float


@dataclass(frozen=True)
class Round:
    """What one distillation round did, as the student's config records it.

    :param teacher_steps: DDIM steps of the round's teacher
    :param steps: DDIM steps of its student
    :param iterations: optimiser steps it took
    """

    teacher_steps: int
    steps: int
    iterations: int


class _Grid:
    """A trailing DDIM grid of n steps with alpha and sigma at each point and at the clean end."""

    def __init__(self, alphas_cumprod: torch.Tensor, steps: int) -> None:
        timesteps = trailing_timesteps(len(alphas_cumprod), steps)
        self.timesteps = torch.from_numpy(timesteps)
        ab = torch.cat([alphas_cumprod.double()[self.timesteps], torch.ones(1, dtype=torch.float64)])
        self.alpha = ab.sqrt().float()  # index steps = the clean sample, alpha 1, sigma 0
        self.sigma = (1 - ab).sqrt().float()


def _ddim(x: torch.Tensor, x0: torch.Tensor, alpha, sigma, alpha_next, sigma_next) -> torch.Tensor:
    """One deterministic DDIM step from (alpha, sigma) to (alpha_next, sigma_next)."""
    return alpha_next * x0 + sigma_next * (x - alpha * x0) / sigma


def _at(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return values[index].view(-1, 1, 1)


def two_step_target(
    teacher: nn.Module,
    guidance: float,
    x_t: torch.Tensor,
    point: torch.Tensor,
    classes: torch.Tensor,
    speed: torch.Tensor | None,
    *,
    student_grid: _Grid,
    teacher_grid: _Grid,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(x~, x_t''): the clean sample a student's one DDIM step must predict, and where the
    teacher's two DDIM steps from x_t at student grid point ``point`` land.

    :param teacher: the teacher denoiser
    :param guidance: its guidance weight (1: one conditional pass)
    :param x_t: (batch, tokens, channels) noisy samples at the student's grid points
    :param point: (batch,) index of each sample's point on the student's grid
    :param classes: (batch,) class indices
    :param speed: (batch,) normalised speeds, or None
    :param student_grid: the student's grid (n steps)
    :param teacher_grid: the teacher's grid (2n steps)
    """
    alpha, sigma = _at(student_grid.alpha, point), _at(student_grid.sigma, point)
    alpha_mid, sigma_mid = _at(teacher_grid.alpha, 2 * point + 1), _at(teacher_grid.sigma, 2 * point + 1)
    alpha_next, sigma_next = _at(student_grid.alpha, point + 1), _at(student_grid.sigma, point + 1)
    eps = Diffusion.guided_noise(teacher, x_t, student_grid.timesteps[point], classes, speed, guidance)
    x_mid = _ddim(x_t, (x_t - sigma * eps) / alpha, alpha, sigma, alpha_mid, sigma_mid)
    eps = Diffusion.guided_noise(
        teacher, x_mid, teacher_grid.timesteps[2 * point + 1], classes, speed, guidance
    )
    x_next = _ddim(x_mid, (x_mid - sigma_mid * eps) / alpha_mid, alpha_mid, sigma_mid, alpha_next, sigma_next)
    ratio = sigma_next / sigma
    return (x_next - ratio * x_t) / (alpha_next - ratio * alpha), x_next


def distil_round(
    teacher: nn.Module,
    teacher_guidance: float,
    *,
    alphas_cumprod: torch.Tensor,
    student_steps: int,
    data: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    options: DistillOptions,
    save: Callable[[nn.Module, list[LogRow], bool], None],
) -> tuple[nn.Module, list[LogRow]]:
    """One round: a student of ``student_steps`` DDIM steps matching two steps of the teacher.

    :param teacher: the teacher denoiser (eval mode)
    :param teacher_guidance: its guidance weight (1: one conditional pass)
    :param alphas_cumprod: the schedule
    :param student_steps: DDIM steps of the student
    :param data: normalised increments, class indices and normalised speeds (or None)
    :param options: the distillation settings
    :param save: called as ``save(student, log, finished)`` at each checkpoint
    :returns: the student's EMA copy and the loss log
    """
    x_all, c_all, s_all = data
    student_grid = _Grid(alphas_cumprod, student_steps)
    teacher_grid = _Grid(alphas_cumprod, 2 * student_steps)
    generator = torch.Generator().manual_seed(options.seed + student_steps)
    student = copy.deepcopy(teacher).train()
    for parameter in student.parameters():
        parameter.requires_grad_(True)
    ema = AveragedModel(student, multi_avg_fn=ema_average(options.ema_decay), use_buffers=True)
    optimizer = torch.optim.Adam(student.parameters(), lr=options.learning_rate)
    counts = np.bincount(c_all.numpy(), minlength=int(c_all.max()) + 1).astype(np.float64)
    weights = torch.from_numpy(counts[c_all.numpy()] ** -options.class_balance)
    warmup = min(options.warmup_steps, options.iterations // 2)
    log: list[LogRow] = []
    losses: list[float] = []
    started = time.perf_counter()
    for iteration in range(options.iterations):
        index = torch.multinomial(weights, options.batch_size, replacement=True, generator=generator)
        x0, classes = x_all[index], c_all[index]
        speed = None if s_all is None else s_all[index]
        point = torch.randint(0, student_steps, (options.batch_size,), generator=generator)
        alpha, sigma = _at(student_grid.alpha, point), _at(student_grid.sigma, point)
        x_t = alpha * x0 + sigma * torch.randn(x0.shape, generator=generator)
        step = student_grid.timesteps[point]
        with torch.no_grad():
            target, _ = two_step_target(
                teacher,
                teacher_guidance,
                x_t,
                point,
                classes,
                speed,
                student_grid=student_grid,
                teacher_grid=teacher_grid,
            )
        predicted = (x_t - sigma * student(x_t, step, classes, speed)) / alpha
        snr_weight = torch.clamp((alpha / sigma) ** 2, min=1.0).view(-1)
        loss = (snr_weight * ((predicted - target) ** 2).mean(dim=(1, 2))).mean()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise RuntimeError(f"distillation loss became {value} at iteration {iteration + 1}; stopped")
        wall = time.perf_counter() - started
        # The share of the round done: of its iterations, or of its time budget when that ends first.
        done = iteration / options.iterations
        if options.minutes is not None:
            done = max(done, wall / (60 * options.minutes))
        for group in optimizer.param_groups:
            group["lr"] = options.learning_rate * learning_rate_factor(iteration, done, warmup)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), 1.0)
        optimizer.step()
        ema.update_parameters(student)
        losses.append(value)
        out_of_time = options.minutes is not None and wall >= 60 * options.minutes
        last = iteration == options.iterations - 1 or out_of_time
        if (iteration + 1) % options.checkpoint_every == 0 or last:
            log.append(
                LogRow(
                    iteration=iteration + 1,
                    loss=round(float(np.mean(losses)), 6),
                    learning_rate=optimizer.param_groups[0]["lr"],
                    wall_time_s=round(wall, 1),
                )
            )
            losses = []
            save(ema.module, log, last)
        if out_of_time:
            break
    return ema.module.eval(), log


def _log_csv(log: list[LogRow]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=[item.name for item in dataclasses.fields(LogRow)])
    writer.writeheader()
    writer.writerows(dataclasses.asdict(row) for row in log)
    return buffer.getvalue()


def distil(
    teacher: str | Path | None,
    data: str | Path,
    out: str | Path,
    options: DistillOptions,
    command: str | None = None,
) -> list[Path]:
    """Distil a Transfusor checkpoint; writes one checkpoint per round, ``out/steps<n>``.

    :param teacher: teacher checkpoint folder or shipped name (None: the shipped teacher, transfusor)
    :param data: LaneChangeDataset npz file (the training split)
    :param out: folder of the rounds' checkpoints
    :param options: the distillation settings
    :param command: the command line to record (default: sys.argv)
    :returns: the rounds' checkpoint folders, the last one the final student
    """
    from transfusor_env.data.dataset import LaneChangeDataset

    checkpoint: Checkpoint = load_checkpoint(TEACHER_CHECKPOINT if teacher is None else teacher)
    if not checkpoint.generative.is_diffusion:
        raise ValueError(
            f"only a transfusor checkpoint can be distilled, {checkpoint.path} is a {checkpoint.kind}"
        )
    if checkpoint.config.get("training", {}).get("distillation"):
        raise ValueError(f"{checkpoint.path} is already a distilled student; distil its teacher instead")
    data = Path(data)
    dataset = LaneChangeDataset.load(data)
    if len(dataset) == 0:
        raise ValueError(f"dataset {data} has no lane changes")
    normalisation = checkpoint.normalisation
    x_all, s_all = map(torch.from_numpy, normalisation.normalise(dataset.increments.astype(np.float32)))
    if not checkpoint.model.config.speed_conditioned:
        s_all = None
    c_all = torch.from_numpy(dataset.labels.astype(np.int64))
    guidance = (
        float(checkpoint.config.get("sampling", {}).get("guidance", 1.0))
        if options.guidance is None
        else options.guidance
    )
    diffusion = Diffusion(checkpoint.diffusion)
    torch.manual_seed(options.seed)
    out = Path(out)
    command = command if command is not None else " ".join(sys.argv)
    data_info = {"path": str(data), "sha256": file_sha256(data), "trajectories": len(dataset)}
    teacher_model, teacher_guidance = checkpoint.model.eval(), guidance
    for parameter in teacher_model.parameters():
        parameter.requires_grad_(False)
    folders, steps, started = [], options.start_steps // 2, time.perf_counter()
    rounds: list[Round] = []  # the earlier rounds
    while steps >= options.final_steps:
        folder = out / f"steps{steps}"
        teacher_steps = 2 * steps

        def save(student, log, finished, folder=folder, steps=steps, teacher_steps=teacher_steps) -> None:
            this_round = Round(teacher_steps=teacher_steps, steps=steps, iterations=log[-1].iteration)
            training = {
                "command": command,
                "data": data_info,
                "options": dataclasses.asdict(options),
                "distillation": {
                    "teacher": TEACHER_CHECKPOINT if teacher is None else str(teacher),
                    "guidance": guidance,
                    "rounds": [dataclasses.asdict(done) for done in (*rounds, this_round)],
                },
                "seed": options.seed,
                "finished": finished,
                "final_loss": log[-1].loss,
                "wall_time_s": round(time.perf_counter() - started, 1),
                "machine": machine_info(),
                "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            }
            save_checkpoint(
                folder,
                student,
                checkpoint.kind,
                normalisation,
                diffusion=checkpoint.diffusion,
                training=training,
                sampling={"sampler": "ddim", "steps": steps, "guidance": 1.0},
            )
            atomic_write_text(folder / "loss.csv", _log_csv(log))

        teacher_model, log = distil_round(
            teacher_model,
            teacher_guidance,
            alphas_cumprod=diffusion.alphas_cumprod,
            student_steps=steps,
            data=(x_all, c_all, s_all),
            options=options,
            save=save,
        )
        for parameter in teacher_model.parameters():
            parameter.requires_grad_(False)
        teacher_guidance = 1.0  # the student has the guidance built in
        rounds.append(Round(teacher_steps=teacher_steps, steps=steps, iterations=log[-1].iteration))
        folders.append(folder)
        steps //= 2
    return folders


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--teacher", default=TEACHER_CHECKPOINT, help="teacher checkpoint folder or name")
    parser.add_argument("--data", required=True, help="training split (LaneChangeDataset npz)")
    parser.add_argument("--out", required=True, help="folder of the rounds' checkpoints (out/steps<n>)")
    defaults = DistillOptions()
    parser.add_argument(
        "--start-steps", type=int, default=defaults.start_steps, help="guided teacher's DDIM steps"
    )
    parser.add_argument(
        "--final-steps", type=int, default=defaults.final_steps, help="last student's DDIM steps"
    )
    parser.add_argument("--guidance", type=float, default=None, help="guidance built in (default: teacher's)")
    parser.add_argument(
        "--iterations", type=int, default=defaults.iterations, help="optimiser steps per round"
    )
    parser.add_argument("--minutes", type=float, default=None, help="time budget per round")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="trajectories per step")
    parser.add_argument("--lr", type=float, default=defaults.learning_rate, help="peak learning rate")
    parser.add_argument(
        "--class-balance", type=float, default=defaults.class_balance, help="weight count(class)^-x"
    )
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    try:  # bounded like every thread count, and no more than the CPUs run (see run_threads)
        torch.set_num_threads(run_threads(check_threads(args.threads, "--threads")))
    except ValueError as error:
        parser.error(str(error))
    try:
        options = DistillOptions(
            start_steps=args.start_steps,
            final_steps=args.final_steps,
            guidance=args.guidance,
            iterations=args.iterations,
            minutes=args.minutes,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            class_balance=args.class_balance,
            seed=args.seed,
        )
        folders = distil(
            args.teacher,
            args.data,
            args.out,
            options,
            command=" ".join(
                ["python -m transfusor_env.generation.distill", *(argv if argv is not None else sys.argv[1:])]
            ),
        )
    except (ValueError, FileNotFoundError) as error:
        print(f"transfusor distill: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    for folder in folders:
        print(folder)


if __name__ == "__main__":
    main()
