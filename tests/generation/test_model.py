"""The denoiser, the CVAE, the diffusion, training, checkpoints and the sampler, on tiny models."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from float_tolerance import assert_same_up_to_kernels, network_passes
from tiny_models import TINY, TINY_CVAE

from transfusor_env.generation.checkpoint import FORMAT_VERSION, build_model, load_checkpoint, read_config
from transfusor_env.generation.diffusion import Diffusion, DiffusionConfig
from transfusor_env.generation.models import MODEL_KINDS, SamplingOptions
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.generation.train import TrainingDiverged, TrainOptions, fit
from transfusor_env.labels import LABELS
from transfusor_env.model import CVAE, CVAEConfig, Transfusor, TransfusorConfig, parameter_count
from transfusor_env.model.cvae import PAPER_PARAMETER_COUNT as CVAE_PAPER_COUNT
from transfusor_env.model.layers import ConditionInducedLinear
from transfusor_env.model.transfusor import PAPER_PARAMETER_COUNT


def synthetic_lane_changes(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 15, 2) increments of smooth lane changes and their class indices."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, len(LABELS), n)
    t = np.arange(1, 16) * 0.4
    speed = rng.uniform(20, 35, n)
    sign = np.where(np.isin(labels % 6, (0, 1, 2)), 1.0, -1.0)  # left classes first in LABELS
    duration = np.array([6.0, 4.5, 3.0])[labels % 3]
    y = sign[:, None] * 3.5 / (1 + np.exp(-(t[None] - 3.0) * 8 / duration[:, None]))
    positions = np.stack([speed[:, None] * t[None], y - y[:, :1] * 0], axis=-1)
    increments = np.diff(positions, axis=1, prepend=np.zeros_like(positions[:, :1]))
    return increments.astype(np.float32), labels


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory):
    """Briefly trained tiny checkpoints: labels-only and speed-conditioned Transfusor, CVAE."""
    increments, labels = synthetic_lane_changes(64)
    root = tmp_path_factory.mktemp("checkpoints")
    paths = {}
    for name, model, speed, hyper in (
        ("plain", "transfusor", False, TINY),
        ("speed", "transfusor", True, {**TINY, "speed_dim": 16}),
        ("cvae", "cvae", False, TINY_CVAE),
    ):
        options = TrainOptions(
            model=model,
            speed_conditioned=speed,
            epochs=2,
            batch_size=32,
            hyperparameters=hyper,
            checkpoint_every=10,
        )
        paths[name] = fit(increments, labels, root / name, options, progress=False)
    return paths


def test_condition_induced_linear_gates():
    x, c = torch.randn(3, 15, 8), torch.randn(3, 1, 5)
    for gate in ("condition", "x"):
        layer = ConditionInducedLinear(8, 4, 5, gate=gate)
        out = layer(x, c)
        assert out.shape == (3, 15, 4)
        gate_input = c if gate == "condition" else x
        expected = layer.layer(x) * torch.sigmoid(layer.gate_layer(gate_input)) + (layer.condition_bias(c))
        torch.testing.assert_close(out, expected)
    with pytest.raises(ValueError, match="gate"):
        ConditionInducedLinear(8, 4, 5, gate="y")


def test_parameter_counts_near_the_paper():
    transfusor = parameter_count(Transfusor(TransfusorConfig()))
    assert abs(transfusor - PAPER_PARAMETER_COUNT) <= 0.25 * PAPER_PARAMETER_COUNT
    speed = parameter_count(Transfusor(TransfusorConfig(speed_dim=64)))
    assert abs(speed - PAPER_PARAMETER_COUNT) <= 0.25 * PAPER_PARAMETER_COUNT
    cvae = parameter_count(CVAE(CVAEConfig()))
    assert abs(cvae - CVAE_PAPER_COUNT) <= 0.25 * CVAE_PAPER_COUNT


def test_denoiser_shapes_and_the_no_class_path():
    model = Transfusor(TransfusorConfig(**TINY)).eval()
    x, step = torch.randn(4, 15, 2), torch.tensor([0, 10, 50, 99])
    classes = torch.tensor([0, 5, 11, model.null_class])  # the extra entry is "no class"
    assert model(x, step, classes).shape == (4, 15, 2)
    with pytest.raises(IndexError):
        model(x, step, torch.tensor([0, 1, 2, model.null_class + 1]))
    with pytest.raises(ValueError, match="not speed-conditioned"):
        model(x, step, classes, torch.zeros(4))
    speed_model = Transfusor(TransfusorConfig(**TINY, speed_dim=16))
    with pytest.raises(ValueError, match="speed-conditioned"):
        speed_model(x, step, classes)
    assert speed_model(x, step, classes, torch.zeros(4)).shape == (4, 15, 2)


def test_guidance_batches_conditional_and_unconditional_passes():
    model = Transfusor(TransfusorConfig(**TINY)).eval()
    x, step, classes = torch.randn(3, 15, 2), torch.full((3,), 40), torch.tensor([0, 4, 7])
    with torch.inference_mode():
        conditional = model(x, step, classes)
        unconditional = model(x, step, torch.full((3,), model.null_class))
        guided = Diffusion.guided_noise(model, x, step, classes, None, 2.5)
    torch.testing.assert_close(
        guided, unconditional + 2.5 * (conditional - unconditional), rtol=1e-4, atol=1e-5
    )
    torch.testing.assert_close(Diffusion.guided_noise(model, x, step, classes, None, 1.0), conditional)


@pytest.mark.slow
def test_diffusion_schedule_loss_and_samplers():
    diffusion = Diffusion(DiffusionConfig())
    betas = 1 - diffusion.alphas_cumprod[1:] / diffusion.alphas_cumprod[:-1]
    assert betas[0].item() == pytest.approx(1e-4 + (0.05 - 1e-4) / 99, rel=1e-3)
    assert betas[-1].item() == pytest.approx(0.05, rel=1e-3)
    assert len(Diffusion(DiffusionConfig(schedule="cosine")).alphas_cumprod) == 100
    model = Transfusor(TransfusorConfig(**TINY)).eval()
    loss = diffusion.loss(model, torch.randn(8, 15, 2), torch.randint(0, 12, (8,)))
    assert loss.ndim == 0 and torch.isfinite(loss)
    classes = torch.tensor([1, 2])
    for sampler, steps in (("ddpm", None), ("ddim", 5), ("dpmsolver++", 5)):
        x, recorded = diffusion.sample(
            model, classes, sampler=sampler, steps=steps, generator=torch.Generator().manual_seed(0)
        )
        assert x.shape == (2, 15, 2) and torch.isfinite(x).all() and not recorded
    x, recorded = diffusion.sample(
        model, classes, sampler="ddpm", record_steps=(100, 50, 0), generator=torch.Generator().manual_seed(0)
    )
    assert sorted(recorded) == [0, 50, 100]
    torch.testing.assert_close(recorded[0], x)
    with pytest.raises(ValueError, match="record_steps needs the ddpm"):
        diffusion.sample(model, classes, sampler="ddim", record_steps=(50,))
    with pytest.raises(ValueError, match="unknown sampler"):
        diffusion.sample(model, classes, sampler="euler")
    with pytest.raises(ValueError, match="schedule"):
        DiffusionConfig(schedule="quadratic")


def test_cvae_shapes_and_loss():
    model = CVAE(CVAEConfig(**TINY_CVAE))
    x, classes = torch.randn(5, 15, 2), torch.randint(0, 12, (5,))
    assert torch.isfinite(model.loss(x, classes))
    assert model.generate(torch.randn(5, TINY_CVAE["latent_dim"]), classes).shape == (5, 15, 2)


@pytest.mark.parametrize("kind, hyperparameters", [("transfusor", TINY), ("cvae", TINY_CVAE)])
def test_both_models_train_and_generate_through_one_interface(kind, hyperparameters):
    model = MODEL_KINDS[kind].for_training(build_model(kind, hyperparameters))
    assert model.kind == kind and model.is_diffusion == (model.diffusion_config is not None)
    x, classes = torch.randn(4, 15, 2), torch.randint(0, 12, (4,))
    generator = torch.Generator().manual_seed(0)
    assert model.loss(x, classes, generator=generator).ndim == 0
    noise = torch.randn(4, *model.noise_shape(), generator=generator)
    diffusion_settings = {"sampler": "ddim", "steps": 3, "guidance": 1.0} if model.is_diffusion else {}
    options = SamplingOptions(**diffusion_settings)
    with torch.inference_mode():
        generated, intermediates = model.generate(noise, classes, None, options, generator)
    assert generated.shape == (4, 15, 2) and torch.isfinite(generated).all() and not intermediates


@pytest.mark.slow
def test_tiny_transfusor_overfits_eight_trajectories(tmp_path):
    increments, labels = synthetic_lane_changes(200, seed=1)
    chosen = [int(np.flatnonzero(labels == c)[0]) for c in range(8)]
    increments, labels = increments[chosen], labels[chosen]
    options = TrainOptions(
        epochs=1000,
        batch_size=64,
        learning_rate=3e-3,
        warmup_steps=50,
        ema_decay=0.99,
        checkpoint_every=10_000,
        hyperparameters={
            "width": 64,
            "heads": 2,
            "layers": 1,
            "feedforward": 128,
            "class_dim": 32,
            "step_dim": 32,
        },
    )
    # eight copies of each trajectory in a batch of 64: steady gradients, same 8 trajectories
    fit(np.tile(increments, (8, 1, 1)), np.tile(labels, 8), tmp_path, options, progress=False)
    sampler = TrajectorySampler.from_checkpoint(tmp_path)
    samples = sampler.sample([LABELS[c] for c in labels] * 4, seed=0, sampler="ddpm")
    targets = np.tile(np.cumsum(increments, axis=1), (4, 1, 1))
    ade = np.linalg.norm(samples - targets, axis=-1).mean(axis=-1)
    assert np.median(ade) < 0.3, ade


@pytest.mark.slow
def test_same_seed_same_samples_and_batching(tiny_checkpoints):
    sampler = TrajectorySampler.from_checkpoint(tiny_checkpoints["plain"])
    first = sampler.sample("car-left-normal", n=6, seed=3)
    assert first.shape == (6, 15, 2) and first.dtype == np.float32
    np.testing.assert_array_equal(first, sampler.sample("car-left-normal", n=6, seed=3))
    assert not np.allclose(first, sampler.sample("car-left-normal", n=6, seed=4))
    # the default dpmsolver++, 10 steps at guidance 2: the same up to BLAS kernel rounding
    batched = sampler.sample("car-left-normal", n=6, seed=3, batch_size=4)
    assert_same_up_to_kernels(batched, first, network_passes(steps=10, guidance=2.0))
    mixed = sampler.sample(["car-left-less", "truck-right-over"], seed=0)
    assert mixed.shape == (2, 15, 2)
    cvae = TrajectorySampler.from_checkpoint(tiny_checkpoints["cvae"])
    np.testing.assert_array_equal(
        cvae.sample("truck-left-over", n=3, seed=1), cvae.sample("truck-left-over", n=3, seed=1)
    )


def test_the_checkpoint_sets_the_grid_of_its_dpm_solver_samplers(tiny_checkpoints, tmp_path):
    linspace = TrajectorySampler.from_checkpoint(tiny_checkpoints["plain"])
    karras_folder = tmp_path / "karras"
    shutil.copytree(tiny_checkpoints["plain"], karras_folder)
    config = json.loads((karras_folder / "config.json").read_text())
    config["sampling"] = {"sampler": "sde-dpmsolver++", "steps": 6, "guidance": 2.0, "spacing": "karras"}
    (karras_folder / "config.json").write_text(json.dumps(config))
    karras = TrajectorySampler.from_checkpoint(karras_folder)
    settings = {"sampler": "sde-dpmsolver++", "steps": 6, "guidance": 2.0, "seed": 1}
    expected = linspace.sample("car-left-over", n=4, spacing="karras", **settings)
    np.testing.assert_array_equal(karras.sample("car-left-over", n=4, seed=1), expected)
    assert not np.allclose(karras.sample("car-left-over", n=4, spacing="linspace", **settings), expected)
    # ddim and ddpm keep their own grids under a karras default; asking for karras there is an error
    np.testing.assert_array_equal(
        karras.sample("car-left-over", n=2, sampler="ddim", seed=0),
        linspace.sample("car-left-over", n=2, sampler="ddim", steps=6, guidance=2.0, seed=0),
    )
    with pytest.raises(ValueError, match="ddim has its own grid"):
        karras.sample("car-left-over", n=2, sampler="ddim", spacing="karras")
    with pytest.raises(ValueError, match="valid choices: linspace, karras"):
        karras.sample("car-left-over", n=2, spacing="uniform")
    with pytest.raises(ValueError, match="spacing apply to diffusion checkpoints only"):
        TrajectorySampler.from_checkpoint(tiny_checkpoints["cvae"]).sample("car-left-over", spacing="karras")
    config["sampling"] = {"sampler": "ddim", "spacing": "karras"}
    (karras_folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="sampling.spacing: spacing 'karras' applies to the dpmsolver"):
        TrajectorySampler.from_checkpoint(karras_folder)


def test_sampler_input_errors(tiny_checkpoints):
    plain = TrajectorySampler.from_checkpoint(tiny_checkpoints["plain"])
    speed = TrajectorySampler.from_checkpoint(tiny_checkpoints["speed"])
    with pytest.raises(ValueError, match="car-left-less"):  # names the valid labels
        plain.sample("bus-left-over", n=2)
    with pytest.raises(ValueError, match="not speed-conditioned"):
        plain.sample("car-left-over", n=2, initial_speed=30.0)
    for bad in (-1.0, 120.0, float("nan")):
        with pytest.raises(ValueError, match="0..70 m/s"):
            speed.sample("car-left-over", n=2, initial_speed=bad)
    with pytest.raises(ValueError, match="3 values for 2"):
        speed.sample("car-left-over", n=2, initial_speed=[20, 25, 30])
    with pytest.raises(ValueError, match="n=3 but 2 labels"):
        plain.sample(["car-left-over", "car-left-less"], n=3)
    with pytest.raises(ValueError, match="guidance"):
        plain.sample("car-left-over", guidance=-1)
    # a speed-conditioned checkpoint without a speed draws it from the class's training speeds
    assert speed.sample("car-left-over", n=3, seed=0).shape == (3, 15, 2)


def test_checkpoint_round_trip_and_errors(tiny_checkpoints, tmp_path):
    path = tiny_checkpoints["speed"]
    loaded = load_checkpoint(path)
    reloaded = load_checkpoint(path / "config.json")
    for name, tensor in loaded.model.state_dict().items():
        torch.testing.assert_close(tensor, reloaded.model.state_dict()[name])
    config = read_config(path)
    assert config["labels"] == list(LABELS) and config["kind"] == "transfusor"
    assert config["training"]["machine"]["cpu_count"] >= 1
    assert config["normalisation"]["speed_std"] > 0
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_checkpoint(tmp_path / "missing")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.json", "model.safetensors"):
        (broken / name).write_bytes((path / name).read_bytes())
    document = json.loads((broken / "config.json").read_text())
    document["format_version"] = FORMAT_VERSION + 1
    (broken / "config.json").write_text(json.dumps(document))
    with pytest.raises(ValueError, match="format version"):
        load_checkpoint(broken)
    document["format_version"] = FORMAT_VERSION
    document["hyperparameters"]["width"] = 48  # the stored weights are width 32
    (broken / "config.json").write_text(json.dumps(document))
    with pytest.raises(ValueError, match="wrong shape"):
        load_checkpoint(broken)
    document["hyperparameters"]["width"] = 32
    (broken / "config.json").write_text(json.dumps(document))
    (broken / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        load_checkpoint(broken)
    with pytest.raises(ValueError, match="unknown shipped checkpoint"):
        from transfusor_env.generation.checkpoint import shipped_path

        shipped_path("nonsense")


@pytest.mark.slow
def test_resume_continues_exactly_after_a_nan_stop(tmp_path, monkeypatch):
    increments, labels = synthetic_lane_changes(32)
    options = TrainOptions(epochs=4, batch_size=32, hyperparameters=TINY, checkpoint_every=1, ema_decay=0.9)
    straight = fit(increments, labels, tmp_path / "straight", options, progress=False)

    original = Diffusion.loss
    calls = {"n": 0}

    def nan_on_third_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            return torch.tensor(float("nan"), requires_grad=True)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Diffusion, "loss", nan_on_third_step)
    with pytest.raises(TrainingDiverged, match=r"epoch 2\)"):
        fit(increments, labels, tmp_path / "resumed", options, progress=False)
    assert read_config(tmp_path / "resumed")["training"]["epochs"] == 2  # last good one kept
    monkeypatch.setattr(Diffusion, "loss", original)
    fit(increments, labels, tmp_path / "resumed", options, resume=True, progress=False)
    a, b = load_checkpoint(straight).model, load_checkpoint(tmp_path / "resumed").model
    for name, tensor in a.state_dict().items():
        torch.testing.assert_close(tensor, b.state_dict()[name])
    log = (tmp_path / "resumed" / "loss.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in log[1:]] == ["1", "2", "3", "4"]


def test_resume_refuses_other_data(tmp_path):
    increments, labels = synthetic_lane_changes(32)
    options = TrainOptions(epochs=1, batch_size=32, hyperparameters=TINY)
    trained_on = {"path": "train.npz", "sha256": "a" * 64, "trajectories": 32}
    fit(increments, labels, tmp_path, options, data_info=trained_on, progress=False)
    longer = dataclasses.replace(options, epochs=2)
    other = {**trained_on, "path": "other.npz", "sha256": "b" * 64}
    with pytest.raises(ValueError, match=r"trained on train.npz \(sha256 a{12}...\), not on other.npz"):
        fit(increments, labels, tmp_path, longer, resume=True, data_info=other, progress=False)
    fit(increments, labels, tmp_path, longer, resume=True, data_info=trained_on, progress=False)
    assert read_config(tmp_path)["training"]["epochs"] == 2


def test_bank_draws_refill_and_reproduce(tiny_checkpoints):
    sampler = TrajectorySampler.from_checkpoint(tiny_checkpoints["speed"])
    draws = []
    for _ in range(2):
        bank = sampler.bank(np.random.default_rng(7), per_bin=3, steps=4)
        draws.append([bank.draw("car-left-normal", 25.3) for _ in range(5)])  # refills once
        assert len(bank) == 1
    np.testing.assert_array_equal(np.array(draws[0]), np.array(draws[1]))
    assert draws[0][0].shape == (15, 2)
    with pytest.raises(ValueError, match="speed-conditioned"):
        bank.draw("car-left-normal")
    plain_bank = TrajectorySampler.from_checkpoint(tiny_checkpoints["plain"]).bank(
        np.random.default_rng(0), per_bin=2, steps=4
    )
    with pytest.raises(ValueError, match="not speed-conditioned"):
        plain_bank.draw("car-left-normal", 25.0)
    assert plain_bank.draw("truck-right-less").shape == (15, 2)
    with pytest.raises(ValueError, match="numpy.random.Generator"):
        sampler.bank(7)


@pytest.mark.slow
def test_cli_train_and_sample(tmp_path):
    from transfusor_env.cli import main
    from transfusor_env.data.dataset import LaneChangeDataset

    increments, labels = synthetic_lane_changes(48)
    positions = np.cumsum(increments, axis=1)
    n = len(labels)
    dataset = LaneChangeDataset(
        positions=positions,
        vehicle_type=[LABELS[c].split("-")[0] for c in labels],
        direction=[LABELS[c].split("-")[1] for c in labels],
        speed_ratio=np.abs(increments[..., 1]).mean(1) / increments[..., 0].mean(1),
        recording_id=np.arange(n) % 4,
        vehicle_id=np.arange(n),
        cbt_frame=np.full(n, 100),
        duration=np.full(n, 6.0),
    )
    data = dataset.save(tmp_path / "train.npz")
    out = tmp_path / "model"
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--out",
                str(out),
                "--epochs",
                "1",
                "--speed-conditioned",
                "--sampler",
                "sde-dpmsolver++",
                "--spacing",
                "karras",
                "--keep-snapshots",
                "--no-progress",
            ]
        )
        == 0
    )
    config = read_config(out)
    training = config["training"]
    assert training["data"]["trajectories"] == n and training["epochs"] == 1
    expected_sampling = {"sampler": "sde-dpmsolver++", "steps": 10, "guidance": 2.0, "spacing": "karras"}
    assert config["sampling"] == expected_sampling
    assert read_config(out / "snapshots" / "epoch_0001")["training"]["epochs"] == 1
    assert (
        main(
            [
                "sample",
                "--checkpoint",
                str(out),
                "--label",
                "car-left-over",
                "--n",
                "3",
                "--speed",
                "30",
                "--steps",
                "3",
                "--sampler",
                "dpmsolver++",
                "--spacing",
                "linspace",
                "--out",
                str(tmp_path / "t.npz"),
                "--plot",
                str(tmp_path / "t.png"),
            ]
        )
        == 0
    )
    with np.load(tmp_path / "t.npz") as archive:
        assert archive["positions"].shape == (3, 15, 2)
    assert (tmp_path / "t.png").stat().st_size > 0
    assert (
        main(["sample", "--checkpoint", str(out), "--label", "car-up-over", "--out", str(tmp_path / "u.npz")])
        == 2
    )
