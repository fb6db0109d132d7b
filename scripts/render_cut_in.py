"""Render a frame of an aggressive cut-in in TransfusorHighway-v0 (the README's picture).

Usage: python scripts/render_cut_in.py [--out docs/cut_in.png] [--seed 0]
The ego is orange (agents/cut_in_render.py: highway-env's green is the ``less`` level's);
Transfusor-driven vehicles are lilac when lane keeping and, while they follow a sampled lane
change, green (less), blue (normal) or red (over); IDM traffic is highway-env's light blue. A
legend below the road names each colour.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import matplotlib
from matplotlib.patches import Patch

import transfusor_env  # noqa: F401
from transfusor_agents.cut_in_render import legend_entries, paint_ego

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/cut_in.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = {
        "screen_width": 900,
        "screen_height": 200,
        "scaling": 6.0,
        "vehicles_count": 15,
        "transfusor": {
            "share": 1.0,
            "label_mix": {"aggressiveness": {"over": 1.0}},
            "cut_in": {"probability_per_second": 3.0},
        },
    }
    env = gym.make("TransfusorHighway-v0", render_mode="rgb_array", config=config)
    for seed in range(args.seed, args.seed + 50):
        env.reset(seed=seed)
        paint_ego(env)
        for _ in range(12):
            _, _, terminated, truncated, info = env.step(1)
            live = [c for c in info["cut_ins"] if not c["finished"]]
            if live:
                env.step(1)
                frame = env.render()
                figure = plt.figure(figsize=(9, 2), dpi=100)
                plt.imshow(frame)
                plt.axis("off")
                plt.title(f"cut-in {live[0]['label']} in front of the ego (seed {seed})", fontsize=9)
                handles = [Patch(facecolor=[c / 255 for c in colour], edgecolor="black", label=name)
                           for name, colour in legend_entries()]  # fmt: skip
                figure.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7,
                              frameon=False, bbox_to_anchor=(0.5, -0.08))  # fmt: skip
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                figure.savefig(args.out, bbox_inches="tight")
                print(f"wrote {args.out}: seed {seed}, {live[0]}")
                return
            if terminated or truncated:
                break
    raise SystemExit("no cut-in found in 50 seeds")


if __name__ == "__main__":
    main()
