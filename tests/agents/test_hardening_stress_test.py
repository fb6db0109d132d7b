"""The stress test under careless and hostile input (issue 26: #3, #4, #5, #14, #24).

Most tests replace the episode pool with one that answers at once (no environment is built), so
that what is checked is the stress test's own bookkeeping: names, folders, bounds, the lock. A
pool that must not be reached fails the test when an argument should have been refused first.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import pytest

import transfusor_agents.stress_test as stress_module
from transfusor_agents.policy_io import resolve_policy
from transfusor_agents.stress_test import main, policy_names, stress_test
from transfusor_env.files import run_folder_lock
from transfusor_env.limits import MAX_STRESS_TEST_EPISODES, MAX_STRESS_TEST_GRID_VALUES

ONE_CELL = ["--labels", "car-left-over", "--gaps", "10", "--relative-speeds", "-5"]
ONE_CELL_KW = {"labels": ["car-left-over"], "gaps": [10.0], "relative_speeds": [-5.0]}


class InstantPool:
    """Stands in for the episode pool: every task's outcome at once, its chunks' sizes recorded."""

    chunks: list[int] = []

    def __init__(self, *args) -> None:
        InstantPool.chunks = []

    def __enter__(self) -> InstantPool:
        return self

    def __exit__(self, *exc_info) -> None:
        pass

    def imap(self, function, items):
        items = list(items)
        InstantPool.chunks.append(len(items))
        for index, task in items:
            outcome = {"crashed": task.episode % 2 == 0, "distance_km": 0.5, "mean_speed": 20.0, "cpu_s": 0.0}
            if task.suite == "cut-in":
                crashed = task.episode % 2 == 0
                outcome.update(min_ttc=2.0, min_gap=3.0, peak_deceleration=1.0, time_ttc_below_1_5=0.0,
                               collided_with_cutter=crashed, collided_with_other=False)  # fmt: skip
            yield index, {**asdict(task), **outcome}


def _no_pool(*args):
    raise AssertionError("an episode pool was started for input that should have been refused first")


@pytest.fixture
def instant(monkeypatch):
    monkeypatch.setattr(stress_module, "_pool", InstantPool)


@pytest.fixture
def refused_first(monkeypatch):
    monkeypatch.setattr(stress_module, "_pool", _no_pool)


def _policy_copy(folder: Path) -> Path:
    shutil.copytree(resolve_policy("ego_highway"), folder)
    return folder


# --- #3: one name per policy -------------------------------------------------------------------


def test_two_policy_folders_with_one_name_are_both_kept(tmp_path, instant):
    a, b = _policy_copy(tmp_path / "a" / "ego"), _policy_copy(tmp_path / "b" / "ego")
    out = tmp_path / "out"
    document = stress_test([a, b], suite="plain", episodes=3, out=out, workers=1, progress=False)
    assert list(document["policies"]) == ["a/ego", "b/ego"]
    assert all(d["plain"]["episodes"] == 3 for d in document["policies"].values())
    assert (out / "a" / "ego" / "stress_test.json").is_file() and (
        out / "b" / "ego" / "stress_test.md"
    ).is_file()


def test_a_folder_named_like_a_reference_driver_keeps_both(tmp_path):
    folder = _policy_copy(tmp_path / "runs" / "idm")
    assert policy_names(["idm", folder]) == {"idm": "idm", "runs/idm": str(folder)}


def test_policy_dot_is_named_after_the_working_folder(tmp_path, monkeypatch):
    folder = _policy_copy(tmp_path / "ego_run")
    monkeypatch.chdir(folder)
    assert policy_names(["."]) == {"ego_run": str(folder)}


def test_a_policy_given_twice_is_refused(tmp_path, monkeypatch, capsys, refused_first):
    folder = _policy_copy(tmp_path / "ego_run")
    monkeypatch.chdir(tmp_path)
    assert main(["--policy", "ego_run", "--policy", "./ego_run", *ONE_CELL, "--out", "o"]) == 2
    assert (
        f"names one policy twice: ./ego_run (ego_run and ./ego_run are both {folder})"
        in capsys.readouterr().err
    )
    with pytest.raises(ValueError, match=r"policies \(--policy\) names one policy twice: idm; give each"):
        policy_names(["idm", "idm"])
    assert folder.is_dir()


# --- #4: --out checked before any episode ------------------------------------------------------


def test_out_an_existing_file_is_refused_before_any_episode(tmp_path, capsys, refused_first):
    existing = tmp_path / "f"
    existing.write_text("x")
    assert (
        main(["--policy", "idm", *ONE_CELL, "--episodes", "1", "--workers", "1", "--out", str(existing)]) == 2
    )
    err = capsys.readouterr().err
    assert f"--out {existing}: {existing} is a file, not a folder" in err and "Traceback" not in err
    assert main(["--policy", "idm", *ONE_CELL, "--out", str(existing / "sub")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert existing.read_text() == "x"


def test_out_the_root_folder_is_refused(capsys, refused_first):
    assert main(["--policy", "idm", *ONE_CELL, "--out", "/"]) == 2
    assert "--out / is the root folder; give a folder inside it" in capsys.readouterr().err


def test_out_that_cannot_be_written_is_refused_before_any_episode(
    tmp_path, capsys, monkeypatch, refused_first
):
    # A read-only folder does not stop root, so the probe's failure is simulated.
    def denied(path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(stress_module, "temporary_path", denied)
    assert main(["--policy", "idm", *ONE_CELL, "--out", str(tmp_path / "o")]) == 2
    assert (
        f"--out {tmp_path / 'o'}: cannot write in {tmp_path / 'o'} (Permission denied)"
        in capsys.readouterr().err
    )


def test_a_file_where_a_policy_folder_goes_is_refused_first(tmp_path, capsys, refused_first):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "idm").write_text("mine")
    assert main(["--policy", "idm", *ONE_CELL, "--out", str(tmp_path / "o")]) == 2
    assert "block the results" in capsys.readouterr().err


def test_a_failed_write_is_an_error_naming_the_folder(tmp_path, capsys, monkeypatch, instant):
    def full_disk(*args):
        raise OSError(28, "No space left on device", str(tmp_path / "o" / ".stress_test-1234.tmp.json"))

    monkeypatch.setattr(stress_module, "_write_outputs", full_disk)
    assert (
        main(["--policy", "idm", *ONE_CELL, "--workers", "1", "--no-progress", "--out", str(tmp_path / "o")])
        == 2
    )
    err = capsys.readouterr().err
    assert f"writing the results into {tmp_path / 'o'} failed: No space left on device" in err
    assert "Traceback" not in err


def test_a_previous_run_holding_a_policy_is_not_moved_from_under_it(tmp_path, capsys, refused_first):
    out = tmp_path / "o"
    (out / "stress_test.json").parent.mkdir()
    (out / "stress_test.json").write_text("{}")
    policy = _policy_copy(out / "ego")
    assert main(["--policy", str(policy), *ONE_CELL, "--out", str(out)]) == 2
    assert f"and the policy folder(s) {policy}; choose another --out" in capsys.readouterr().err


# --- #5: bounded counts, lazy tasks ------------------------------------------------------------


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--episodes", str(MAX_STRESS_TEST_EPISODES + 1), "episodes (--episodes) must be an int in 1.."),
        ("--plain-episodes", "0", "plain_episodes (--plain-episodes) must be an int in 1.."),
        ("--workers", "-1", "workers (--workers) must be an int in 1.."),
        ("--workers", "0", "workers (--workers) must be an int in 1.."),
        ("--workers", "100000", "workers (--workers) must be an int in 1.."),
        ("--seed", "-1", "seed (--seed) must be an int in 0.."),
        ("--gaps", "500", "gaps (--gaps) [500.0] is out of range"),
        ("--relative-speeds", "-35", "relative_speeds (--relative-speeds) [-35.0] is out of range"),
    ],
)
def test_counts_and_ranges_are_bounded_and_name_their_option(
    option, value, message, tmp_path, capsys, refused_first
):
    argv = ["--policy", "idm", *ONE_CELL, "--suite", "all", "--out", str(tmp_path / "o"), option, value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_grid_sizes_labels_and_the_total_are_bounded(tmp_path, refused_first):
    many = [float(v) for v in range(MAX_STRESS_TEST_GRID_VALUES + 1)]
    with pytest.raises(ValueError, match=r"gaps \(--gaps\) takes at most"):
        stress_test(["idm"], out=None, gaps=many)
    with pytest.raises(ValueError, match=r"labels \(--labels\) repeats \['car-left-over'\]"):
        stress_test(["idm"], out=None, labels=["car-left-over", "car-left-over"])
    grid = {"gaps": [float(v) for v in range(40)], "relative_speeds": [-0.5 * v for v in range(40)]}
    with pytest.raises(ValueError, match="the stress test would run 249600 episodes"):
        stress_test(["idm", "constant"], episodes=6, out=None, **grid)  # 2 x 13 x 40 x 40 x 6


def test_the_task_list_is_handed_to_the_pool_in_chunks(tmp_path, instant):
    document = stress_test(
        ["idm"], suite="cut-in", episodes=1000, out=None, workers=1, progress=False, **ONE_CELL_KW
    )
    (cell,) = document["policies"]["idm"]["cells"]
    assert cell["episodes"] == 1000 and cell["crashes"] == 500
    assert (
        sum(InstantPool.chunks) == 1000
        and max(InstantPool.chunks) <= stress_module.TASKS_PER_WORKER_PER_CHUNK
    )


# --- #14: one stress test per --out ------------------------------------------------------------


def test_a_second_stress_test_on_a_busy_out_is_refused(tmp_path, capsys, refused_first):
    out = tmp_path / "o"
    with run_folder_lock(out):
        assert main(["--policy", "idm", *ONE_CELL, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is being written by another process" in err and "Traceback" not in err


@pytest.mark.slow
def test_stress_tests_sharing_out_leave_only_listed_sub_folders(tmp_path, capsys, instant):
    out = tmp_path / "o"
    for policy in ("idm", "constant"):
        assert (
            main(["--policy", policy, *ONE_CELL, "--workers", "1", "--no-progress", "--out", str(out)]) == 0
        )
    listed = set(json.loads((out / "stress_test.json").read_text())["policies"])
    folders = {p.name for p in out.iterdir() if p.is_dir()}
    assert listed == folders == {"constant"}
    # The first run was moved aside whole, not deleted.
    previous = tmp_path / "o.replaced-1"
    assert set(json.loads((previous / "stress_test.json").read_text())["policies"]) == {"idm"}
    assert (previous / "idm" / "stress_test.json").is_file()
    assert f"the previous stress test in {out} is now {previous}" in capsys.readouterr().err
