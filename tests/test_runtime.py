"""What the environments and the sampler cost at run time: no training-only imports, no warnings."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import pytest
from gymnasium.utils.env_checker import check_env

import transfusor_env  # noqa: F401  (registers the Transfusor environments)

TRAINING_ONLY = (
    "diffusers",
    "huggingface_hub",
    "transfusor_env.generation.train",
    "transfusor_env.generation.distill",
)


@pytest.mark.slow
def test_import_and_env_build_import_nothing_training_needs():
    script = f"""
import json, sys
import transfusor_env
after_import = [m for m in {TRAINING_ONLY!r} if m in sys.modules]
import gymnasium as gym
env = gym.make("TransfusorHighwayFast-v0")
env.reset(seed=0)
env.step(env.action_space.sample())
print(json.dumps({{"import": after_import, "env": [m for m in {TRAINING_ONLY!r} if m in sys.modules],
                  "sampler": "transfusor_env.generation.sampler" in sys.modules}}))
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    loaded = json.loads(result.stdout.splitlines()[-1])
    assert loaded["sampler"]  # the environment did sample trajectories
    assert loaded["import"] == [] and loaded["env"] == []


def _checker_warnings(env_id: str) -> set[str]:
    env = gym.make(env_id, config={"vehicles_count": 10})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()
    return {str(warning.message) for warning in caught}


@pytest.mark.parametrize(
    ("ours", "theirs"),
    [("TransfusorHighway-v0", "highway-v0"), ("TransfusorHighwayFast-v0", "highway-fast-v0")],
)
def test_env_checker_warns_no_more_than_for_highway_env(ours, theirs):
    assert _checker_warnings(ours) <= _checker_warnings(theirs)
