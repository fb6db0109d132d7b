"""Property-based fuzzing of ``transfusor train --resume`` on tampered resume states: exit 2
naming the file, or a checkpoint the sampler accepts."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from fuzzing import SMALL, apply_tampering, tampered_state
from hypothesis import event, given, settings
from hypothesis import strategies as st

from transfusor_env.data.extract import extract_lane_changes

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """(dataset npz, TR): a tiny Transfusor trained 2 epochs on `transfusor synth --recordings 1` data."""
    from dataclasses import replace

    from tiny_models import TINY

    from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus
    from transfusor_env.generation.train import TrainOptions, train

    folder = tmp_path_factory.mktemp("tiny_train")
    write_corpus(folder / "REC", replace(DEFAULT_SETTINGS, recordings=1), seed=0)
    data = extract_lane_changes(folder / "REC").save(folder / "lc.npz")
    options = TrainOptions(epochs=2, checkpoint_every=1, batch_size=64, hyperparameters=dict(TINY))
    out = train(data, folder / "TR", options, progress=False, command="test")
    return Path(data), Path(out)


TRAIN_STATE_KEYS = ["epoch", "global_step", "wall_time_s", "param_groups", "options", "normalisation"]


@settings(SMALL, max_examples=15)
@given(change=tampered_state(TRAIN_STATE_KEYS), seed=st.integers(0, 2))
def test_transfusor_train_resume_states_give_a_named_error_or_resume(
    tiny_run, change, seed, tmp_path_factory, capsys
):
    """``transfusor train --resume`` on a tampered state: exit 2 naming the file, or a loadable checkpoint."""
    from transfusor_env.cli import main
    from transfusor_env.generation.checkpoint_files import load_numpy_checkpoint

    data, trained = tiny_run
    run = tmp_path_factory.mktemp("resume") / "TR"
    shutil.copytree(trained, run)
    files = [run / "training_state.safetensors", run / "training_state.json"]
    apply_tampering(*change, run / "training_state.json", files, seed)
    before = (run / "model.safetensors").read_bytes()
    capsys.readouterr()
    rc = main(["train", "--data", str(data), "--out", str(run), "--resume", "--epochs", "3", "--no-progress"])
    captured = capsys.readouterr()
    if rc == 2:
        event(f"{change[0]}: named error")
        assert "Traceback" not in captured.err
        assert "training_state" in captured.err or str(run) in captured.err, captured.err
        assert (run / "model.safetensors").read_bytes() == before, "a refused resume rewrote the checkpoint"
        return
    event(f"{change[0]}: resumed")
    assert rc == 0, (change, rc, captured.err)
    load_numpy_checkpoint(run)  # what was written is a checkpoint the sampler accepts
