"""Training loss, classifier-free guidance and sampling of the Transfusor.

The schedule (linear betas from 1e-4 to 0.05, the paper's, or cosine) and the samplers'
coefficients come from :mod:`transfusor_env.generation.schedule`, computed once per (sampler, steps) and
kept: ``"ddpm"`` (the paper's ancestral sampler over all K steps, Sigma = beta_k I), ``"ddim"``
(deterministic, any number of steps), ``"dpmsolver++"`` (the fast default, second-order
multistep DPM-Solver++) and ``"sde-dpmsolver++"`` (its stochastic variant). The same
``alphas_cumprod`` drive the training loss, so there is one definition of the schedule. Sample
clipping is off: normalised increments are not confined to [-1, 1].

Step indexing: timestep t = 0..K-1 is the paper's step k = t + 1; the model sees t.
The paper's x_K is the initial noise and x_0 the result.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from transfusor_env.generation.schedule import SAMPLERS, SCHEDULES, SamplerPlan, alphas_cumprod, make_plan

__all__ = ["SAMPLERS", "SCHEDULES", "Diffusion", "DiffusionConfig"]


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
            raise ValueError(f"num_steps must be >= 2, got {self.num_steps}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown schedule {self.schedule!r}; valid choices: {', '.join(SCHEDULES)}")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError(f"need 0 < beta_start < beta_end < 1, got {self.beta_start}, {self.beta_end}")
        if not 0 <= self.class_dropout < 1:
            raise ValueError(f"class_dropout must be in [0, 1), got {self.class_dropout}")

    def to_json(self) -> dict:
        return asdict(self)


class Diffusion:
    """Training loss and samplers for an epsilon-predicting denoiser.

    The denoiser is called as ``model(x, step, class_index, speed)``; its ``null_class``
    attribute is the "no class" index of classifier-free guidance.

    :param config: the forward process
    """

    def __init__(self, config: DiffusionConfig | None = None) -> None:
        self.config = config or DiffusionConfig()
        self.alphas_cumprod = alphas_cumprod(
            self.config.num_steps, self.config.schedule, self.config.beta_start, self.config.beta_end
        )
        self._plans: dict[tuple[str, int | None], SamplerPlan] = {}

    def plan(self, sampler: str, steps: int | None = None) -> SamplerPlan:
        """The coefficients of a sampler at a step count, computed on first use and kept.

        :param sampler: one of SAMPLERS
        :param steps: model calls (all samplers but ddpm, which always takes K)
        """
        key = (sampler, None if sampler == "ddpm" else steps)
        if key not in self._plans:
            self._plans[key] = make_plan(self.alphas_cumprod, sampler, steps)
        return self._plans[key]

    def loss(
        self,
        model: nn.Module,
        x0: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Mean squared error between the injected and the predicted noise (paper eq. 6).

        :param model: the denoiser
        :param x0: (batch, tokens, channels) clean normalised increments
        :param class_index: (batch,) class indices
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        :param generator: source of the step, noise and class-dropout randomness
        """
        batch = x0.shape[0]
        step = torch.randint(0, self.config.num_steps, (batch,), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        alpha_bar = self.alphas_cumprod[step].view(batch, 1, 1)
        noisy = alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise
        drop = torch.rand(batch, generator=generator) < self.config.class_dropout
        class_index = torch.where(drop, torch.full_like(class_index, model.null_class), class_index)
        return nn.functional.mse_loss(model(noisy, step, class_index, speed), noise)

    @staticmethod
    def guided_noise(
        model: nn.Module,
        x: torch.Tensor,
        step: torch.Tensor,
        class_index: torch.Tensor,
        speed: torch.Tensor | None,
        guidance: float,
    ) -> torch.Tensor:
        """Classifier-free-guided noise ``eps_u + guidance * (eps_c - eps_u)``.

        ``guidance = 1`` is the plain conditional model (one pass), ``0`` the unconditional one;
        otherwise the conditional and the unconditional passes run as one batch.
        """
        null = torch.full_like(class_index, model.null_class)
        if guidance == 1.0:
            return model(x, step, class_index, speed)
        if guidance == 0.0:
            return model(x, step, null, speed)
        both = model(
            torch.cat([x, x]),
            torch.cat([step, step]),
            torch.cat([class_index, null]),
            None if speed is None else torch.cat([speed, speed]),
        )
        conditional, unconditional = both.chunk(2)
        return unconditional + guidance * (conditional - unconditional)

    @torch.inference_mode()
    def sample(
        self,
        model: nn.Module,
        class_index: torch.Tensor,
        speed: torch.Tensor | None = None,
        *,
        sampler: str = "dpmsolver++",
        steps: int | None = None,
        guidance: float = 1.0,
        generator: torch.Generator | None = None,
        record_steps: tuple[int, ...] = (),
        precision: str = "float32",
        initial_noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
        """Generate normalised increments; returns ``(x_0, {k: x_k for k in record_steps})``.

        :param model: the denoiser (in eval mode)
        :param class_index: (batch,) class indices; ``model.null_class`` for "no class"
        :param speed: (batch,) normalised initial speed for a speed-conditioned model
        :param sampler: ``"ddpm"`` (the paper's, all K steps), ``"ddim"``, ``"dpmsolver++"`` or
            ``"sde-dpmsolver++"``
        :param steps: model calls (default 10); ddpm always takes K
        :param guidance: classifier-free guidance scale (1 = conditional only)
        :param generator: source of the initial and (ddpm) per-step noise
        :param record_steps: paper steps k (K = initial noise, 0 = result) whose x_k to return;
            only the ddpm sampler visits every step, so only it accepts them
        :param precision: ``"float32"`` or ``"bfloat16"`` (CPU autocast of the denoiser)
        :param initial_noise: (batch, tokens, channels) x_K; None draws it from ``generator``
        """
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; valid choices: {', '.join(SAMPLERS)}")
        if precision not in ("float32", "bfloat16"):
            raise ValueError(f"unknown precision {precision!r}; valid choices: float32, bfloat16")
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
        plan = self.plan(sampler, steps)
        batch = class_index.shape[0]
        tokens, channels = model.config.tokens, model.config.channels
        if initial_noise is None:
            x = torch.randn((batch, tokens, channels), generator=generator)
        elif initial_noise.shape != (batch, tokens, channels):
            raise ValueError(
                f"initial_noise has shape {tuple(initial_noise.shape)}, expected {(batch, tokens, channels)}"
            )
        else:
            x = initial_noise.float()
        recorded = {num_steps: x.clone()} if num_steps in record_steps else {}
        steps_tensor = {t: torch.full((batch,), t, dtype=torch.long) for t in plan.timesteps}
        denoised_before = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            for i, t in enumerate(plan.timesteps):
                noise = self.guided_noise(model, x, steps_tensor[t], class_index, speed, guidance).float()
                denoised = (x - plan.noise[i] * noise) / plan.signal[i]
                update = plan.denoised[i] * denoised
                if plan.keep[i]:
                    update = update + plan.keep[i] * x
                if plan.previous[i]:
                    update = update + plan.previous[i] * denoised_before
                if plan.fresh[i]:
                    update = update + plan.fresh[i] * torch.randn(x.shape, generator=generator)
                x, denoised_before = update, denoised
                if t in record_steps:
                    # after the step at timestep t the sample is the paper's x_t
                    recorded[t] = x.clone()
        return x, recorded
