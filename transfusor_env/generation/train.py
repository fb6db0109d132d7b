"""One training loop for the Transfusor and the CVAE.

Adam, batch 128, a cosine learning-rate schedule with linear warm-up, an EMA
of the weights (torch.optim.swa_utils; the EMA weights are what a checkpoint stores for
sampling), gradient clipping, a tqdm bar with the loss, a CSV loss log per epoch (and
TensorBoard when it is installed), periodic checkpoints with resumable training state
(safetensors + JSON, no pickles) and a stop with a clear message on a non-finite loss, which
keeps the last good checkpoint. The cosine schedule runs over ``epochs``; with a time budget
(``minutes``) it runs over whichever ends first, the epochs or the minutes, so that a run cut
short by the budget still ends at a low learning rate (on a busy CPU the number of epochs then
varies: the checkpoint records how many there were).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch.optim.swa_utils import AveragedModel
from tqdm import tqdm

from transfusor_env.files import AlreadyTrained, atomic_write_text, move_aside, read_json, run_folder_lock
from transfusor_env.generation.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    Normalisation,
    build_model,
    check_tensor_values,
    non_finite_tensors,
    save_checkpoint,
    save_tensors,
)
from transfusor_env.generation.checkpoint_files import (
    _check_fields,
    _is_int,
    _is_number,
    check_hyperparameters,
    check_normalisation,
)
from transfusor_env.generation.models import MODEL_KINDS
from transfusor_env.generation.schedule import check_precision
from transfusor_env.labels import LABELS, TIME_STEP
from transfusor_env.limits import MAX_LEARNING_RATE

STATE_WEIGHTS = "training_state.safetensors"
STATE_JSON = "training_state.json"
SNAPSHOTS = "snapshots"  # folder of the kept periodic checkpoints
LOSS_LOG = "loss.csv"


class TrainingDiverged(RuntimeError):
    """The loss or the weights became NaN or infinite; the last good checkpoint is kept."""


# What a user can change on the command line, named as `transfusor train` names it, for messages.
OPTION_FLAGS = {
    "learning_rate": "--lr",
    "hyperparameters": "the model size",
    "sampling": "--sampler/--spacing",
}


@dataclass
class TrainOptions:
    """What to train and how.

    :param model: ``"transfusor"`` or ``"cvae"``
    :param speed_conditioned: condition on the initial speed too
    :param epochs: (maximum) passes over the data
    :param minutes: time budget in minutes (None: none); training stops at the first epoch end
        after it, and the learning-rate schedule follows the budget
    :param batch_size: trajectories per step
    :param learning_rate: peak Adam learning rate
    :param warmup_steps: linear warm-up steps of the cosine schedule
    :param ema_decay: decay of the exponential moving average of the weights
    :param seed: seed of the initialisation, the batches and the noise
    :param class_balance: sampling weight of a trajectory is count(class) ** -class_balance:
        0 = uniform over trajectories (the paper), 1 = uniform over classes
    :param checkpoint_every: epochs between periodic checkpoints
    :param keep_snapshots: also keep a copy of every periodic checkpoint in
        ``out/snapshots/epoch_NNNN`` (to measure coverage against epochs)
    :param gate: gate of the condition-induced layers: ``"condition"`` or ``"x"``
    :param schedule: beta schedule of the diffusion: ``"linear"`` or ``"cosine"``
    :param precision: ``"float32"`` or ``"bfloat16"`` (CPU autocast of forward and backward)
    :param grad_clip: maximum gradient norm
    :param hyperparameters: overrides of the model's hyper-parameters (e.g. a tiny test model)
    :param sampling: default sampler settings stored in a Transfusor checkpoint (guidance 2:
        on the default corpus it raised aggressiveness control from 88 % to 99 % at equal
        coverage)
    """

    model: str = "transfusor"
    speed_conditioned: bool = False
    epochs: int = 200
    minutes: float | None = None
    batch_size: int = 128
    learning_rate: float = 1e-3
    warmup_steps: int = 200
    ema_decay: float = 0.999
    seed: int = 0
    class_balance: float = 0.0
    checkpoint_every: int = 25
    keep_snapshots: bool = False
    gate: str = "condition"
    schedule: str = "linear"
    precision: str = "float32"
    grad_clip: float = 1.0
    hyperparameters: dict = field(default_factory=dict)
    sampling: dict = field(default_factory=lambda: {"sampler": "dpmsolver++", "steps": 10, "guidance": 2.0})

    def __post_init__(self) -> None:
        if self.model not in MODEL_KINDS:
            raise ValueError(f"unknown model {self.model!r}; valid choices: {', '.join(MODEL_KINDS)}")
        for name in ("epochs", "batch_size", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")
        if not 0 < self.learning_rate <= MAX_LEARNING_RATE:
            raise ValueError(
                f"learning_rate (--lr) must be in (0, {MAX_LEARNING_RATE:g}], got {self.learning_rate}"
            )
        if not math.isfinite(self.grad_clip) or self.grad_clip <= 0 or self.warmup_steps < 0:
            raise ValueError("grad_clip must be finite and > 0, warmup_steps >= 0")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0 <= self.class_balance <= 1:
            raise ValueError(f"class_balance must be in [0, 1], got {self.class_balance}")
        check_precision(self.precision)

    def model_hyperparameters(self) -> dict:
        hyperparameters = {"gate": self.gate, "num_classes": len(LABELS)}
        if self.speed_conditioned:
            hyperparameters["speed_dim"] = 64
        hyperparameters.update(self.hyperparameters)
        return hyperparameters


def machine_info() -> dict:
    """Where a run happened: platform, CPU, cores, torch version and threads."""
    cpu = platform.processor()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (which data a checkpoint was trained on)."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def train(
    data: str | os.PathLike,
    out: str | os.PathLike,
    options: TrainOptions,
    resume: bool = False,
    command: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Train on a lane-change dataset file (all of it: pass the training split's file).

    :param data: LaneChangeDataset npz file
    :param out: checkpoint folder
    :param options: what to train and how
    :param resume: continue from the training state in ``out``
    :param command: the command line to record (default: sys.argv)
    :param progress: show a tqdm progress bar
    :param overwrite: start afresh in an ``out`` that holds a checkpoint (else that is an error)
    """
    from transfusor_env.data.dataset import LaneChangeDataset

    data = Path(data)
    dataset = LaneChangeDataset.load(data)
    if len(dataset) == 0:
        raise ValueError(f"dataset {data} has no lane changes")
    data_info = {
        "path": str(data),
        "sha256": file_sha256(data),
        "trajectories": len(dataset),
        "class_counts": {LABELS[c]: int((dataset.labels == c).sum()) for c in range(len(LABELS))},
    }
    return fit(
        dataset.increments,
        dataset.labels,
        out,
        options,
        resume=resume,
        command=command,
        data_info=data_info,
        time_step=float(np.median(dataset.time_step)),
        progress=progress,
        overwrite=overwrite,
    )


