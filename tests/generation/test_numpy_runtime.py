"""The numpy run time: the numpy denoiser and sampling loop against the torch ones, seeding,
backend choice and that the environments and the sampler import no torch."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from float_tolerance import assert_same_up_to_kernels, network_passes
from tiny_models import TINY, TINY_CVAE

import transfusor_env
from transfusor_env.generation.checkpoint import Normalisation, build_model, load_checkpoint, save_checkpoint
from transfusor_env.generation.checkpoint_files import load_numpy_checkpoint
from transfusor_env.generation.diffusion import SAMPLERS, Diffusion, DiffusionConfig
from transfusor_env.generation.numpy_diffusion import CHUNK, NumpyDiffusion
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.generation.schedule import SamplerPlan
from transfusor_env.labels import LABELS
from transfusor_env.model import Transfusor, TransfusorConfig
from transfusor_env.model.numpy_transfusor import NumpyTransfusor, parameter_shapes


class ReplayedNoise:
    """Stands in for the numpy Generator: hands out what a torch.Generator of the same seed draws,
    in the order the torch loop draws it, so that both loops see the same fresh noise."""

    def __init__(self, seed: int) -> None:
        self.generator = torch.Generator().manual_seed(seed)

    def standard_normal(self, shape, dtype):
        return torch.randn(shape, generator=self.generator).numpy().astype(dtype)


def random_denoiser(seed: int = 0, **hyperparameters) -> tuple[Transfusor, NumpyTransfusor]:
    """A torch denoiser with random weights (larger than at initialisation, so that every layer
    matters) and the numpy denoiser of the same state dict."""
    torch.manual_seed(seed)
    model = Transfusor(TransfusorConfig(**hyperparameters)).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.normal_(0, 0.3)
    state = {name: tensor.numpy() for name, tensor in model.state_dict().items()}
    return model, NumpyTransfusor(model.config, state)


def inputs(batch: int, speed: bool, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn((batch, 15, 2), generator=generator)
    step = torch.randint(0, 100, (batch,), generator=generator)
    classes = torch.randint(0, len(LABELS) + 1, (batch,), generator=generator)  # 12: no class
    return x, step, classes, torch.randn(batch, generator=generator) if speed else None


def numpy_of(tensor: torch.Tensor | None) -> np.ndarray | None:
    return None if tensor is None else tensor.numpy()


@pytest.mark.parametrize(
    "hyperparameters",
    [TINY, {**TINY, "speed_dim": 8}, {**TINY, "speed_dim": 8, "gate": "x", "layers": 2}],
    ids=["labels-only", "speed", "x-gate"],
)
def test_numpy_denoiser_equals_torch_on_a_tiny_random_model(hyperparameters):
    model, numpy_model = random_denoiser(**hyperparameters)
    shapes = {name: tuple(tensor.shape) for name, tensor in model.state_dict().items()}
    assert parameter_shapes(model.config) == shapes
    x, step, classes, speed = inputs(7, model.config.speed_conditioned)
    with torch.no_grad():
        expected = model(x, step, classes, speed).numpy()
    got = numpy_model(x.numpy(), step.numpy(), classes.numpy(), numpy_of(speed))
    assert got.dtype == np.float32 and got.shape == (7, 15, 2)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="speed"):  # the same errors as the torch denoiser
        numpy_model(x.numpy(), step.numpy(), classes.numpy(), None if speed is not None else step.numpy())


@pytest.fixture(scope="module")
def shipped() -> tuple:
    return load_checkpoint("transfusor"), load_numpy_checkpoint("transfusor")


def test_numpy_denoiser_equals_torch_on_the_shipped_checkpoint(shipped):
    torch_checkpoint, numpy_checkpoint = shipped
    for batch, seed in ((1, 0), (5, 1), (40, 2)):
        x, step, classes, speed = inputs(batch, True, seed)
        with torch.no_grad():
            expected = torch_checkpoint.model(x, step, classes, speed).numpy()
        got = numpy_checkpoint.model(x.numpy(), step.numpy(), classes.numpy(), speed.numpy())
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sampler", "spacing"), [(s, "linspace") for s in SAMPLERS] + [("sde-dpmsolver++", "karras")]
)
@pytest.mark.parametrize("guidance", [1.0, 2.0, 0.0])
def test_numpy_loop_equals_the_torch_loop_step_by_step(shipped, sampler, spacing, guidance, monkeypatch):
    """The deliberate twins (Diffusion.sample, NumpyDiffusion.sample): every step's sample agrees."""
    visited = {"torch": [], "numpy": []}
    backend = ["torch"]
    update = SamplerPlan.update

    def recorded_update(self, i, x, *args):
        x, denoised = update(self, i, x, *args)
        as_numpy = x.float().numpy() if isinstance(x, torch.Tensor) else x
        visited[backend[0]].append((i, np.array(as_numpy, dtype=np.float32)))
        return x, denoised

    monkeypatch.setattr(SamplerPlan, "update", recorded_update)
    torch_checkpoint, numpy_checkpoint = shipped
    diffusion = Diffusion(torch_checkpoint.diffusion)
    numpy_diffusion = NumpyDiffusion(numpy_checkpoint.model, numpy_checkpoint.diffusion)
    _, _, classes, speed = inputs(3, True)
    initial = torch.randn((3, 15, 2), generator=torch.Generator().manual_seed(5))
    steps = None if sampler == "ddpm" else 6
    record = (100, 50, 0) if sampler == "ddpm" else ()
    expected, expected_steps = diffusion.sample(
        torch_checkpoint.model,
        classes,
        speed,
        sampler=sampler,
        steps=steps,
        guidance=guidance,
        spacing=spacing,
        generator=torch.Generator().manual_seed(9),
        record_steps=record,
        initial_noise=initial,
    )
    backend[0] = "numpy"
    got, got_steps = numpy_diffusion.sample(
        classes.numpy(),
        speed.numpy(),
        sampler=sampler,
        steps=steps,
        guidance=guidance,
        spacing=spacing,
        rng=ReplayedNoise(9),
        record_steps=record,
        initial_noise=initial.numpy(),
    )
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected.numpy(), rtol=1e-4, atol=1e-4)
    assert sorted(got_steps) == sorted(expected_steps)
    for k, value in expected_steps.items():
        np.testing.assert_allclose(got_steps[k], value.numpy(), rtol=1e-4, atol=1e-4)
    calls = torch_checkpoint.diffusion.num_steps if sampler == "ddpm" else steps
    assert [i for i, _ in visited["numpy"]] == [i for i, _ in visited["torch"]] == list(range(calls))
    for (i, torch_x), (_, numpy_x) in zip(visited["torch"], visited["numpy"], strict=True):
        np.testing.assert_allclose(numpy_x, torch_x, rtol=1e-4, atol=1e-4, err_msg=f"step {i}")


