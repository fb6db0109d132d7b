"""Checkpoints: safetensors weights + a JSON config, never pickles.

A checkpoint is a folder with ``model.safetensors`` (the EMA weights used for sampling) and
``config.json``: format version, model kind and hyper-parameters, diffusion settings,
normalisation statistics (increments per channel, initial speed), the label order and how the
checkpoint was trained. Training state for ``--resume`` (raw weights, EMA, optimiser) sits in
``training_state.safetensors`` + ``training_state.json`` next to it and is not needed to
sample. Shipped checkpoints live in the repository's ``checkpoints/`` folder, which the wheel
carries as the package ``transfusor_env._shipped``.

This module builds the torch networks; reading and checking the files without torch is
:mod:`~transfusor_env.generation.checkpoint_files`, whose names are re-exported here.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from torch.overrides import TorchFunctionMode

from transfusor_env.files import replace_together
from transfusor_env.generation.checkpoint_files import (
    CONFIG_FILE,
    DEFAULT_CHECKPOINT,
    FLOAT_DTYPES,
    FORMAT_VERSION,
    SHIPPED,
    TEACHER_CHECKPOINT,
    WEIGHTS_FILE,
    WEIGHTS_ID,
    Normalisation,
    check_guidance,
    check_hyperparameters,
    check_normalisation,
    check_sampling,
    check_weight_values,
    check_weights,
    is_bare_name,
    non_finite_arrays,
    read_config,
    resolve,
    resolve_name,
    shipped_path,
    weights_file,
)
from transfusor_env.generation.diffusion import DiffusionConfig
from transfusor_env.generation.models import MODEL_KINDS, GenerativeModel
from transfusor_env.labels import LABELS

__all__ = [
    "CONFIG_FILE",
    "DEFAULT_CHECKPOINT",
    "TEACHER_CHECKPOINT",
    "FLOAT_DTYPES",
    "FORMAT_VERSION",
    "SHIPPED",
    "WEIGHTS_FILE",
    "WEIGHTS_ID",
    "Checkpoint",
    "Normalisation",
    "build_model",
    "check_guidance",
    "check_tensor_values",
    "check_sampling",
    "is_bare_name",
    "load_checkpoint",
    "non_finite_tensors",
    "read_config",
    "resolve",
    "resolve_name",
    "save_checkpoint",
    "save_tensors",
    "shipped_path",
]


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (eval mode, EMA weights) and its configuration.

    :param generative: the model behind the one interface of both kinds (loss, generate)
    :param normalisation: statistics to map to metres
    :param config: the whole JSON document
    :param path: folder the checkpoint came from
    """

    generative: GenerativeModel
    normalisation: Normalisation
    config: dict
    path: Path | None = None

    @property
    def model(self) -> nn.Module:
        """The network: the denoiser or the CVAE."""
        return self.generative.network

    @property
    def kind(self) -> str:
        """The model kind as the config names it: ``"transfusor"`` or ``"cvae"``."""
        return self.generative.kind

    @property
    def diffusion(self) -> DiffusionConfig | None:
        """Diffusion settings (diffusion models only)."""
        return self.generative.diffusion_config


def build_model(kind: str, hyperparameters: dict, where: str = "hyperparameters") -> nn.Module:
    """A freshly initialised network of a kind from its (type- and size-checked) hyper-parameters.

    :param kind: a key of :data:`~transfusor_env.generation.models.MODEL_KINDS`
    :param hyperparameters: fields of the kind's config dataclass
    :param where: how error messages name the hyper-parameters (e.g. the config file)
    """
    return MODEL_KINDS[kind].network_class(check_hyperparameters(kind, hyperparameters, where))


def save_checkpoint(
    folder: str | os.PathLike,
    model: nn.Module,
    kind: str,
    normalisation: Normalisation,
    diffusion: DiffusionConfig | None = None,
    training: dict | None = None,
    sampling: dict | None = None,
    also: dict[Path, Callable[[Path], object]] | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``config.json`` into a folder; returns the folder.

    Both are written to temporary names first and renamed into place only once both are
    complete, the config last (:func:`transfusor_env.files.replace_together`); both carry one
    random ``weights_id``, which loading compares, so a config never pairs silently with weights
    it was not saved with. A write cut short leaves the previous checkpoint as it was.

    :param folder: output folder (created)
    :param model: the model whose weights to store (the EMA copy when training)
    :param kind: the model kind, a key of :data:`~transfusor_env.generation.models.MODEL_KINDS`
    :param normalisation: statistics to map to metres
    :param diffusion: diffusion settings (diffusion models only)
    :param training: how it was trained (command, data, seed, epochs, wall time, machine)
    :param sampling: default sampler settings (sampler, steps, guidance)
    :param also: more files (path -> writer) replaced in the same group, e.g. the training state
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid choices: {', '.join(MODEL_KINDS)}")
    folder = Path(folder)
    state = {name: tensor.detach().contiguous().clone() for name, tensor in model.state_dict().items()}
    # Checked before anything is written: a NaN model would replace the good checkpoint on disk.
    check_tensor_values(state, f"the weights to save in {folder / WEIGHTS_FILE}")
    weights_id = uuid.uuid4().hex
    config = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "hyperparameters": model.config.to_json(),
        "diffusion": diffusion.to_json() if diffusion else None,
        "normalisation": normalisation.to_json(),
        "labels": list(LABELS),
        "sampling": sampling or {},
        "training": training or {},
        WEIGHTS_ID: weights_id,
    }
    replace_together(
        {
            folder / WEIGHTS_FILE: lambda p: save_tensors(state, p, {"kind": kind, WEIGHTS_ID: weights_id}),
            **(also or {}),
            folder / CONFIG_FILE: lambda p: p.write_text(json.dumps(config, indent=2) + "\n"),
        }
    )
    return folder


