"""Distil the teacher's stochastic, guided sampler into a one-pass student by matching distributions.

The teacher's quality comes from a stochastic sampler (sde-dpmsolver++ on the Karras grid, with
classifier-free guidance): a sample depends on fresh noise at every step, so there is no map from
the initial noise to the sample for a student to regress on. Progressive distillation
(:mod:`transfusor_env.generation.distill`) regresses on the deterministic DDIM sampler instead and
inherits its shortfall on the rare classes. Consistency distillation likewise follows the
deterministic probability-flow ODE. So the student here is trained to match the *distribution*
of what the teacher samples, per condition, not its samples one by one:

- a bank of teacher samples: ``teacher_samples`` draws of the teacher's own sampler (its config's
  sampler, steps, grid and guidance) at each of ``conditions`` conditions (a class and an initial
  speed: the speed of a training trajectory of the class, or, for a share of them, a speed drawn
  uniformly over the range the environments ask for);
- a one-pass student, ``x0 = (z - sigma_K eps(z, K-1, class, speed)) / alpha_K`` from pure
  noise z: one DDIM step from the top of the schedule, so the student is an ordinary
  ``transfusor`` checkpoint that samples with ``ddim``, one step and guidance 1 (the teacher's
  guidance is in its samples, so it is built in);
- the loss: the energy distance (Szekely and Rizzo) between ``student_samples`` student draws and
  the teacher's draws at each condition, ``E|X - Y| - E|X - X'| / 2``, on the normalised
  increments and their running sums (the positions the coverage metric compares). It is the
  energy score, a strictly proper scoring rule (Gneiting and Raftery, JASA 2007), so its
  minimiser is the teacher's conditional distribution itself; the same principle trains
  engression's generators (Shen and Meinshausen, JRSS-B 2024) and moment-matching distillation
  (Salimans et al., NeurIPS 2024) matches the teacher's distribution rather than its paths.

The student starts from the teacher's weights. Training is resumable: the bank, the student,
its EMA, the optimiser and the step count are saved every ``checkpoint_every`` steps.

    python -m transfusor_env.generation.energy_distill --teacher transfusor \\
        --data data/default/train.npz --out runs/energy
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.optim.swa_utils import AveragedModel

from transfusor_env.files import atomic_write, atomic_write_text, complete_replacements, replace_together
from transfusor_env.generation.checkpoint import (
    TEACHER_CHECKPOINT,
    Checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from transfusor_env.generation.diffusion import Diffusion
from transfusor_env.generation.numpy_diffusion import check_threads, run_threads
from transfusor_env.generation.train import (
    ema_average,
    file_sha256,
    learning_rate_factor,
    machine_info,
    optimizer_tensors,
    restore_optimizer,
)

SPEED_RANGE = (3.0, 45.0)  # m/s, the initial speeds the environments may ask for
STUDENT_SAMPLING = {"sampler": "ddim", "steps": 1, "guidance": 1.0}
BANK_FILE = "teacher_samples.npz"
STATE_FILES = ("student_state.safetensors", "student_state.json")


@dataclass(frozen=True)
class EnergyDistillOptions:
    """What to distil and how.

    :param conditions: conditions (class, initial speed) in the teacher bank
    :param teacher_samples: teacher draws per condition
    :param student_samples: student draws per condition and step (>= 2: the energy distance
        needs pairs)
    :param batch_conditions: conditions per optimiser step
    :param iterations: optimiser steps
    :param minutes: time budget in minutes (None: none); the learning rate follows whichever of
        iterations and minutes ends first, as in training
    :param learning_rate: peak Adam learning rate
    :param warmup_steps: linear warm-up steps of the cosine schedule
    :param ema_decay: decay of the EMA of the student's weights (what is saved)
    :param speed_weight: weight of the squared error of the first longitudinal increment, which
        the asked initial speed fixes (in units of the longitudinal increments' spread); 0: none
    :param peak_jerk_weight: weight of the peak-jerk block against the others (1: alike); a
        block's weight divides its scale, so the distance sees it as if that much more precise
    :param speed_balance: a bank condition is trained on with weight count(its 5 m/s speed band)
        ** -x, so x = 1 trains every band alike (0: as drawn)
    :param class_balance: a condition's class is drawn with weight count(class) ** (1 - x), so
        x = 1 draws classes uniformly and 0 as often as the data has them
    :param uniform_speed_share: share of conditions whose speed is uniform over SPEED_RANGE
        (the rest take a training trajectory's speed)
    :param checkpoint_every: optimiser steps between saves
    :param seed: seed of the bank, the batches and the noise
    """

    conditions: int = 8192
    teacher_samples: int = 4
    student_samples: int = 4
    batch_conditions: int = 32
    iterations: int = 6000
    minutes: float | None = None
    learning_rate: float = 1e-4
    warmup_steps: int = 100
    ema_decay: float = 0.999
    speed_weight: float = 1.0
    peak_jerk_weight: float = 1.0
    speed_balance: float = 0.75
    class_balance: float = 0.5
    uniform_speed_share: float = 0.2
    checkpoint_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("conditions", "batch_conditions", "iterations", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.teacher_samples < 2:
            raise ValueError(
                "teacher_samples must be >= 2 (the features are scaled by the teacher's spread), "
                f"got {self.teacher_samples}"
            )
        if self.student_samples < 2:
            raise ValueError(
                f"student_samples must be >= 2 (the energy distance needs pairs), got {self.student_samples}"
            )
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")
        if not self.learning_rate > 0 or self.warmup_steps < 0:
            raise ValueError("learning_rate must be > 0 and warmup_steps >= 0")
        if not (math.isfinite(self.speed_weight) and self.speed_weight >= 0):
            raise ValueError(f"speed_weight must be a finite weight >= 0, got {self.speed_weight}")
        if not (math.isfinite(self.peak_jerk_weight) and self.peak_jerk_weight > 0):
            raise ValueError(f"peak_jerk_weight must be a finite weight > 0, got {self.peak_jerk_weight}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        for name in ("class_balance", "uniform_speed_share", "speed_balance"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def bank_settings(self) -> dict:
        """The options the teacher bank depends on (a bank made under others is not reused)."""
        return {
            name: getattr(self, name)
            for name in ("conditions", "teacher_samples", "class_balance", "uniform_speed_share", "seed")
        }


@dataclass(frozen=True)
class TeacherBank:
    """Teacher draws at fixed conditions, in model space.

    :param classes: (C,) class indices
    :param speed: (C,) normalised initial speeds, or None for a model that follows none
    :param samples: (C, teacher_samples, tokens, channels) normalised increments
    """

    classes: torch.Tensor
    speed: torch.Tensor | None
    samples: torch.Tensor


def draw_conditions(
    classes: np.ndarray, speeds: np.ndarray, checkpoint: Checkpoint, options: EnergyDistillOptions
) -> tuple[np.ndarray, np.ndarray]:
    """(class indices, initial speeds in m/s) of the bank's conditions.

    :param classes: (N,) class indices of the training trajectories
    :param speeds: (N,) their initial speeds in m/s
    :param checkpoint: the teacher (its class count)
    :param options: the distillation settings
    """
    rng = np.random.default_rng(options.seed)
    num_classes = checkpoint.model.config.num_classes
    counts = np.bincount(classes, minlength=num_classes).astype(np.float64)
    present = counts > 0
    weights = np.where(present, counts, 0.0) ** (1 - options.class_balance) * present
    chosen = rng.choice(num_classes, size=options.conditions, p=weights / weights.sum())
    speed = np.empty(options.conditions)
    for label in np.flatnonzero(present):
        rows = chosen == label
        speed[rows] = rng.choice(speeds[classes == label], size=int(rows.sum()))
    uniform = rng.random(options.conditions) < options.uniform_speed_share
    speed[uniform] = rng.uniform(*SPEED_RANGE, size=int(uniform.sum()))
    return chosen, speed


def sample_teacher_bank(
    checkpoint: Checkpoint,
    classes: np.ndarray,
    speeds: np.ndarray,
    options: EnergyDistillOptions,
    batch_size: int = 512,
) -> TeacherBank:
    """Draw the teacher's samples at each condition with its own sampler settings.

    :param checkpoint: the teacher
    :param classes: (C,) class indices of the conditions
    :param speeds: (C,) initial speeds in m/s
    :param options: the distillation settings (draws per condition, seed)
    :param batch_size: trajectories per sampler call
    """
    sampling = checkpoint.config.get("sampling", {})
    diffusion = Diffusion(checkpoint.diffusion)
    normalisation = checkpoint.normalisation
    speed_conditioned = checkpoint.model.config.speed_conditioned
    norm_speed = ((speeds - normalisation.speed_mean) / normalisation.speed_std).astype(np.float32)
    repeated_classes = torch.from_numpy(np.repeat(classes, options.teacher_samples).astype(np.int64))
    repeated_speed = torch.from_numpy(np.repeat(norm_speed, options.teacher_samples))
    generator = torch.Generator().manual_seed(options.seed)
    model = checkpoint.model.eval()
    parts = []
    for start in range(0, len(repeated_classes), batch_size):
        part = slice(start, start + batch_size)
        x, _ = diffusion.sample(
            model,
            repeated_classes[part],
            repeated_speed[part] if speed_conditioned else None,
            sampler=sampling.get("sampler", "dpmsolver++"),
            steps=sampling.get("steps", 10),
            guidance=float(sampling.get("guidance", 1.0)),
            spacing=sampling.get("spacing"),
            generator=generator,
        )
        parts.append(x)
    samples = torch.cat(parts).view(len(classes), options.teacher_samples, *parts[0].shape[1:])
    return TeacherBank(
        classes=torch.from_numpy(classes.astype(np.int64)),
        speed=torch.from_numpy(norm_speed) if speed_conditioned else None,
        samples=samples,
    )


def read_bank(path: str | os.PathLike) -> tuple[dict, TeacherBank]:
    """A saved bank (``OUT/teacher_samples.npz``): the settings it was drawn with, and the bank."""
    with np.load(path, allow_pickle=False) as stored:
        speed = torch.from_numpy(stored["speed"]) if stored["speed"].size else None
        bank = TeacherBank(torch.from_numpy(stored["classes"]), speed, torch.from_numpy(stored["samples"]))
        return json.loads(str(stored["settings"])), bank


def load_or_sample_bank(
    folder: Path, checkpoint: Checkpoint, data: Path, options: EnergyDistillOptions
) -> TeacherBank:
    """The bank saved in ``folder`` when it was made under the same settings, else a new one
    (saved there before training starts, so a resumed run never samples it again)."""
    from transfusor_env.data.dataset import LaneChangeDataset

    path = folder / BANK_FILE
    settings = {**options.bank_settings(), "teacher_weights_id": checkpoint.config.get("weights_id")}
    if path.is_file():
        stored_settings, bank = read_bank(path)
        if stored_settings == settings:
            return bank
    dataset = LaneChangeDataset.load(data)
    if len(dataset) == 0:
        raise ValueError(f"dataset {data} has no lane changes")
    classes, speeds = draw_conditions(
        dataset.labels.astype(np.int64), dataset.initial_speed, checkpoint, options
    )
    bank = sample_teacher_bank(checkpoint, classes, speeds, options)
    folder.mkdir(parents=True, exist_ok=True)

    def write(temporary: Path) -> None:
        with temporary.open("wb") as handle:  # a handle: np.savez would add ".npz" to a name
            np.savez(
                handle,
                settings=np.array(json.dumps(settings)),
                classes=bank.classes.numpy(),
                speed=np.zeros(0, np.float32) if bank.speed is None else bank.speed.numpy(),
                samples=bank.samples.numpy(),
            )

    atomic_write(path, write)
    return bank


def feature_blocks(x: torch.Tensor) -> list[torch.Tensor]:
    """What the distance compares, per channel (longitudinal, lateral): the normalised increments
    (speeds), their running sums (the positions' deviation from the mean increment: what ADE
    compares), their second differences (jerk) and the largest of those (the peak jerk, whose
    tail a comparison of whole vectors hardly weighs), each (..., n).

    :param x: (..., tokens, channels) normalised increments
    """
    sums, jerks = torch.cumsum(x, dim=-2), torch.diff(x, n=2, dim=-2)
    peaks = jerks.abs().amax(dim=-2, keepdim=True)
    return [block[..., channel] for block in (x, sums, jerks, peaks) for channel in range(x.shape[-1])]


def block_scales(samples: torch.Tensor) -> torch.Tensor:
    """Each block's spread among the teacher's draws at one condition, averaged over coordinates
    and conditions (standard deviation).

    Dividing by it weighs every block by how precisely the teacher fixes it given the condition:
    unscaled, the longitudinal increments (the initial speed is nearly determined by the
    condition) and the jerks (small against the spread of the positions) would hardly count, and
    a one-pass student drifts on speed following and smoothness while matching the positions.

    :param samples: (conditions, draws, tokens, channels) the teacher's draws, draws >= 2
    """
    return torch.stack([block.std(dim=1).mean() for block in feature_blocks(samples)])


def distance_features(x: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(..., features): :func:`feature_blocks` divided by their :func:`block_scales`, side by side.

    :param x: (..., tokens, channels) normalised increments
    :param scales: (blocks,) the blocks' scales
    """
    return torch.cat([block / scale for block, scale in zip(feature_blocks(x), scales, strict=True)], dim=-1)


def energy_distance(student: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Mean over conditions of ``E|X - Y| - E|X - X'| / 2`` (the energy score of the student's
    draws X against the teacher's Y, up to the teacher-only term, which has no gradient).

    :param student: (conditions, m, features) student draws, m >= 2
    :param teacher: (conditions, k, features) teacher draws
    """
    m = student.shape[1]
    across = torch.cdist(student, teacher).mean(dim=(1, 2))
    within = torch.cdist(student, student).sum(dim=(1, 2)) / (m * (m - 1))
    return (across - within / 2).mean()


def condition_weights(bank: TeacherBank, normalisation, speed_balance: float) -> torch.Tensor:
    """(conditions,) training weights of the bank's conditions: count(5 m/s speed band) ** -speed_balance.

    :param bank: the teacher bank
    :param normalisation: the checkpoint's :class:`Normalisation`
    :param speed_balance: the exponent (0: every condition alike)
    """
    if bank.speed is None or speed_balance == 0:
        return torch.ones(len(bank.classes), dtype=torch.float64)
    band = ((bank.speed.double() * normalisation.speed_std + normalisation.speed_mean) // 5).long()
    band = band - band.min()
    return torch.bincount(band).double()[band] ** -speed_balance


def first_increment(speed: torch.Tensor, normalisation) -> torch.Tensor:
    """The normalised first longitudinal increment an initial speed fixes.

    :param speed: (n,) normalised initial speeds
    :param normalisation: the checkpoint's :class:`Normalisation`
    """
    metres = (speed * normalisation.speed_std + normalisation.speed_mean) * normalisation.time_step
    return (metres - normalisation.increment_mean[0]) / normalisation.increment_std[0]


class OnePassStudent:
    """The student's sample: one DDIM step from pure noise at the schedule's top."""

    def __init__(self, alphas_cumprod: torch.Tensor) -> None:
        self.top = len(alphas_cumprod) - 1
        alpha_bar = float(alphas_cumprod[-1])
        self.alpha, self.sigma = math.sqrt(alpha_bar), math.sqrt(1 - alpha_bar)

    def __call__(
        self, network: nn.Module, noise: torch.Tensor, classes: torch.Tensor, speed: torch.Tensor | None
    ) -> torch.Tensor:
        step = torch.full((noise.shape[0],), self.top, dtype=torch.long)
        return (noise - self.sigma * network(noise, step, classes, speed)) / self.alpha


def _save_state(
    folder: Path, student: nn.Module, ema: AveragedModel, optimizer, iteration: int, log: list
) -> None:
    tensors = {f"student.{k}": v.contiguous() for k, v in student.state_dict().items()}
    tensors.update({f"ema.{k}": v.contiguous() for k, v in ema.module.state_dict().items()})
    optimizer_weights, optimizer_groups = optimizer_tensors(optimizer)
    tensors.update(optimizer_weights)
    state = {
        "iteration": iteration,
        "ema_updates": int(ema.n_averaged),
        "optimizer": optimizer_groups,
        "log": log,
    }
    # The tensors and the counters belong together: a kill between two writes must not pair them.
    replace_together(
        {
            folder / STATE_FILES[0]: lambda path: save_file(tensors, str(path)),
            folder / STATE_FILES[1]: lambda path: path.write_text(json.dumps(state), encoding="utf-8"),
        }
    )


def _load_state(folder: Path, student: nn.Module, ema: AveragedModel, optimizer) -> tuple[int, list]:
    complete_replacements(folder)
    if not all((folder / name).is_file() for name in STATE_FILES):
        return 0, []
    state = json.loads((folder / STATE_FILES[1]).read_text())
    tensors = load_file(str(folder / STATE_FILES[0]))
    student.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("student.")})
    ema.module.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    ema.n_averaged.fill_(state["ema_updates"])
    restore_optimizer(optimizer, tensors, state["optimizer"])
    return int(state["iteration"]), list(state["log"])


def distil_energy(
    teacher: str | Path | None,
    data: str | Path,
    out: str | Path,
    options: EnergyDistillOptions,
    command: str | None = None,
) -> Path:
    """Train a one-pass student; writes its checkpoint to ``out/student`` and returns that folder.

    :param teacher: teacher checkpoint folder or shipped name (None: the shipped teacher, transfusor)
    :param data: LaneChangeDataset npz file (the training split: the bank's conditions)
    :param out: run folder (the bank, the resumable state and the student)
    :param options: the distillation settings
    :param command: the command line to record (default: sys.argv)
    """
    checkpoint: Checkpoint = load_checkpoint(TEACHER_CHECKPOINT if teacher is None else teacher)
    if not checkpoint.generative.is_diffusion:
        raise ValueError(
            f"only a transfusor checkpoint can be distilled, {checkpoint.path} is a {checkpoint.kind}"
        )
    if checkpoint.config.get("training", {}).get("distillation"):
        raise ValueError(f"{checkpoint.path} is already a distilled student; distil its teacher instead")
    out, data = Path(out), Path(data)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(options.seed)
    for parameter in checkpoint.model.parameters():
        parameter.requires_grad_(False)
    bank = load_or_sample_bank(out, checkpoint, data, options)
    scales = block_scales(bank.samples)
    channels = bank.samples.shape[-1]
    scales[-channels:] /= options.peak_jerk_weight  # feature_blocks puts the peak jerks last, one per channel
    teacher_features = distance_features(bank.samples, scales)
    student = copy.deepcopy(checkpoint.model).train()
    for parameter in student.parameters():
        parameter.requires_grad_(True)
    ema = AveragedModel(student, multi_avg_fn=ema_average(options.ema_decay), use_buffers=True)
    optimizer = torch.optim.Adam(student.parameters(), lr=options.learning_rate)
    start, log = _load_state(out, student, ema, optimizer)
    one_pass = OnePassStudent(Diffusion(checkpoint.diffusion).alphas_cumprod)
    generator = torch.Generator().manual_seed(options.seed + 1 + start)
    m, shape = options.student_samples, bank.samples.shape[2:]
    weights = condition_weights(bank, checkpoint.normalisation, options.speed_balance)
    warmup = min(options.warmup_steps, options.iterations // 2)
    command = command if command is not None else " ".join(sys.argv)
    started, losses = time.perf_counter(), []
    previous_wall = log[-1]["wall_time_s"] if log else 0.0
    for iteration in range(start, options.iterations):
        index = torch.multinomial(weights, options.batch_conditions, replacement=True, generator=generator)
        classes = bank.classes[index].repeat_interleave(m)
        speed = None if bank.speed is None else bank.speed[index].repeat_interleave(m)
        noise = torch.randn((len(classes), *shape), generator=generator)
        drawn = one_pass(student, noise, classes, speed)
        energy = energy_distance(
            distance_features(drawn, scales).view(options.batch_conditions, m, -1), teacher_features[index]
        )
        speed_term = torch.zeros(())
        if speed is not None and options.speed_weight > 0:
            # The condition is the first increment itself (speed = increment / time step): the
            # energy distance would reach it slowly, one coordinate of many, so it is pinned directly.
            asked = first_increment(speed, checkpoint.normalisation)
            speed_term = (((drawn[:, 0, 0] - asked) / scales[0]) ** 2).mean()
        loss = energy + options.speed_weight * speed_term
        value = float(loss.detach())
        if not math.isfinite(value):
            raise RuntimeError(f"energy distance became {value} at step {iteration + 1}; stopped")
        wall = previous_wall + time.perf_counter() - started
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
        losses.append((float(energy.detach()), float(speed_term.detach())))
        out_of_time = options.minutes is not None and wall >= 60 * options.minutes
        last = iteration == options.iterations - 1 or out_of_time
        if (iteration + 1) % options.checkpoint_every == 0 or last:
            means = np.mean(losses, axis=0)
            log.append(
                {
                    "iteration": iteration + 1,
                    "energy_distance": round(float(means[0]), 6),
                    "speed_term": round(float(means[1]), 6),
                    "learning_rate": optimizer.param_groups[0]["lr"],
                    "wall_time_s": round(wall, 1),
                }
            )
            losses = []
            _save_student(
                out / "student", ema.module, checkpoint, options, log, last, teacher, data, command, scales
            )
            _save_state(out, student, ema, optimizer, iteration + 1, log)
        if out_of_time:
            break
    return out / "student"


def _save_student(folder, model, checkpoint, options, log, finished, teacher, data, command, scales) -> None:
    training = {
        "command": command,
        "data": {"path": str(data), "sha256": file_sha256(data)},
        "options": dataclasses.asdict(options),
        "distillation": {
            "method": "energy distance to the teacher's samples",
            "teacher": TEACHER_CHECKPOINT if teacher is None else str(teacher),
            "teacher_sampling": checkpoint.config.get("sampling", {}),
            "guidance": float(checkpoint.config.get("sampling", {}).get("guidance", 1.0)),
            "block_scales": [round(float(scale), 6) for scale in scales],
        },
        "seed": options.seed,
        "iterations": log[-1]["iteration"],
        "finished": finished,
        "final_energy_distance": log[-1]["energy_distance"],
        "wall_time_s": log[-1]["wall_time_s"],
        "machine": machine_info(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    save_checkpoint(
        folder,
        model,
        checkpoint.kind,
        checkpoint.normalisation,
        diffusion=checkpoint.diffusion,
        training=training,
        sampling=dict(STUDENT_SAMPLING),
    )
    columns = ("iteration", "energy_distance", "speed_term", "learning_rate", "wall_time_s")
    rows = [",".join(columns), *(",".join(str(row[name]) for name in columns) for row in log)]
    atomic_write_text(folder / "loss.csv", "\n".join(rows) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = EnergyDistillOptions()
    parser.add_argument("--teacher", default=TEACHER_CHECKPOINT, help="teacher checkpoint folder or name")
    parser.add_argument("--data", required=True, help="training split (LaneChangeDataset npz)")
    parser.add_argument("--out", required=True, help="run folder; the student is written to OUT/student")
    parser.add_argument("--conditions", type=int, default=defaults.conditions, help="conditions in the bank")
    parser.add_argument(
        "--teacher-samples", type=int, default=defaults.teacher_samples, help="teacher draws per condition"
    )
    parser.add_argument(
        "--student-samples", type=int, default=defaults.student_samples, help="student draws per condition"
    )
    parser.add_argument(
        "--batch-conditions", type=int, default=defaults.batch_conditions, help="conditions per step"
    )
    parser.add_argument("--iterations", type=int, default=defaults.iterations, help="optimiser steps")
    parser.add_argument("--minutes", type=float, default=None, help="time budget")
    parser.add_argument("--lr", type=float, default=defaults.learning_rate, help="peak learning rate")
    parser.add_argument(
        "--class-balance",
        type=float,
        default=defaults.class_balance,
        help="classes drawn with weight count^(1-x)",
    )
    parser.add_argument(
        "--speed-weight",
        type=float,
        default=defaults.speed_weight,
        help="weight of the initial speed's error",
    )
    parser.add_argument(
        "--peak-jerk-weight",
        type=float,
        default=defaults.peak_jerk_weight,
        help="weight of the peak-jerk block (1: as the others)",
    )
    parser.add_argument(
        "--speed-balance",
        type=float,
        default=defaults.speed_balance,
        help="train speed bands alike (1) or not (0)",
    )
    parser.add_argument(
        "--uniform-speed-share",
        type=float,
        default=defaults.uniform_speed_share,
        help=f"share of bank conditions at a speed uniform over {SPEED_RANGE[0]:g}-{SPEED_RANGE[1]:g} m/s",
    )
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    try:
        torch.set_num_threads(run_threads(check_threads(args.threads, "--threads")))
        options = EnergyDistillOptions(
            conditions=args.conditions,
            teacher_samples=args.teacher_samples,
            student_samples=args.student_samples,
            batch_conditions=args.batch_conditions,
            iterations=args.iterations,
            minutes=args.minutes,
            learning_rate=args.lr,
            class_balance=args.class_balance,
            speed_weight=args.speed_weight,
            peak_jerk_weight=args.peak_jerk_weight,
            speed_balance=args.speed_balance,
            uniform_speed_share=args.uniform_speed_share,
            seed=args.seed,
        )
        folder = distil_energy(
            args.teacher,
            args.data,
            args.out,
            options,
            command=" ".join(
                [
                    "python -m transfusor_env.generation.energy_distill",
                    *(argv if argv is not None else sys.argv[1:]),
                ]
            ),
        )
    except (ValueError, FileNotFoundError) as error:
        print(f"transfusor energy-distill: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    print(folder)


if __name__ == "__main__":
    main()
