"""The noise schedule and the samplers' per-step coefficients, computed once per sampler.

numpy only: the torch sampling loop (``diffusion.py``) and the numpy one (``numpy_diffusion.py``)
share :class:`DiffusionConfig` (the forward process) and :class:`Schedule` (its plans).

Three samplers of an epsilon-predicting denoiser, each reduced to the same update, so that one
loop runs them all:

    x0   = (x - noise_i * eps) / signal_i                      (the denoised estimate)
    x   <- keep_i * x + denoised_i * x0 + previous_i * x0_prev + fresh_i * z,   z ~ N(0, I)

- ``"ddpm"``: the paper's ancestral sampler over all K steps, variance beta_k (Ho et al. 2020,
  "fixed_large");
- ``"ddim"``: deterministic DDIM (eta = 0) on a "trailing" grid of steps (K-1, ..., ending at
  the clean sample; Lin et al. 2024, Table 2), so that the first step sees the noise level the
  initial noise has, whatever the number of steps;
- ``"dpmsolver++"``: the second-order multistep DPM-Solver++ (Lu et al. 2022), first order at
  the first and the last step, ending at sigma = 0;
- ``"sde-dpmsolver++"``: its stochastic (SDE) variant, which adds fresh noise at every step but
  the last, as the ancestral sampler does, in 10-20 steps.

The two DPM-Solver++ samplers take one of two grids (``spacing``): ``"linspace"``, timesteps
evenly spaced from K-1 to 0 with the last call one spacing above clean; or ``"karras"``, the
noise levels of Karras et al. 2022 (EDM, rho = 7) from the schedule's largest to its smallest,
which spends the later calls at the low noise levels where a trajectory's fine texture is
decided (the model sees the nearest integer timestep, the solver the exact level, as diffusers'
``use_karras_sigmas`` does).

The coefficients are a few dozen floats; they reproduce diffusers' DDPMScheduler,
DDIMScheduler (``timestep_spacing="trailing"``) and DPMSolverMultistepScheduler on the same
noise (tests/generation/test_schedule.py compares them; ``"sde-dpmsolver++"`` is diffusers'
``algorithm_type="sde-dpmsolver++"``, ``"karras"`` its ``use_karras_sigmas=True``), without
importing diffusers at run time.

Step indexing: timestep t = 0..K-1 is the paper's step k = t + 1; the model sees t.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

SCHEDULES = ("linear", "cosine")
SAMPLERS = ("ddpm", "ddim", "dpmsolver++", "sde-dpmsolver++")
# Timestep grids of the DPM-Solver++ samplers (ddpm visits every step, ddim its trailing grid).
SPACINGS = ("linspace", "karras")
KARRAS_RHO = 7.0
PRECISIONS = ("float32", "bfloat16")


def is_dpm_solver(sampler: str) -> bool:
    """Whether a sampler is one of the two DPM-Solver++ ones (their grid is a choice, SPACINGS)."""
    return sampler in ("dpmsolver++", "sde-dpmsolver++")


def check_spacing(sampler: str, spacing: str) -> None:
    """A clear error for a grid other than SPACINGS, or a grid for a sampler that has its own.

    :param sampler: one of SAMPLERS
    :param spacing: one of SPACINGS
    """
    if spacing not in SPACINGS:
        raise ValueError(f"unknown spacing {spacing!r}; valid choices: {', '.join(SPACINGS)}")
    if spacing != "linspace" and not is_dpm_solver(sampler):
        raise ValueError(
            f"spacing {spacing!r} applies to the dpmsolver++ and sde-dpmsolver++ samplers; "
            f"{sampler} has its own grid (ddpm every step, ddim a trailing one): use 'linspace'"
        )


def check_precision(precision: str) -> None:
    """A clear error for a precision other than PRECISIONS (training, sampling and the samplers).

    :param precision: ``"float32"`` or ``"bfloat16"``
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; valid choices: {', '.join(PRECISIONS)}")


def alphas_cumprod(num_steps: int, schedule: str, beta_start: float, beta_end: float) -> np.ndarray:
    """(K,) float32 cumulative products of 1 - beta_k, bit for bit torch's (and so diffusers').

    :param num_steps: K, the number of diffusion steps
    :param schedule: ``"linear"`` (betas from beta_start to beta_end) or ``"cosine"`` (Nichol
        and Dhariwal 2021, betas capped at 0.999)
    :param beta_start: first beta of the linear schedule
    :param beta_end: last beta of the linear schedule
    """
    if schedule == "linear":
        betas = _linspace_float32(beta_start, beta_end, num_steps)
    elif schedule == "cosine":

        def alpha_bar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = np.array(
            [
                min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), 0.999)
                for i in range(num_steps)
            ],
            dtype=np.float32,
        )
    else:
        raise ValueError(f"unknown schedule {schedule!r}; valid choices: {', '.join(SCHEDULES)}")
    # Accumulated in float64 and rounded once, as torch.cumprod does for float32 on the CPU.
    return np.cumprod((np.float32(1.0) - betas).astype(np.float64)).astype(np.float32)