def _trim_loss_log(path: Path, epoch: int) -> None:
    """Keep the header and the rows of epochs 1..epoch: what a run logged after its last checkpoint
    (cut short by a failed write or a kill) is dropped, so the log and the checkpoint agree."""
    with path.open(newline="") as handle:
        rows = list(csv.reader(handle))
    kept = rows[:1] + [
        row for row in rows[1:] if len(row) == len(rows[0]) and row[0].isdigit() and int(row[0]) <= epoch
    ]
    buffer = io.StringIO()
    csv.writer(buffer).writerows(kept)
    atomic_write_text(path, buffer.getvalue())


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """An optimiser's state as safetensors-ready tensors (``optimizer.{index}.{name}``, copies on the
    CPU) and its parameter groups (JSON-ready), for a resume state without pickle.

    :param optimizer: the optimiser whose state to save
    """
    state = optimizer.state_dict()
    tensors = {
        f"optimizer.{index}.{name}": torch.as_tensor(value).detach().cpu().clone().contiguous()
        for index, values in state["state"].items()
        for name, value in values.items()
    }
    return tensors, state["param_groups"]


def restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict, groups: list) -> None:
    """Load into ``optimizer`` the state :func:`optimizer_tensors` saved.

    :param optimizer: the optimiser to restore (built over the same parameters)
    :param tensors: the saved tensors; keys not starting with ``optimizer.`` are ignored
    :param groups: the saved parameter groups
    """
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def ema_average(decay: float) -> Callable[[list, list, torch.Tensor], None]:
    """The EMA step of ``AveragedModel(multi_avg_fn=...)``, with warm-up: decay
    min(decay, (1 + n) / (10 + n)) after n updates, so that a short run's average is not
    dominated by its random initial weights.

    :param decay: the decay the warm-up reaches
    """

    def update(averaged: list, current: list, num_averaged: torch.Tensor) -> None:
        n = float(num_averaged)
        weight = 1 - min(decay, (1 + n) / (10 + n))
        torch._foreach_lerp_(averaged, current, weight)

    return update


