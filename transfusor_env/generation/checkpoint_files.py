"""Checkpoint files without torch: shipped names, the validated ``config.json``, the weights as numpy.

What reading a checkpoint needs whatever runs it: :mod:`~transfusor_env.generation.checkpoint`
builds the torch networks on top of it, and :func:`load_numpy_checkpoint` the numpy denoiser the
run time samples with (:class:`~transfusor_env.generation.sampler.TrajectorySampler`'s default
backend), so that the environments never import torch. The format itself is described in
:mod:`~transfusor_env.generation.checkpoint`.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from importlib import resources
from pathlib import Path

import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file

from transfusor_env.files import read_json
from transfusor_env.generation.schedule import SAMPLERS, DiffusionConfig, check_spacing, max_steps
from transfusor_env.labels import LABELS, TIME_STEP
from transfusor_env.limits import (
    MAX_DIFFUSION_STEPS,
    MAX_GUIDANCE,
    MAX_MODEL_PARAMETERS,
    MAX_TIME_STEP,
    MAX_TRAJECTORY_SPEED,
    MAX_WEIGHT_MAGNITUDE,
    MIN_NORMALISATION_STD,
    MODEL_SIZE_LIMITS,
)
from transfusor_env.model.configs import ArchitectureConfig, CVAEConfig, TransfusorConfig
from transfusor_env.model.numpy_transfusor import NumpyTransfusor, parameter_shapes

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
# transfusor_distilled: the one-pass student of transfusor, distilled from the teacher's
# stochastic, guided samples (energy_distill.py); not yet the default (docs/sampler.md says why).
SHIPPED = ("transfusor", "transfusor_paper", "cvae", "transfusor_distilled")
DEFAULT_CHECKPOINT = "transfusor"
TEACHER_CHECKPOINT = "transfusor"  # what a distillation starts from when no teacher is named
# Written into both files of a checkpoint; a config and weights that do not carry the same id
# were not saved together.
WEIGHTS_ID = "weights_id"
FLOAT_DTYPES = ("F32", "F16", "BF16", "F64")


@dataclass(frozen=True)
class KindSpec:
    """What a checkpoint's ``kind`` says about its config, without torch.

    :param config_class: the hyper-parameters' dataclass
    :param is_diffusion: whether the diffusion settings and the sampler settings apply
    """

    config_class: type[ArchitectureConfig]
    is_diffusion: bool


# The kinds a config.json may name; generation.models.MODEL_KINDS maps each to its torch classes.
KINDS: dict[str, KindSpec] = {
    "transfusor": KindSpec(TransfusorConfig, is_diffusion=True),
    "cvae": KindSpec(CVAEConfig, is_diffusion=False),
}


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

    def normalise(self, increments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Training data in model space: the normalised increments and initial speeds.

        :param increments: (N, 15, 2) float32 increments in metres
        :returns: (N, 15, 2) normalised increments and (N,) normalised initial speeds, float32
        """
        x = (increments - np.float32(self.increment_mean)) / np.float32(self.increment_std)
        speed = increments[:, 0, 0] / self.time_step
        speed = ((speed - self.speed_mean) / self.speed_std).astype(np.float32)
        return x, speed

    def to_json(self) -> dict:
        return dict(self.__dict__)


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
    if not KINDS[config["kind"]].is_diffusion:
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


