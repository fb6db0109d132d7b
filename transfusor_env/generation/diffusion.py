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

import torch
from torch import nn

from transfusor_env.generation.schedule import (
    SAMPLERS,
    SCHEDULES,
    DiffusionConfig,
    SamplerPlan,
    Schedule,
    check_precision,
)

__all__ = ["SAMPLERS", "SCHEDULES", "Diffusion", "DiffusionConfig"]


class Diffusion:
    """Training loss and samplers for an epsilon-predicting denoiser.

    The denoiser is called as ``model(x, step, class_index, speed)``; its ``null_class``
    attribute is the "no class" index of classifier-free guidance.

    :param config: the forward process
    """

    def __init__(self, config: DiffusionConfig | None = None) -> None:
        self.config = config or DiffusionConfig()
        self.schedule = Schedule(self.config)
        self.alphas_cumprod = torch.from_numpy(self.schedule.alphas_cumprod)

    def plan(self, sampler: str, steps: int | None = None, spacing: str = "linspace") -> SamplerPlan:
        """The coefficients of a sampler at a step count, computed on first use and kept.

        :param sampler: one of SAMPLERS
        :param steps: model calls (all samplers but ddpm, which always takes K)
        :param spacing: the DPM-Solver++ samplers' grid, one of SPACINGS
        """
        return self.schedule.plan(sampler, steps, spacing)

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
        spacing: str | None = None,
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
        :param spacing: the DPM-Solver++ samplers' grid, ``"linspace"`` (default) or ``"karras"``
        :param generator: source of the initial and (ddpm) per-step noise
        :param record_steps: paper steps k (K = initial noise, 0 = result) whose x_k to return;
            only the ddpm sampler visits every step, so only it accepts them
        :param precision: ``"float32"`` or ``"bfloat16"`` (CPU autocast of the denoiser)
        :param initial_noise: (batch, tokens, channels) x_K; None draws it from ``generator``
        """
        check_precision(precision)
        plan = self.schedule.sampling_plan(sampler, steps, record_steps, spacing)
        num_steps = self.config.num_steps
        batch = class_index.shape[0]
        shape = (batch, model.config.tokens, model.config.channels)
        if initial_noise is None:
            x = torch.randn(shape, generator=generator)
        elif initial_noise.shape != shape:
            raise ValueError(f"initial_noise has shape {tuple(initial_noise.shape)}, expected {shape}")
        else:
            x = initial_noise.float()
        recorded = {num_steps: x.clone()} if num_steps in record_steps else {}
        steps_tensor = {t: torch.full((batch,), t, dtype=torch.long) for t in plan.timesteps}
        denoised_before = None
        # A deliberate twin of NumpyDiffusion.sample's loop (numpy_diffusion.py), which the environments
        # run without torch: change both together; tests/generation/test_numpy_runtime.py checks every
        # step agrees.
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bfloat16"):
            for i, t in enumerate(plan.timesteps):
                noise = self.guided_noise(model, x, steps_tensor[t], class_index, speed, guidance).float()
                x, denoised_before = plan.update(
                    i, x, noise, denoised_before, lambda: torch.randn(shape, generator=generator)
                )
                if t in record_steps:
                    # after the step at timestep t the sample is the paper's x_t
                    recorded[t] = x.clone()
        return x, recorded
