"""Speed of the Transfusor on this machine; prints one JSON document.

Measures training throughput (trajectories/s through forward + backward + Adam, batch 128);
for each shipped checkpoint at its own sampler settings and on each backend (numpy, the run
time's default, and torch; the CVAE has torch only), sampling throughput in batches of 1024
(``--threads``), the latency of one trajectory and of the environment's bank refill (4
trajectories, one thread), side by side in alternating rounds, with the numpy/torch ratios; and
reads the recorded training wall time of each shipped checkpoint. The targets are the default
checkpoint's on the default backend (what from_checkpoint() loads).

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
from transfusor_env.generation.sampler import BACKENDS, TrajectorySampler
from transfusor_env.generation.train import machine_info
from transfusor_env.model import parameter_count

TARGET_THROUGHPUT = 1000.0  # trajectories/s of the default sampler in batches, 2 threads
TARGET_LATENCY_MS = 10.0  # one trajectory, one thread
TARGET_REFILL_MS = 15.0  # the environment's bank refill (4 trajectories), one thread
BATCH = 1024
LATENCY = "one_trajectory_ms_threads1"
REFILL = "bank_refill_of_4_ms_threads1"
THROUGHPUT = f"trajectories_per_s_batch{BATCH}"  # at --threads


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


def sampler_speeds(runs: list[tuple[str, str]], rounds: int, repeats: int, threads: int) -> dict:
    """Throughput (batch, ``threads``), latency and refill (one thread) per (checkpoint, backend),
    in alternating rounds so that a busy machine slows every one alike; medians of rounds."""
    samplers = {run: TrajectorySampler.from_checkpoint(run[0], backend=run[1]) for run in runs}
    for sampler in samplers.values():  # warm-up
        sampler.sample("car-left-normal", n=64, seed=0)
    measured = {run: {"throughput": [], "latency": [], "refill": []} for run in runs}
    for _ in range(rounds):
        for run, sampler in samplers.items():
            sampler.set_num_threads(threads)
            measured[run]["throughput"].append(sampling_throughput(sampler, BATCH))
            sampler.set_num_threads(1)
            measured[run]["latency"].append(call_ms(sampler, 1, repeats))
            measured[run]["refill"].append(call_ms(sampler, 4, repeats))
    report: dict = {}
    for (name, backend), m in measured.items():
        entry = report.setdefault(
            name, {"settings": samplers[name, backend].checkpoint.config.get("sampling", {})}
        )
        entry[backend] = {
            THROUGHPUT: round(float(np.median(m["throughput"]))),
            LATENCY: round(float(np.median(m["latency"])), 2),
            REFILL: round(float(np.median(m["refill"])), 2),
        }
    for entry in report.values():
        if "numpy" in entry and "torch" in entry:
            numpy, torch_ = entry["numpy"], entry["torch"]
            entry["numpy_speed-up_over_torch"] = {
                THROUGHPUT: round(numpy[THROUGHPUT] / torch_[THROUGHPUT], 2),
                LATENCY: round(torch_[LATENCY] / numpy[LATENCY], 2),
                REFILL: round(torch_[REFILL] / numpy[REFILL], 2),
            }
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=2, help="CPU threads of training and of the batch throughput"
    )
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
    # transfusor_paper: the same network as transfusor, slower settings
    runs = [(name, backend) for name in (DEFAULT_CHECKPOINT, "transfusor_distilled") for backend in BACKENDS]
    speeds = sampler_speeds(
        [*runs, ("cvae", "torch")],
        rounds=1 if args.quick else 3,
        repeats=5 if args.quick else 20,
        threads=args.threads,
    )
    report["sampling"] = speeds
    default = speeds[DEFAULT_CHECKPOINT][BACKENDS[0]]
    throughput = default[THROUGHPUT]
    report["targets"] = {
        f"default ({DEFAULT_CHECKPOINT}, {BACKENDS[0]}) >= {TARGET_THROUGHPUT:g} trajectories/s, "
        f"batch {BATCH}, {args.threads} threads": throughput >= TARGET_THROUGHPUT,
        f"default <= {TARGET_LATENCY_MS:g} ms for one trajectory, 1 thread": default[LATENCY]
        <= TARGET_LATENCY_MS,
        f"default <= {TARGET_REFILL_MS:g} ms for a bank refill of 4, 1 thread": default[REFILL]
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
