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
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch.optim.swa_utils import AveragedModel
from tqdm import tqdm

from transfusor_env.files import atomic_write_text
from transfusor_env.generation.checkpoint import (
    CONFIG_FILE,
    MODEL_KINDS,
    Normalisation,
    build_model,
    save_checkpoint,
)
from transfusor_env.generation.diffusion import Diffusion, DiffusionConfig
from transfusor_env.labels import LABELS, TIME_STEP

STATE_WEIGHTS = "training_state.safetensors"
STATE_JSON = "training_state.json"
LOSS_LOG = "loss.csv"


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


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
        if not self.learning_rate > 0 or self.warmup_steps < 0 or self.grad_clip <= 0:
            raise ValueError("learning_rate and grad_clip must be > 0, warmup_steps >= 0")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0 <= self.class_balance <= 1:
            raise ValueError(f"class_balance must be in [0, 1], got {self.class_balance}")
        if self.precision not in ("float32", "bfloat16"):
            raise ValueError(f"unknown precision {self.precision!r}; valid: float32, bfloat16")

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


def _file_sha256(path: Path) -> str:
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
        "sha256": _file_sha256(data),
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


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict, dict]:
    state = optimizer.state_dict()
    tensors = {}
    for index, values in state["state"].items():
        for name, value in values.items():
            tensors[f"optimizer.{index}.{name}"] = torch.as_tensor(value).clone()
    return tensors, {"param_groups": state["param_groups"]}


def _restore_optimizer(optimizer: torch.optim.Optimizer, tensors: dict, groups: list) -> None:
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def _ema_update(decay: float):
    """EMA step with warm-up: decay min(decay, (1 + n) / (10 + n)) after n updates, so that a
    short run's average is not dominated by its random initial weights."""

    def update(averaged: list, current: list, num_averaged: torch.Tensor) -> None:
        n = float(num_averaged)
        weight = 1 - min(decay, (1 + n) / (10 + n))
        torch._foreach_lerp_(averaged, current, weight)

    return update


