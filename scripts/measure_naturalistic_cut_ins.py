"""How often cut-ins in front of the ego happen in TransfusorHighway-v0's default traffic, and of what kind.

    python scripts/measure_naturalistic_cut_ins.py [--episodes 60] [--workers 1] [--out PATH]

The ego is the ``idm`` reference driver in the benchmark's action space; the traffic is
TransfusorHighway-v0's default (its Transfusor-driven lane changes and cut-ins, and the IDM/MOBIL
vehicles' own lane changes, labelled ``highway-env``). A cut-in is a lane change into the ego's
lane whose vehicle is ahead of the ego when its centre crosses into the lane (bumper gap 0-100 m).
Its gap and relative speed (cutter minus ego, longitudinal) are read, as in the benchmark, at the
start of its lateral movement: the last time, polled once a second, that it was within
LATERAL_ONSET of its origin lane's centre. The JSON (written to a temporary name, then renamed)
is what agents.stress_test weighs its cells with; the package ships one.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "transfusor_env" / "envs" / "naturalistic_cut_ins.json"
POLL_FREQUENCY = 1  # Hz: the env's default decision rate; the traffic is polled then
HISTORY_S = 12.0  # s of each vehicle's past kept to find the start of its lateral movement
MAX_GAP = 100.0  # m, bumper gap at the crossing beyond which a lane change is not a cut-in


def _config() -> dict:
    from transfusor_env.envs.cut_in import TARGET_SPEEDS

    return {
        "action": {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS)},
        "policy_frequency": POLL_FREQUENCY,
    }


def _label(vehicle) -> str:
    from transfusor_env.envs.cut_in import HIGHWAY_ENV_LABEL

    manoeuvre = getattr(vehicle, "manoeuvre", None)
    return str(manoeuvre.label) if manoeuvre is not None else HIGHWAY_ENV_LABEL


def measure_episode(seed: int) -> dict:
    """Cut-ins in front of the ego and the ego's distance in one seeded episode."""
    import gymnasium as gym
    import torch

    import transfusor_env  # noqa: F401
    from transfusor_agents.reference_drivers import IDMDriver
    from transfusor_env.envs.cut_in import LATERAL_ONSET

    torch.set_num_threads(1)
    env = gym.make("TransfusorHighway-v0", config=_config())
    driver = IDMDriver(env)
    obs, _ = env.reset(seed=seed)
    core = env.unwrapped
    ego = core.vehicle
    start_x = float(ego.position[0])
    history: dict[int, deque] = {}
    last_lane: dict[int, int] = {}
    cut_ins, done = [], False
    while not done:
        obs, _, terminated, truncated, _ = env.step(driver(obs))
        done = terminated or truncated
        lane = ego.lane
        ego_s = lane.local_coordinates(ego.position)[0]
        ego_lane = ego.lane_index[2]
        for vehicle in core.road.vehicles:
            if vehicle is ego:
                continue
            s, lateral = lane.local_coordinates(vehicle.position)
            gap = float(s - ego_s - (vehicle.LENGTH + ego.LENGTH) / 2)
            relative_speed = float(vehicle.velocity[0] - ego.velocity[0])
            past = history.setdefault(id(vehicle), deque(maxlen=int(HISTORY_S * POLL_FREQUENCY)))
            previous = last_lane.get(id(vehicle))
            current = vehicle.lane_index[2]
            if (
                previous is not None
                and abs(previous - ego_lane) == 1
                and current == ego_lane
                and 0 < gap <= MAX_GAP
            ):
                # Origin lane centre in the ego lane's frame (lanes are 4 m wide, +y to the right).
                origin = (previous - ego_lane) * lane.width_at(ego_s)
                onset = next((h for h in reversed(past) if abs(h[2] - origin) <= LATERAL_ONSET), past[0])
                cut_ins.append({"label": _label(vehicle), "gap": onset[0], "relative_speed": onset[1]})
            past.append((gap, relative_speed, float(lateral), ego_lane))
            last_lane[id(vehicle)] = current
    env.close()
    return {"seed": seed, "distance_km": (float(ego.position[0]) - start_x) / 1000.0, "cut_ins": cut_ins}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=60, help="seeded episodes 0..N-1")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--out", type=Path, default=OUT, help="output JSON")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.workers < 1:
        print("measure_naturalistic_cut_ins: error: --episodes and --workers must be >= 1", file=sys.stderr)
        return 2
    from tqdm import tqdm

    from transfusor_env.files import atomic_write_text

    started = time.perf_counter()
    with multiprocessing.get_context("forkserver").Pool(args.workers) as pool:
        episodes = list(
            tqdm(pool.imap(measure_episode, range(args.episodes)), total=args.episodes, file=sys.stderr)
        )
    cut_ins = [event for episode in episodes for event in episode["cut_ins"]]
    distance = float(sum(e["distance_km"] for e in episodes))
    labels = sorted({e["label"] for e in cut_ins})
    document = {
        "command": "python scripts/measure_naturalistic_cut_ins.py " + " ".join(argv or sys.argv[1:]),
        "env_id": "TransfusorHighway-v0",
        "config": _config(),
        "ego": "idm",
        "episodes": args.episodes,
        "distance_km": distance,
        "wall_time_s": round(time.perf_counter() - started, 1),
        "cut_ins_per_km": len(cut_ins) / distance,
        "by_label": {label: sum(e["label"] == label for e in cut_ins) for label in labels},
        "gap_quantiles": np.quantile([e["gap"] for e in cut_ins], [0.1, 0.5, 0.9]).round(2).tolist()
        if cut_ins
        else [],
        "relative_speed_quantiles": (
            np.quantile([e["relative_speed"] for e in cut_ins], [0.1, 0.5, 0.9]).round(2).tolist()
            if cut_ins
            else []
        ),
        "cut_ins": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in e.items()} for e in cut_ins],
    }
    atomic_write_text(args.out, json.dumps(document, indent=1) + "\n")
    print(
        f"{len(cut_ins)} cut-ins in {distance:.1f} km ({len(cut_ins) / distance:.2f} per km), "
        f"{args.episodes} episodes, {document['wall_time_s']} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
