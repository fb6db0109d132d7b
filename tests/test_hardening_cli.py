"""The command line answers bad input with one line and exit 2; figures and samples are written
atomically."""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest
from highd_builders import write_tiny_recording

from transfusor_env.cli import main
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.evaluation import figures

matplotlib.use("Agg")


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data")
    write_tiny_recording(folder)
    return extract_lane_changes(folder).save(folder / "lane_changes.npz")


def one_line_error(capsys, *fragments: str) -> str:
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err
    return err


def rewritten(source, target, **changes):
    """A copy of a dataset npz with some arrays replaced."""
    with np.load(source) as archive:
        arrays = {name: archive[name] for name in archive.files}
    np.savez_compressed(target, **{**arrays, **changes})
    return target


def test_truncated_npz(dataset_file, tmp_path, capsys):
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(dataset_file.read_bytes()[:500])
    assert main(["stats", str(truncated)]) == 2
    one_line_error(capsys, "truncated.npz is not a (complete) lane-change dataset")


def test_foreign_npz_and_invalid_json_inside(dataset_file, tmp_path, capsys):
    meta = json.loads(str(np.load(dataset_file)["meta"]))
    del meta["window"]
    foreign = rewritten(dataset_file, tmp_path / "foreign.npz", meta=np.array(json.dumps(meta)))
    assert main(["stats", str(foreign)]) == 2
    one_line_error(capsys, "foreign.npz: its meta array lacks window")
    broken = rewritten(dataset_file, tmp_path / "broken.npz", meta=np.array("{not json"))
    assert main(["stats", str(broken)]) == 2
    one_line_error(capsys, "broken.npz: its meta array is not valid JSON")


def test_folders_where_files_belong(dataset_file, tmp_path, capsys):
    assert main(["stats", str(tmp_path)]) == 2
    one_line_error(capsys, "is a folder")
    assert main(["extract", "--highd", str(dataset_file.parent), "--out", str(tmp_path)]) == 2
    one_line_error(capsys, "is a folder; give an npz file name")
    sample = ["sample", "--label", "car-left-over", "--out", str(tmp_path / "x.npz")]
    assert main([*sample, "--plot", str(tmp_path)]) == 2
    one_line_error(capsys, "--plot")


def test_permission_error_is_one_line(dataset_file, monkeypatch, capsys):
    def denied(path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(LaneChangeDataset, "load", denied)
    assert main(["stats", str(dataset_file)]) == 2
    one_line_error(capsys, "Permission denied", "lane_changes.npz")


def test_train_into_a_checkpoint_folder_refuses(dataset_file, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "loss.csv").write_text("epoch,step,loss,learning_rate,wall_time_s\n1,1,0.5,1e-3,1.0\n")
    (out / "config.json").write_text("{}")
    argv = ["train", "--data", str(dataset_file), "--out", str(out), "--epochs", "1", "--no-progress"]
    assert main(argv) == 2
    one_line_error(capsys, "already holds a training run", "--resume", "--overwrite")
    assert (out / "loss.csv").read_text().endswith("1,1,0.5,1e-3,1.0\n")


def test_interrupted_sample_keeps_the_previous_file(tmp_path, monkeypatch, capsys):
    out = tmp_path / "samples.npz"
    argv = ["sample", "--label", "car-left-over", "--n", "2", "--steps", "2", "--out", str(out)]
    assert main(argv) == 0
    before = out.read_bytes()
    real = np.savez_compressed

    def disk_full(handle, **arrays):
        handle.write(b"PK\x03\x04")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", disk_full)
    capsys.readouterr()
    assert main([*argv, "--seed", "1"]) == 1  # the CLI reports a full disk in one line, rc 1 (#17)
    one_line_error(capsys, "No space left on device", "samples.npz")
    monkeypatch.setattr(np, "savez_compressed", real)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["samples.npz"]


@pytest.mark.slow
def test_interrupted_figure_keeps_the_previous_image(dataset_file, tmp_path, monkeypatch):
    dataset = LaneChangeDataset.load(dataset_file)
    path = figures.figure4(dataset, tmp_path / "figure4.png", dpi=20)
    before = path.read_bytes()

    def disk_full(self, target, **kwargs):
        (target if hasattr(target, "write") else open(target, "wb")).write(b"\x89PNG")  # noqa: SIM115
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", disk_full)
    with pytest.raises(OSError, match="No space"):
        figures.figure4(dataset, path, dpi=20)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["figure4.png"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["synth", "--out", "R", "--recordings", "1000000000"], "--recordings"),
        (["synth", "--out", "R", "--recordings", "1", "--seed", "-1"], "--seed"),
        (["figures", "--out", "F", "--dpi", "100000"], "--dpi must be in 10..1200"),
    ],
)
def test_command_line_counts_are_bounded_and_named(argv, message, tmp_path, monkeypatch, capsys):
    """Issue 26 (probes gen_synth_recordings_1e9, d24_synth_seed_negative, gen_figures_dpi_1e5):
    a memory bomb or a message without the option became one named error, before any work."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "R").exists() and not (tmp_path / "F").exists()
