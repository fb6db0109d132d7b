"""Sampling the numpy denoiser: the torch loop (:meth:`~transfusor_env.generation.diffusion.Diffusion.sample`)
without torch.

The same plans (:class:`~transfusor_env.generation.schedule.Schedule`), the same update (one
method of the plan, :meth:`~transfusor_env.generation.schedule.SamplerPlan.update`, serves both
loops) and the same classifier-free guidance (guidance 1 is one conditional pass, 0 one unconditional pass,
otherwise the conditional and unconditional passes run as one batch); the initial and the fresh
noise come from a ``numpy.random.Generator`` (float32 ``standard_normal``), so a seed gives other
samples than on the torch loop, which draws from a ``torch.Generator``, but the same ones on every
numpy run. Float32 only: bfloat16 autocast is the torch loop's.
"""

from __future__ import annotations

import operator
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from transfusor_env.generation.schedule import DiffusionConfig, Schedule
from transfusor_env.limits import MAX_THREADS
from transfusor_env.model.numpy_transfusor import NumpyTransfusor

# Rows of a model batch run at once: few enough that a chunk's activations stay in the CPU's caches
# (measured: chunks of 32 run a batch of 512 in 0.6 of the time one batch of 512 takes, one thread).
CHUNK = 32


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the platform says, else all)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def check_threads(threads: object, name: str = "threads") -> int:
    """A thread count as an int in 1..:data:`~transfusor_env.limits.MAX_THREADS`, or ValueError
    naming ``name``. What runs is at most :func:`usable_cpus` of them (see :func:`run_threads`)."""
    try:
        count = None if isinstance(threads, bool) else operator.index(threads)
    except TypeError:
        count = None
    if count is None or not 1 <= count <= MAX_THREADS:
        raise ValueError(f"{name} must be an integer in 1..{MAX_THREADS}, got {threads!r}")
    return count


def run_threads(threads: int) -> int:
    """The threads to run for a checked count: no more than the CPUs. BLAS threads that outnumber
    the cores spin waiting for each other (64 threads on 2 cores took 1000 times as long as 1), and
    a config written on a larger machine should still run here."""
    return min(threads, usable_cpus())


