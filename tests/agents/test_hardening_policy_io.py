"""agents.policy_io against tampered policies: capped sizes, named errors, whole saves, shipped names."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file
from stable_baselines3 import DQN

from transfusor_agents import policy_io


class TinySpaces(gym.Env):
    """An environment with the Kinematics spaces of highway-fast-v0, for building policies only."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (5, 5), np.float32)
    action_space = gym.spaces.Discrete(5)


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    model = DQN("MlpPolicy", TinySpaces(), policy_kwargs={"net_arch": [8]}, buffer_size=10, device="cpu")
    return policy_io.save_policy(model, tmp_path_factory.mktemp("policy"), "dqn", {"net_arch": [8]}, {})


def copy_policy(policy: Path, folder: Path) -> Path:
    folder.mkdir()
    for name in (policy_io.CONFIG, policy_io.WEIGHTS):
        (folder / name).write_bytes((policy / name).read_bytes())
    return folder


@pytest.mark.parametrize(
    "net_arch, message",
    [
        ([5000], r"net_arch must be a list of at most 16 layer sizes, each an integer in 1..4096"),
        ([8] * 17, r"at most 16 layer sizes"),
        ({"pi": ["8"]}, r"net_arch.pi must be a list"),
    ],
)
def test_policy_net_arch_is_capped(policy, tmp_path, net_arch, message):
    folder = copy_policy(policy, tmp_path / "bad")
    document = json.loads((folder / policy_io.CONFIG).read_text())
    document["policy_kwargs"]["net_arch"] = net_arch
    (folder / policy_io.CONFIG).write_text(json.dumps(document))
    with pytest.raises(ValueError, match=message):
        policy_io.load_policy(folder, TinySpaces())


def test_invalid_policy_json_is_named(policy, tmp_path):
    folder = copy_policy(policy, tmp_path / "bad")
    (folder / policy_io.CONFIG).write_text('{"format_version": 1,')
    with pytest.raises(ValueError, match=r"bad/policy.json is not valid JSON"):
        policy_io.read_policy_config(folder)


def test_nan_policy_weights_are_refused(policy, tmp_path):
    folder = copy_policy(policy, tmp_path / "bad")
    state = load_file(folder / policy_io.WEIGHTS)
    name = sorted(state)[0]
    state[name] = torch.full_like(state[name], float("nan"))
    save_file(state, folder / policy_io.WEIGHTS)
    with pytest.raises(ValueError, match=f"{name}.*not finite"):
        policy_io.load_policy(folder, TinySpaces())
    assert policy_io.load_policy(policy, TinySpaces()).policy is not None


def test_interrupted_policy_save_keeps_the_old_policy(policy, tmp_path, monkeypatch):
    folder = copy_policy(policy, tmp_path / "kept")
    before = {name: (folder / name).read_bytes() for name in (policy_io.CONFIG, policy_io.WEIGHTS)}

    def disk_full(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\x00" * 10)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(policy_io, "save_file", disk_full)
    model = policy_io.load_policy(policy, TinySpaces())
    with pytest.raises(OSError, match="No space"):
        policy_io.save_policy(model, folder, "dqn", {"net_arch": [8]}, {})
    assert {name: (folder / name).read_bytes() for name in before} == before


def test_shipped_policy_name_is_not_shadowed(tmp_path, monkeypatch, policy):
    shipped = policy_io.shipped_policies()
    name = sorted(shipped)[0]
    copy_policy(policy, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    with pytest.warns(UserWarning, match=f"shipped policy.*write ./{name}"):
        assert policy_io.resolve_policy(name) == shipped[name]
    assert policy_io.resolve_policy(f"./{name}") == tmp_path / name


def test_a_policy_json_from_another_save_is_refused(policy, tmp_path):
    """Issue 26 (probe gen_policy_weights_id_mismatch): policy.json and policy.safetensors pair as a
    checkpoint's files do, by their weights_id."""
    folder = copy_policy(policy, tmp_path / "p")
    document = json.loads((folder / policy_io.CONFIG).read_text())
    document["weights_id"] = "0" * 32
    (folder / policy_io.CONFIG).write_text(json.dumps(document))
    with pytest.raises(ValueError, match="not saved together"):
        policy_io.load_policy(folder, TinySpaces())