def learning_rate_factor(step: int, progress: float, warmup_steps: int) -> float:
    """Learning-rate factor: linear warm-up, then cosine decay over the run's progress.

    :param step: optimiser steps taken
    :param progress: share of the run done, 0..1 (more counts as 1)
    :param warmup_steps: steps of the linear warm-up (0: none)
    """
    warmup = min(1.0, (step + 1) / warmup_steps) if warmup_steps else 1.0
    return warmup * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def _checked_arrays(increments: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 increments and int64 class indices, or ValueError naming what is wrong."""
    increments = np.asarray(increments, dtype=np.float32)
    labels = np.asarray(labels, dtype=np.int64)
    if increments.ndim != 3 or increments.shape[2] != 2 or len(increments) != len(labels):
        raise ValueError(
            f"need (N, T, 2) increments and (N,) labels, got {increments.shape} and {labels.shape}"
        )
    if not np.isfinite(increments).all():
        raise ValueError("increments contain NaN or infinite values")
    if labels.min() < 0 or labels.max() >= len(LABELS):
        raise ValueError(f"class indices must be in 0..{len(LABELS) - 1}")
    return increments, labels


def _run_files(out: Path) -> list[str]:
    """The files that make ``out`` hold a training run."""
    return [name for name in (CONFIG_FILE, STATE_JSON, LOSS_LOG) if (out / name).exists()]


def _prepare_folder(out: Path, resume: bool, overwrite: bool) -> dict | None:
    """Check ``out`` for the run asked for; the saved training state to resume, None for a fresh run.

    A fresh run in a folder that holds a run needs ``overwrite``; nothing is removed here: the old
    run is moved aside whole (:func:`fit`) once the new one has been validated. The state to resume
    is checked (:func:`_read_state_json`) before anything is written.
    """
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite replaces it: give one")
    existing = _run_files(out)
    if existing and not resume and not overwrite:
        raise ValueError(
            f"{out} already holds a training run ({', '.join(existing)}); pass --resume to "
            "continue it or --overwrite to replace it"
        )
    if not resume:
        return None
    if not (out / STATE_JSON).is_file() or not (out / STATE_WEIGHTS).is_file():
        raise FileNotFoundError(f"--resume: {out} has no {STATE_JSON}/{STATE_WEIGHTS}")
    return _read_state_json(out / STATE_JSON)


def _read_state_json(path: Path) -> dict:
    """``training_state.json``, every value the resumed run uses checked, or ValueError naming the file.

    :param path: the state file
    """
    state = read_json(path)
    if not isinstance(state, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(state).__name__}")
    keys = ("options", "normalisation", "epoch", "global_step", "wall_time_s", "param_groups")
    missing = [key for key in keys if key not in state]
    if missing:
        raise ValueError(f"{path} lacks the key(s) {missing}; the resume state is damaged: start afresh")
    for key in ("epoch", "global_step"):
        if not _is_int(state[key]) or state[key] < 0:
            raise ValueError(f"{path}: {key} must be an integer >= 0, got {state[key]!r}")
    if not _is_number(state["wall_time_s"]) or state["wall_time_s"] < 0:
        raise ValueError(f"{path}: wall_time_s must be a number >= 0, got {state['wall_time_s']!r}")
    groups = state["param_groups"]
    if not isinstance(groups, list) or not groups or not all(isinstance(group, dict) for group in groups):
        raise ValueError(f"{path}: param_groups must be a list of the optimiser's parameter groups")
    stored = _check_fields(state["options"], TrainOptions, f"{path}: options")
    for key in ("hyperparameters", "sampling"):  # typed `dict`, which _check_fields leaves alone
        if key in stored and not isinstance(stored[key], dict):
            raise ValueError(f"{path}: options.{key} must be a JSON object, got {stored[key]!r}")
    try:
        options = TrainOptions(**stored)
        check_hyperparameters(
            options.model, options.model_hyperparameters(), f"{path}: options.hyperparameters"
        )
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: options: {error}") from None
    check_normalisation(state["normalisation"], options.speed_conditioned, f"{path}: normalisation")
    return state


def _resumed_options(out: Path, state: dict, given: TrainOptions) -> TrainOptions:
    """The options a resumed run goes on with: its own, but for the epochs and the time budget.

    Other settings given for the resume (a new learning rate, batch size, model) cannot apply to a
    run half done, so they are kept as they were, and a line on stderr says which.
    """
    stored = TrainOptions(**{**state["options"], "epochs": given.epochs, "minutes": given.minutes})
    kept = [
        f"{OPTION_FLAGS.get(item.name, '--' + item.name.replace('_', '-'))} {getattr(stored, item.name)!r} "
        f"(not {getattr(given, item.name)!r})"
        for item in dataclasses.fields(TrainOptions)
        if getattr(stored, item.name) != getattr(given, item.name)
    ]
    if kept:
        print(
            f"resume: {out} goes on with the settings it was started with: {', '.join(kept)}; "
            "only --epochs and --minutes change on a resume (--overwrite starts afresh with new ones)",
            file=sys.stderr,
        )
    return stored


def _check_same_data(out: Path, data_info: dict | None) -> None:
    """A resumed run goes on with the data it was trained on (its checkpoint's recorded hash)."""
    config = read_json(out / CONFIG_FILE)
    training = config.get("training") if isinstance(config, dict) else None
    recorded = (training.get("data") if isinstance(training, dict) else None) or {}
    if not isinstance(recorded, dict):
        raise ValueError(f"{out / CONFIG_FILE}: training.data must be an object, got {recorded!r}")
    if data_info and recorded.get("sha256") and data_info.get("sha256") != recorded["sha256"]:
        raise ValueError(
            f"--resume: {out} was trained on {recorded.get('path')} (sha256 {recorded['sha256'][:12]}...), "
            f"not on {data_info.get('path')} (sha256 {str(data_info.get('sha256'))[:12]}...): resume "
            "with the same data, or start afresh with --overwrite"
        )


class _LossLog:
    """``loss.csv``, one row per epoch (and TensorBoard when it is installed), as a context manager.

    :param out: the run's folder
    :param resume_at: the epoch a resumed run continues from (the log is cut back to it); None
        starts a new log
    """

    HEADER = ("epoch", "step", "loss", "learning_rate", "wall_time_s")

    def __init__(self, out: Path, resume_at: int | None) -> None:
        self.path = out / LOSS_LOG
        new = resume_at is None or not self.path.is_file()
        if not new:
            _trim_loss_log(self.path, resume_at)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(str(out / "tensorboard"))
        except ImportError:  # TensorBoard is optional
            self.tensorboard = None
        self.file = self.path.open("w" if new else "a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(self.HEADER)

    def __enter__(self) -> _LossLog:
        return self

    def __exit__(self, *exception) -> None:
        self.file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()

    def write(self, epoch: int, step: int, loss: float, learning_rate: float, wall: float) -> None:
        """Log one epoch's mean loss and its last learning rate."""
        self.csv.writerow([epoch, step, f"{loss:.6f}", f"{learning_rate:.3e}", f"{wall:.1f}"])
        self.file.flush()
        if self.tensorboard is not None:
            self.tensorboard.add_scalar("loss", loss, step)
            self.tensorboard.add_scalar("learning_rate", learning_rate, step)

    def cut_back(self, epoch: int) -> None:
        """Drop the rows after ``epoch`` (those the checkpoint on disk lacks); errors are ignored."""
        self.file.flush()
        with contextlib.suppress(OSError):
            _trim_loss_log(self.path, epoch)


class _TrainingRun:
    """One run's model, EMA, optimiser, noise, data and counters, cut as stable-baselines3 cuts
    ``learn``: set up here, :meth:`resume`, then :meth:`learn` runs :meth:`train_epoch` and
    :meth:`save`.

    :param increments: (N, 15, 2) checked increments in metres
    :param labels: (N,) checked class indices
    :param options: what to train and how
    :param normalisation: the statistics of the data (a resumed run's own)
    :param out: checkpoint folder
    :param command: the command line to record
    :param data_info: description of the data to record
    """

    def __init__(
        self,
        increments: np.ndarray,
        labels: np.ndarray,
        *,
        options: TrainOptions,
        normalisation: Normalisation,
        out: Path,
        command: str,
        data_info: dict | None,
    ) -> None:
        self.options, self.normalisation, self.out, self.command = options, normalisation, out, command
        torch.manual_seed(options.seed)  # the network's initial weights
        self.generator = torch.Generator().manual_seed(options.seed)  # batches and loss noise
        self.x_all, self.s_all = map(torch.from_numpy, normalisation.normalise(increments))
        self.c_all = torch.from_numpy(labels)
        self.data_info = data_info or {"trajectories": len(self.x_all)}
        network = build_model(options.model, options.model_hyperparameters())
        if increments.shape[1] != network.config.tokens:
            raise ValueError(
                f"the model takes {network.config.tokens} points, data has {increments.shape[1]}"
            )
        self.model = MODEL_KINDS[options.model].for_training(network, options.schedule)
        self.ema = AveragedModel(network, multi_avg_fn=ema_average(options.ema_decay), use_buffers=True)
        self.optimizer = torch.optim.Adam(network.parameters(), lr=options.learning_rate)
        self.total_steps = options.epochs * math.ceil(len(self.x_all) / options.batch_size)
        self.warmup_steps = min(options.warmup_steps, self.total_steps // 2)
        counts = np.bincount(labels, minlength=len(LABELS)).astype(np.float64)
        self.sample_weights = torch.from_numpy(counts[labels] ** -options.class_balance)
        self.epoch, self.global_step = 0, 0
        self.saved_epoch: int | None = None  # the epoch of the checkpoint on disk
        self.elapsed_before, self.started = 0.0, time.perf_counter()  # started: reset by learn

    def resume(self, state: dict) -> None:
        """Continue where the saved training state (``training_state.json``'s document) left off.

        Everything is checked before it is used, and before anything is written: a damaged or
        foreign ``training_state.safetensors`` is a ValueError naming it, as are weights that are
        not finite or beyond any trained model's (resuming them would overwrite the good checkpoint).
        """
        path = self.out / STATE_WEIGHTS
        try:
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as error:
            raise ValueError(f"{path} is not a readable safetensors file ({error}); start afresh") from None
        rng = tensors.get("rng")
        expected_rng = torch.Generator().get_state()
        if rng is None or rng.dtype != expected_rng.dtype or rng.shape != expected_rng.shape:
            raise ValueError(f"{path} lacks the random generator's state 'rng' (or it is not one)")
        weights = {k: v for k, v in tensors.items() if k.startswith(("model.", "ema."))}
        check_tensor_values(weights, path)
        # The optimiser's moments must be finite too; their step counts may well exceed the
        # weights' magnitude bound, so they are checked for finiteness only.
        not_finite = non_finite_tensors(tensors)
        if not_finite:
            raise ValueError(f"{path}: tensor(s) {not_finite[:5]} hold NaN or infinite values")
        try:
            self.model.network.load_state_dict(
                {k[6:]: v for k, v in weights.items() if k.startswith("model.")}
            )
            self.ema.load_state_dict({k[4:]: v for k, v in weights.items() if k.startswith("ema.")})
            restore_optimizer(self.optimizer, tensors, state["param_groups"])
        except (RuntimeError, ValueError, KeyError, TypeError) as error:
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise ValueError(
                f"{path} does not hold the state of the {self.options.model} its {STATE_JSON} "
                f"describes ({first_line}); start afresh"
            ) from None
        self.generator.set_state(rng)
        self.epoch, self.global_step = state["epoch"], state["global_step"]
        self.saved_epoch = self.epoch
        self.elapsed_before = state["wall_time_s"]

    def wall(self) -> float:
        """Seconds of training so far, those of the runs this one resumes included."""
        return self.elapsed_before + time.perf_counter() - self.started

    def train_epoch(self) -> float:
        """One pass over the data in a fresh random order; returns the mean loss of its steps."""
        options = self.options
        if options.class_balance > 0:
            order = torch.multinomial(
                self.sample_weights, len(self.x_all), replacement=True, generator=self.generator
            )
        else:
            order = torch.randperm(len(self.x_all), generator=self.generator)
        losses = [
            self._train_step(order[start : start + options.batch_size])
            for start in range(0, len(order), options.batch_size)
        ]
        self.epoch += 1
        return float(np.mean(losses))

    def _train_step(self, index: torch.Tensor) -> float:
        """One optimiser step on the trajectories at ``index``; returns its loss."""
        options = self.options
        speed = self.s_all[index] if options.speed_conditioned else None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=options.precision == "bfloat16"):
            loss = self.model.loss(self.x_all[index], self.c_all[index], speed, self.generator)
        value = float(loss.detach())
        if not math.isfinite(value):
            # `transfusor train` has --lr and --warmup-steps; precision is TrainOptions' only.
            precision = " or precision='float32'" if options.precision == "bfloat16" else ""
            raise TrainingDiverged(
                f"training loss became {value} at epoch {self.epoch + 1}, "
                f"step {self.global_step + 1}; stopped. The last good checkpoint "
                f"(epoch {self.saved_epoch}) is kept in {self.out}; "
                f"try a lower --lr or a longer --warmup-steps{precision}"
            )
        # The share of the run done: of its steps, or of its time budget when that ends first.
        done = self.global_step / self.total_steps
        if options.minutes is not None:
            done = max(done, self.wall() / (60 * options.minutes))
        factor = learning_rate_factor(self.global_step, done, self.warmup_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = options.learning_rate * factor
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.network.parameters(), options.grad_clip)
        self.optimizer.step()
        self.ema.update_parameters(self.model.network)
        self.global_step += 1
        return value

    def learn(self, progress: bool) -> None:
        """Train until ``options.epochs`` (or the time budget), logging every epoch and saving
        every ``checkpoint_every`` epochs and at the end.

        :param progress: show a tqdm progress bar
        """
        options = self.options
        self.out.mkdir(parents=True, exist_ok=True)
        bar = tqdm(
            total=options.epochs,
            initial=self.epoch,
            disable=not progress,
            unit="epoch",
            desc=f"train {options.model}",
        )
        with _LossLog(self.out, self.saved_epoch) as log, bar:
            self.started = time.perf_counter()
            self.model.network.train()
            while self.epoch < options.epochs:
                last_loss = self.train_epoch()
                wall, learning_rate = self.wall(), self.optimizer.param_groups[0]["lr"]
                log.write(self.epoch, self.global_step, last_loss, learning_rate, wall)
                bar.set_postfix(loss=f"{last_loss:.4f}", lr=f"{learning_rate:.1e}")
                bar.update(1)
                out_of_time = options.minutes is not None and wall >= 60 * options.minutes
                if self.epoch % options.checkpoint_every == 0 or self.epoch == options.epochs or out_of_time:
                    self.save(final=self.epoch == options.epochs or out_of_time, last_loss=last_loss, log=log)
                if out_of_time:
                    break

    def save(self, final: bool, last_loss: float, log: _LossLog) -> None:
        """Write the checkpoint (EMA weights) and the training state to resume from, as one group.

        :param final: whether the run ends here
        :param last_loss: the mean loss of the last epoch
        :param log: the loss log, cut back to the previous checkpoint if the write fails
        """
        options, wall = self.options, self.wall()
        training = {
            "command": self.command,
            "data": self.data_info,
            "options": dataclasses.asdict(options),
            "seed": options.seed,
            "epochs": self.epoch,
            "steps": self.global_step,
            "finished": final,
            "final_epoch_loss": last_loss,
            "wall_time_s": round(wall, 1),
            "machine": machine_info(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        tensors = {f"model.{k}": v.detach().clone() for k, v in self.model.network.state_dict().items()}
        tensors.update({f"ema.{k}": v.detach().clone() for k, v in self.ema.state_dict().items()})
        try:  # before anything is written: a diverged model must not replace the last good one
            check_tensor_values(tensors, f"the weights of epoch {self.epoch}")
        except ValueError as error:
            log.cut_back(self.saved_epoch or 0)
            raise TrainingDiverged(
                f"{error}; stopped. The last good checkpoint (epoch {self.saved_epoch}) is kept in "
                f"{self.out}; try a lower --lr or a longer --warmup-steps"
            ) from None
        saved_optimizer, param_groups = optimizer_tensors(self.optimizer)
        tensors.update(saved_optimizer)
        tensors["rng"] = self.generator.get_state()
        state = {
            "options": dataclasses.asdict(options),
            "normalisation": self.normalisation.to_json(),
            "epoch": self.epoch,
            "global_step": self.global_step,
            "wall_time_s": wall,
            "param_groups": param_groups,
        }
        # One group with the checkpoint: the training state never disagrees with it.
        training_state = {
            self.out / STATE_WEIGHTS: lambda p: save_tensors(tensors, p),
            self.out / STATE_JSON: lambda p: p.write_text(json.dumps(state, indent=2) + "\n"),
        }
        try:
            save_checkpoint(
                self.out,
                self.ema.module,
                options.model,
                self.normalisation,
                diffusion=self.model.diffusion_config,
                training=training,
                sampling=options.sampling if self.model.is_diffusion else {},
                also=training_state,
            )
        except OSError:  # save_tensors turns safetensors' own write errors into OSError
            log.cut_back(self.saved_epoch or 0)  # the previous checkpoint stands
            raise
        self.saved_epoch = self.epoch
        if options.keep_snapshots:
            snapshot = self.out / SNAPSHOTS / f"epoch_{self.epoch:04d}"
            snapshot.mkdir(parents=True, exist_ok=True)
            for name in (CONFIG_FILE, WEIGHTS_FILE):
                shutil.copy2(self.out / name, snapshot / name)


def fit(
    increments: np.ndarray,
    labels: np.ndarray,
    out: str | os.PathLike,
    options: TrainOptions,
    resume: bool = False,
    command: str | None = None,
    data_info: dict | None = None,
    time_step: float = TIME_STEP,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Train on arrays: (N, 15, 2) increments in metres and (N,) class indices.

    :param increments: (N, 15, 2) increments in metres
    :param labels: (N,) class indices into LABELS
    :param out: checkpoint folder
    :param options: what to train and how (a resumed run keeps its own, but for epochs and minutes)
    :param resume: continue from the training state in ``out``
    :param command: the command line to record (default: sys.argv)
    :param data_info: description of the data to record in the checkpoint
    :param time_step: seconds between trajectory points (a resumed run keeps its normalisation's)
    :param progress: show a tqdm progress bar
    :param overwrite: start afresh in an ``out`` that holds a checkpoint (else that is an error)
    """
    increments, labels = _checked_arrays(increments, labels)
    out = Path(out)
    with run_folder_lock(out.resolve()):
        return _fit_locked(
            increments, labels, out, options, resume, command, data_info, time_step, progress, overwrite
        )


def _fit_locked(
    increments: np.ndarray,
    labels: np.ndarray,
    out: Path,
    options: TrainOptions,
    resume: bool,
    command: str | None,
    data_info: dict | None,
    time_step: float,
    progress: bool,
    overwrite: bool,
) -> Path:
    """:func:`fit` while holding ``out``'s lock: validate everything, then replace or resume."""
    saved_state = _prepare_folder(out, resume, overwrite)
    if saved_state is not None:
        _check_same_data(out, data_info)
    if saved_state is None:
        normalisation = Normalisation.fit(increments, labels, time_step)
        # Refused now, not after training: the checkpoint loader would refuse these statistics.
        check_normalisation(
            normalisation.to_json(), options.speed_conditioned, "the training data's statistics"
        )
    else:
        options = _resumed_options(out, saved_state, options)
        normalisation = Normalisation(**saved_state["normalisation"])
    command = command if command is not None else " ".join(sys.argv)
    run = _TrainingRun(
        increments,
        labels,
        options=options,
        normalisation=normalisation,
        out=out,
        command=command,
        data_info=data_info,
    )
    if saved_state is not None:
        run.resume(saved_state)
        if run.epoch >= options.epochs:
            raise AlreadyTrained(
                f"--resume: {out} is already at epoch {run.epoch}, not before --epochs {options.epochs}: "
                f"nothing to train, its checkpoint is unchanged; give --epochs above {run.epoch} to go on"
            )
    elif overwrite and _run_files(out):
        # Only now, with the new run's data, options and model checked: the old run stays whole.
        run.out = out.resolve()  # a relative out (say '.') would follow the renamed folder
        aside = move_aside(run.out)
        print(f"the previous run in {out} was moved to {aside}", file=sys.stderr)
    run.learn(progress)
    return out