def _schedule(step: int, progress: float, warmup_steps: int) -> float:
    """Learning-rate factor: linear warm-up, then cosine decay over the run's progress 0..1."""
    warmup = min(1.0, (step + 1) / warmup_steps) if warmup_steps else 1.0
    return warmup * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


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
    :param options: what to train and how
    :param resume: continue from the training state in ``out``
    :param command: the command line to record (default: sys.argv)
    :param data_info: description of the data to record in the checkpoint
    :param time_step: seconds between trajectory points
    :param progress: show a tqdm progress bar
    :param overwrite: start afresh in an ``out`` that holds a checkpoint (else that is an error)
    """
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
    out = Path(out)
    state_json = out / STATE_JSON
    state_weights = out / STATE_WEIGHTS
    saved_state = None
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite replaces it: give one")
    existing = [name for name in (CONFIG_FILE, STATE_JSON, LOSS_LOG) if (out / name).exists()]
    if existing and not resume:
        if not overwrite:
            raise ValueError(
                f"{out} already holds a training run ({', '.join(existing)}); pass --resume to "
                "continue it or --overwrite to replace it"
            )
        # A fresh run must not be resumable from the old run's state.
        for name in (STATE_JSON, STATE_WEIGHTS):
            (out / name).unlink(missing_ok=True)
    if resume:
        if not state_json.is_file() or not state_weights.is_file():
            raise FileNotFoundError(f"--resume: {out} has no {STATE_JSON}/{STATE_WEIGHTS}")
        saved_state = json.loads(state_json.read_text())
        stored = dict(saved_state["options"])
        stored.update(epochs=options.epochs, minutes=options.minutes)
        options = TrainOptions(**stored)

    torch.manual_seed(options.seed)
    generator = torch.Generator().manual_seed(options.seed)
    normalisation = (
        Normalisation(**saved_state["normalisation"])
        if saved_state
        else Normalisation.fit(increments, labels, time_step)
    )
    x_all = torch.from_numpy(
        (increments - np.float32(normalisation.increment_mean)) / np.float32(normalisation.increment_std)
    )
    c_all = torch.from_numpy(labels)
    s_all = torch.from_numpy(
        ((increments[:, 0, 0] / time_step - normalisation.speed_mean) / normalisation.speed_std).astype(
            np.float32
        )
    )
    hyperparameters = options.model_hyperparameters()
    model = build_model(options.model, hyperparameters)
    if increments.shape[1] != model.config.tokens:
        raise ValueError(f"the model takes {model.config.tokens} points, data has {increments.shape[1]}")
    diffusion_config = DiffusionConfig(schedule=options.schedule) if options.model == "transfusor" else None
    diffusion = Diffusion(diffusion_config) if diffusion_config else None
    ema = AveragedModel(model, multi_avg_fn=_ema_update(options.ema_decay), use_buffers=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=options.learning_rate)
    steps_per_epoch = math.ceil(len(x_all) / options.batch_size)
    total_steps = options.epochs * steps_per_epoch
    warmup_steps = min(options.warmup_steps, total_steps // 2)
    epoch, global_step, elapsed_before = 0, 0, 0.0
    if saved_state:
        tensors = load_file(str(state_weights))
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        ema.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
        _restore_optimizer(optimizer, tensors, saved_state["param_groups"])
        generator.set_state(tensors["rng"])
        epoch, global_step = saved_state["epoch"], saved_state["global_step"]
        elapsed_before = saved_state["wall_time_s"]
    counts = np.bincount(labels, minlength=len(LABELS)).astype(np.float64)
    sample_weights = torch.from_numpy(counts[labels] ** -options.class_balance)

    saved = {"epoch": epoch if resume else None}

    def record(final: bool, last_loss: float) -> None:
        wall = elapsed_before + time.perf_counter() - started
        training = {
            "command": command if command is not None else " ".join(sys.argv),
            "data": data_info or {"trajectories": len(x_all)},
            "options": dataclasses.asdict(options),
            "seed": options.seed,
            "epochs": epoch,
            "steps": global_step,
            "finished": final,
            "final_epoch_loss": last_loss,
            "wall_time_s": round(wall, 1),
            "machine": machine_info(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        tensors = {f"model.{k}": v.detach().clone() for k, v in model.state_dict().items()}
        tensors.update({f"ema.{k}": v.detach().clone() for k, v in ema.state_dict().items()})
        optimizer_tensors, optimizer_groups = _optimizer_tensors(optimizer)
        tensors.update(optimizer_tensors)
        tensors["rng"] = generator.get_state()
        state = {
            "options": dataclasses.asdict(options),
            "normalisation": normalisation.to_json(),
            "epoch": epoch,
            "global_step": global_step,
            "wall_time_s": wall,
            **optimizer_groups,
        }
        # One group with the checkpoint: the training state never disagrees with it.
        training_state = {
            state_weights: lambda p: save_file(tensors, str(p)),
            state_json: lambda p: p.write_text(json.dumps(state, indent=2) + "\n"),
        }
        try:
            save_checkpoint(
                out,
                ema.module,
                options.model,
                normalisation,
                diffusion_config,
                training,
                options.sampling if options.model == "transfusor" else {},
                also=training_state,
            )
        except OSError:
            # The previous checkpoint stands: the log must not list epochs it lacks.
            log_file.flush()
            with contextlib.suppress(OSError):
                _trim_loss_log(log_path, saved["epoch"] or 0)
            raise
        saved["epoch"] = epoch

    out.mkdir(parents=True, exist_ok=True)
    log_path = out / LOSS_LOG
    new_log = not (resume and log_path.is_file())
    if not new_log:
        _trim_loss_log(log_path, epoch)
    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))
    except ImportError:  # TensorBoard is optional
        writer = None
    started = time.perf_counter()
    last_loss = float("nan")
    model.train()
    with log_path.open("w" if new_log else "a", newline="") as log_file:
        log = csv.writer(log_file)
        if new_log:
            log.writerow(["epoch", "step", "loss", "learning_rate", "wall_time_s"])
        bar = tqdm(
            total=options.epochs,
            initial=epoch,
            disable=not progress,
            unit="epoch",
            desc=f"train {options.model}",
        )
        while epoch < options.epochs:
            if options.class_balance > 0:
                order = torch.multinomial(sample_weights, len(x_all), replacement=True, generator=generator)
            else:
                order = torch.randperm(len(x_all), generator=generator)
            losses = []
            for start in range(0, len(order), options.batch_size):
                index = order[start : start + options.batch_size]
                x, c = x_all[index], c_all[index]
                s = s_all[index] if options.speed_conditioned else None
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=options.precision == "bfloat16"):
                    if diffusion is not None:
                        loss = diffusion.loss(model, x, c, s, generator)
                    else:
                        loss = model.loss(x, c, s, generator)
                value = float(loss.detach())
                if not math.isfinite(value):
                    bar.close()
                    raise TrainingDiverged(
                        f"training loss became {value} at epoch {epoch + 1}, "
                        f"step {global_step + 1}; stopped. The last good checkpoint "
                        f"(epoch {saved['epoch']}) is kept in {out}; "
                        "try a lower --lr or --precision float32"
                    )
                wall = elapsed_before + time.perf_counter() - started
                progress = global_step / total_steps
                if options.minutes is not None:
                    progress = max(progress, wall / (60 * options.minutes))
                for group in optimizer.param_groups:
                    group["lr"] = options.learning_rate * _schedule(global_step, progress, warmup_steps)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
                optimizer.step()
                ema.update_parameters(model)
                global_step += 1
                losses.append(value)
            epoch += 1
            last_loss = float(np.mean(losses))
            wall = elapsed_before + time.perf_counter() - started
            learning_rate = optimizer.param_groups[0]["lr"]
            log.writerow([epoch, global_step, f"{last_loss:.6f}", f"{learning_rate:.3e}", f"{wall:.1f}"])
            log_file.flush()
            if writer is not None:
                writer.add_scalar("loss", last_loss, global_step)
                writer.add_scalar("learning_rate", learning_rate, global_step)
            bar.set_postfix(loss=f"{last_loss:.4f}", lr=f"{learning_rate:.1e}")
            bar.update(1)
            out_of_time = options.minutes is not None and wall >= 60 * options.minutes
            if epoch % options.checkpoint_every == 0 or epoch == options.epochs or out_of_time:
                record(final=epoch == options.epochs or out_of_time, last_loss=last_loss)
            if out_of_time:
                break
        bar.close()
    if writer is not None:
        writer.close()
    return out
