"""A plain SB3 model (``model.save``, a .zip) to the benchmark: converted, or read with the opt-in."""

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN

from transfusor_agents.convert_policy import main as convert_main
from transfusor_agents.policy_io import load_policy

BENCHMARK = "TransfusorCutIn-v0"


@pytest.fixture(scope="module")
def sb3_zip(tmp_path_factory):
    """A DQN trained for 50 steps with SB3 alone, saved as users save it."""
    path = tmp_path_factory.mktemp("sb3") / "model.zip"
    env = gym.make(BENCHMARK)
    model = DQN("MlpPolicy", env, policy_kwargs={"net_arch": [32, 32]}, learning_starts=10, train_freq=1,
                buffer_size=200, seed=0, device="cpu")  # fmt: skip
    model.learn(50)
    model.save(path)
    return path


def benchmark_observations(count: int = 20) -> np.ndarray:
    env = gym.make(BENCHMARK)
    observation, _ = env.reset(seed=3)
    observations = []
    for step in range(count):
        observations.append(observation)
        observation, _, terminated, truncated, _ = env.step(step % env.action_space.n)
        if terminated or truncated:
            observation, _ = env.reset(seed=4 + step)
    return np.array(observations)


def greedy_actions(model, observations: np.ndarray) -> list[int]:
    return [int(model.predict(observation, deterministic=True)[0]) for observation in observations]


@pytest.mark.slow
def test_a_converted_sb3_model_acts_as_the_sb3_model(sb3_zip, tmp_path, capsys):
    folder = tmp_path / "my_policy"
    assert convert_main([str(sb3_zip), "--env", BENCHMARK, "--out", str(folder)]) == 0
    assert "policy written to" in capsys.readouterr().out
    record = json.loads((folder / "policy.json").read_text())
    assert record["algo"] == "dqn" and record["policy_kwargs"] == {"net_arch": [32, 32]}
    assert record["training"]["converted_from"] == str(sb3_zip)
    observations = benchmark_observations()
    original = DQN.load(sb3_zip, device="cpu")
    converted = load_policy(folder, gym.make(BENCHMARK))
    assert greedy_actions(converted, observations) == greedy_actions(original, observations)
    q_original = original.q_net(original.policy.obs_to_tensor(observations)[0])
    q_converted = converted.q_net(converted.policy.obs_to_tensor(observations)[0])
    assert np.array_equal(q_original.detach().numpy(), q_converted.detach().numpy())


@pytest.mark.slow
def test_a_zip_is_refused_without_the_opt_in_and_read_with_it(sb3_zip):
    env = gym.make(BENCHMARK)
    with pytest.raises(ValueError) as refused:
        load_policy(sb3_zip, env)
    message = str(refused.value)
    assert str(sb3_zip) in message and "pickled" in message
    assert "convert-policy" in message and "--trust-pickle" in message and "trust_pickle=True" in message
    observations = benchmark_observations(8)
    trusted = load_policy(sb3_zip, env, trust_pickle=True)
    original = DQN.load(sb3_zip, device="cpu")
    assert greedy_actions(trusted, observations) == greedy_actions(original, observations)


def test_a_model_of_other_spaces_is_refused_naming_both(sb3_zip, tmp_path, capsys):
    seven = json.dumps({"observation": {"type": "Kinematics", "vehicles_count": 7}})
    argv = [str(sb3_zip), "--env", BENCHMARK, "--env-config", seven, "--out", str(tmp_path / "p")]
    assert convert_main(argv) == 2
    err = capsys.readouterr().err
    assert "agents.convert_policy: error:" in err and "observation_space" in err
    assert "'shape': [5, 5]" in err and "'shape': [7, 5]" in err
    assert not (tmp_path / "p").exists()


def test_a_file_that_is_not_an_sb3_zip_is_named(tmp_path, capsys):
    fake = tmp_path / "model.zip"
    fake.write_bytes(b"not a zip")
    assert convert_main([str(fake), "--out", str(tmp_path / "p")]) == 2
    assert f"{fake} is not a model saved by SB3's model.save" in capsys.readouterr().err


@pytest.mark.slow
def test_the_stress_test_runs_a_trusted_zip_as_its_converted_folder(sb3_zip, tmp_path, capsys):
    from transfusor_agents.stress_test import stress_test

    cell = {"gaps": [10.0], "relative_speeds": [-5.0], "labels": ["car-left-over"], "episodes": 1}
    with pytest.raises(ValueError, match="--trust-pickle"):
        stress_test([str(sb3_zip)], out=None, workers=1, progress=False, **cell)
    folder = tmp_path / "model"  # the name the stress test gives the zip
    assert convert_main([str(sb3_zip), "--env", BENCHMARK, "--out", str(folder)]) == 0
    from_folder = stress_test([str(folder)], out=None, workers=1, progress=False, **cell)
    from_zip = stress_test([str(sb3_zip)], out=None, workers=1, progress=False, trust_pickle=True, **cell)
    assert list(from_zip["policies"]) == ["model"]
    assert from_zip["policies"]["model"] == from_folder["policies"]["model"]