def _linspace_float32(start: float, end: float, num: int) -> np.ndarray:
    """torch.linspace(start, end, num, dtype=torch.float32), bit for bit: the shipped checkpoints
    were trained on torch's schedule. Its CPU kernel steps from both ends with a float32 step and a
    fused multiply-add (one rounding)."""
    start32, end32 = np.float32(start), np.float32(end)
    step = np.float64((end32 - start32) / np.float32(max(num - 1, 1)))
    index = np.arange(num)
    from_start = np.float64(start32) + step * index
    from_end = np.float64(end32) - step * (num - 1 - index)
    return np.where(index < num // 2, from_start, from_end).astype(np.float32)


@dataclass(frozen=True)
class DiffusionConfig:
    """The forward process and the training-time guidance dropout.

    :param num_steps: K, the number of diffusion steps
    :param schedule: ``"linear"`` (the paper) or ``"cosine"``
    :param beta_start: first beta of the linear schedule
    :param beta_end: last beta of the linear schedule
    :param class_dropout: probability of replacing the class by "no class" in training (CFG)
    """

    num_steps: int = 100
    schedule: str = "linear"
    beta_start: float = 1e-4
    beta_end: float = 0.05
    class_dropout: float = 0.1

    def __post_init__(self) -> None:
        if self.num_steps < 2:
            raise ValueError(f"diffusion.num_steps must be >= 2, got {self.num_steps}")
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"diffusion.schedule {self.schedule!r} is unknown; valid choices: {', '.join(SCHEDULES)}"
            )
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError(
                "diffusion.beta_start and diffusion.beta_end must satisfy 0 < beta_start < beta_end < 1, "
                f"got beta_start {self.beta_start}, beta_end {self.beta_end}"
            )
        if not 0 <= self.class_dropout < 1:
            raise ValueError(f"diffusion.class_dropout must be in [0, 1), got {self.class_dropout}")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SamplingOptions:
    """How to generate one batch; ``None`` leaves a setting to the checkpoint's default.

    :param sampler: ``"dpmsolver++"``, ``"ddim"``, ``"sde-dpmsolver++"`` or ``"ddpm"``
        (diffusion only)
    :param steps: model calls of the fast sampler (diffusion only)
    :param guidance: classifier-free guidance scale (diffusion only)
    :param spacing: the DPM-Solver++ samplers' grid, ``"linspace"`` or ``"karras"`` (diffusion only)
    :param precision: ``"float32"`` or ``"bfloat16"`` (CPU autocast of the network)
    :param record_steps: paper steps k whose x_k to return as well (the ddpm sampler only)
    """

    sampler: str | None = None
    steps: int | None = None
    guidance: float | None = None
    spacing: str | None = None
    precision: str = "float32"
    record_steps: tuple[int, ...] = ()


@dataclass(frozen=True)
class SamplerPlan:
    """The model's timesteps and the update coefficients of one sampler at one step count.

    :param sampler: one of SAMPLERS
    :param timesteps: the model's step index at each call, from noisy to clean
    :param signal: sqrt(alpha_bar) at each call's timestep
    :param noise: sqrt(1 - alpha_bar) at each call's timestep
    :param keep: coefficient of the current sample in the update
    :param denoised: coefficient of this call's denoised estimate
    :param previous: coefficient of the previous call's denoised estimate (multistep solvers)
    :param fresh: standard deviation of the fresh noise added (ancestral sampler)
    """

    sampler: str
    timesteps: tuple[int, ...]
    signal: tuple[float, ...]
    noise: tuple[float, ...]
    keep: tuple[float, ...]
    denoised: tuple[float, ...]
    previous: tuple[float, ...]
    fresh: tuple[float, ...]

    def __len__(self) -> int:
        return len(self.timesteps)

    def update(self, i: int, x, noise, denoised_before, fresh_noise: Callable[[], object]) -> tuple:
        """(the sample after call i, call i's denoised estimate), on arrays of either backend.

        :param i: the call's index in the plan
        :param x: the current sample (numpy array or torch tensor)
        :param noise: the (guided) noise the denoiser predicted for it
        :param denoised_before: the previous call's denoised estimate (None at the first call)
        :param fresh_noise: draws standard normal noise of x's shape, called only where the
            sampler adds some
        """
        denoised = (x - self.noise[i] * noise) / self.signal[i]
        update = self.denoised[i] * denoised
        if self.keep[i]:
            update = update + self.keep[i] * x
        if self.previous[i]:
            update = update + self.previous[i] * denoised_before
        if self.fresh[i]:
            update = update + self.fresh[i] * fresh_noise()
        return update, denoised


