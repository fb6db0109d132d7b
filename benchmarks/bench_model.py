"""Speed of the Transfusor on this machine; prints one JSON document.

Measures training throughput (trajectories/s through forward + backward + Adam, batch 128);
for each shipped checkpoint at its own sampler settings, sampling throughput in batches of 1024,
the latency of one trajectory and of the environment's bank refill (4 trajectories, one thread),
side by side in alternating rounds; and reads the recorded training wall time of each shipped
checkpoint. The targets are the default checkpoint's (the one from_checkpoint() loads).

    python benchmarks/bench_model.py [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from transfusor_env.generation.checkpoint import (
    DEFAULT_CHECKPOINT,
    SHIPPED,
    build_model,
    read_config,
    shipped_path,
)
from transfusor_env.generation.models import MODEL_KINDS
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.generation.train import machine_info
from transfusor_env.model import parameter_count

TARGET_THROUGHPUT = 1000.0  # trajectories/s of the default sampler in batches, 2 threads
TARGET_LATENCY_MS = 10.0  # one trajectory, one thread
TARGET_REFILL_MS = 15.0  # the environment's bank refill (4 trajectories), one thread
BATCH = 1024


def training_throughput(kind: str, speed: bool, steps: int, batch: int = 128) -> float:
    """Trajectories per second through one optimiser step of a freshly built model."""
    torch.manual_seed(0)
    network = build_model(kind, {"speed_dim": 64} if speed else {})
    model = MODEL_KINDS[kind].for_training(network)
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
    x, c, s = torch.randn(batch, 15, 2), torch.randint(0, 12, (batch,)), torch.randn(batch)
    s = s if speed else None

    def step() -> None:
        loss = model.loss(x, c, s)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    return batch * steps / (time.perf_counter() - started)


def sampling_throughput(sampler: TrajectorySampler, n: int) -> float:
    """Trajectories per second of one TrajectorySampler.sample call of n (mixed classes)."""
    labels = [sampler.labels[i % 12] for i in range(n)]
    started = time.perf_counter()
    sampler.sample(labels, seed=0)
    return n / (time.perf_counter() - started)


def call_ms(sampler: TrajectorySampler, n: int, repeats: int) -> float:
    """Median milliseconds of a call for n trajectories of one class (at 30 m/s where the
    checkpoint follows a speed; n=4: the environment's bank refill)."""
    speed = 30.0 if sampler.speed_conditioned else None
    times = []
    for repeat in range(repeats):
        started = time.perf_counter()
        sampler.sample("car-left-normal", n=n, initial_speed=speed, seed=repeat)
        times.append(time.perf_counter() - started)
    return 1000 * float(np.median(times))


def sampler_speeds(names: list[str], rounds: int, repeats: int, threads: int) -> dict:
    """Throughput (batch, ``threads``), latency and refill (one thread) per checkpoint, in
    alternating rounds so that a busy machine slows every checkpoint alike; medians of rounds."""
    samplers = {name: TrajectorySampler.from_checkpoint(name) for name in names}
    for sampler in samplers.values():  # warm-up
        sampler.sample("car-left-normal", n=64, seed=0)
    measured = {name: {"throughput": [], "latency": [], "refill": []} for name in names}
    for _ in range(rounds):
        for name, sampler in samplers.items():
            torch.set_num_threads(threads)
            measured[name]["throughput"].append(sampling_throughput(sampler, BATCH))
            torch.set_num_threads(1)
            measured[name]["latency"].append(call_ms(sampler, 1, repeats))
            measured[name]["refill"].append(call_ms(sampler, 4, repeats))
    return {
        name: {
            "settings": samplers[name].checkpoint.config.get("sampling", {}),
            f"trajectories_per_s_batch{BATCH}_threads{threads}": round(float(np.median(m["throughput"]))),
            "one_trajectory_ms_threads1": round(float(np.median(m["latency"])), 2),
            "bank_refill_of_4_ms_threads1": round(float(np.median(m["refill"])), 2),
        }
        for name, m in measured.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke test)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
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
    names = list(dict.fromkeys([DEFAULT_CHECKPOINT, *SHIPPED]))
    names.remove("transfusor_paper")  # the same network as transfusor, slower settings
    speeds = sampler_speeds(
        names, rounds=1 if args.quick else 3, repeats=5 if args.quick else 20, threads=args.threads
    )
    report["sampling"] = speeds
    default = speeds[DEFAULT_CHECKPOINT]
    report["targets"] = {
        f"default ({DEFAULT_CHECKPOINT}) >= {TARGET_THROUGHPUT:g} trajectories/s, batch {BATCH}, "
        f"{args.threads} threads": default[f"trajectories_per_s_batch{BATCH}_threads{args.threads}"]
        >= TARGET_THROUGHPUT,
        f"default <= {TARGET_LATENCY_MS:g} ms for one trajectory, 1 thread": default[
            "one_trajectory_ms_threads1"
        ]
        <= TARGET_LATENCY_MS,
        f"default <= {TARGET_REFILL_MS:g} ms for a bank refill of 4, 1 thread": default[
            "bank_refill_of_4_ms_threads1"
        ]
        <= TARGET_REFILL_MS,
    }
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
