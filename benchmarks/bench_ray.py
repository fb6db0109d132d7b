"""Scaling on Ray, measured on this machine: RLlib training and the distributed stress test.

    python benchmarks/bench_ray.py [--timesteps 3072] [--episodes 24] [--json]

- RLlib PPO training on TransfusorHighwayFast-v0: environment steps/s with 1 and 2 EnvRunners,
  same hyper-parameters (the ppo.yml entry), same seed, same number of steps; their ratio.
- Stress test: episodes/s of the same cut-in cells (same seeds) on the local process pool and on
  Ray with 1 and 2 workers; their ratios, and whether the Ray runs' results equal the local one's.
Needs the ray extra (pip install 'transfusor-env[ray]').
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from transfusor_agents.ray_pool import require_ray
from transfusor_agents.train_rllib import train_rllib

ENV_ID = "TransfusorHighwayFast-v0"


def rllib_steps_per_second(timesteps: int, env_runners: int, out: str) -> float:
    """Environment steps per second of one RLlib training run (sampling and learning together)."""
    folder = train_rllib(ENV_ID, timesteps, env_runners, 0, out)
    record = json.loads((folder / "policy.json").read_text())["training"]
    return record["timesteps"] / record["wall_time_s"]


def stress_test_episodes_per_second(
    backend: str, workers: int, episodes: int, out: str
) -> tuple[float, list[dict]]:
    """Episodes per second of a small cut-in grid, and its per-cell results without timing fields."""
    from transfusor_agents.stress_test import stress_test

    start = time.perf_counter()
    document = stress_test(
        ["idm"], episodes=episodes, out=out, workers=workers, backend=backend, progress=False,
        labels=["car-left-over", "car-left-less"], gaps=[10.0], relative_speeds=[-5.0],
    )  # fmt: skip
    elapsed = time.perf_counter() - start
    cells = document["policies"]["idm"]["cells"]
    return sum(cell["episodes"] for cell in cells) / elapsed, cells


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=3072, help="RLlib environment steps per run")
    parser.add_argument("--episodes", type=int, default=24, help="stress-test episodes per cell")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args(argv)
    ray = require_ray()
    results: dict = {}
    with tempfile.TemporaryDirectory() as scratch:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            one = rllib_steps_per_second(args.timesteps, 1, f"{scratch}/rllib1")
            two = rllib_steps_per_second(args.timesteps, 2, f"{scratch}/rllib2")
            ratio = round(two / one, 2)
            results["rllib_env_steps_per_s"] = {"1": round(one, 1), "2": round(two, 1), "ratio": ratio}
            ray_one, cells_one = stress_test_episodes_per_second("ray", 1, args.episodes, f"{scratch}/r1")
            ray_two, cells_two = stress_test_episodes_per_second("ray", 2, args.episodes, f"{scratch}/r2")
        finally:
            ray.shutdown()
        local, cells_local = stress_test_episodes_per_second("local", 2, args.episodes, f"{scratch}/local")
    results["stress_test_episodes_per_s"] = {
        "local_2": round(local, 2), "ray_1": round(ray_one, 2), "ray_2": round(ray_two, 2),
        "ray_2_over_ray_1": round(ray_two / ray_one, 2), "ray_2_over_local_2": round(ray_two / local, 2),
        "same_results_as_local": cells_one == cells_local and cells_two == cells_local,
    }  # fmt: skip
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for section, values in results.items():
            print(section, " ".join(f"{key}={value}" for key, value in values.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
