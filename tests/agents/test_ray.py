"""Ray backends: the actor pool, RLlib training and its export to the project's policy format."""

import dataclasses
import itertools
import json
import os
import sys

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-fast-v0)
import numpy as np
import pytest
import torch

# CI sets TRANSFUSOR_REQUIRE_RAY=1, so a missing extra fails there instead of skipping.
if os.environ.get("TRANSFUSOR_REQUIRE_RAY") == "1":
    import ray
else:
    ray = pytest.importorskip("ray", reason="the ray extra is not installed")

from transfusor_agents.policy_io import load_policy  # noqa: E402
from transfusor_agents.ray_pool import TASKS_AHEAD_PER_ACTOR, RayPool  # noqa: E402
from transfusor_agents.stress_test import stress_test  # noqa: E402
from transfusor_agents.train_rllib import (  # noqa: E402
    RllibOptions,
    hidden_layers,
    main,
    sb3_state_dict,
    train_rllib,
)

INIT_COUNT = "TRANSFUSOR_TEST_POOL_INITIALISED"


def _count_init(tag: str) -> None:
    os.environ[INIT_COUNT] = str(int(os.environ.get(INIT_COUNT, "0")) + 1)


def _square_with_worker(task: int) -> tuple[int, int, int]:
    return task * task, os.getpid(), int(os.environ.get(INIT_COUNT, "0"))


@pytest.fixture(scope="module")
def local_ray():
    # Workers cannot import this test module: ship its functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.slow
def test_pool_returns_results_in_task_order_and_initialises_each_worker_once(local_ray):
    with RayPool(2, _count_init, ("policy",)) as pool:
        results = list(pool.imap(_square_with_worker, range(12)))
    assert [value for value, _, _ in results] == [task * task for task in range(12)]
    assert len({pid for _, pid, _ in results}) == 2  # two worker processes, neither of them this one
    assert os.getpid() not in {pid for _, pid, _ in results}
    assert {count for _, _, count in results} == {1}  # the initializer ran once per worker


@pytest.mark.slow
def test_pool_reads_its_tasks_as_the_actors_take_them(local_ray):
    read = []

    def tasks():  # endless: a pool that lists its tasks first never returns
        for task in itertools.count():
            read.append(task)
            assert task < 100, "the pool read its tasks far ahead of its actors"
            yield task

    with RayPool(2) as pool:
        results = pool.imap(_square_with_worker, tasks())
        first = [next(results)[0] for _ in range(3)]
    assert first == [0, 1, 4] and len(read) <= 3 + TASKS_AHEAD_PER_ACTOR * 2


def _fail_on_three(task: int) -> int:
    if task == 3:
        raise ValueError("policy P: bad weights")
    return task


@pytest.mark.slow
def test_a_failed_task_raises_its_own_error_not_the_workers_traceback(local_ray):
    # As multiprocessing.Pool does: the command line then prints one line (#24).
    with RayPool(1) as pool, pytest.raises(ValueError, match=r"^policy P: bad weights$"):
        list(pool.imap(_fail_on_three, range(6)))


def test_pool_refuses_no_workers():
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        RayPool(0)


@pytest.mark.slow
def test_exported_weights_give_the_rllib_modules_logits_and_values():
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from stable_baselines3 import PPO

    env = gym.make("highway-fast-v0")
    flat = gym.spaces.Box(-np.inf, np.inf, (int(np.prod(env.observation_space.shape)),), np.float32)
    model_config = DefaultModelConfig(fcnet_hiddens=[16, 8], fcnet_activation="tanh", vf_share_layers=False)
    module = RLModuleSpec(
        module_class=DefaultPPOTorchRLModule, observation_space=flat, action_space=env.action_space,
        model_config=dataclasses.asdict(model_config),
    ).build()  # fmt: skip
    rllib_state = {name: tensor.detach().numpy() for name, tensor in module.state_dict().items()}
    sb3 = PPO("MlpPolicy", env, policy_kwargs={"net_arch": {"pi": [16, 8], "vf": [16, 8]}}, n_steps=8,
              batch_size=8, device="cpu")  # fmt: skip
    sb3.policy.load_state_dict(sb3_state_dict(rllib_state, 2))

    observations = torch.rand(7, *env.observation_space.shape) * 2 - 1
    with torch.no_grad():
        logits = module.forward_inference({Columns.OBS: observations.flatten(1)})[Columns.ACTION_DIST_INPUTS]
        values = module.compute_values({Columns.OBS: observations.flatten(1)})
        distribution = sb3.policy.get_distribution(observations)
        sb3_values = sb3.policy.predict_values(observations).squeeze(-1)
    np.testing.assert_allclose(distribution.distribution.logits, torch.log_softmax(logits, -1), atol=1e-6)
    np.testing.assert_allclose(sb3_values, values, atol=1e-6)


def test_hidden_layers_need_one_mlp_shape():
    assert hidden_layers({"net_arch": {"pi": [256, 256], "vf": [256, 256]}}) == [256, 256]
    assert hidden_layers({"net_arch": [64]}) == [64]
    with pytest.raises(ValueError, match="equal pi and vf layers"):
        hidden_layers({"net_arch": {"pi": [64], "vf": [32]}})


@pytest.mark.slow
def test_tiny_rllib_training_exports_a_policy_that_load_policy_runs(local_ray, tmp_path):
    tiny = {"n_steps": 32, "n_envs": 1, "batch_size": 32, "n_epochs": 1}
    tiny["policy_kwargs"] = "dict(net_arch=[16])"
    folder = train_rllib(RllibOptions(
        env_id="TransfusorHighwayFast-v0", out=tmp_path, timesteps=32, env_runners=2,
        env_config={"duration": 5}, hyperparameters=tiny,
    ))  # fmt: skip
    record = json.loads((folder / "policy.json").read_text())
    assert record["algo"] == "ppo" and record["training"]["trainer"] == "rllib"
    assert record["training"]["env_runners"] == 2 and record["training"]["timesteps"] >= 32
    assert (folder / "progress.csv").read_text().count("\n") >= 2  # header + one iteration
    env = gym.make("TransfusorHighwayFast-v0", config={"duration": 5})
    policy = load_policy(folder, env)
    observation, _ = env.reset(seed=0)
    action, _ = policy.predict(observation, deterministic=True)
    assert env.action_space.contains(int(action))
    cell = {"gaps": [20.0], "relative_speeds": [-5.0], "labels": ["car-left-over"]}
    document = stress_test([folder], suite="cut-in", episodes=1, out=None, workers=1, progress=False, **cell)
    (row,) = document["policies"][folder.name]["cells"]
    assert row["episodes"] == 1 and row["crashes"] in (0, 1)


@pytest.mark.slow
def test_ray_backend_gives_the_local_backends_document(local_ray):
    grid = {"gaps": [8.0, 30.0], "relative_speeds": [-10.0], "labels": ["highway-env", "car-left-over"]}
    options = {"workers": 2, "progress": False, **grid}
    documents = [
        stress_test(["idm", "constant"], suite="cut-in", episodes=2, out=None, backend=backend, **options)
        for backend in ("local", "ray")
    ]
    for document in documents:
        document.pop("timing")
    assert documents[0] == documents[1]
    assert sum(cell["episodes"] for cell in documents[1]["policies"]["idm"]["cells"]) == 8


@pytest.mark.slow
def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["--env", "NoSuchHighway-v0", "--timesteps", "10", "--out", str(tmp_path)]) == 2
    assert "unknown env id 'NoSuchHighway-v0'" in capsys.readouterr().err