@pytest.mark.slow
def test_parallel_chunks_equal_one_batch(shipped):
    _, numpy_checkpoint = shipped
    one = NumpyDiffusion(numpy_checkpoint.model, numpy_checkpoint.diffusion)
    two = NumpyDiffusion(numpy_checkpoint.model, numpy_checkpoint.diffusion, threads=2)
    batch = 2 * CHUNK + 5  # two full chunks and a short one
    classes = np.arange(batch) % len(LABELS)
    speed = np.linspace(-1, 1, batch, dtype=np.float32)
    options = {"sampler": "ddim", "steps": 2, "guidance": 2.0}
    noise = np.random.default_rng(0).standard_normal((batch, 15, 2), dtype=np.float32)
    expected, _ = one.sample(classes, speed, initial_noise=noise, **options)
    got, _ = two.sample(classes, speed, initial_noise=noise, **options)
    # one-thread BLAS per chunk against the default threads: other kernels, float32 rounding only
    assert_same_up_to_kernels(got, expected, network_passes(steps=2, guidance=2.0))
    with pytest.raises(ValueError, match=r"threads must be an integer in 1..64, got 0"):
        two.threads = 0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Untrained tiny checkpoints: a speed-conditioned Transfusor and a CVAE."""
    rng = np.random.default_rng(0)
    increments = np.stack([rng.uniform(10, 13, (48, 15)), rng.normal(0, 0.1, (48, 15))], axis=-1)
    normalisation = Normalisation.fit(increments.astype(np.float32), rng.integers(0, len(LABELS), 48))
    root = tmp_path_factory.mktemp("checkpoints")
    sampling = {"sampler": "sde-dpmsolver++", "steps": 4, "guidance": 2.0}
    torch.manual_seed(0)
    transfusor = build_model("transfusor", {**TINY, "speed_dim": 8})
    return {
        "transfusor": save_checkpoint(
            root / "transfusor", transfusor, "transfusor", normalisation, DiffusionConfig(), sampling=sampling
        ),
        "cvae": save_checkpoint(root / "cvae", build_model("cvae", TINY_CVAE), "cvae", normalisation),
    }


def test_numpy_backend_is_seeded_and_the_default(tiny):
    sampler = TrajectorySampler.from_checkpoint(tiny["transfusor"])
    assert sampler.backend == "numpy" and isinstance(sampler.model, NumpyTransfusor)
    first = sampler.sample("car-left-normal", n=6, seed=3)
    assert first.shape == (6, 15, 2) and first.dtype == np.float32
    np.testing.assert_array_equal(first, sampler.sample("car-left-normal", n=6, seed=3))
    assert not np.allclose(first, sampler.sample("car-left-normal", n=6, seed=4))
    # a deterministic sampler gives the same trajectories whatever the batch size, up to the
    # float32 rounding of BLAS's shape-dependent kernels (tests/float_tolerance.py): the
    # checkpoint's 4 steps at guidance 2 are 8 network passes
    ddim = sampler.sample("car-left-normal", n=6, seed=3, sampler="ddim")
    batched = sampler.sample("car-left-normal", n=6, seed=3, sampler="ddim", batch_size=4)
    assert_same_up_to_kernels(batched, ddim, network_passes(steps=4, guidance=2.0))
    # the torch backend draws from torch's generator: the same seed, other samples
    on_torch = TrajectorySampler.from_checkpoint(tiny["transfusor"], backend="torch")
    assert on_torch.backend == "torch"
    np.testing.assert_array_equal(
        on_torch.sample("car-left-normal", n=6, seed=3), on_torch.sample("car-left-normal", n=6, seed=3)
    )
    assert not np.allclose(first, on_torch.sample("car-left-normal", n=6, seed=3))


def test_backend_choice_errors(tiny):
    with pytest.raises(ValueError, match="unknown backend 'jax'; valid choices: numpy, torch"):
        TrajectorySampler.from_checkpoint(tiny["transfusor"], backend="jax")
    with pytest.raises(
        ValueError, match="numpy backend runs transfusor checkpoints only; use backend='torch'"
    ):
        TrajectorySampler.from_checkpoint(tiny["cvae"], backend="numpy")
    cvae = TrajectorySampler.from_checkpoint(tiny["cvae"])  # the CVAE's default: torch
    assert cvae.backend == "torch"
    sampler = TrajectorySampler.from_checkpoint(tiny["transfusor"])
    with pytest.raises(ValueError, match="bfloat16' needs the torch backend"):
        sampler.sample("car-left-normal", precision="bfloat16")
    with pytest.raises(ValueError, match="unknown precision 'float16'; valid choices: float32, bfloat16"):
        sampler.sample("car-left-normal", precision="float16")
    with pytest.raises(ValueError, match=r"num_threads must be an integer in 1..64, got 0"):
        sampler.set_num_threads(0)
    bank = sampler.bank(np.random.default_rng(0), per_bin=3, precision="bfloat16")
    with pytest.raises(ValueError, match="needs the torch backend"):
        bank.draw("car-left-normal", 25.0)


def test_sample_with_intermediates_on_numpy(tiny):
    sampler = TrajectorySampler.from_checkpoint(tiny["transfusor"])
    steps = sampler.sample_with_intermediates("car-left-normal", n=2, seed=0, record_steps=(100, 50, 0))
    assert sorted(steps) == [0, 50, 100] and steps[0].shape == (2, 15, 2)


@pytest.mark.slow
def test_the_environment_and_the_sampler_import_no_torch():
    script = textwrap.dedent(
        """
        import sys
        import gymnasium as gym
        import transfusor_env
        env = gym.make("TransfusorHighway-v0")
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        sampler = transfusor_env.TrajectorySampler.from_checkpoint(num_threads=1)
        assert sampler.sample("car-left-normal", n=2, seed=0).shape == (2, 15, 2)
        print("torch" in sys.modules)
        """
    )
    # the child imports the transfusor_env under test, wherever it was imported from here
    here = str(Path(transfusor_env.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False"


def test_softmax_survives_rows_that_would_overflow_or_underflow():
    from transfusor_env.model.numpy_transfusor import _softmax

    rng = np.random.default_rng(0)
    for offset in (0.0, 200.0, -200.0):  # plain, exp overflows, every exp underflows
        scores = (rng.standard_normal((2, 3, 15, 15)) * 5 + offset).astype(np.float32)
        expected = torch.softmax(torch.from_numpy(scores), dim=-1).numpy()
        np.testing.assert_allclose(_softmax(scores.copy()), expected, rtol=1e-5, atol=1e-7)
