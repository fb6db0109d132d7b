"""Every entry point run the way users run it: a subprocess of the documented command (issue 26).

Each command runs from a temporary folder outside the checkout, so that it imports the installed
package, as a user's shell does, and not the checkout's files beside it; imported as functions,
these paths passed while ``python -m agents.stress_test --backend ray`` failed (#2). Inputs are
tiny: one cut-in cell, one episode, one recording, two samples. ``agents.train`` has its own.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from transfusor_agents.policy_io import resolve_policy

TIMEOUT = 300  # s; each command takes seconds, but the 2 cores may be shared
ONE_CELL = ["--episodes", "1", "--labels", "car-left-over", "--gaps", "10", "--relative-speeds", "-5"]
# Two ego runs (copies of the shipped policies, named as agents.train_egos names its runs) and IDM,
# in both suites: what agents.ego_report reads.
STRESS_ARGS = [
    "--policy", "runs/highway_seed0", "--policy", "runs/transfusor_seed0", "--policy", "idm",
    "--suite", "all", "--plain-episodes", "1", *ONE_CELL, "--workers", "1", "--no-progress", "--json",
]  # fmt: skip


def _run(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT)


def python_m(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``python -m MODULE ARGS`` with this interpreter, in ``cwd``."""
    return _run([sys.executable, "-m", module, *args], cwd)


def transfusor(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """The ``transfusor`` console command the package installs beside this interpreter."""
    script = Path(sys.executable).with_name("transfusor")
    assert script.is_file(), f"the transfusor console script is not installed beside {sys.executable}"
    return _run([str(script), *args], cwd)


def assert_ok(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0, (
        f"exit {result.returncode}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}"
    )


def assert_refused(result: subprocess.CompletedProcess, prog: str, message: str) -> None:
    """Exit 2 with a one-line error that says what is wrong, and no traceback."""
    assert result.returncode == 2, f"exit {result.returncode}\n{result.stderr[-4000:]}"
    assert "Traceback" not in result.stderr
    assert f"{prog}: error: " in result.stderr and message in result.stderr, result.stderr


def without_timing(document: dict) -> dict:
    return {key: value for key, value in document.items() if key != "timing"}


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """A folder outside the checkout holding two ego runs."""
    work = tmp_path_factory.mktemp("entry_points")
    for setup in ("highway", "transfusor"):
        shutil.copytree(resolve_policy(f"ego_{setup}"), work / "runs" / f"{setup}_seed0")
    return work


@pytest.fixture(scope="module")
def local_stress_test(work) -> dict:
    result = python_m("transfusor_agents.stress_test", *STRESS_ARGS, "--out", "stress_local", cwd=work)
    assert_ok(result)
    return json.loads(result.stdout)


# --- python -m agents.stress_test ----------------------------------------------------------------


@pytest.mark.slow
def test_stress_test_writes_its_documented_outputs(work, local_stress_test):
    out = work / "stress_local"
    assert list(local_stress_test["policies"]) == ["highway_seed0", "transfusor_seed0", "idm"]
    assert json.loads((out / "stress_test.json").read_text()) == local_stress_test
    for path in ("comparison.md", "min_ttc.png", "idm/stress_test.md", "highway_seed0/crash_heat_map.png"):
        assert (out / path).is_file(), path
    for document in local_stress_test["policies"].values():
        (cell,) = document["cells"]
        assert cell["episodes"] == 1 and document["plain"]["episodes"] == 1


@pytest.mark.slow
def test_stress_test_with_ray_gives_the_local_backends_document(work, local_stress_test):
    # CI sets TRANSFUSOR_REQUIRE_RAY=1: there a missing extra fails instead of skipping.
    if os.environ.get("TRANSFUSOR_REQUIRE_RAY") != "1":
        pytest.importorskip("ray", reason="the ray extra is not installed")
    # The documented command, on one worker (a local Ray with one CPU).
    result = python_m(
        "transfusor_agents.stress_test", *STRESS_ARGS, "--backend", "ray", "--out", "stress_ray", cwd=work
    )
    assert_ok(result)
    document = json.loads(result.stdout)
    assert without_timing(document) == without_timing(local_stress_test)
    assert json.loads((work / "stress_ray" / "stress_test.json").read_text()) == document


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, message",
    [
        # Two of them; tests/agents/test_hardening_stress_test.py has the rest, in-process.
        (["--workers", "-1"], "workers (--workers) must be an int in 1.."),
        (["--out", "runs/highway_seed0/policy.json"], "is a file, not a folder"),
    ],
)
def test_stress_test_bad_argument_exits_2(work, args, message):
    result = python_m(
        "transfusor_agents.stress_test", "--policy", "idm", *ONE_CELL, "--no-progress", *args, cwd=work
    )
    assert_refused(result, "agents.stress_test", message)


# --- python -m agents.ego_report -----------------------------------------------------------------


@pytest.mark.slow
def test_ego_report_reads_the_runs_and_the_stress_test(work, local_stress_test):
    args = ["--runs", "runs", "--stress-test", "stress_local/stress_test.json", "--out", "report"]
    result = python_m("transfusor_agents.ego_report", *args, cwd=work)
    assert_ok(result)
    assert "## training" in result.stdout and "## targets" in result.stdout
    assert "highway_seed0" in result.stdout and (work / "report" / "ego_learning_curves.png").is_file()
    result = python_m("transfusor_agents.ego_report", *args, "--json", cwd=work)
    assert_ok(result)
    targets = json.loads(result.stdout)
    assert targets and all(set(target) == {"target", "value", "met"} for target in targets)


@pytest.mark.slow
def test_ego_report_bad_argument_exits_2(work):
    result = python_m("transfusor_agents.ego_report", "--runs", "runs", "--stress-test", "runs", cwd=work)
    assert_refused(result, "agents.ego_report", "--stress-test runs: cannot read it as JSON")
    result = python_m("transfusor_agents.ego_report", "--runs", "runs", "--bin", "0", cwd=work)
    assert_refused(result, "agents.ego_report", "argument --bin: must be an int in 1..")


# --- the transfusor console command --------------------------------------------------------------


@pytest.mark.slow
def test_transfusor_synth_extract_stats(tmp_path):
    assert_ok(transfusor("synth", "--out", "rec", "--recordings", "1", cwd=tmp_path))
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == [
        "01_recordingMeta.csv", "01_tracks.csv", "01_tracksMeta.csv"
    ]  # fmt: skip
    result = transfusor("extract", "--highd", "rec", "--out", "lc.npz", "--json", cwd=tmp_path)
    assert_ok(result)
    summary = json.loads(result.stdout)
    assert summary["recordings"] == 1 and summary["lane_changes"] > 0 and (tmp_path / "lc.npz").is_file()
    result = transfusor("stats", "lc.npz", "--json", cwd=tmp_path)
    assert_ok(result)
    rows = json.loads(result.stdout)["rows"]
    assert sum(row["count"] for row in rows) == summary["lane_changes"]


@pytest.mark.slow
def test_transfusor_sample_with_the_shipped_checkpoint(tmp_path):
    args = ["--label", "car-left-normal", "--n", "2", "--sampler", "ddim", "--steps", "5", "--out", "s.npz"]
    assert_ok(transfusor("sample", *args, cwd=tmp_path))
    with np.load(tmp_path / "s.npz") as samples:
        positions = samples["positions"]
    assert positions.shape == (2, 15, 2) and np.isfinite(positions).all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, message",
    [
        (["synth", "--out", "rec", "--recordings", "0"], "(--recordings) must be an integer in 1..600"),
        (["extract", "--highd", "missing", "--out", "lc.npz"], "missing is not a highD recording"),
        (["stats", "missing.npz"], "missing.npz does not exist"),
        (["sample", "--label", "car-left-wild", "--n", "2", "--out", "s.npz"], "bad label 'car-left-wild'"),
    ],
)
def test_transfusor_bad_argument_exits_2(tmp_path, args, message):
    assert_refused(transfusor(*args, cwd=tmp_path), f"transfusor {args[0]}", message)


