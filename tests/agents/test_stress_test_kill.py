"""``python -m agents.stress_test`` killed at random moments keeps the previous results readable,
and a rerun completes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from kill_runs import delays, run, run_killed, timed

pytestmark = pytest.mark.slow

STRESS = [
    sys.executable,
    "-m",
    "transfusor_agents.stress_test",
    "--policy",
    "idm",
    "--labels",
    "car-left-normal",
    "--gaps",
    "20",
    "--relative-speeds",
    "-5",
    "--workers",
    "1",
    "--no-progress",
]


def readable_stress_tests(out: Path) -> list[dict]:
    """Every stress test document in ``out`` and in the copies moved aside beside it; each must parse."""
    documents = []
    for folder in [out, *sorted(out.parent.glob(f"{out.name}.replaced-*"))]:
        path = folder / "stress_test.json"
        if path.exists():
            document = json.loads(path.read_text())
            assert "policies" in document and "idm" in document["policies"], path
            for name in document["policies"]:
                json.loads((folder / name / "stress_test.json").read_text())
            documents.append(document)
    return documents


def _supports_resume() -> bool:
    import inspect

    from transfusor_agents import stress_test

    return '"--resume"' in inspect.getsource(stress_test.main)


def test_stress_test_killed_anywhere_keeps_the_previous_results_and_reruns(tmp_path):
    out = tmp_path / "S"
    whole = timed([*STRESS, "--episodes", "1", "--out", str(out)], tmp_path)
    assert readable_stress_tests(out)
    # The stress test keeps no resume state (a --resume is used if it gets one): a rerun goes on.
    again = [*STRESS, "--episodes", "2", "--out", str(out), *(["--resume"] if _supports_resume() else [])]
    for delay in delays(2, 1.5 * whole):
        run_killed(again, tmp_path, delay)
        documents = readable_stress_tests(out)
        assert documents, "a kill left no readable stress test: the previous results are lost"
    finished = run(again, tmp_path)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert readable_stress_tests(out)[0]["grid"]["episodes_per_cell"] == 2
