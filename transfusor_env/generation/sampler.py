"""TrajectorySampler: a checkpoint in, lane-change trajectories in metres out.

It knows the checkpoint format, not the dataset files. Trajectories are (n, 15, 2) absolute
positions in the vehicle frame (origin excluded, +x along the road, +y to the driver's left):
the cumulative sum of the de-normalised increments the model generates.

Speed: a speed-conditioned checkpoint (the shipped default) follows ``initial_speed`` when it
is given; when it is ``None`` each trajectory's speed is drawn (seeded) from its class's
training distribution of initial speeds, stored in the checkpoint as quantiles, so that the
labels-only call works with every checkpoint. A labels-only checkpoint cannot follow a speed:
passing one is an error, not silently ignored. Speeds must lie in 0..70 m/s.

Backends: ``"numpy"`` (the default for transfusor checkpoints) runs the numpy denoiser
(:mod:`~transfusor_env.model.numpy_transfusor`, :mod:`~transfusor_env.generation.numpy_diffusion`)
and imports no torch, so the environments sample without it; ``"torch"`` runs the torch network
(the CVAE's only backend; also bfloat16). Torch is still what trains and distils the models. The
same seed gives the same samples on one backend (bit for bit at the same batch size and thread
count, up to float32 rounding otherwise: see :meth:`TrajectorySampler.sample`); the two backends
draw their noise from different generators (numpy's and torch's), so a seed gives other samples on
each.
"""

from __future__ import annotations

import itertools
import operator
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from transfusor_env.generation.checkpoint_files import (
    KINDS,
    NumpyCheckpoint,
    check_guidance,
    load_numpy_checkpoint,
    read_config,
    resolve,
)
from transfusor_env.generation.numpy_diffusion import NumpyDiffusion, check_threads, run_threads
from transfusor_env.generation.schedule import (
    SAMPLERS,
    SamplingOptions,
    check_precision,
    check_spacing,
    is_dpm_solver,
)
from transfusor_env.labels import LABELS, TIME_STEP, Label
from transfusor_env.limits import MAX_GENERATED_SPEED, MAX_PER_BIN, MAX_SAMPLES

if TYPE_CHECKING:  # the torch backend's types, imported only when it is used
    from transfusor_env.generation.checkpoint import Checkpoint

MAX_SPEED = 70.0  # m/s; 252 km/h, beyond any highway lane change
BACKENDS = ("numpy", "torch")


def whole_number(value: object, name: str, low: int, high: int | None = None) -> int:
    """``value`` as an int in low..high, or ValueError naming ``name`` and the range.

    Python and numpy integers pass; floats (1.7, NaN), strings and bools do not, since
    truncating them would run something other than what was asked for.
    """
    try:
        number = operator.index(value) if not isinstance(value, bool) else None
    except TypeError:
        number = None
    if number is None or number < low or (high is not None and number > high):
        bounds = f"in {low:,}..{high:,}" if high is not None else f">= {low:,}"
        raise ValueError(f"{name} must be an integer {bounds}, got {value!r}")
    return number


def _parse_label(label: str | Label) -> int:
    if not isinstance(label, (str, Label)):
        raise ValueError(
            f"a label must be a class string, got {type(label).__name__} {label!r}; "
            f"valid labels: {', '.join(LABELS)}"
        )
    try:
        return Label.parse(label).index
    except ValueError as error:
        raise ValueError(f"{error}; valid labels: {', '.join(LABELS)}") from None