def max_steps(sampler: str, num_steps: int) -> int:
    """The most model calls a sampler can take over a K-step schedule.

    DPM-Solver++'s grid holds steps + 1 distinct integer timesteps in 0..K-1, so at most K - 1
    steps (one more repeats a timestep and its multistep update divides by zero).
    """
    return num_steps - 1 if is_dpm_solver(sampler) else num_steps


def trailing_timesteps(num_steps: int, steps: int) -> np.ndarray:
    """DDIM's "trailing" grid: K-1 first, evenly spaced, the last call one spacing above clean."""
    return np.round(np.arange(num_steps, 0, -num_steps / steps)).astype(np.int64) - 1


def karras_grid(alpha_bar: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, alpha_bar at each call) of the Karras et al. 2022 grid of noise levels.

    The levels sigma = sqrt((1 - ab) / ab) run from the schedule's largest to its smallest with
    rho = 7; the model is called at the nearest integer timestep (interpolated in log sigma, as
    diffusers' ``_sigma_to_t``), the solver steps between the exact levels.

    :param alpha_bar: (K,) cumulative products of 1 - beta
    :param steps: model calls
    """
    ab = np.asarray(alpha_bar, dtype=np.float64)
    log_sigmas = np.log(np.sqrt((1 - ab) / ab))  # increasing with the timestep
    ramp = np.linspace(0, 1, steps)
    low, high = np.exp(log_sigmas[0]) ** (1 / KARRAS_RHO), np.exp(log_sigmas[-1]) ** (1 / KARRAS_RHO)
    sigmas = (high + ramp * (low - high)) ** KARRAS_RHO
    timesteps = np.interp(np.log(sigmas), log_sigmas, np.arange(len(ab))).round().astype(np.int64)
    return timesteps, 1 / (1 + sigmas**2)


def make_plan(
    alpha_bar: np.ndarray, sampler: str, steps: int | None = None, spacing: str = "linspace"
) -> SamplerPlan:
    """Coefficients of a sampler over a schedule (float64 arithmetic, float32 schedule).

    :param alpha_bar: (K,) cumulative products of 1 - beta
    :param sampler: ``"ddpm"`` (always all K steps), ``"ddim"``, ``"dpmsolver++"`` or
        ``"sde-dpmsolver++"``
    :param steps: model calls of the samplers but ddpm (1..K)
    :param spacing: the DPM-Solver++ samplers' grid, ``"linspace"`` or ``"karras"``
    """
    ab = np.asarray(alpha_bar, dtype=np.float64)
    num_steps = len(ab)
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; valid choices: {', '.join(SAMPLERS)}")
    check_spacing(sampler, spacing)
    if sampler == "ddpm":
        if steps not in (None, num_steps):
            raise ValueError(f"the ddpm sampler takes all {num_steps} steps, got steps={steps}")
        timesteps = np.arange(num_steps - 1, -1, -1)
        ab_t = ab[timesteps]
        ab_prev = np.append(ab[timesteps[1:]], 1.0)
        beta = 1 - ab_t / ab_prev
        keep = np.sqrt(1 - beta) * (1 - ab_prev) / (1 - ab_t)
        denoised = np.sqrt(ab_prev) * beta / (1 - ab_t)
        fresh = np.where(timesteps > 0, np.sqrt(beta), 0.0)
        return _plan(sampler, timesteps, ab_t, keep, denoised, np.zeros(num_steps), fresh)
    highest = max_steps(sampler, num_steps)
    if steps is None or not 1 <= int(steps) <= highest:
        raise ValueError(f"steps of the {sampler} sampler must be in 1..{highest}, got {steps}")
    steps = int(steps)
    zeros = np.zeros(steps)
    if sampler == "ddim":
        timesteps = trailing_timesteps(num_steps, steps)
        ab_t = ab[timesteps]
        ab_prev = np.append(ab[timesteps[1:]], 1.0)
        # x' = sqrt(ab') x0 + sqrt(1 - ab') eps with eps = (x - sqrt(ab) x0) / sqrt(1 - ab)
        keep = np.sqrt((1 - ab_prev) / (1 - ab_t))
        denoised = np.sqrt(ab_prev) - keep * np.sqrt(ab_t)
        return _plan(sampler, timesteps, ab_t, keep, denoised, zeros, zeros)
    if spacing == "karras":
        timesteps, ab_t = karras_grid(ab, steps)
    else:
        timesteps = np.linspace(0, num_steps - 1, steps + 1).round()[::-1][:-1].astype(np.int64)
        ab_t = ab[timesteps]
    # DPM-Solver++ in (alpha, sigma, lambda = log alpha / sigma); the last step goes to sigma 0
    alphas = np.append(np.sqrt(ab_t), 1.0)
    sigmas = np.append(np.sqrt(1 - ab_t), 0.0)
    lambdas = np.log(alphas[:-1]) - np.log(sigmas[:-1])
    keep, denoised, previous, fresh = np.zeros(steps), np.zeros(steps), np.zeros(steps), np.zeros(steps)
    stochastic = sampler == "sde-dpmsolver++"
    for i in range(steps):
        if i == steps - 1:  # to sigma = 0: the update is the denoised estimate itself
            denoised[i] = 1.0
            continue
        h = lambdas[i + 1] - lambdas[i]
        if stochastic:  # x' = (s'/s) e^-h x + a' (1 - e^-2h) D + s' sqrt(1 - e^-2h) z
            phi = -alphas[i + 1] * np.expm1(-2 * h)
            keep[i] = sigmas[i + 1] / sigmas[i] * np.exp(-h)
            fresh[i] = sigmas[i + 1] * np.sqrt(-np.expm1(-2 * h))
        else:
            phi = -alphas[i + 1] * np.expm1(-h)
            keep[i] = sigmas[i + 1] / sigmas[i]
        if i == 0:  # no previous estimate yet
            denoised[i] = phi
        else:  # midpoint second-order multistep update, D1 = (x0 - x0_prev) / r
            half_over_r = 0.5 * h / (lambdas[i] - lambdas[i - 1])
            denoised[i] = phi * (1 + half_over_r)
            previous[i] = -phi * half_over_r
    return _plan(sampler, timesteps, ab_t, keep, denoised, previous, fresh)


def _plan(sampler, timesteps, ab_t, keep, denoised, previous, fresh) -> SamplerPlan:
    def floats(values) -> tuple[float, ...]:
        return tuple(float(v) for v in values)

    return SamplerPlan(
        sampler=sampler,
        timesteps=tuple(int(t) for t in timesteps),
        signal=floats(np.sqrt(ab_t)),
        noise=floats(np.sqrt(1 - ab_t)),
        keep=floats(keep),
        denoised=floats(denoised),
        previous=floats(previous),
        fresh=floats(fresh),
    )


class Schedule:
    """A forward process's schedule and its samplers' plans, each computed on first use and kept.

    What the torch loop (:class:`~transfusor_env.generation.diffusion.Diffusion`) and the numpy one
    (:class:`~transfusor_env.generation.numpy_diffusion.NumpyDiffusion`) share.

    :param config: the forward process
    """

    def __init__(self, config: DiffusionConfig) -> None:
        self.config = config
        self.alphas_cumprod = alphas_cumprod(
            config.num_steps, config.schedule, config.beta_start, config.beta_end
        )
        self._plans: dict[tuple[str, int | None, str], SamplerPlan] = {}

    def plan(self, sampler: str, steps: int | None = None, spacing: str = "linspace") -> SamplerPlan:
        """The coefficients of a sampler at a step count, computed on first use and kept.

        :param sampler: one of SAMPLERS
        :param steps: model calls (all samplers but ddpm, which always takes K)
        :param spacing: the DPM-Solver++ samplers' grid, one of SPACINGS
        """
        key = (sampler, None if sampler == "ddpm" else steps, spacing)
        if key not in self._plans:
            self._plans[key] = make_plan(self.alphas_cumprod, sampler, steps, spacing)
        return self._plans[key]

    def sampling_plan(
        self,
        sampler: str,
        steps: int | None,
        record_steps: tuple[int, ...] = (),
        spacing: str | None = None,
    ) -> SamplerPlan:
        """The plan of one sampling call, its arguments checked as both sampling loops take them.

        :param sampler: one of SAMPLERS
        :param steps: model calls (default 10); ddpm always takes K
        :param record_steps: paper steps k whose x_k to return; the ddpm sampler only
        :param spacing: the DPM-Solver++ samplers' grid, one of SPACINGS (default "linspace")
        """
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; valid choices: {', '.join(SAMPLERS)}")
        num_steps = self.config.num_steps
        if sampler == "ddpm":
            if steps not in (None, num_steps):
                raise ValueError(f"the ddpm sampler takes all {num_steps} steps, got steps={steps}")
            steps = num_steps
        elif steps is None:
            steps = 10
        if not 1 <= int(steps) <= num_steps:
            raise ValueError(f"steps must be in 1..{num_steps}, got {steps}")
        bad = [k for k in record_steps if not 0 <= k <= num_steps]
        if bad:
            raise ValueError(f"record_steps {bad} outside 0..{num_steps}")
        if record_steps and sampler != "ddpm":
            raise ValueError("record_steps needs the ddpm sampler, which visits every step")
        return self.plan(sampler, steps, spacing or "linspace")
