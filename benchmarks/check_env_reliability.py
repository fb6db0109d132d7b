"""10,000 random-action steps of TransfusorHighwayFast-v0 over 20 seeds: no exception, no NaN in an
observation, no vehicle leaving the road. Prints JSON; exits 1 on any failure.

Usage: python benchmarks/check_env_reliability.py [--steps 10000] [--seeds 20] [--env ID]
Traffic is made busy on purpose: most background vehicles Transfusor-driven, frequent cut-ins.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback

import gymnasium as gym
import numpy as np

import transfusor_env  # noqa: F401

CONFIG = {
    "transfusor": {
        "share": 0.6,
        "truck_share": 0.2,
        "lane_change_rate": 0.1,
        "cut_in": {"probability_per_second": 1.0},
    }
}


def describe(vehicle) -> dict:
    return {
        "class": type(vehicle).__name__,
        "position": [round(float(x), 2) for x in vehicle.position],
        "heading": round(float(vehicle.heading), 3),
        "speed": round(float(vehicle.speed), 2),
        "crashed": bool(vehicle.crashed),
        "following_trajectory": getattr(vehicle, "manoeuvre", None) is not None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--env", default="TransfusorHighwayFast-v0")
    args = parser.parse_args()
    env = gym.make(args.env, config=CONFIG)
    failures, episodes, lane_changes, cut_ins = [], 0, 0, 0
    per_seed = args.steps // args.seeds
    start = time.perf_counter()
    for seed in range(args.seeds):
        actions = np.random.default_rng(seed).integers(env.action_space.n, size=per_seed)
        try:
            env.reset(seed=seed)
            for step, action in enumerate(actions):
                obs, _, terminated, truncated, info = env.step(int(action))
                if not np.all(np.isfinite(obs)):
                    failures.append({"seed": seed, "step": step, "what": "non-finite observation"})
                off_road = [v for v in env.unwrapped.road.vehicles if not v.on_road]
                if off_road:
                    failures.append(
                        {
                            "seed": seed,
                            "step": step,
                            "what": "off the road",
                            "vehicles": [describe(v) for v in off_road],
                        }
                    )
                if terminated or truncated:
                    episodes += 1
                    lane_changes += info["episode_summary"]["lane_changes"]
                    cut_ins += info["episode_summary"]["cut_ins"]
                    env.reset()
        except Exception:  # the check is that nothing raises: report it, with its traceback
            failures.append({"seed": seed, "what": traceback.format_exc(limit=3)})
    report = {
        "env": args.env,
        "steps": per_seed * args.seeds,
        "seeds": args.seeds,
        "episodes": episodes,
        "lane_changes": lane_changes,
        "cut_ins": cut_ins,
        "seconds": round(time.perf_counter() - start, 1),
        "failures": failures[:20],
        "ok": not failures,
    }
    print(json.dumps(report, indent=2))
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
