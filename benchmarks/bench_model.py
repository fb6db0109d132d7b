"""Speed of the Transfusor on this machine; prints one JSON document.

Measures training throughput (trajectories/s through forward + backward + Adam, batch 128),
sampling throughput of the fast sampler in batches, single-trajectory latency, and reads the
recorded training wall time of each shipped checkpoint.

    python benchmarks/bench_model.py [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from transfusor_env.checkpoint import SHIPPED, build_model, read_config, shipped_path
from transfusor_env.diffusion import Diffusion
from transfusor_env.model import parameter_count
from transfusor_env.sampler import TrajectorySampler
from transfusor_env.train import machine_info

TARGET_THROUGHPUT = 500.0  # trajectories/s, fast sampler, <= 20 steps, in batches
TARGET_LATENCY_MS = 30.0  # one trajectory


def training_throughput(kind: str, speed: bool, steps: int, batch: int = 128) -> float:
    """Trajectories per second through one optimiser step of a freshly built model."""
    torch.manual_seed(0)
    model = build_model(kind, {"speed_dim": 64} if speed else {})
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    diffusion = Diffusion() if kind == "transfusor" else None
    x, c, s = torch.randn(batch, 15, 2), torch.randint(0, 12, (batch,)), torch.randn(batch)
    s = s if speed else None

    def step() -> None:
        loss = diffusion.loss(model, x, c, s) if diffusion else model.loss(x, c, s)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    return batch * steps / (time.perf_counter() - started)


def sampling_throughput(sampler: TrajectorySampler, n: int, repeats: int, **options) -> float:
    """Trajectories per second of TrajectorySampler.sample in one call of n."""
    labels = [sampler.labels[i % 12] for i in range(n)]
    sampler.sample(labels[:64], seed=0, **options)
    started = time.perf_counter()
    for repeat in range(repeats):
        sampler.sample(labels, seed=repeat, **options)
    return n * repeats / (time.perf_counter() - started)


def latency_ms(sampler: TrajectorySampler, repeats: int, **options) -> float:
    """Median milliseconds of one single-trajectory call."""
    sampler.sample("car-left-normal", n=1, seed=0, **options)
    times = []
    for repeat in range(repeats):
        started = time.perf_counter()
        sampler.sample("car-left-normal", n=1, seed=repeat, **options)
        times.append(time.perf_counter() - started)
    return 1000 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke test)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 1 if args.quick else 3
    report: dict = {"machine": machine_info(), "threads": args.threads}
    report["parameters"] = {
        "transfusor": parameter_count(build_model("transfusor", {})),
        "transfusor_speed": parameter_count(build_model("transfusor", {"speed_dim": 64})),
        "cvae": parameter_count(build_model("cvae", {})),
    }
    train_steps = 5 if args.quick else 20
    report["training_samples_per_s"] = {
        "transfusor_speed": round(training_throughput("transfusor", True, train_steps)),
        "transfusor": round(training_throughput("transfusor", False, train_steps)),
        "cvae": round(training_throughput("cvae", False, train_steps)),
    }
    sampler = TrajectorySampler.from_checkpoint(None)
    sampling = {}
    for steps in (10, 20):
        for guidance in (1.0, 2.0):
            for precision in ("float32", "bfloat16"):
                key = f"dpmsolver++_steps{steps}_guidance{guidance:g}_{precision}"
                sampling[key] = round(
                    sampling_throughput(
                        sampler, 2048, repeats, steps=steps, guidance=guidance, precision=precision
                    )
                )
    report["sampling_trajectories_per_s_batch2048"] = sampling
    cvae = TrajectorySampler.from_checkpoint("cvae")
    sampling["cvae"] = round(sampling_throughput(cvae, 2048, repeats))
    report["single_trajectory_latency_ms"] = {
        f"dpmsolver++_steps{steps}_guidance{guidance:g}": round(
            latency_ms(sampler, 10 if args.quick else 30, steps=steps, guidance=guidance), 2
        )
        for steps in (10, 20)
        for guidance in (1.0, 2.0)
    }
    latency = report["single_trajectory_latency_ms"]
    # The shipped Transfusors sample with guidance 2 by default (two passes per step, batched);
    # guidance 1 is the plain conditional model.
    report["targets"] = {
        f"throughput_500_per_s_{key}": sampling[f"dpmsolver++_steps10_{key}"] >= TARGET_THROUGHPUT
        for key in ("guidance1_float32", "guidance2_float32", "guidance2_bfloat16")
    }
    report["targets"].update(
        {
            f"latency_30_ms_{key}": latency[f"dpmsolver++_steps10_{key}"] <= TARGET_LATENCY_MS
            for key in ("guidance1", "guidance2")
        }
    )
    walls = {}
    for name in SHIPPED:
        training = read_config(shipped_path(name)).get("training", {})
        walls[name] = {
            "wall_time_min": round(training.get("wall_time_s", float("nan")) / 60, 2),
            "epochs": training.get("epochs"),
            "machine": training.get("machine", {}).get("cpu"),
            "torch_threads": training.get("machine", {}).get("torch_threads"),
        }
    report["shipped_training"] = walls
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
