import json

import gymnasium as gym
import pytest

from transfusor_agents.policy_io import load_policy
from transfusor_agents.stress_test import stress_test
from transfusor_agents.train import main as train_main
from transfusor_agents.train import train
from transfusor_agents.train_options import TrainOptions
from transfusor_env.files import AlreadyTrained

FAST = "TransfusorHighwayFast-v0"


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    out = tmp_path_factory.mktemp("dqn")
    train(TrainOptions(env_id=FAST, out=out, timesteps=200, n_envs=2, eval_freq=100, eval_episodes=1,
                       progress_bar=False))  # fmt: skip
    return out


@pytest.mark.slow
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


@pytest.mark.slow
def test_ppo_with_two_subprocess_workers(tmp_path):
    train(TrainOptions(
        env_id=FAST, out=tmp_path, algo="ppo", timesteps=200, n_envs=2, env_config={"duration": 10},
        eval_freq=1000, progress_bar=False, hyperparameters={"n_steps": 64, "batch_size": 32, "n_epochs": 2},
    ))  # fmt: skip
    assert json.loads((tmp_path / "policy.json").read_text())["algo"] == "ppo"


@pytest.mark.slow
def test_a_trained_policy_folder_runs_in_the_cut_in_benchmark(tiny_policy):
    # Trained with the default DiscreteMetaAction: still Discrete(5) in the benchmark's action space.
    document = stress_test([tiny_policy], suite="cut-in", episodes=1, out=None, workers=1, gaps=[10.0],
                           relative_speeds=[-5.0], labels=["highway-env"], progress=False)  # fmt: skip
    cell = document["policies"][tiny_policy.name]["cells"][0]
    assert cell["episodes"] == 1 and cell["label"] == "highway-env"


@pytest.mark.slow
def test_clear_errors(tiny_policy, tmp_path):
    assert train_main(["--env", "NoSuchHighway-v0", "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match="unknown env id 'NoSuchHighway-v0'"):
        train(TrainOptions(env_id="NoSuchHighway-v0", out=tmp_path, timesteps=10))
    other_observation = gym.make(FAST, config={"observation": {"type": "Kinematics", "vehicles_count": 7}})
    with pytest.raises(ValueError, match="observation_space"):
        load_policy(tiny_policy, other_observation)


@pytest.mark.slow
def test_resume_continues_the_counters_buffer_and_curves_of_a_run(tmp_path):
    from transfusor_agents.train import EVALUATIONS, RESUME, STATE_JSON, TRAINING_EPISODES

    small = {"learning_starts": 20, "buffer_size": 500}
    kwargs = dict(
        env_id=FAST,
        out=tmp_path,
        env_config={"duration": 5},
        eval_freq=60,
        eval_episodes=1,
        progress_bar=False,
        hyperparameters=small,
        checkpoint_freq=50,
    )
    train(TrainOptions(timesteps=120, **kwargs))
    first = json.loads((tmp_path / RESUME / STATE_JSON).read_text())
    assert first["num_timesteps"] == 120
    with pytest.raises(ValueError, match="already holds a policy or a training state"):
        train(TrainOptions(timesteps=240, **kwargs))
    with pytest.raises(ValueError, match="it was trained with seed 0, this run asks for 1"):
        train(TrainOptions(timesteps=240, seed=1, resume=True, **kwargs))
    train(TrainOptions(timesteps=240, resume=True, **kwargs))
    state = json.loads((tmp_path / RESUME / STATE_JSON).read_text())
    assert state["num_timesteps"] == 240 and state["n_updates"] > first["n_updates"]
    assert state["wall_time_s"] > first["wall_time_s"]
    evaluated = [int(line.split(",")[0]) for line in (tmp_path / EVALUATIONS).read_text().splitlines()[1:]]
    assert evaluated == [60, 120, 180, 240]  # each once, the resumed run's after the first's
    episodes = (tmp_path / TRAINING_EPISODES).read_text().splitlines()
    assert episodes[0] == "timesteps,reward,length,crashed,mean_speed" and len(episodes) > 2
    steps = [int(line.split(",")[0]) for line in episodes[1:]]
    assert steps == sorted(steps) and steps[-1] <= 240
    config = json.loads((tmp_path / "policy.json").read_text())["training"]
    assert config["timesteps"] == 240 and config["resumed"]
    with pytest.raises(AlreadyTrained, match="has trained 240 steps already, not fewer than --timesteps 120"):
        train(TrainOptions(timesteps=120, resume=True, **kwargs))


@pytest.mark.slow
def test_every_evaluation_meets_the_same_episodes(tmp_path):
    from transfusor_agents.train import EVALUATIONS

    # No learning before 1000 steps: one policy, so the same episodes give the same rows.
    train(TrainOptions(env_id=FAST, out=tmp_path, timesteps=90, env_config={"duration": 4}, eval_freq=30,
                       eval_episodes=2, progress_bar=False,
                       hyperparameters={"learning_starts": 1000, "buffer_size": 500}))  # fmt: skip
    rows = [line.split(",")[1:] for line in (tmp_path / EVALUATIONS).read_text().splitlines()[1:]]
    assert len(rows) == 3 and rows[0] == rows[1] == rows[2]


@pytest.mark.slow
def test_batched_engine_trains_a_loadable_policy(tmp_path, capsys):
    out = tmp_path / "batched"
    argv = ["--env", "TransfusorCutIn-v0", "--engine", "batched", "--n-envs", "4", "--timesteps", "200",
            "--eval-freq", "100", "--eval-episodes", "1", "--checkpoint-freq", "100", "--no-progress",
            "--no-tensorboard", "--out", str(out)]  # fmt: skip
    assert train_main(argv) == 0
    training = json.loads((out / "policy.json").read_text())["training"]
    assert training["engine"] == "batched" and training["n_envs"] == 4 and training["timesteps"] == 200
    state = json.loads((out / "resume" / "state.json").read_text())
    assert state["engine"] == "batched" and state["num_timesteps"] == 200
    rows = (out / "training_episodes.csv").read_text().splitlines()[1:]
    assert rows and all(0 < int(row.split(",")[0]) <= 200 for row in rows)
    model = load_policy(out, gym.make("TransfusorCutIn-v0"))
    observation, _ = gym.make("TransfusorCutIn-v0").reset(seed=0)
    assert 0 <= int(model.predict(observation, deterministic=True)[0]) < 5
    # A resume must keep the engine: the episode engine's run of the same state is refused.
    resume = [*argv[:2], *argv[4:]]
    resume[resume.index("200")] = "300"
    assert train_main([*resume, "--resume"]) == 2
    assert "it was trained with engine 'batched', this run asks for 'episode'" in capsys.readouterr().err


def test_batched_engine_names_the_envs_it_simulates(tmp_path, capsys):
    argv = ["--env", FAST, "--engine", "batched", "--timesteps", "10", "--out", str(tmp_path / "p")]
    assert train_main(argv) == 2
    err = capsys.readouterr().err
    assert "--engine batched simulates TransfusorCutIn-v0, TransfusorCutInMix-v0 only" in err
    assert not (tmp_path / "p").exists()