def _class_indices(labels: str | Label | Sequence[str | Label], n: int | None) -> np.ndarray:
    if isinstance(labels, (str, Label)):
        count = 1 if n is None else whole_number(n, "n", 1, MAX_SAMPLES)
        return np.full(count, _parse_label(labels), dtype=np.int64)
    # bytes are a sequence too: b"car-left-normal" would be read as one label per byte
    if not isinstance(labels, Iterable) or isinstance(labels, (bytes, bytearray, Mapping)):
        raise ValueError(
            f"labels must be a class string or a sequence of them, got {type(labels).__name__} "
            f"{labels!r}; valid labels: {', '.join(LABELS)}"
        )
    labels = list(itertools.islice(labels, MAX_SAMPLES + 1))  # an endless iterator stops here
    if len(labels) > MAX_SAMPLES:
        raise ValueError(
            f"more than {MAX_SAMPLES:,} labels given; at most {MAX_SAMPLES:,} trajectories per call"
        )
    if not labels:
        raise ValueError("labels is empty: give a class string or a sequence of them")
    if n is not None and whole_number(n, "n", 1, MAX_SAMPLES) != len(labels):
        raise ValueError(f"n={n} but {len(labels)} labels were given: give one or the other")
    return np.array([_parse_label(label) for label in labels], dtype=np.int64)


def _seed(seed: object) -> int:
    """A sampling seed: a non-negative integer, or None for fresh randomness."""
    if seed is None:
        return int(np.random.default_rng().integers(2**62))
    return whole_number(seed, "seed", 0)


