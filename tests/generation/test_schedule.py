"""The hand-held schedule and samplers against diffusers' schedulers on the same noise."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler
from tiny_models import TINY

from transfusor_env.generation.diffusion import Diffusion, DiffusionConfig
from transfusor_env.generation.schedule import make_plan
from transfusor_env.model import Transfusor, TransfusorConfig


def diffusers_scheduler(sampler: str, config: DiffusionConfig, spacing: str = "linspace"):
    common = {
        "num_train_timesteps": config.num_steps,
        "beta_schedule": {"linear": "linear", "cosine": "squaredcos_cap_v2"}[config.schedule],
        "beta_start": config.beta_start,
        "beta_end": config.beta_end,
        "prediction_type": "epsilon",
    }
    if sampler == "ddpm":
        return DDPMScheduler(**common, variance_type="fixed_large", clip_sample=False)
    if sampler == "ddim":
        return DDIMScheduler(**common, clip_sample=False, set_alpha_to_one=True, timestep_spacing="trailing")
    return DPMSolverMultistepScheduler(
        **common, algorithm_type=sampler, solver_order=2, use_karras_sigmas=spacing == "karras"
    )


def diffusers_sample(model, scheduler, steps, x, class_index, generator):
    scheduler.set_timesteps(steps)
    for t in scheduler.timesteps:
        step = torch.full((len(x),), int(t), dtype=torch.long)
        noise = Diffusion.guided_noise(model, x, step, class_index, None, 2.0)
        x = scheduler.step(noise, t, x, generator=generator).prev_sample
    return x


@pytest.fixture(scope="module")
def tiny_denoiser():
    torch.manual_seed(0)
    return Transfusor(TransfusorConfig(**TINY)).eval()


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_schedule_matches_diffusers(schedule):
    config = DiffusionConfig(schedule=schedule)
    expected = diffusers_scheduler("ddpm", config).alphas_cumprod
    assert torch.allclose(Diffusion(config).alphas_cumprod, expected, rtol=1e-6, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sampler", "steps", "spacing"),
    [
        ("dpmsolver++", 10, "linspace"),
        ("dpmsolver++", 4, "linspace"),
        ("dpmsolver++", 20, "linspace"),
        ("sde-dpmsolver++", 10, "linspace"),
        ("dpmsolver++", 10, "karras"),
        ("dpmsolver++", 30, "karras"),  # rounded timesteps repeat at the low end
        ("sde-dpmsolver++", 10, "karras"),
        ("ddim", 4, "linspace"),
        ("ddim", 10, "linspace"),
        ("ddpm", 100, "linspace"),
    ],
)
def test_samplers_match_diffusers_on_the_same_noise(tiny_denoiser, sampler, steps, spacing):
    config = DiffusionConfig()
    diffusion = Diffusion(config)
    classes = torch.arange(12) % 12
    x_init = torch.randn((12, 15, 2), generator=torch.Generator().manual_seed(1))
    ours, _ = diffusion.sample(
        tiny_denoiser,
        classes,
        sampler=sampler,
        steps=None if sampler == "ddpm" else steps,
        guidance=2.0,
        spacing=spacing,
        generator=torch.Generator().manual_seed(2),
        initial_noise=x_init,
    )
    with torch.inference_mode():
        theirs = diffusers_sample(
            tiny_denoiser,
            diffusers_scheduler(sampler, config, spacing),
            steps,
            x_init,
            classes,
            torch.Generator().manual_seed(2),
        )
    assert diffusion.plan(sampler, None if sampler == "ddpm" else steps, spacing).timesteps[0] == 99
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=2e-5)


def test_plans_are_computed_once_and_validated():
    diffusion = Diffusion()
    assert diffusion.plan("dpmsolver++", 10) is diffusion.plan("dpmsolver++", 10)
    assert diffusion.plan("ddim", 4).timesteps == (99, 74, 49, 24)
    with pytest.raises(ValueError, match="valid choices"):
        make_plan(diffusion.alphas_cumprod, "euler", 4)
    with pytest.raises(ValueError, match="steps of the ddim sampler must be in 1..100"):
        make_plan(diffusion.alphas_cumprod, "ddim", 0)
    for sampler in ("dpmsolver++", "sde-dpmsolver++"):  # K steps would repeat a timestep: NaN
        with pytest.raises(ValueError, match=re.escape(f"steps of the {sampler} sampler must be in 1..99")):
            make_plan(diffusion.alphas_cumprod, sampler, 100)
        plan = make_plan(diffusion.alphas_cumprod, sampler, 99)
        assert len(set(plan.timesteps)) == 99 and all(np.isfinite(plan.denoised + plan.previous))
    with pytest.raises(ValueError, match="all 100 steps"):
        make_plan(diffusion.alphas_cumprod, "ddpm", 10)
    with pytest.raises(ValueError, match="unknown spacing 'leading'; valid choices: linspace, karras"):
        make_plan(diffusion.alphas_cumprod, "dpmsolver++", 10, "leading")
    for sampler in ("ddim", "ddpm"):
        with pytest.raises(ValueError, match=f"{sampler} has its own grid"):
            make_plan(diffusion.alphas_cumprod, sampler, None if sampler == "ddpm" else 10, "karras")


def test_karras_grid_spends_the_late_calls_at_low_noise():
    diffusion = Diffusion()
    linspace, karras = diffusion.plan("sde-dpmsolver++", 10), diffusion.plan("sde-dpmsolver++", 10, "karras")
    assert linspace.timesteps == (99, 89, 79, 69, 59, 50, 40, 30, 20, 10)
    assert karras.timesteps[0] == 99 and karras.timesteps[-1] == 0
    assert sum(t < 10 for t in karras.timesteps) == 4  # the linspace grid's last call is at 10
    # the solver steps between the exact levels, not those of the rounded timesteps
    lowest_noise = float(np.sqrt(1 - diffusion.schedule.alphas_cumprod[0]))
    assert karras.noise[-1] == pytest.approx(lowest_noise, rel=1e-6)
    assert np.all(np.diff(karras.noise) < 0)