# --- the agents' jobs as transfusor commands ----------------------------------------------------

CHECKOUT = Path(__file__).resolve().parents[1]


def _agent_commands() -> list[tuple[str, str]]:
    from transfusor_env.cli import AGENT_COMMANDS

    return [(command, module) for command, (module, _) in AGENT_COMMANDS.items()]


@pytest.mark.slow
@pytest.mark.parametrize("command, module", _agent_commands())
def test_transfusor_agent_command_prints_its_modules_help(tmp_path, command, module):
    console = transfusor(command, "--help", cwd=tmp_path)
    assert_ok(console)
    module_help = python_m(module, "--help", cwd=tmp_path)
    assert_ok(module_help)
    assert console.stdout == module_help.stdout and "--" in console.stdout


def test_transfusor_lists_the_agent_commands(tmp_path):
    from transfusor_env.cli import AGENT_COMMANDS

    result = transfusor("--help", cwd=tmp_path)
    assert_ok(result)
    assert all(command in result.stdout for command in AGENT_COMMANDS)


@pytest.mark.slow
def test_transfusor_stress_test_gives_python_m_agents_stress_tests_document(tmp_path):
    args = ["--policy", "idm", *ONE_CELL, "--workers", "1", "--no-progress", "--json"]
    console = transfusor("stress-test", *args, "--out", str(tmp_path / "console"), cwd=tmp_path)
    assert_ok(console)
    # From the repository root, as the README runs it: the checkout's agents/ delegates to the package.
    checkout = python_m("agents.stress_test", *args, "--out", str(tmp_path / "checkout"), cwd=CHECKOUT)
    assert_ok(checkout)
    document = json.loads(console.stdout)
    assert without_timing(document) == without_timing(json.loads(checkout.stdout))
    assert document["policies"]["idm"]["cells"][0]["episodes"] == 1


@pytest.mark.slow
def test_python_m_agents_stress_test_help_from_the_checkout():
    result = python_m("agents.stress_test", "--help", cwd=CHECKOUT)
    assert_ok(result)
    assert result.stdout.startswith("usage: python -m agents.stress_test")


@pytest.mark.slow
def test_transfusor_stress_test_bad_argument_exits_2(tmp_path):
    result = transfusor("stress-test", "--policy", "idm", "--workers", "-1", cwd=tmp_path)
    assert_refused(result, "agents.stress_test", "workers (--workers) must be an int in 1..")
