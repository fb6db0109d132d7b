"""Speed and memory of TransfusorHighway-v0 against highway-env's own highway, side by side.

Prints one JSON document:
- steps/s of TransfusorHighway-v0 vs highway-v0 and of TransfusorHighwayFast-v0 vs highway-fast-v0
  with the same traffic settings (highway-env's defaults), the same seeds and the same actions,
  measured in alternating rounds in one run, and their ratios (target: >= 0.9);
- the first reset of a fresh process (checkpoint load included), after importing the libraries
  (target: <= 3 s), and cold (imports of torch and diffusers included);
- peak resident memory of a process that runs 100 steps of each env (target: <= 300 MB above
  highway-env's alone).

Usage: python benchmarks/bench_env.py [--steps 40] [--fast-steps 300] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import numpy as np

import transfusor_env  # noqa: F401  (registers TransfusorHighway-v0)

PAIRS = {
    "highway": ("highway-v0", "TransfusorHighway-v0"),
    "fast": ("highway-fast-v0", "TransfusorHighwayFast-v0"),
}

FIRST_RESET = """
import time, sys
start = time.perf_counter()
import gymnasium as gym, highway_env, transfusor_env
{preload}
imported = time.perf_counter()
env = gym.make("TransfusorHighway-v0")
env.reset(seed=0)
print(time.perf_counter() - imported, imported - start)
"""

# Peak RSS from /proc (VmHWM): getrusage's ru_maxrss survives exec, so a child would report the
# benchmark's own peak.
MEMORY = """
import gymnasium as gym, highway_env, transfusor_env
env = gym.make({env_id!r})
env.reset(seed=0)
for step in range(100):
    _, _, terminated, truncated, _ = env.step(1)
    if terminated or truncated:
        env.reset()
status = open("/proc/self/status").read()
print(int(status.split("VmHWM:")[1].split()[0]) / 1024)
"""


def steps_per_second(env_id: str, steps: int, seed: int) -> float:
    env = gym.make(env_id)
    actions = np.random.default_rng(seed).integers(env.action_space.n, size=steps)
    env.reset(seed=seed)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def run_python(code: str) -> list[float]:
    output = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return [float(value) for value in output.split()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="steps per round of highway-v0 and its twin")
    parser.add_argument("--fast-steps", type=int, default=300, help="steps per round of the fast pair")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per pair")
    args = parser.parse_args()

    speed: dict = {}
    for name, (base, ours) in PAIRS.items():
        steps = args.steps if name == "highway" else args.fast_steps
        totals = {base: [], ours: []}
        for round_ in range(args.rounds):
            for env_id in (base, ours) if round_ % 2 == 0 else (ours, base):
                totals[env_id].append(steps_per_second(env_id, steps, seed=round_))
        speed[name] = {
            base: round(float(np.mean(totals[base])), 2),
            ours: round(float(np.mean(totals[ours])), 2),
            "ratio": round(float(np.mean(totals[ours]) / np.mean(totals[base])), 3),
        }

    after_imports = run_python(FIRST_RESET.format(preload="import torch, diffusers"))[0]
    cold_reset, cold_imports = run_python(FIRST_RESET.format(preload=""))
    memory = {
        env_id: run_python(MEMORY.format(env_id=env_id))[0]
        for env_id in ("highway-v0", "TransfusorHighway-v0")
    }
    report = {
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "steps_per_second": speed,
        "first_reset_s": {
            "after_imports": round(after_imports, 2),
            "cold_including_torch_import": round(cold_reset, 2),
            "imports_before_make": round(cold_imports, 2),
        },
        "peak_rss_mb": {k: round(v, 1) for k, v in memory.items()},
        "rss_above_highway_env_mb": round(memory["TransfusorHighway-v0"] - memory["highway-v0"], 1),
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