def check_normalisation(values: object, speed_conditioned: bool, where: str) -> Normalisation:
    """``values`` as Normalisation, each statistic checked, or ValueError naming ``where``."""
    normalisation = Normalisation(**_check_fields(values, Normalisation, where))
    for key in ("increment_mean", "increment_std"):
        vector = getattr(normalisation, key)
        if not (isinstance(vector, list) and len(vector) == 2 and all(map(_is_number, vector))):
            raise ValueError(f"{where}.{key} must be 2 finite numbers (x, y), got {vector!r}")
    if min(normalisation.increment_std) <= 0 or normalisation.speed_std <= 0:
        raise ValueError(f"{where}: increment_std and speed_std must be > 0")
    if not 0 < normalisation.time_step <= MAX_TIME_STEP:
        raise ValueError(
            f"{where}.time_step must be in (0, {MAX_TIME_STEP:g}] s, got {normalisation.time_step}"
        )
    _check_physical(normalisation, where)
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
    if quantiles and float(np.abs(np.asarray(quantiles, dtype=np.float64)).max()) > MAX_TRAJECTORY_SPEED:
        raise ValueError(
            f"{where}.speed_quantiles must lie in -{MAX_TRAJECTORY_SPEED:g}..{MAX_TRAJECTORY_SPEED:g} m/s"
        )
    return normalisation


def _check_physical(normalisation: Normalisation, where: str) -> None:
    """The statistics describe vehicles: the mean and spread of a step (m) and of the initial speed
    (m/s) no faster than :data:`~transfusor_env.limits.MAX_TRAJECTORY_SPEED`, the spreads no
    smaller than Normalisation.fit makes them (:data:`~transfusor_env.limits.MIN_NORMALISATION_STD`).
    A finite but absurd value (std 1e30 or 1e-30) turns every sample into garbage."""
    step = MAX_TRAJECTORY_SPEED * normalisation.time_step  # the longest step, m
    ranges = {
        "increment_mean": (normalisation.increment_mean, -step, step, "m"),
        "increment_std": (normalisation.increment_std, MIN_NORMALISATION_STD, step, "m"),
        # The initial speed is along the vehicle's own driving direction: never negative.
        "speed_mean": ([normalisation.speed_mean], 0.0, MAX_TRAJECTORY_SPEED, "m/s"),
        "speed_std": ([normalisation.speed_std], MIN_NORMALISATION_STD, MAX_TRAJECTORY_SPEED, "m/s"),
    }
    for key, (values, low, high, unit) in ranges.items():
        if not all(low <= value <= high for value in values):
            raise ValueError(
                f"{where}.{key} must lie in {low:g}..{high:g} {unit} (vehicles no faster than "
                f"{MAX_TRAJECTORY_SPEED:g} m/s, points {normalisation.time_step:g} s apart), "
                f"got {getattr(normalisation, key)}"
            )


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
    config = read_json(config_path)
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
    if kind not in KINDS:
        raise ValueError(f"{config_path}: unknown kind {kind!r}; valid choices: {', '.join(KINDS)}")
    model_kind = KINDS[kind]
    config_class = model_kind.config_class
    where = f"{config_path}: hyperparameters"
    hyperparameters = _check_fields(config["hyperparameters"], config_class, where)
    speed_conditioned = hyperparameters.get("speed_dim", config_class.speed_dim) > 0
    check_normalisation(config["normalisation"], speed_conditioned, f"{config_path}: normalisation")
    if model_kind.is_diffusion:
        _check_diffusion(config, config_path)
    sampling = config.setdefault("sampling", {})
    keys = ("sampler", "steps", "guidance", "spacing")
    if not isinstance(sampling, dict) or set(sampling) - set(keys):
        raise ValueError(f"{config_path}: sampling must be an object of {', '.join(keys)}; got {sampling!r}")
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
    try:
        DiffusionConfig(**diffusion)  # its own range checks
    except ValueError as error:
        raise ValueError(f"{config_path}: {error}") from None


def _check_sampling_defaults(config: dict, config_path: Path) -> None:
    """A diffusion checkpoint's ``sampling`` section: settings the sampler accepts."""
    sampling = config["sampling"]
    if "sampler" in sampling and sampling["sampler"] not in SAMPLERS:
        raise ValueError(
            f"{config_path}: sampling.sampler {sampling['sampler']!r} is unknown; "
            f"valid: {', '.join(SAMPLERS)}"
        )
    if "spacing" in sampling:
        try:
            check_spacing(sampling.get("sampler", "dpmsolver++"), sampling["spacing"])
        except ValueError as error:
            raise ValueError(f"{config_path}: sampling.spacing: {error}") from None
    key = f"{config_path}: sampling.{{}}"
    check_sampling(config, sampling.get("steps"), sampling.get("guidance"), key)


