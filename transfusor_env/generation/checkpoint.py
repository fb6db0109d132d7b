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
import math
import os
import uuid
import warnings
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn
from torch.overrides import TorchFunctionMode

from transfusor_env.files import replace_together
from transfusor_env.generation.diffusion import SAMPLERS, DiffusionConfig
from transfusor_env.generation.models import MODEL_KINDS, GenerativeModel
from transfusor_env.generation.schedule import max_steps
from transfusor_env.labels import LABELS, TIME_STEP
from transfusor_env.limits import MAX_DIFFUSION_STEPS, MAX_GUIDANCE, MAX_MODEL_PARAMETERS, MODEL_SIZE_LIMITS

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
# transfusor_distilled: the transfusor distilled to 2 DDIM steps of one pass each (distill.py);
# not the default: it falls short of the teacher's coverage on the rare "less" and "over" classes.
SHIPPED = ("transfusor", "transfusor_paper", "cvae", "transfusor_distilled")
DEFAULT_CHECKPOINT = "transfusor"
# Written into both files of a checkpoint; a config and weights that do not carry the same id
# were not saved together.
WEIGHTS_ID = "weights_id"
FLOAT_DTYPES = ("F32", "F16", "BF16", "F64")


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
    time_step: float = TIME_STEP

    @classmethod
    def fit(cls, increments: np.ndarray, labels: np.ndarray, time_step: float = TIME_STEP) -> Normalisation:
        """Statistics of (N, 15, 2) increments in metres and their (N,) class indices."""
        increments = np.asarray(increments, dtype=np.float64)
        speed = increments[:, 0, 0] / time_step
        overall = np.quantile(speed, np.linspace(0, 1, 21))
        quantiles = [
            (
                np.quantile(speed[labels == c], np.linspace(0, 1, 21)) if np.any(labels == c) else overall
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

    def normalise(self, increments: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Training data in model space: the normalised increments and initial speeds.

        :param increments: (N, 15, 2) float32 increments in metres
        :returns: (N, 15, 2) normalised increments and (N,) normalised initial speeds, float32
        """
        x = (increments - np.float32(self.increment_mean)) / np.float32(self.increment_std)
        speed = increments[:, 0, 0] / self.time_step
        speed = ((speed - self.speed_mean) / self.speed_std).astype(np.float32)
        return torch.from_numpy(x), torch.from_numpy(speed)

    def to_json(self) -> dict:
        return dict(self.__dict__)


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


def shipped_path(name: str = DEFAULT_CHECKPOINT) -> Path:
    """Folder of a shipped checkpoint, found through the installed package's resources.

    :param name: one of SHIPPED (``transfusor``, ``transfusor_paper``, ``cvae``, ``transfusor_distilled``)
    """
    if name not in SHIPPED:
        raise ValueError(f"unknown shipped checkpoint {name!r}; valid choices: {', '.join(SHIPPED)}")
    return Path(str(resources.files("transfusor_env._shipped") / name))


def is_bare_name(text: str | os.PathLike) -> bool:
    """True for a name without a folder separator ("transfusor"), False for "./transfusor" or "a/b"."""
    text = os.fspath(text)
    return not any(separator and separator in text for separator in (os.sep, os.altsep, "/"))


def resolve_name(text: str | os.PathLike, shipped: dict[str, Path], what: str) -> Path | None:
    """The shipped-name rule shared by checkpoints and policies; None when ``text`` is a path.

    A bare shipped name (no separator) is the shipped item, even when the working folder holds
    something of that name (then a warning says to write ``./NAME`` for the local one); a text
    with a separator, or a bare name that is not shipped, is a path.

    :param text: what the user gave
    :param shipped: the shipped items by name
    :param what: "checkpoint" or "policy", for the warning
    """
    if not is_bare_name(text) or os.fspath(text) not in shipped:
        return None
    name = os.fspath(text)
    if Path(name).exists():
        warnings.warn(
            f"{what} {name!r} is the shipped {what}, not the folder {name} in the working folder; "
            f"write ./{name} to use that folder",
            UserWarning,
            stacklevel=3,
        )
    return shipped[name]


def resolve(path: str | os.PathLike | None) -> Path:
    """A checkpoint folder from a path, a shipped name or None (the shipped default).

    A bare shipped name always means the shipped checkpoint (see :func:`resolve_name`).
    """
    if path is None:
        return shipped_path(DEFAULT_CHECKPOINT)
    shipped = resolve_name(path, {name: shipped_path(name) for name in SHIPPED}, "checkpoint")
    if shipped is not None:
        return shipped
    # Absolute, so that resolving the result again (pathlib drops a leading "./") keeps it a path.
    path = Path(path).absolute()
    if path.is_file() and path.name in (WEIGHTS_FILE, CONFIG_FILE):
        path = path.parent
    return path


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_fields(values: object, config_class: type, where: str) -> dict:
    """``values`` as keyword arguments of a config dataclass, each of its field's type, or ValueError."""
    if not isinstance(values, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(values).__name__}")
    # Annotations are strings under `from __future__ import annotations`, classes otherwise.
    types = {item.name: getattr(item.type, "__name__", item.type) for item in fields(config_class)}
    unknown = sorted(set(values) - set(types))
    if unknown:
        raise ValueError(f"{where} has unknown key(s) {unknown}; valid: {sorted(types)}")
    required = [item.name for item in fields(config_class) if item.default is item.default_factory is MISSING]
    missing = [key for key in required if key not in values]
    if missing:
        raise ValueError(f"{where} lacks the key(s) {missing}")
    for key, value in values.items():
        expected = types[key]
        if expected == "int" and not _is_int(value):
            raise ValueError(f"{where}.{key} must be an integer, got {value!r}")
        if expected == "float" and not _is_number(value):
            raise ValueError(f"{where}.{key} must be a finite number, got {value!r}")
        if expected in ("str", "bool") and type(value).__name__ != expected:
            raise ValueError(f"{where}.{key} must be a {expected}, got {value!r}")
    return values


def build_model(kind: str, hyperparameters: dict, where: str = "hyperparameters") -> nn.Module:
    """A freshly initialised network of a kind from its (type- and size-checked) hyper-parameters.

    :param kind: a key of :data:`~transfusor_env.generation.models.MODEL_KINDS`
    :param hyperparameters: fields of the kind's config dataclass
    :param where: how error messages name the hyper-parameters (e.g. the config file)
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid choices: {', '.join(MODEL_KINDS)}")
    model_kind = MODEL_KINDS[kind]
    _check_fields(hyperparameters, model_kind.config_class, where)
    for key, limit in MODEL_SIZE_LIMITS.items():
        if key in hyperparameters and not -1 < hyperparameters[key] <= limit:
            raise ValueError(f"{where}.{key} must be in 0..{limit}, got {hyperparameters[key]}")
    config = model_kind.config_class(**hyperparameters)
    fixed = {"tokens": 15, "channels": 2, "num_classes": len(LABELS)}
    for key, value in fixed.items():
        if getattr(config, key) != value:
            raise ValueError(
                f"{where}.{key} must be {value} (the trajectory format), got {getattr(config, key)}"
            )
    return model_kind.network_class(config)


def check_guidance(guidance: object, where: str = "guidance") -> float:
    """``guidance`` as a float in 0..MAX_GUIDANCE, or ValueError naming ``where``."""
    if not _is_number(guidance) or not 0 <= guidance <= MAX_GUIDANCE:
        raise ValueError(f"{where} must be a number in 0..{MAX_GUIDANCE:g}, got {guidance!r}")
    return float(guidance)


def check_sampling(config: dict, steps: object = None, guidance: object = None, key: str = "{}") -> None:
    """Check sampler settings against a checkpoint's config: the limits the sampler itself applies.

    :param config: a validated checkpoint config (:func:`read_config`)
    :param steps: fast-sampler steps (None: not given); diffusion checkpoints only, 1..K
    :param guidance: classifier-free guidance weight (None: not given); diffusion checkpoints only
    :param key: how error messages name a setting, e.g. ``'config["transfusor"]["sampler"][{!r}]'``
    """
    if not MODEL_KINDS[config["kind"]].is_diffusion:
        settings = (("steps", steps), ("guidance", guidance))
        given = [key.format(name) for name, value in settings if value is not None]
        if given:
            raise ValueError(
                f"{' and '.join(given)} apply to diffusion checkpoints only; "
                f"the checkpoint is a {config['kind']}"
            )
        return
    num_steps = config["diffusion"].get("num_steps", DiffusionConfig.num_steps)
    sampler = config.get("sampling", {}).get("sampler", "dpmsolver++")
    highest = max_steps(sampler, num_steps)
    if steps is not None and (not _is_int(steps) or not 1 <= steps <= highest):
        raise ValueError(
            f"{key.format('steps')} must be an integer in 1..{highest} (the checkpoint's {sampler} "
            f"sampler over {num_steps} diffusion steps), got {steps!r}"
        )
    if guidance is not None:
        check_guidance(guidance, key.format("guidance"))
        built_in = (config.get("training", {}).get("distillation") or {}).get("guidance")
        if built_in is not None and guidance != 1.0:
            raise ValueError(
                f"{key.format('guidance')} must be None (or 1): the checkpoint is a distilled student "
                f"with guidance {built_in:g} built in; sample its teacher for another guidance weight"
            )


def _check_normalisation(values: object, speed_conditioned: bool, where: str) -> Normalisation:
    normalisation = Normalisation(**_check_fields(values, Normalisation, where))
    for key in ("increment_mean", "increment_std"):
        vector = getattr(normalisation, key)
        if not (isinstance(vector, list) and len(vector) == 2 and all(map(_is_number, vector))):
            raise ValueError(f"{where}.{key} must be 2 finite numbers (x, y), got {vector!r}")
    if min(normalisation.increment_std) <= 0 or normalisation.speed_std <= 0:
        raise ValueError(f"{where}: increment_std and speed_std must be > 0")
    if normalisation.time_step <= 0:
        raise ValueError(f"{where}.time_step must be > 0 s, got {normalisation.time_step}")
    quantiles = normalisation.speed_quantiles
    shape_ok = isinstance(quantiles, list) and all(isinstance(row, list) for row in quantiles)
    if shape_ok and quantiles:
        rows = np.asarray(quantiles, dtype=object)
        shape_ok = (
            rows.ndim == 2
            and rows.shape[0] == len(LABELS)
            and rows.shape[1] >= 2
            and all(map(_is_number, rows.ravel()))
            and bool(np.all(np.diff(rows.astype(np.float64), axis=1) >= 0))
        )
    if not shape_ok or (speed_conditioned and not quantiles):
        raise ValueError(
            f"{where}.speed_quantiles must be {len(LABELS)} rows of increasing finite speeds "
            "(one per class; needed by a speed-conditioned checkpoint)"
        )
    return normalisation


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
            folder / WEIGHTS_FILE: lambda p: save_file(
                state, str(p), metadata={"kind": kind, WEIGHTS_ID: weights_id}
            ),
            **(also or {}),
            folder / CONFIG_FILE: lambda p: p.write_text(json.dumps(config, indent=2) + "\n"),
        }
    )
    return folder


def read_config(folder: str | os.PathLike | None) -> dict:
    """The validated ``config.json`` of a checkpoint folder (or shipped name, or None).

    Every value is checked for its type and range (model sizes within
    :data:`~transfusor_env.limits.MODEL_SIZE_LIMITS`, normalisation finite with std > 0, sampling
    defaults the sampler accepts); a bad one is a ValueError naming the file and the key.
    """
    folder = resolve(folder)
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(
            f"checkpoint {folder} has no {CONFIG_FILE}; a checkpoint is a folder with "
            f"{CONFIG_FILE} and {WEIGHTS_FILE}, or one of the shipped names {', '.join(SHIPPED)}"
        )
    try:
        config = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{config_path} is not valid JSON: {error}") from None
    if not isinstance(config, dict):
        raise ValueError(f"{config_path} must hold a JSON object, got {type(config).__name__}")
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
    kind = config["kind"]
    if kind not in MODEL_KINDS:
        raise ValueError(f"{config_path}: unknown kind {kind!r}; valid choices: {', '.join(MODEL_KINDS)}")
    model_kind = MODEL_KINDS[kind]
    config_class = model_kind.config_class
    where = f"{config_path}: hyperparameters"
    hyperparameters = _check_fields(config["hyperparameters"], config_class, where)
    speed_conditioned = hyperparameters.get("speed_dim", config_class.speed_dim) > 0
    _check_normalisation(config["normalisation"], speed_conditioned, f"{config_path}: normalisation")
    if model_kind.is_diffusion:
        _check_diffusion(config, config_path)
    sampling = config.setdefault("sampling", {})
    if not isinstance(sampling, dict) or sorted(set(sampling) - {"sampler", "steps", "guidance"}):
        raise ValueError(
            f"{config_path}: sampling must be an object of sampler, steps, guidance; got {sampling!r}"
        )
    if model_kind.is_diffusion:
        _check_sampling_defaults(config, config_path)
    return config


def _check_diffusion(config: dict, config_path: Path) -> None:
    """A diffusion checkpoint's ``diffusion`` section: present, typed and within range."""
    if not config.get("diffusion"):
        raise ValueError(f"{config['kind']} checkpoint {config_path} lacks its diffusion settings")
    diffusion = _check_fields(config["diffusion"], DiffusionConfig, f"{config_path}: diffusion")
    if not 2 <= diffusion.get("num_steps", DiffusionConfig.num_steps) <= MAX_DIFFUSION_STEPS:
        raise ValueError(f"{config_path}: diffusion.num_steps must be in 2..{MAX_DIFFUSION_STEPS}")
    DiffusionConfig(**diffusion)  # its own range checks


def _check_sampling_defaults(config: dict, config_path: Path) -> None:
    """A diffusion checkpoint's ``sampling`` section: settings the sampler accepts."""
    sampling = config["sampling"]
    if "sampler" in sampling and sampling["sampler"] not in SAMPLERS:
        raise ValueError(
            f"{config_path}: sampling.sampler {sampling['sampler']!r} is unknown; "
            f"valid: {', '.join(SAMPLERS)}"
        )
    key = f"{config_path}: sampling.{{}}"
    check_sampling(config, sampling.get("steps"), sampling.get("guidance"), key)


def _check_weights_header(weights_path: Path, expected: dict[str, torch.Tensor], config: dict) -> None:
    """Compare the safetensors header (names, shapes, dtypes) with the configured model's tensors.

    Read before the model is built, so a tampered file costs no memory.
    """
    try:
        with safe_open(str(weights_path), "pt") as handle:
            metadata = handle.metadata() or {}
            header = {name: handle.get_slice(name) for name in handle.keys()}  # noqa: SIM118
            shapes = {name: tuple(part.get_shape()) for name, part in header.items()}
            dtypes = {name: part.get_dtype() for name, part in header.items()}
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights_path} is not a readable safetensors file: {error}") from None
    if WEIGHTS_ID in config and metadata.get(WEIGHTS_ID) != config[WEIGHTS_ID]:
        raise ValueError(
            f"{weights_path} and its {CONFIG_FILE} were not saved together (weights_id "
            f"{metadata.get(WEIGHTS_ID)!r} vs {config[WEIGHTS_ID]!r}); save the checkpoint again"
        )
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path} does not match a {config['kind']} with the configured "
            f"hyper-parameters: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    wrong = [
        f"{name}: file {shapes[name]}, model {tuple(tensor.shape)}"
        for name, tensor in expected.items()
        if shapes[name] != tuple(tensor.shape)
    ]
    if wrong:
        raise ValueError(f"{weights_path} has tensors of the wrong shape: {'; '.join(wrong[:5])}")
    not_float = sorted(name for name, dtype in dtypes.items() if dtype not in FLOAT_DTYPES)
    if not_float:
        raise ValueError(
            f"{weights_path}: tensor(s) {not_float[:5]} are not floating point "
            f"({dtypes[not_float[0]]}); valid: {', '.join(FLOAT_DTYPES)}"
        )