def _float_arrays(state: dict[str, torch.Tensor]) -> dict:
    """The floating-point tensors as numpy arrays (bfloat16 as float32), to check with numpy: one
    torch op per tensor costs a thread hand-off each, which on a busy machine adds up to most of a
    checkpoint's load time."""
    return {
        name: (tensor.detach().float() if tensor.dtype == torch.bfloat16 else tensor.detach()).numpy()
        for name, tensor in state.items()
        if tensor.is_floating_point()
    }


def save_tensors(state: dict[str, torch.Tensor], path: Path, metadata: dict[str, str] | None = None) -> None:
    """``safetensors.torch.save_file`` whose failure is an OSError, as a failed write is elsewhere.

    safetensors reports a full disk or a file size limit as its own SafetensorError, which the
    callers that keep files consistent on a failed write (and the command line) would not catch.
    """
    try:
        save_file(state, str(path), metadata=metadata)
    except SafetensorError as error:
        raise OSError(f"could not write {path}: {error}") from None


def non_finite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors that hold a NaN or an infinity, sorted."""
    return non_finite_arrays(_float_arrays(state))


def check_tensor_values(state: dict[str, torch.Tensor], where: str | os.PathLike) -> None:
    """:func:`~transfusor_env.generation.checkpoint_files.check_weight_values` of torch tensors."""
    check_weight_values(_float_arrays(state), where)


class _ShapesOnly(TorchFunctionMode):
    """Build a model whose parameters live on the meta device, uninitialised: only their names and
    shapes are wanted (to compare with a weights file's header), so nothing is allocated whatever
    the config asks for. Parameters are made by ``torch.empty``; other tensors (small buffers such
    as positional encodings) stay on the CPU, and ``normal_`` is skipped, because torch's meta
    kernels for those are Python code whose first use imports torch._dynamo (about 2 s a process).
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.empty:
            kwargs = {**kwargs, "device": "meta"}
        elif getattr(func, "__name__", None) == "normal_":  # torch.nn.init.normal_ or Tensor.normal_
            tensor = args[0] if args else kwargs.get("tensor")
            if isinstance(tensor, torch.Tensor) and tensor.is_meta:
                return tensor
        return func(*args, **kwargs)


def load_checkpoint(folder: str | os.PathLike | None = None) -> Checkpoint:
    """Load a checkpoint folder, a shipped name or (None) the shipped default.

    The config is validated, the weights file's header compared with the configured shapes
    (of a model whose parameters are built on the meta device, which allocates nothing), and only
    then is the model built and the weights loaded and checked for finiteness.

    :param folder: checkpoint folder, its config.json, a shipped name or None
    """
    folder = resolve(folder)
    config = read_config(folder)
    weights_path = weights_file(folder)
    where = f"{folder / CONFIG_FILE}: hyperparameters"
    with _ShapesOnly():
        skeleton = build_model(config["kind"], config["hyperparameters"], where)
    check_weights(weights_path, {name: tuple(t.shape) for name, t in skeleton.state_dict().items()}, config)
    state = load_file(str(weights_path))
    check_tensor_values(state, weights_path)
    model = build_model(config["kind"], config["hyperparameters"], where)
    model.load_state_dict({name: tensor.to(torch.float32) for name, tensor in state.items()})
    model.eval()
    model_kind = MODEL_KINDS[config["kind"]]
    diffusion = DiffusionConfig(**config["diffusion"]) if model_kind.is_diffusion else None
    speed_conditioned = bool(model.config.speed_conditioned)
    return Checkpoint(
        generative=model_kind(model, diffusion),
        normalisation=check_normalisation(config["normalisation"], speed_conditioned, where),
        config=config,
        path=folder,
    )
