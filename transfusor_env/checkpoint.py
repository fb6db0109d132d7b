"""Checkpoints: safetensors weights + a JSON config, never pickles.

A checkpoint is a folder with ``model.safetensors`` (the EMA weights used for sampling) and
``config.json``: format version, model kind and hyper-parameters, diffusion settings,
normalisation statistics (increments per channel, initial speed), the label order and how the
checkpoint was trained. Training state for ``--resume`` (raw weights, EMA, optimiser) sits in
``training_state.safetensors`` + ``training_state.json`` next to it and is not needed to
sample. Shipped checkpoints live in the repository's ``checkpoints/`` folder, which the wheel
carries as the package ``transfusor_env._shipped``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from transfusor_env.diffusion import DiffusionConfig
from transfusor_env.labels import LABELS
from transfusor_env.model.cvae import CVAE, CVAEConfig
from transfusor_env.model.transfusor import Transfusor, TransfusorConfig

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
MODEL_KINDS = {"transfusor": (Transfusor, TransfusorConfig), "cvae": (CVAE, CVAEConfig)}
SHIPPED = ("transfusor", "transfusor_paper", "cvae")
DEFAULT_CHECKPOINT = "transfusor"


@dataclass
class Normalisation:
    """Statistics that map model space to metres and m/s.

    :param increment_mean: per-channel (x, y) mean of the increments in metres
    :param increment_std: per-channel (x, y) standard deviation of the increments in metres
    :param speed_mean: mean initial speed in m/s
    :param speed_std: standard deviation of the initial speed in m/s
    :param speed_quantiles: per class, 21 quantiles (0, 5, .., 100 %) of the training initial
        speed; used to draw speeds when a speed-conditioned model is asked for none
    :param time_step: seconds between trajectory points
    """

    increment_mean: list[float]
    increment_std: list[float]
    speed_mean: float
    speed_std: float
    speed_quantiles: list[list[float]] = field(default_factory=list)
    time_step: float = 0.4

    @classmethod
    def fit(
        cls, increments: np.ndarray, labels: np.ndarray, time_step: float = 0.4
    ) -> Normalisation:
        """Statistics of (N, 15, 2) increments in metres and their (N,) class indices."""
        increments = np.asarray(increments, dtype=np.float64)
        speed = increments[:, 0, 0] / time_step
        overall = np.quantile(speed, np.linspace(0, 1, 21))
        quantiles = [
            (
                np.quantile(speed[labels == c], np.linspace(0, 1, 21))
                if np.any(labels == c)
                else overall
            ).tolist()
            for c in range(len(LABELS))
        ]
        return cls(
            increment_mean=increments.mean(axis=(0, 1)).tolist(),
            increment_std=np.maximum(increments.std(axis=(0, 1)), 1e-6).tolist(),
            speed_mean=float(speed.mean()),
            speed_std=float(max(speed.std(), 1e-6)),
            speed_quantiles=quantiles,
            time_step=float(time_step),
        )

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, EMA weights) and its configuration.

    :param model: the denoiser or the CVAE
    :param kind: ``"transfusor"`` or ``"cvae"``
    :param normalisation: statistics to map to metres
    :param diffusion: diffusion settings (Transfusor only)
    :param config: the whole JSON document
    :param path: folder the checkpoint came from
    """

    model: nn.Module
    kind: str
    normalisation: Normalisation
    diffusion: DiffusionConfig | None
    config: dict
    path: Path | None = None


def shipped_path(name: str = DEFAULT_CHECKPOINT) -> Path:
    """Folder of a shipped checkpoint, found through the installed package's resources.

    :param name: one of ``transfusor``, ``transfusor_paper``, ``cvae``
    """
    if name not in SHIPPED:
        raise ValueError(
            f"unknown shipped checkpoint {name!r}; valid choices: {', '.join(SHIPPED)}"
        )
    return Path(str(resources.files("transfusor_env._shipped") / name))


def resolve(path: str | os.PathLike | None) -> Path:
    """A checkpoint folder from a path, a shipped name or None (the shipped default)."""
    if path is None:
        return shipped_path(DEFAULT_CHECKPOINT)
    if str(path) in SHIPPED and not Path(path).exists():
        return shipped_path(str(path))
    path = Path(path)
    if path.is_file() and path.name in (WEIGHTS_FILE, CONFIG_FILE):
        path = path.parent
    return path


