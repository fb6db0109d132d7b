"""``transfusor train`` killed at random moments: every file it left is readable and ``--resume``
completes the run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kill_runs import BIN, csv_rows, delays, run, run_killed, timed

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lane_changes(tmp_path_factory) -> Path:
    """``transfusor synth --recordings 1`` then ``transfusor extract``: about 126 lane changes."""
    folder = tmp_path_factory.mktemp("data")
    for argv in (
        ["synth", "--out", "REC", "--recordings", "1"],
        ["extract", "--highd", "REC", "--out", "lc.npz"],
    ):
        done = run([str(BIN / "transfusor"), *argv], folder)
        assert done.returncode == 0, done.stderr
    return folder / "lc.npz"


def check_transfusor_run_readable(out: Path) -> int:
    """The checkpoint a killed ``transfusor train`` left loads and agrees with its state; its epoch."""
    from transfusor_env.generation.checkpoint_files import load_numpy_checkpoint
    from transfusor_env.generation.sampler import TrajectorySampler

    config = json.loads((out / "config.json").read_text())
    state = json.loads((out / "training_state.json").read_text())
    # config.json and training_state.json (and model.safetensors) are renamed into place one after
    # the other: a kill between two renames must not leave a group of two epochs.
    mixed = f"config.json is epoch {config['training']['epochs']}, training_state.json epoch {state['epoch']}"
    try:
        checkpoint = load_numpy_checkpoint(out)
    except ValueError as error:
        raise AssertionError(f"the checkpoint a kill left does not load ({mixed}): {error}") from None
    assert state["epoch"] == config["training"]["epochs"], (
        f"the checkpoint and its training state disagree: {mixed}"
    )
    positions = TrajectorySampler(checkpoint).sample("car-left-normal", n=2, seed=0, steps=2)
    assert np.isfinite(positions).all()
    rows = csv_rows(out / "loss.csv")
    epochs = [int(row[0]) for row in rows[1:]]
    assert epochs == list(range(1, len(epochs) + 1)), f"loss.csv epochs {epochs}"
    assert len(epochs) >= state["epoch"], "loss.csv lacks epochs the checkpoint has"
    return int(state["epoch"])


def test_transfusor_train_killed_anywhere_stays_readable_and_resumes(lane_changes, tmp_path):
    from tiny_models import TINY

    from transfusor_env.generation.train import TrainOptions, train

    out = tmp_path / "TR"
    # A tiny model (as the tests train them), one epoch; `transfusor train --resume` keeps its options
    # (a checkpoint every epoch: most kills fall between a checkpoint's files or inside one).
    options = TrainOptions(epochs=1, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
    train(lane_changes, out, options, progress=False, command="test")
    command = [
        str(BIN / "transfusor"),
        "train",
        "--data",
        str(lane_changes),
        "--out",
        str(out),
        "--resume",
        "--no-progress",
        "--epochs",
    ]
    whole = timed([*command, "40"], tmp_path)
    epochs = [check_transfusor_run_readable(out)]
    assert epochs == [40]
    for delay in delays(2, whole):
        run_killed([*command, "80"], tmp_path, delay)
        epochs.append(check_transfusor_run_readable(out))
    assert epochs == sorted(epochs), f"a kill lost epochs already checkpointed: {epochs}"
    finished = run([*command, "80"], tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert check_transfusor_run_readable(out) == 80
