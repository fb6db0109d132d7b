"""transfusor_env.files: file groups that a kill between two renames cannot tear."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from transfusor_env import files
from transfusor_env.files import complete_replacements, read_json, replace_together


def write_group(folder: Path, epoch: int) -> None:
    replace_together({
        folder / "model.bin": lambda path: path.write_text(f"weights {epoch}"),
        folder / "config.json": lambda path: path.write_text(json.dumps({"epoch": epoch})),
    })  # fmt: skip


def killed_after_first_rename(monkeypatch) -> None:
    """os.replace raises after its first call: the process dies between the group's renames."""
    calls = []
    real = os.replace

    def replace(source, destination):
        if Path(destination).name in ("model.bin", "config.json"):
            if calls:
                raise KeyboardInterrupt  # stands for SIGKILL: nothing after this runs
            calls.append(destination)
        real(source, destination)

    monkeypatch.setattr(files.os, "replace", replace)


def test_a_group_cut_between_its_renames_is_completed_by_the_next_reader(tmp_path, monkeypatch):
    write_group(tmp_path, 1)
    with monkeypatch.context() as patch:
        killed_after_first_rename(patch)
        with pytest.raises(KeyboardInterrupt):
            write_group(tmp_path, 2)
    # Torn on disk: new weights, old config; the journal says how to finish.
    assert (tmp_path / "model.bin").read_text() == "weights 2"
    assert json.loads((tmp_path / "config.json").read_text()) == {"epoch": 1}
    assert read_json(tmp_path / "config.json") == {"epoch": 2}
    assert (tmp_path / "model.bin").read_text() == "weights 2"
    assert sorted(path.name for path in tmp_path.iterdir()) == ["config.json", "model.bin"]


def test_a_whole_group_leaves_no_journal_and_other_folders_are_untouched(tmp_path):
    write_group(tmp_path, 1)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["config.json", "model.bin"]
    complete_replacements(tmp_path / "missing")  # nothing to do, nothing created
    assert not (tmp_path / "missing").exists()
    with pytest.raises(ValueError, match="share a folder"):
        replace_together({tmp_path / "a": lambda p: p.write_text(""), tmp_path / "b" / "c": lambda p: None})


@pytest.mark.parametrize(
    "journal",
    [
        [["../../etc/passwd", "config.json"]],
        [[".x.tmp", "../config.json"]],
        {"a": 1},
        [["plain", "config.json"]],
    ],
)
def test_a_tampered_journal_moves_nothing(tmp_path, journal):
    write_group(tmp_path, 1)
    (tmp_path / f".config.json{files.JOURNAL_SUFFIX}").write_text(json.dumps(journal))
    with pytest.raises(ValueError, match="not a replacement journal"):
        read_json(tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text()) == {"epoch": 1}