def check_hyperparameters(
    kind: str, hyperparameters: dict, where: str = "hyperparameters"
) -> ArchitectureConfig:
    """The config dataclass of a kind from its hyper-parameters, each checked for type and size.

    :param kind: a key of :data:`KINDS`
    :param hyperparameters: fields of the kind's config dataclass
    :param where: how error messages name the hyper-parameters (e.g. the config file)
    """
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid choices: {', '.join(KINDS)}")
    config_class = KINDS[kind].config_class
    _check_fields(hyperparameters, config_class, where)
    for key, limit in MODEL_SIZE_LIMITS.items():
        if key in hyperparameters and not -1 < hyperparameters[key] <= limit:
            raise ValueError(f"{where}.{key} must be in 0..{limit}, got {hyperparameters[key]}")
    try:
        config = config_class(**hyperparameters)  # its own checks: heads divide width, sizes >= 1
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    fixed = {"tokens": 15, "channels": 2, "num_classes": len(LABELS)}
    for key, value in fixed.items():
        if getattr(config, key) != value:
            raise ValueError(
                f"{where}.{key} must be {value} (the trajectory format), got {getattr(config, key)}"
            )
    return config


def check_weights(weights_path: Path, expected: Mapping[str, tuple[int, ...]], config: dict) -> list[str]:
    """Compare the safetensors header (names, shapes, dtypes) with the configured model's tensors.

    Read before any weight is, so a tampered file costs no memory. Returns the file's dtypes.

    :param weights_path: the checkpoint's ``model.safetensors``
    :param expected: the configured model's tensor names and shapes
    :param config: the validated config (:func:`read_config`)
    """
    where = f"{weights_path.parent / CONFIG_FILE}: hyperparameters"
    parameters = sum(math.prod(shape) for shape in expected.values())
    if parameters > MAX_MODEL_PARAMETERS:
        raise ValueError(f"{where} asks for {parameters:,} weights, more than {MAX_MODEL_PARAMETERS:,}")
    try:
        with safe_open(str(weights_path), "numpy") as handle:
            metadata = handle.metadata() or {}
            header = {name: handle.get_slice(name) for name in handle.keys()}  # noqa: SIM118
            shapes = {name: tuple(part.get_shape()) for name, part in header.items()}
            dtypes = {name: part.get_dtype() for name, part in header.items()}
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{weights_path} is not a readable safetensors file: {error}") from None
    # Both carry the id or (a checkpoint saved before ids existed) neither does: a config without
    # one must not pair with weights that were saved with another config.
    if metadata.get(WEIGHTS_ID) != config.get(WEIGHTS_ID):
        raise ValueError(
            f"{weights_path} and its {CONFIG_FILE} were not saved together (weights_id "
            f"{metadata.get(WEIGHTS_ID)!r} vs {config.get(WEIGHTS_ID)!r}); save the checkpoint again"
        )
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path} does not match a {config['kind']} with the configured "
            f"hyper-parameters: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    wrong = [
        f"{name}: file {shapes[name]}, model {tuple(shape)}"
        for name, shape in expected.items()
        if shapes[name] != tuple(shape)
    ]
    if wrong:
        raise ValueError(f"{weights_path} has tensors of the wrong shape: {'; '.join(wrong[:5])}")
    not_float = sorted(name for name, dtype in dtypes.items() if dtype not in FLOAT_DTYPES)
    if not_float:
        raise ValueError(
            f"{weights_path}: tensor(s) {not_float[:5]} are not floating point "
            f"({dtypes[not_float[0]]}); valid: {', '.join(FLOAT_DTYPES)}"
        )
    return sorted(set(dtypes.values()))