def _speeds(initial_speed: float | Sequence[float] | np.ndarray | None, n: int) -> np.ndarray | None:
    if initial_speed is None:
        return None
    try:
        speed = np.asarray(initial_speed, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(
            f"initial_speed must be a number or one number per trajectory (m/s), got {initial_speed!r}"
        ) from None
    if speed.size == 1:
        speed = np.full(n, speed[0])
    if speed.size != n:
        raise ValueError(f"initial_speed has {speed.size} values for {n} trajectories")
    bad = speed[~np.isfinite(speed) | (speed < 0) | (speed > MAX_SPEED)]
    if bad.size:
        raise ValueError(
            f"initial_speed must be in 0..{MAX_SPEED:g} m/s (the first increment / {TIME_STEP} s), "
            f"got {bad[:5].tolist()}"
        )
    return speed


class Generated(NamedTuple):
    """What one generation returns.

    :ivar positions: (n, 15, 2) absolute positions in metres
    :ivar intermediates: {paper step k: (n, 15, 2) positions of x_k} for the recorded steps
    """

    positions: np.ndarray
    intermediates: dict[int, np.ndarray]


class RowRequest(NamedTuple):
    """Row ``row`` of the call ``TrajectorySampler.sample(label, n, initial_speed, seed)``
    (:meth:`TrajectorySampler.sample_rows`).

    :ivar label: the call's class string
    :ivar n: the call's number of trajectories
    :ivar seed: the call's seed
    :ivar row: which of its trajectories, 0..n-1
    :ivar initial_speed: the call's initial speeds (m/s; one or n values), None to draw them
    """

    label: str | Label
    n: int
    seed: int
    row: int
    initial_speed: float | Sequence[float] | np.ndarray | None = None


class _RowStreams:
    """The fresh noise of rows of several sample calls: each call's stream draws its whole batch's
    noise, as the call itself would, and its row's part is kept (a Generator's standard_normal)."""

    def __init__(self, sources: Sequence[tuple[np.random.Generator, int, int]]) -> None:
        self.sources = sources

    def standard_normal(self, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
        rows = [stream.standard_normal((size, *shape[1:]), dtype=dtype) for stream, size, _ in self.sources]
        return np.stack([noise[row] for noise, (_, _, row) in zip(rows, self.sources, strict=True)])


class _NumpyRuntime:
    """The numpy backend: the numpy denoiser and its sampling loop; noise from numpy Generators."""

    def __init__(self, checkpoint: NumpyCheckpoint) -> None:
        self.diffusion = NumpyDiffusion(checkpoint.model, checkpoint.diffusion)
        self.noise_shape = (checkpoint.model.config.tokens, checkpoint.model.config.channels)

    def set_num_threads(self, num_threads: int) -> None:
        # numpy's matmuls run on its BLAS, whose threads threadpoolctl sets in-process; large
        # batches run in as many chunks at once (NumpyDiffusion).
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=run_threads(num_threads), user_api="blas")
        self.diffusion.threads = num_threads

    def stream(self, seed: int) -> np.random.Generator:
        return np.random.default_rng(seed)

    def noise(self, stream: np.random.Generator, n: int) -> np.ndarray:
        return stream.standard_normal((n, *self.noise_shape), dtype=np.float32)

    def generate(self, noise, classes, speed, options: SamplingOptions, stream) -> tuple[np.ndarray, dict]:
        return self.diffusion.sample(
            classes,
            speed,
            sampler=options.sampler,
            steps=options.steps,
            guidance=options.guidance,
            spacing=options.spacing,
            rng=stream,
            record_steps=options.record_steps,
            initial_noise=noise,
        )


class _TorchRuntime:
    """The torch backend: the checkpoint's torch network; noise from torch Generators."""

    def __init__(self, checkpoint: Checkpoint) -> None:
        import torch

        self.torch = torch
        self.generative = checkpoint.generative
        self.diffusion = self.generative.diffusion if self.generative.is_diffusion else None
        self.noise_shape = self.generative.noise_shape()

    def set_num_threads(self, num_threads: int) -> None:
        self.torch.set_num_threads(run_threads(num_threads))

    def stream(self, seed: int):
        return self.torch.Generator().manual_seed(seed)

    def noise(self, stream, n: int):
        return self.torch.randn((n, *self.noise_shape), generator=stream)

    def generate(self, noise, classes, speed, options: SamplingOptions, stream) -> tuple[np.ndarray, dict]:
        torch = self.torch
        with torch.inference_mode():
            x, recorded = self.generative.generate(
                noise,
                torch.from_numpy(classes),
                None if speed is None else torch.from_numpy(speed),
                options,
                stream,
            )
        return x.float().numpy(), {k: v.float().numpy() for k, v in recorded.items()}


class TrajectorySampler:
    """Generates lane changes from a checkpoint.

    :param checkpoint: a loaded checkpoint: a
        :class:`~transfusor_env.generation.checkpoint_files.NumpyCheckpoint` runs on the numpy
        backend, a torch :class:`~transfusor_env.generation.checkpoint.Checkpoint` on the torch one
    :param num_threads: CPU threads of the backend (numpy's BLAS through threadpoolctl, or
        torch's); None leaves the setting alone. Either is process-wide.
    """

    def __init__(self, checkpoint: NumpyCheckpoint | Checkpoint, num_threads: int | None = None) -> None:
        self.checkpoint = checkpoint
        self.backend = "numpy" if isinstance(checkpoint, NumpyCheckpoint) else "torch"
        self._runtime = _NumpyRuntime(checkpoint) if self.backend == "numpy" else _TorchRuntime(checkpoint)
        # The network: the numpy denoiser, or the torch denoiser or CVAE (in eval mode).
        self.model = checkpoint.model if self.backend == "numpy" else checkpoint.model.eval()
        self.kind = checkpoint.kind
        self.normalisation = checkpoint.normalisation
        self.is_diffusion = KINDS[self.kind].is_diffusion
        # The diffusion process, for callers that drive the denoiser step by step: a NumpyDiffusion
        # on the numpy backend, a Diffusion on the torch one.
        self.diffusion = self._runtime.diffusion
        defaults = checkpoint.config.get("sampling", {})
        self.default_sampler = defaults.get("sampler", "dpmsolver++")
        self.default_steps = defaults.get("steps", 10)
        self.default_guidance = float(defaults.get("guidance", 1.0))
        self.default_spacing = defaults.get("spacing", "linspace")
        # A distilled student (transfusor_env.generation.distill) has its teacher's guidance built into its
        # one pass per step; guiding it again would not be the weight the user asked for.
        distillation = checkpoint.config.get("training", {}).get("distillation") or {}
        self.built_in_guidance: float | None = distillation.get("guidance")
        self.speed_conditioned = bool(self.model.config.speed_conditioned)
        self._mean = np.float32(self.normalisation.increment_mean)
        self._std = np.float32(self.normalisation.increment_std)
        if num_threads is not None:
            self.set_num_threads(num_threads)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike | None = None, num_threads: int | None = None, backend: str | None = None
    ) -> TrajectorySampler:
        """Load a checkpoint folder or a shipped name; None loads the shipped ``transfusor``.

        :param path: checkpoint folder, shipped name (see checkpoint.SHIPPED) or None
        :param num_threads: CPU threads of the backend; None leaves the setting alone
        :param backend: ``"numpy"`` (transfusor checkpoints; imports no torch) or ``"torch"``;
            None: numpy for a transfusor checkpoint, torch for a CVAE
        """
        if backend is not None and backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid choices: {', '.join(BACKENDS)}")
        # Resolved once: a shipped name shadowing a local folder is warned about once, not per read.
        folder = resolve(path)
        if backend is None:
            backend = "numpy" if KINDS[read_config(folder)["kind"]].is_diffusion else "torch"
        if backend == "numpy":
            return cls(load_numpy_checkpoint(folder), num_threads=num_threads)
        from transfusor_env.generation.checkpoint import load_checkpoint

        return cls(load_checkpoint(folder), num_threads=num_threads)

    def set_num_threads(self, num_threads: int) -> None:
        """Set the backend's CPU threads (process-wide).

        :param num_threads: threads, 1..:data:`~transfusor_env.limits.MAX_THREADS`; at most the
            CPUs this process may use run (more would only oversubscribe them)
        """
        self._runtime.set_num_threads(check_threads(num_threads, "num_threads"))

    @property
    def labels(self) -> tuple[str, ...]:
        return LABELS

    def _draw_speeds(self, classes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Initial speeds from each class's training distribution (inverse CDF of quantiles)."""
        quantiles = np.asarray(self.normalisation.speed_quantiles, dtype=np.float64)
        levels = np.linspace(0, 1, quantiles.shape[1])
        u = rng.random(len(classes))
        return np.array([np.interp(ui, levels, quantiles[c]) for ui, c in zip(u, classes, strict=True)])

    def sample(
        self,
        labels: str | Label | Sequence[str | Label],
        n: int | None = None,
        initial_speed: float | Sequence[float] | np.ndarray | None = None,
        seed: int | None = None,
        steps: int | None = None,
        guidance: float | None = None,
        sampler: str | None = None,
        batch_size: int = 256,
        precision: str = "float32",
        spacing: str | None = None,
    ) -> np.ndarray:
        """Absolute positions in metres, shape (n, 15, 2), vehicle frame.

        :param labels: one class string such as ``"car-left-over"`` (with ``n``) or a sequence
            of them, one trajectory each
        :param n: number of trajectories for a single class string (default 1)
        :param initial_speed: m/s, one value or one per trajectory; speed-conditioned
            checkpoints only (None draws it from the class's training distribution)
        :param seed: same seed, same samples on the same backend, batch size and thread count
            (bit for bit); the deterministic samplers give the same samples under other batch
            sizes and thread counts up to float32 rounding (BLAS's kernels depend on both), the
            stochastic ones, ddpm and sde-dpmsolver++, need the same batch_size; None is fresh
            randomness
        :param steps: model calls of the fast sampler (default from the checkpoint, 10)
        :param guidance: classifier-free guidance scale (1 = conditional model only)
        :param sampler: ``"dpmsolver++"``, ``"ddim"``, ``"sde-dpmsolver++"`` or ``"ddpm"`` (the
            paper's); default: the checkpoint's
        :param batch_size: trajectories per model batch
        :param precision: ``"float32"`` or ``"bfloat16"`` (the torch backend only; faster on CPUs
            with AMX/AVX512-BF16)
        :param spacing: the grid of the DPM-Solver++ samplers, ``"linspace"`` or ``"karras"``;
            default: the checkpoint's for them (ddpm and ddim have their own grids)
        """
        options = SamplingOptions(
            sampler=sampler, steps=steps, guidance=guidance, spacing=spacing, precision=precision
        )
        return self._generate(labels, n, initial_speed, seed, options, batch_size).positions

    def sample_with_intermediates(
        self,
        labels: str | Label | Sequence[str | Label],
        n: int | None = None,
        initial_speed: float | Sequence[float] | np.ndarray | None = None,
        seed: int | None = None,
        record_steps: Sequence[int] = (100, 75, 50, 25, 10, 0),
        guidance: float | None = None,
    ) -> dict[int, np.ndarray]:
        """The paper's Figure 8: {k: positions of x_k in metres} along the ancestral sampler.

        :param labels: as in :meth:`sample`
        :param n: as in :meth:`sample`
        :param initial_speed: as in :meth:`sample`
        :param seed: as in :meth:`sample`
        :param record_steps: diffusion steps k to return (K = the initial noise, 0 = the result)
        :param guidance: as in :meth:`sample`
        """
        if not self.is_diffusion:
            raise ValueError("intermediate diffusion steps exist only for a transfusor checkpoint")
        options = SamplingOptions(
            sampler="ddpm", guidance=guidance, record_steps=tuple(int(k) for k in record_steps)
        )
        return self._generate(labels, n, initial_speed, seed, options, batch_size=4096).intermediates

    def to_positions(self, increments: np.ndarray) -> np.ndarray:
        """Absolute positions in metres, (n, 15, 2) float32, of the model's normalised increments.

        :param increments: (n, 15, 2) normalised increments, as the network generates them
        """
        metres = np.asarray(increments, dtype=np.float32) * self._std + self._mean
        return np.cumsum(metres, axis=1, dtype=np.float32)

    def _check_output(self, positions: np.ndarray, intermediates: dict[int, np.ndarray]) -> None:
        """Refuse trajectories no vehicle could follow, before one is asked to.

        A checkpoint can pass every load-time check and still generate garbage (weights within
        their bounds that combine badly, a guidance weight far from the trained ones); a NaN or a
        jump of hundreds of metres per step would otherwise surface as an unrelated failure deep
        in the environment, or as a silent wrong result. The bound is
        :data:`~transfusor_env.limits.MAX_GENERATED_SPEED`, well above a model's rare fast tail,
        so that evaluating an untrained or odd model still works; where a vehicle follows a single
        trajectory, the environment holds it to the tighter MAX_TRAJECTORY_SPEED.
        """
        where = f"checkpoint {self.checkpoint.path}"
        for k, recorded in intermediates.items():
            if not np.isfinite(recorded).all():
                raise ValueError(f"{where} generated NaN or infinite positions at diffusion step {k}")
        if not np.isfinite(positions).all():
            bad = int((~np.isfinite(positions)).any(axis=(1, 2)).sum())
            raise ValueError(
                f"{where} generated NaN or infinite positions in {bad} of {len(positions)} "
                "trajectories: its weights or normalisation are broken; retrain or use a shipped one"
            )
        steps = np.diff(positions, axis=1, prepend=np.zeros_like(positions[:, :1]))
        speed = np.abs(steps).max(axis=(1, 2)) / float(self.normalisation.time_step)
        too_fast = speed > MAX_GENERATED_SPEED
        if too_fast.any():
            raise ValueError(
                f"{where} generated {int(too_fast.sum())} of {len(positions)} trajectories moving "
                f"faster than {MAX_GENERATED_SPEED:g} m/s along an axis (up to {float(speed.max()):.3g} "
                "m/s between two points): no vehicle can follow them; check the checkpoint's "
                "weights and normalisation, or lower the guidance"
            )

    def _with_defaults(self, options: SamplingOptions) -> SamplingOptions:
        """The options with the checkpoint's defaults filled in, checked."""
        check_precision(options.precision)
        if options.precision == "bfloat16" and self.backend != "torch":
            raise ValueError(
                "precision='bfloat16' needs the torch backend: "
                "TrajectorySampler.from_checkpoint(..., backend='torch')"
            )
        if not self.is_diffusion:
            settings = (options.steps, options.guidance, options.sampler, options.spacing)
            if any(setting is not None for setting in settings):
                raise ValueError("steps, guidance, sampler and spacing apply to diffusion checkpoints only")
            return options
        if options.steps is not None:
            whole_number(options.steps, "steps", 1)  # the sampler's upper bound is checked next
        sampler = options.sampler or self.default_sampler
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; valid choices: {', '.join(SAMPLERS)}")
        spacing = options.spacing
        if spacing is None:
            spacing = self.default_spacing if is_dpm_solver(sampler) else "linspace"
        check_spacing(sampler, spacing)
        steps = options.steps
        if sampler != "ddpm" and steps is None:
            steps = self.default_steps
        if self.built_in_guidance is not None and options.guidance not in (None, 1.0):
            raise ValueError(
                f"checkpoint {self.checkpoint.path} is a distilled student with guidance "
                f"{self.built_in_guidance:g} built in: leave guidance None, or sample its "
                "teacher for another guidance weight"
            )
        guidance = self.default_guidance if options.guidance is None else check_guidance(options.guidance)
        return replace(options, sampler=sampler, steps=steps, guidance=guidance, spacing=spacing)

    def _call_inputs(
        self,
        labels: str | Label | Sequence[str | Label],
        n: int | None,
        initial_speed: float | Sequence[float] | np.ndarray | None,
        seed: int | None,
    ) -> tuple[np.ndarray, np.ndarray | None, object, np.ndarray]:
        """A sample call's classes, normalised speeds, noise stream and initial noise, from its seed."""
        classes = _class_indices(labels, n)
        speed = _speeds(initial_speed, len(classes))
        if speed is not None and not self.speed_conditioned:
            raise ValueError(
                f"checkpoint {self.checkpoint.path} is not speed-conditioned: it cannot follow "
                "initial_speed; leave it None or use a speed-conditioned checkpoint (transfusor)"
            )
        rng = np.random.default_rng(_seed(seed))
        if self.speed_conditioned and speed is None:
            speed = self._draw_speeds(classes, rng)
        stream = self._runtime.stream(int(rng.integers(2**62)))
        if speed is not None:
            speed = ((speed - self.normalisation.speed_mean) / self.normalisation.speed_std).astype(
                np.float32
            )
        # All the initial noise is drawn at once, so a deterministic sampler (dpmsolver++, ddim,
        # the CVAE) gives the same trajectories whatever the batch size, up to float32 rounding:
        # BLAS picks its kernels (and so its summation order) by the matrix shapes and the thread
        # count, so the batch size and the threads can change the last bits (seen: 3e-5 m at 200 m).
        return classes, speed, stream, self._runtime.noise(stream, len(classes))

    def sample_rows(
        self,
        requests: Sequence[RowRequest],
        steps: int | None = None,
        guidance: float | None = None,
        sampler: str | None = None,
        batch_size: int = 256,
        spacing: str | None = None,
    ) -> np.ndarray:
        """(len(requests), 15, 2) positions in metres: each request's row of its own sample call,
        the rows of all the calls generated together in model batches of ``batch_size``.

        Row ``r`` of :meth:`sample` ``(label, n, initial_speed, seed)`` starts from that call's
        initial noise row and, for the stochastic samplers, takes that row of its fresh noise, so
        it is that call's trajectory up to float32 rounding (BLAS's kernels depend on the batch
        shape); the other rows of the call are not generated. The numpy backend only.

        :param requests: the rows, each :class:`RowRequest`
        :param steps: as in :meth:`sample`
        :param guidance: as in :meth:`sample`
        :param sampler: as in :meth:`sample`
        :param batch_size: rows per model batch; a stochastic sampler's call must fit one
            (``n <= batch_size``), as its fresh noise is drawn per batch
        :param spacing: as in :meth:`sample`
        """
        if self.backend != "numpy":
            raise ValueError(
                "sample_rows runs on the numpy backend, whose noise streams it splits by row; "
                "this sampler runs on the torch backend: call sample() once per request"
            )
        batch_size = whole_number(batch_size, "batch_size", 1)
        options = self._with_defaults(
            SamplingOptions(sampler=sampler, steps=steps, guidance=guidance, spacing=spacing)
        )
        stochastic = options.sampler in ("ddpm", "sde-dpmsolver++")
        requests = list(requests)
        if not requests:
            raise ValueError("requests is empty: give at least one RowRequest")
        classes, speeds, sources, noise = [], [], [], []
        for request in requests:
            call_classes, call_speed, stream, call_noise = self._call_inputs(
                request.label, request.n, request.initial_speed, request.seed
            )
            size = len(call_classes)
            row = whole_number(request.row, "a RowRequest's row", 0, size - 1)
            if stochastic and size > batch_size:
                raise ValueError(
                    f"sampler {options.sampler!r} draws fresh noise per model batch: a call of n={size} "
                    f"exceeds batch_size={batch_size}, so its row's noise is not one batch's; "
                    "raise batch_size or use a deterministic sampler"
                )
            classes.append(call_classes[row])
            speeds.append(None if call_speed is None else call_speed[row])
            sources.append((stream, size, row))
            noise.append(call_noise[row])
        classes_array = np.array(classes, dtype=np.int64)
        speed_array = None if speeds[0] is None else np.array(speeds, dtype=np.float32)
        noise_array = np.stack(noise)
        outputs = []
        for start in range(0, len(requests), batch_size):
            part = slice(start, start + batch_size)
            x, _ = self._runtime.generate(
                noise_array[part],
                classes_array[part],
                None if speed_array is None else speed_array[part],
                options,
                _RowStreams(sources[part]),
            )
            outputs.append(x)
        positions = self.to_positions(np.concatenate(outputs))
        self._check_output(positions, {})
        return positions

    def _generate(
        self,
        labels: str | Label | Sequence[str | Label],
        n: int | None,
        initial_speed: float | Sequence[float] | np.ndarray | None,
        seed: int | None,
        options: SamplingOptions,
        batch_size: int,
    ) -> Generated:
        classes, speed, stream, noise = self._call_inputs(labels, n, initial_speed, seed)
        batch_size = whole_number(batch_size, "batch_size", 1)
        options = self._with_defaults(options)
        outputs, recorded = [], {}
        for start in range(0, len(classes), batch_size):
            part = slice(start, start + batch_size)
            x, steps_part = self._runtime.generate(
                noise[part], classes[part], None if speed is None else speed[part], options, stream
            )
            outputs.append(x)
            for k, value in steps_part.items():
                recorded.setdefault(k, []).append(value)
        positions = self.to_positions(np.concatenate(outputs))
        intermediates = {k: self.to_positions(np.concatenate(v)) for k, v in recorded.items()}
        self._check_output(positions, intermediates)
        return Generated(positions, intermediates)

    def bank(
        self,
        rng: np.random.Generator,
        per_bin: int = 32,
        speed_bin_width: float = 2.0,
        **sample_options,
    ) -> TrajectoryBank:
        """A bank of pre-sampled trajectories for the environment (see :class:`TrajectoryBank`)."""
        return TrajectoryBank(self, rng, per_bin=per_bin, speed_bin_width=speed_bin_width, **sample_options)


class FillCall(NamedTuple):
    """One bank fill's sample call: ``sampler.sample(label, n, initial_speed=initial_speed, seed=seed)``
    with the bank's options.

    :ivar label: class string
    :ivar n: trajectories of the fill
    :ivar initial_speed: (n,) m/s, None for a labels-only checkpoint
    :ivar seed: the call's seed
    """

    label: str
    n: int
    initial_speed: np.ndarray | None
    seed: int


class TrajectoryBank:
    """Pre-sampled trajectories per (label, speed bin), drawn one at a time, refilled as used.

    All randomness (which speeds a refill asks for, the diffusion seed, which stored trajectory
    a draw returns) comes from the numpy Generator passed in, so an environment seeded with
    ``reset(seed=s)`` gets the same trajectories. For a speed-conditioned checkpoint a refill
    samples speeds uniformly within the bin, so a draw's initial speed is within half a bin of
    the request; a labels-only checkpoint has one bin per label.

    :param sampler: the trajectory sampler
    :param rng: numpy Generator, the source of all the bank's randomness
    :param per_bin: trajectories generated per refill of a bin
    :param speed_bin_width: width of the speed bins in m/s
    :param sample_options: passed to :meth:`TrajectorySampler.sample` (steps, guidance, ...)
    """

    def __init__(
        self,
        sampler: TrajectorySampler,
        rng: np.random.Generator,
        per_bin: int = 32,
        speed_bin_width: float = 2.0,
        **sample_options,
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        per_bin = whole_number(per_bin, "per_bin", 1, MAX_PER_BIN)
        width = speed_bin_width
        number = isinstance(width, (int, float, np.number)) and not isinstance(width, bool)
        if not number or not 0 < width <= MAX_SPEED:
            raise ValueError(
                f"speed_bin_width must be a number in (0, {MAX_SPEED:g}] m/s, got {speed_bin_width!r}"
            )
        unknown = sorted(set(sample_options) - {"steps", "guidance", "sampler", "precision"})
        if unknown:
            raise ValueError(f"unknown sample options {unknown}; valid: steps, guidance, sampler, precision")
        self.sampler = sampler
        self.rng = rng
        self.per_bin = per_bin
        self.speed_bin_width = float(speed_bin_width)
        self.sample_options = sample_options
        self._stock: dict[tuple[int, int], list[np.ndarray]] = {}

    def _bin(self, speed: float | None) -> int:
        if not self.sampler.speed_conditioned:
            if speed is not None:
                raise ValueError("this bank's checkpoint is not speed-conditioned: pass speed=None")
            return -1
        if speed is None:
            raise ValueError("this bank's checkpoint is speed-conditioned: pass the speed in m/s")
        _speeds(speed, 1)  # validates the range
        return int(np.floor(float(speed) / self.speed_bin_width))

    def fill(self, label: str | Label, speed: float | None = None) -> None:
        """Generate ``per_bin`` trajectories for a label and speed bin (e.g. before a run)."""
        index = _parse_label(label)
        speed_bin = self._bin(speed)
        speeds = None
        if speed_bin >= 0:
            low = speed_bin * self.speed_bin_width
            speeds = np.clip(self.rng.uniform(low, low + self.speed_bin_width, self.per_bin), 0, MAX_SPEED)
        call = FillCall(LABELS[index], self.per_bin, speeds, int(self.rng.integers(2**62)))
        self._stock.setdefault((index, speed_bin), []).extend(self.sample_fill(call))

    def sample_fill(self, call: FillCall) -> list:
        """A fill's trajectories, ``call`` sampled with the bank's options; a subclass may return
        stand-ins instead (which :meth:`draw` then hands out) to sample the drawn ones later.

        :param call: the fill's label, size, initial speeds and seed, drawn from the bank's generator
        """
        return list(
            self.sampler.sample(
                call.label, n=call.n, initial_speed=call.initial_speed, seed=call.seed, **self.sample_options
            )
        )

    def draw(self, label: str | Label, speed: float | None = None) -> np.ndarray:
        """One (15, 2) trajectory in metres for a label (and speed, m/s), removed from the bank.

        :param label: class string such as ``"car-left-normal"``
        :param speed: the vehicle's current speed in m/s (speed-conditioned checkpoints only)
        """
        index = _parse_label(label)
        key = (index, self._bin(speed))
        if not self._stock.get(key):
            self.fill(LABELS[index], speed)
        stock = self._stock[key]
        return stock.pop(int(self.rng.integers(len(stock))))

    def __len__(self) -> int:
        return sum(len(stock) for stock in self._stock.values())