def build_model(kind: str, hyperparameters: dict) -> nn.Module:
    """A freshly initialised model of a kind from its hyper-parameters."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid choices: {', '.join(MODEL_KINDS)}")
    model_class, config_class = MODEL_KINDS[kind]
    known = set(config_class.__dataclass_fields__)
    unknown = sorted(set(hyperparameters) - known)
    if unknown:
        raise ValueError(f"unknown {kind} hyper-parameters {unknown}; valid: {sorted(known)}")
    return model_class(config_class(**hyperparameters))


def _atomic_write(path: Path, write) -> None:
    temporary = path.with_name(path.name + ".tmp")
    write(temporary)
    os.replace(temporary, path)


def save_checkpoint(
    folder: str | os.PathLike,
    model: nn.Module,
    kind: str,
    normalisation: Normalisation,
    diffusion: DiffusionConfig | None = None,
    training: dict | None = None,
    sampling: dict | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``config.json`` into a folder; returns the folder.

    :param folder: output folder (created)
    :param model: the model whose weights to store (the EMA copy when training)
    :param kind: ``"transfusor"`` or ``"cvae"``
    :param normalisation: statistics to map to metres
    :param diffusion: diffusion settings (Transfusor only)
    :param training: how it was trained (command, data, seed, epochs, wall time, machine)
    :param sampling: default sampler settings (sampler, steps, guidance)
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid choices: {', '.join(MODEL_KINDS)}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {
        name: tensor.detach().contiguous().clone() for name, tensor in model.state_dict().items()
    }
    config = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "hyperparameters": model.config.to_json(),
        "diffusion": diffusion.to_json() if diffusion else None,
        "normalisation": normalisation.to_json(),
        "labels": list(LABELS),
        "sampling": sampling or {},
        "training": training or {},
    }
    _atomic_write(
        folder / WEIGHTS_FILE, lambda p: save_file(state, str(p), metadata={"kind": kind})
    )
    _atomic_write(folder / CONFIG_FILE, lambda p: p.write_text(json.dumps(config, indent=2) + "\n"))
    return folder


def read_config(folder: str | os.PathLike | None) -> dict:
    """The validated ``config.json`` of a checkpoint folder (or shipped name, or None)."""
    folder = resolve(folder)
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(
            f"checkpoint {folder} has no {CONFIG_FILE}; a checkpoint is a folder with "
            f"{CONFIG_FILE} and {WEIGHTS_FILE}, or one of the shipped names {', '.join(SHIPPED)}"
        )
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{config_path} is not valid JSON: {error}") from None
    version = config.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {folder} has format version {version!r}; this transfusor-env reads "
            f"format version {FORMAT_VERSION}"
        )
    if config.get("labels") != list(LABELS):
        raise ValueError(
            f"checkpoint {folder} uses class order {config.get('labels')}, expected {list(LABELS)}"
        )
    for key in ("kind", "hyperparameters", "normalisation"):
        if key not in config:
            raise ValueError(f"checkpoint {config_path} lacks the key {key!r}")
    return config


def load_checkpoint(folder: str | os.PathLike | None = None) -> Checkpoint:
    """Load a checkpoint folder, a shipped name or (None) the shipped default.

    :param folder: checkpoint folder, its config.json, a shipped name or None
    """
    folder = resolve(folder)
    config = read_config(folder)
    weights_path = folder / WEIGHTS_FILE
    if not weights_path.is_file():
        raise FileNotFoundError(f"checkpoint {folder} has no weights file {WEIGHTS_FILE}")
    model = build_model(config["kind"], config["hyperparameters"])
    try:
        state = load_file(str(weights_path))
    except Exception as error:  # safetensors raises its own error types for corrupt files
        raise ValueError(f"{weights_path} is not a readable safetensors file: {error}") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path} does not match a {config['kind']} with the configured "
            f"hyper-parameters: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    wrong = [
        f"{name}: file {tuple(state[name].shape)}, model {tuple(tensor.shape)}"
        for name, tensor in expected.items()
        if state[name].shape != tensor.shape
    ]
    if wrong:
        raise ValueError(f"{weights_path} has tensors of the wrong shape: {'; '.join(wrong[:5])}")
    model.load_state_dict({name: tensor.to(torch.float32) for name, tensor in state.items()})
    model.eval()
    diffusion = DiffusionConfig(**config["diffusion"]) if config.get("diffusion") else None
    if config["kind"] == "transfusor" and diffusion is None:
        raise ValueError(f"transfusor checkpoint {folder} lacks its diffusion settings")
    return Checkpoint(
        model=model,
        kind=config["kind"],
        normalisation=Normalisation(**config["normalisation"]),
        diffusion=diffusion,
        config=config,
        path=folder,
    )