def non_finite_arrays(state: Mapping[str, np.ndarray]) -> list[str]:
    """Names of the floating-point arrays that hold a NaN or an infinity, sorted."""
    return sorted(
        name
        for name, array in state.items()
        if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all()
    )


def check_weight_values(state: Mapping[str, np.ndarray], where: str | os.PathLike) -> None:
    """Refuse weights no trained model has: NaN or infinite values, or any magnitude above
    :data:`~transfusor_env.limits.MAX_WEIGHT_MAGNITUDE` (a tampered or diverged file).

    :param state: tensor name -> array (floating-point ones are checked)
    :param where: the file (or run) the weights belong to, for the message
    """
    not_finite = non_finite_arrays(state)
    if not_finite:
        raise ValueError(f"{where}: tensor(s) {not_finite[:5]} hold NaN or infinite values")
    too_large = sorted(
        name
        for name, array in state.items()
        if np.issubdtype(array.dtype, np.floating)
        and array.size
        and float(np.abs(array).max()) > MAX_WEIGHT_MAGNITUDE
    )
    if too_large:
        largest = max(float(np.abs(state[name]).max()) for name in too_large)
        raise ValueError(
            f"{where}: tensor(s) {too_large[:5]} hold weights up to {largest:.3g} in magnitude, beyond "
            f"{MAX_WEIGHT_MAGNITUDE:g} (no trained model has them: the file is damaged or the run diverged)"
        )


def weights_file(folder: Path) -> Path:
    """A checkpoint folder's weights file, or FileNotFoundError."""
    weights_path = folder / WEIGHTS_FILE
    if not weights_path.is_file():
        raise FileNotFoundError(f"checkpoint {folder} has no weights file {WEIGHTS_FILE}")
    return weights_path


@dataclass
class NumpyCheckpoint:
    """A transfusor checkpoint loaded for the numpy run time: the denoiser and its configuration.

    :param model: the numpy denoiser (EMA weights)
    :param diffusion: the forward process
    :param normalisation: statistics to map to metres
    :param config: the whole JSON document
    :param path: folder the checkpoint came from
    """

    model: NumpyTransfusor
    diffusion: DiffusionConfig
    normalisation: Normalisation
    config: dict
    path: Path | None = None

    @property
    def kind(self) -> str:
        """The model kind as the config names it: always ``"transfusor"``."""
        return self.config["kind"]


def load_numpy_checkpoint(folder: str | os.PathLike | None = None) -> NumpyCheckpoint:
    """Load a transfusor checkpoint folder, a shipped name or (None) the shipped default, without torch.

    The same checks as :func:`~transfusor_env.generation.checkpoint.load_checkpoint`: the config
    validated, the weights file's header compared with the configured shapes before any weight is
    read, the weights checked for finiteness.

    :param folder: checkpoint folder, its config.json, a shipped name or None
    """
    folder = resolve(folder)
    config = read_config(folder)
    if not KINDS[config["kind"]].is_diffusion:
        raise ValueError(
            f"checkpoint {folder} is a {config['kind']}: the numpy backend runs transfusor checkpoints "
            "only; use backend='torch'"
        )
    weights_path = weights_file(folder)
    where = f"{folder / CONFIG_FILE}: hyperparameters"
    model_config = check_hyperparameters(config["kind"], config["hyperparameters"], where)
    dtypes = check_weights(weights_path, parameter_shapes(model_config), config)
    if "BF16" in dtypes:  # numpy has no bfloat16
        raise ValueError(
            f"{weights_path} stores bfloat16 tensors, which numpy cannot read; use backend='torch'"
        )
    state = load_file(str(weights_path))
    check_weight_values(state, weights_path)
    return NumpyCheckpoint(
        model=NumpyTransfusor(model_config, state),
        diffusion=DiffusionConfig(**config["diffusion"]),
        normalisation=check_normalisation(config["normalisation"], model_config.speed_conditioned, where),
        config=config,
        path=folder,
    )
