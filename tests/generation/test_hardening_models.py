"""Tampered checkpoints, shipped checkpoint names, bounded guidance and safe `transfusor train` runs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from tiny_models import TINY

import transfusor_env.generation.checkpoint as checkpoint_module
from transfusor_env.cli import main
from transfusor_env.files import FolderBusyError, run_folder_lock
from transfusor_env.generation.checkpoint import (
    Normalisation,
    build_model,
    check_guidance,
    load_checkpoint,
    resolve,
    save_checkpoint,
    shipped_path,
)
from transfusor_env.generation.diffusion import DiffusionConfig
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.generation.train import TrainOptions, fit
from transfusor_env.labels import LABELS


def lane_changes(n: int = 48, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    increments = np.stack([rng.uniform(10, 13, (n, 15)), rng.normal(0, 0.1, (n, 15))], axis=-1)
    return increments.astype(np.float32), rng.integers(0, len(LABELS), n)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    increments, labels = lane_changes()
    folder = tmp_path_factory.mktemp("checkpoint") / "tiny"
    model = build_model("transfusor", {**TINY, "speed_dim": 16})
    normalisation = Normalisation.fit(increments, labels)
    return save_checkpoint(folder, model, "transfusor", normalisation, DiffusionConfig())


def tampered(checkpoint: Path, folder: Path, config=None, weights=None) -> Path:
    """A copy of the checkpoint with its config and/or weights changed by the given functions."""
    folder.mkdir()
    document = json.loads((checkpoint / "config.json").read_text())
    state = load_file(checkpoint / "model.safetensors")
    weights_id = document.get("weights_id")
    if config:
        config(document)
    if weights:
        weights(state)
    (folder / "config.json").write_text(json.dumps(document))
    metadata = {"weights_id": weights_id} if weights_id else None  # older checkpoints have none
    save_file(state, folder / "model.safetensors", metadata=metadata)
    return folder


# Every size at its cap: about 13e9 weights (52 GB) that must be refused without being allocated.
HUGE = {"width": 4096, "feedforward": 16_384, "layers": 64, "heads": 64}


@pytest.mark.parametrize(
    "section, values, message",
    [
        ("hyperparameters", {"width": "128"}, r"hyperparameters.width must be an integer, got '128'"),
        ("hyperparameters", {"layers": [4]}, r"hyperparameters.layers must be an integer"),
        ("hyperparameters", {"layers": 100_000}, r"hyperparameters.layers must be in 0..64"),
        ("hyperparameters", HUGE, r"asks for 12,9\d\d,\d{3},\d{3} weights, more than 100,000,000"),
        ("normalisation", {"increment_std": [0.0, 1.0]}, r"increment_std and speed_std must be > 0"),
        ("normalisation", {"speed_mean": "fast"}, r"normalisation.speed_mean must be a finite number"),
        ("diffusion", {"num_steps": 10**9}, r"diffusion.num_steps must be in 2..10000"),
        ("sampling", {"guidance": 1e30}, r"sampling.guidance must be a number in 0..20"),
        ("sampling", {"steps": 500}, r"sampling.steps must be an integer in 1..99"),
        (None, {"weights_id": "other"}, r"were not saved together"),
    ],
)
def test_tampered_config_is_named_before_any_model_is_built(checkpoint, tmp_path, section, values, message):
    folder = tampered(checkpoint, tmp_path / "bad", config=lambda c: c.get(section, c).update(values))
    with pytest.raises(ValueError, match=message):
        load_checkpoint(folder)


def nan_weight(state: dict) -> None:
    state["input_layer.weight"][0, 0] = float("nan")


def integer_bias(state: dict) -> None:
    state["input_layer.bias"] = state["input_layer.bias"].to(torch.int32)


@pytest.mark.parametrize(
    "change, message",
    [
        (nan_weight, r"input_layer.weight.*NaN or infinite"),
        (integer_bias, r"input_layer.bias.*not floating point"),
    ],
)
def test_tampered_weights_are_refused(checkpoint, tmp_path, change, message):
    folder = tampered(checkpoint, tmp_path / "bad", weights=change)
    with pytest.raises(ValueError, match=message):
        load_checkpoint(folder)


def test_interrupted_checkpoint_save_keeps_the_old_pair(checkpoint, tmp_path, monkeypatch):
    folder = tmp_path / "ckpt"
    for name in ("config.json", "model.safetensors"):
        folder.mkdir(exist_ok=True)
        (folder / name).write_bytes((checkpoint / name).read_bytes())
    before = {name: (folder / name).read_bytes() for name in ("config.json", "model.safetensors")}
    original = Path.write_text

    def disk_full(self, text, *args, **kwargs):
        original(self, text[:10])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", disk_full)  # the config fails after the weights were written
    model = build_model("transfusor", {**TINY, "speed_dim": 16})
    normalisation = load_checkpoint(checkpoint).normalisation
    with pytest.raises(OSError, match="No space"):
        save_checkpoint(folder, model, "transfusor", normalisation, DiffusionConfig())
    assert {name: (folder / name).read_bytes() for name in before} == before
    assert sorted(p.name for p in folder.iterdir()) == sorted(before)


def test_guidance_is_bounded(checkpoint, tmp_path, capsys):
    out = tmp_path / "samples.npz"
    argv = ["sample", "--checkpoint", str(checkpoint), "--label", "car-left-over", "--n", "2", "--steps", "2"]
    assert main([*argv, "--guidance", "1e30", "--out", str(out)]) == 2
    assert "--guidance must be a number in 0..20" in capsys.readouterr().err and not out.exists()
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--guidance-weights", "1", "1e30"]) == 2
    assert "--guidance-weights must be a number in 0..20" in capsys.readouterr().err
    with pytest.raises(ValueError, match="guidance must be a number in 0..20"):
        check_guidance(float("inf"))
    sampler = TrajectorySampler.from_checkpoint(checkpoint)
    with pytest.raises(ValueError, match="guidance must be a number in 0..20"):
        sampler.sample("car-left-over", n=1, steps=2, guidance=1e30)


def test_shipped_name_is_not_shadowed_by_a_local_folder(checkpoint, tmp_path, monkeypatch):
    local = tmp_path / "transfusor"
    local.mkdir()
    for name in ("config.json", "model.safetensors"):
        (local / name).write_bytes((checkpoint / name).read_bytes())
    monkeypatch.chdir(tmp_path)
    with pytest.warns(UserWarning, match=r"shipped checkpoint.*write ./transfusor"):
        assert resolve("transfusor") == shipped_path("transfusor")
    assert resolve("./transfusor") == local
    assert load_checkpoint("./transfusor").model.config.width == TINY["width"]


@pytest.mark.slow
def test_train_refuses_a_folder_with_a_checkpoint_and_resume_keeps_log_and_checkpoint_in_step(
    tmp_path, monkeypatch
):
    increments, labels = lane_changes(32)
    options = TrainOptions(epochs=2, batch_size=32, hyperparameters=TINY, checkpoint_every=1)
    out = fit(increments, labels, tmp_path / "run", options, progress=False)
    log = (out / "loss.csv").read_text()
    with pytest.raises(ValueError, match="already holds a training run.*--resume.*--overwrite"):
        fit(increments, labels, out, options, progress=False)
    assert (out / "loss.csv").read_text() == log

    original = checkpoint_module.save_file

    def disk_full_at_epoch_4(tensors, filename, metadata=None):
        if epochs_logged(out) == 4:  # the row of epoch 4 is logged just before its checkpoint
            Path(filename).write_bytes(b"\x00" * 10)
            raise OSError(28, "No space left on device")
        return original(tensors, filename, metadata=metadata)

    monkeypatch.setattr(checkpoint_module, "save_file", disk_full_at_epoch_4)
    longer = dataclasses.replace(options, epochs=5)
    with pytest.raises(OSError, match="No space"):
        fit(increments, labels, out, longer, resume=True, progress=False)
    monkeypatch.undo()
    assert epochs_logged(out) == 3 == checkpoint_epochs(out)
    fit(increments, labels, out, longer, resume=True, progress=False)
    assert epochs_logged(out) == 5 == checkpoint_epochs(out)
    rows = (out / "loss.csv").read_text().splitlines()[1:]
    assert [row.split(",")[0] for row in rows] == ["1", "2", "3", "4", "5"]
    fit(increments, labels, out, options, overwrite=True, progress=False)
    assert epochs_logged(out) == 2 == checkpoint_epochs(out)


def epochs_logged(out: Path) -> int:
    return len((out / "loss.csv").read_text().splitlines()) - 1


def checkpoint_epochs(out: Path) -> int:
    return json.loads((out / "config.json").read_text())["training"]["epochs"]


@pytest.mark.slow
def test_overwrite_validates_the_new_run_before_moving_the_old_one_aside(tmp_path, capsys):
    """Issue 26 item 3: `transfusor train --overwrite` with a bad option (here a model too deep)
    leaves the old run whole; a valid one moves it aside in one rename, still readable."""
    increments, labels = lane_changes(32)
    options = TrainOptions(epochs=2, batch_size=32, hyperparameters=TINY, checkpoint_every=1)
    out = fit(increments, labels, tmp_path / "run", options, progress=False)
    before = {path.name: path.read_bytes() for path in out.iterdir() if path.is_file()}
    bad = dataclasses.replace(options, hyperparameters={**TINY, "layers": 10_000})
    with pytest.raises(ValueError, match="layers"):
        fit(increments, labels, out, bad, overwrite=True, progress=False)
    assert {path.name: path.read_bytes() for path in out.iterdir() if path.is_file()} == before

    fit(increments, labels, out, dataclasses.replace(options, epochs=1), overwrite=True, progress=False)
    aside = tmp_path / "run.replaced-1"
    assert {path.name: path.read_bytes() for path in aside.iterdir() if path.is_file()} == before
    assert epochs_logged(out) == 1 == checkpoint_epochs(out)
    assert str(aside) in capsys.readouterr().err


def test_a_run_folder_has_one_writer(tmp_path, capsys):
    """Issue 26 item 8: a second `transfusor train` into a folder being written is refused at once."""
    increments, labels = lane_changes(32)
    options = TrainOptions(epochs=1, batch_size=32, hyperparameters=TINY)
    out = tmp_path / "run"
    with run_folder_lock(out), pytest.raises(FolderBusyError, match="another process"):
        fit(increments, labels, out, options, progress=False)
    assert not out.exists()


def test_a_negative_mean_speed_is_refused(checkpoint, tmp_path):
    """Issue 26 #8 (probe d08_speed_mean_negative): the initial speed is a magnitude."""

    def negative_speed(document):
        document["normalisation"]["speed_mean"] = -30.0

    with pytest.raises(ValueError, match="speed_mean must lie in 0"):
        TrajectorySampler.from_checkpoint(tampered(checkpoint, tmp_path / "c", config=negative_speed))


def test_initial_speed_that_is_no_number_is_named(checkpoint):
    """Issue 26 #24 (probe gen_speed_string)."""
    with pytest.raises(ValueError, match="initial_speed must be a number"):
        TrajectorySampler.from_checkpoint(checkpoint).sample("car-left-normal", n=2, initial_speed="fast")


@pytest.mark.parametrize("lr", [float("inf"), float("nan"), 10.0, 0.0])
def test_learning_rate_is_refused_before_training(lr):
    """Issue 26 (probe gen_train_lr_inf): --lr inf used to train an epoch, then stop diverged."""
    with pytest.raises(ValueError, match=r"learning_rate \(--lr\) must be in"):
        TrainOptions(epochs=1, learning_rate=lr)