class NumpyDiffusion:
    """The samplers of one numpy denoiser.

    The denoiser's step terms are computed once per timestep and kept, so repeated sampling calls
    spend their time in the network's x-dependent part only. A large model batch runs in chunks of
    :data:`CHUNK` rows; with ``threads`` > 1, as many worker threads run chunks at once, each on a
    one-thread BLAS: numpy's element-wise operations (norms, softmax, activations) use one thread,
    so splitting the batch, not BLAS's threads, is what makes them run in parallel.

    :param model: the denoiser
    :param config: the forward process it was trained with
    :param threads: worker threads for large batches (1: the calling thread only)
    """

    def __init__(self, model: NumpyTransfusor, config: DiffusionConfig, threads: int = 1) -> None:
        self.model = model
        self.config = config
        self.schedule = Schedule(config)
        self._step_terms: dict[int, np.ndarray] = {}
        self._pool: ThreadPoolExecutor | None = None
        self.threads = threads

    @property
    def threads(self) -> int:
        """Worker threads for large batches."""
        return self._threads

    @threads.setter
    def threads(self, threads: int) -> None:
        self._threads = run_threads(check_threads(threads))
        if self._pool is not None:
            self._pool.shutdown()
        self._pool = ThreadPoolExecutor(self._threads) if self._threads > 1 else None

    def denoise(self, x: np.ndarray, terms: np.ndarray) -> np.ndarray:
        """The denoiser on a batch, in chunks when it is large (see the class)."""
        if len(x) <= CHUNK:
            return self.model.denoise(x, terms)
        starts = range(0, len(x), CHUNK)

        def chunk(start: int) -> np.ndarray:
            return self.model.denoise(x[start : start + CHUNK], terms[start : start + CHUNK])

        if self._pool is None:
            return np.concatenate([chunk(start) for start in starts])
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            return np.concatenate(list(self._pool.map(chunk, starts)))

    def step_terms(self, timestep: int) -> np.ndarray:
        """(terms,) the denoiser's step terms at a timestep, computed on first use and kept."""
        if timestep not in self._step_terms:
            self._step_terms[timestep] = self.model.step_terms(np.array([timestep]))[0]
        return self._step_terms[timestep]

    def guided_terms(self, class_index: np.ndarray, speed: np.ndarray | None, guidance: float) -> np.ndarray:
        """The condition terms of the passes a guidance weight needs: (batch, terms) for guidance 1
        (conditional) or 0 (unconditional), else (2 * batch, terms), conditional rows first."""
        null = np.full_like(class_index, self.model.null_class)
        if guidance == 1.0:
            return self.model.condition_terms(class_index, speed)
        if guidance == 0.0:
            return self.model.condition_terms(null, speed)
        both_speeds = None if speed is None else np.concatenate([speed, speed])
        return self.model.condition_terms(np.concatenate([class_index, null]), both_speeds)

    def guided_noise(self, x: np.ndarray, terms: np.ndarray, guidance: float) -> np.ndarray:
        """Classifier-free-guided noise ``eps_u + guidance * (eps_c - eps_u)``.

        :param x: (batch, tokens, channels) float32 current sample
        :param terms: :meth:`guided_terms` plus the step terms
        :param guidance: the weight :meth:`guided_terms` was given
        """
        if len(terms) == len(x):
            return self.denoise(x, terms)
        conditional, unconditional = np.split(self.denoise(np.concatenate([x, x]), terms), 2)
        conditional -= unconditional
        conditional *= np.float32(guidance)
        conditional += unconditional
        return conditional

    def sample(
        self,
        class_index: np.ndarray,
        speed: np.ndarray | None = None,
        *,
        sampler: str = "dpmsolver++",
        steps: int | None = None,
        guidance: float = 1.0,
        spacing: str | None = None,
        rng: np.random.Generator | None = None,
        record_steps: tuple[int, ...] = (),
        initial_noise: np.ndarray | None = None,
    ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Generate normalised increments; returns ``(x_0, {k: x_k for k in record_steps})``, float32.

        :param class_index: (batch,) class indices; ``model.null_class`` for "no class"
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        :param sampler: ``"ddpm"`` (the paper's, all K steps), ``"ddim"``, ``"dpmsolver++"`` or
            ``"sde-dpmsolver++"``
        :param steps: model calls (default 10); ddpm always takes K
        :param guidance: classifier-free guidance scale (1 = conditional only)
        :param spacing: the DPM-Solver++ samplers' grid, ``"linspace"`` (default) or ``"karras"``
        :param rng: source of the initial and the fresh noise (None: fresh randomness)
        :param record_steps: paper steps k (K = initial noise, 0 = result) whose x_k to return;
            only the ddpm sampler visits every step, so only it accepts them
        :param initial_noise: (batch, tokens, channels) x_K; None draws it from ``rng``
        """
        plan = self.schedule.sampling_plan(sampler, steps, record_steps, spacing)
        class_index = np.asarray(class_index, dtype=np.int64)
        shape = (len(class_index), self.model.config.tokens, self.model.config.channels)
        rng = np.random.default_rng() if rng is None else rng
        if initial_noise is None:
            x = rng.standard_normal(shape, dtype=np.float32)
        elif np.shape(initial_noise) != shape:
            raise ValueError(f"initial_noise has shape {tuple(np.shape(initial_noise))}, expected {shape}")
        else:
            x = np.array(initial_noise, dtype=np.float32)
        num_steps = self.config.num_steps
        recorded = {num_steps: x.copy()} if num_steps in record_steps else {}
        terms = self.guided_terms(class_index, speed, guidance)
        denoised_before = None
        # A deliberate twin of Diffusion.sample's torch loop (diffusion.py), for a run time without torch:
        # change both together; tests/generation/test_numpy_runtime.py checks every step agrees.
        for i, t in enumerate(plan.timesteps):
            noise = self.guided_noise(x, terms + self.step_terms(t), guidance)
            x, denoised_before = plan.update(
                i, x, noise, denoised_before, lambda: rng.standard_normal(shape, dtype=np.float32)
            )
            if t in record_steps:
                # after the step at timestep t the sample is the paper's x_t
                recorded[t] = x.copy()
        return x, recorded
