import json

import gymnasium as gym
import pytest

from agents.policy_io import load_policy
from agents.stress_test import stress_test
from agents.train import main as train_main
from agents.train import train

FAST = "TransfusorHighwayFast-v0"


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    out = tmp_path_factory.mktemp("dqn")
    train(FAST, "dqn", 200, 2, 0, out, eval_freq=100, eval_episodes=1, progress_bar=False)
    return out


def test_dqn_with_two_subprocess_workers_trains_and_saves(tiny_policy):
    config = json.loads((tiny_policy / "policy.json").read_text())
    assert (
        config["algo"] == "dqn"
        and config["training"]["timesteps"] == 200
        and config["training"]["n_envs"] == 2
    )
    assert config["training"]["env_config"]["transfusor"]["cut_in"]["probability_per_second"] == 0.5
    assert (tiny_policy / "policy.safetensors").is_file()
    assert list((tiny_policy / "monitor").glob("*.monitor.csv"))
    model = load_policy(tiny_policy, gym.make(FAST))
    assert model.policy.q_net is not None


def test_ppo_with_two_subprocess_workers(tmp_path):
    train(
        FAST, "ppo", 200, 2, 0, tmp_path, env_config={"duration": 10}, eval_freq=1000, progress_bar=False,
        hyperparameters={"n_steps": 64, "batch_size": 32, "n_epochs": 2},
    )  # fmt: skip
    assert json.loads((tmp_path / "policy.json").read_text())["algo"] == "ppo"


def test_a_trained_policy_folder_runs_in_the_cut_in_benchmark(tiny_policy):
    # Trained with the default DiscreteMetaAction: still Discrete(5) in the benchmark's action space.
    document = stress_test([tiny_policy], "cut-in", 1, None, workers=1, gaps=[10.0], relative_speeds=[-5.0],
                           labels=["highway-env"], progress=False)  # fmt: skip
    cell = document["policies"][tiny_policy.name]["cells"][0]
    assert cell["episodes"] == 1 and cell["label"] == "highway-env"


def test_clear_errors(tiny_policy, tmp_path):
    assert train_main(["--env", "NoSuchHighway-v0", "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match="unknown env id 'NoSuchHighway-v0'"):
        train("NoSuchHighway-v0", "dqn", 10, 1, 0, tmp_path)
    other_observation = gym.make(FAST, config={"observation": {"type": "Kinematics", "vehicles_count": 7}})
    with pytest.raises(ValueError, match="observation_space"):
        load_policy(tiny_policy, other_observation)