def non_finite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors that hold a NaN or an infinity, sorted.

    Checked with numpy: one torch op per tensor costs a thread hand-off each, which on a busy
    machine adds up to most of a checkpoint's load time.
    """
    return sorted(
        name
        for name, tensor in state.items()
        if tensor.is_floating_point()
        and not np.isfinite((tensor.float() if tensor.dtype == torch.bfloat16 else tensor).numpy()).all()
    )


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
    weights_path = folder / WEIGHTS_FILE
    if not weights_path.is_file():
        raise FileNotFoundError(f"checkpoint {folder} has no weights file {WEIGHTS_FILE}")
    where = f"{folder / CONFIG_FILE}: hyperparameters"
    with _ShapesOnly():
        skeleton = build_model(config["kind"], config["hyperparameters"], where)
    expected = skeleton.state_dict()
    parameters = sum(tensor.numel() for tensor in expected.values())
    if parameters > MAX_MODEL_PARAMETERS:
        raise ValueError(f"{where} asks for {parameters:,} weights, more than {MAX_MODEL_PARAMETERS:,}")
    _check_weights_header(weights_path, expected, config)
    state = load_file(str(weights_path))
    not_finite = non_finite_tensors(state)
    if not_finite:
        raise ValueError(f"{weights_path}: tensor(s) {not_finite[:5]} hold NaN or infinite values")
    model = build_model(config["kind"], config["hyperparameters"], where)
    model.load_state_dict({name: tensor.to(torch.float32) for name, tensor in state.items()})
    model.eval()
    model_kind = MODEL_KINDS[config["kind"]]
    diffusion = DiffusionConfig(**config["diffusion"]) if model_kind.is_diffusion else None
    speed_conditioned = bool(model.config.speed_conditioned)
    return Checkpoint(
        generative=model_kind(model, diffusion),
        normalisation=_check_normalisation(config["normalisation"], speed_conditioned, where),
        config=config,
        path=folder,
    )
