"""Fit the synthetic generator's lane-change profiles to the paper's Table 1 (fixed window).

For each (vehicle type, direction) it searches the speed and duration distributions of
``transfusor_env.data.synthetic.LaneChangeProfile`` so that the speed ratios the generator's
own lane-change model produces over the 6 s window match the paper's mean, std and shares of
less/normal/over, with weak priors that keep speeds and durations realistic. It prints the
fitted profiles in the form of ``FITTED_PROFILES`` in ``transfusor_env/data/synthetic/settings.py``;
paste them there, then confirm on the full pipeline with ``python benchmarks/bench_data.py``
(which runs synth, extract and stats).

The search starts from the current ``PROFILES``, so a rerun refines them. The shares are step
functions of the parameters and Nelder-Mead can stall: truck-right, whose Table 1 row is
left-skewed (15.7 % less, 13.8 % over), needed a start with short, widely spread durations
(median 4 s, log sigma 0.5), where the window saturates for quick changes and only slow ones
reach the lower tail.

Usage: python scripts/fit_synthetic_profiles.py [--n 8000] --table TABLE1.json
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import optimize

from transfusor_env.data.synthetic import (
    DEFAULT_SETTINGS,
    PROFILES,
    LaneChangeProfile,
    fixed_window_speed_ratio,
)

# Realistic centres (m/s, log sigma, s) and widths of the priors.
SPEED_PRIOR = {"car": (31.0, 4.0), "truck": (23.0, 2.5)}
SPEED_SIGMA_PRIOR = (0.10, 0.05)
DURATION_PRIOR = (5.0, 2.0)
# The LaneChangeProfile fields the search fits, in the order of FITTED_PROFILES' values.
FITTED_FIELDS = (
    "speed_median",
    "speed_log_sigma",
    "slow_share",
    "slow_speed_median",
    "duration_median",
    "duration_log_sigma",
)


def ratio_statistics(ratios: np.ndarray) -> tuple[float, float, float, float]:
    mean, std = ratios.mean(), ratios.std()
    return mean, std, np.mean(ratios < mean - std), np.mean(ratios > mean + std)


def fit_profile(base: LaneChangeProfile, vehicle_type: str, target: dict, n: int) -> LaneChangeProfile:
    goal = (target["mean"], target["std"], target["less"] / target["count"], target["over"] / target["count"])

    def profile_of(q: np.ndarray) -> LaneChangeProfile:
        return replace(
            base,
            speed_median=float(q[0]),
            speed_log_sigma=float(abs(q[1])),
            slow_share=float(np.clip(q[2], 0.0, 0.4)),
            slow_speed_median=float(np.clip(q[3], 6.0, 25.0)),
            duration_median=float(np.clip(q[4], 2.0, 12.0)),
            duration_log_sigma=float(np.clip(abs(q[5]), 0.05, 1.0)),
        )

    def loss(q: np.ndarray) -> float:
        profile = profile_of(q)
        stats = ratio_statistics(
            fixed_window_speed_ratio(profile, n, DEFAULT_SETTINGS, np.random.default_rng(7))
        )
        speed_centre, speed_width = SPEED_PRIOR[vehicle_type]
        return (
            ((stats[0] - goal[0]) / (0.03 * goal[0])) ** 2
            + ((stats[1] - goal[1]) / (0.08 * goal[1])) ** 2
            + ((stats[2] - goal[2]) / 0.01) ** 2
            + ((stats[3] - goal[3]) / 0.01) ** 2
            + ((profile.speed_median - speed_centre) / speed_width) ** 2
            + ((profile.speed_log_sigma - SPEED_SIGMA_PRIOR[0]) / SPEED_SIGMA_PRIOR[1]) ** 2
            + ((profile.duration_median - DURATION_PRIOR[0]) / DURATION_PRIOR[1]) ** 2
        )

    start = np.array([getattr(base, name) for name in FITTED_FIELDS])
    result = optimize.minimize(
        loss, start, method="Nelder-Mead", options={"maxiter": 800, "xatol": 1e-3, "fatol": 1e-3}
    )
    profile = profile_of(result.x)
    stats = ratio_statistics(fixed_window_speed_ratio(profile, n, DEFAULT_SETTINGS, np.random.default_rng(8)))
    print(
        f"# {vehicle_type}: loss {result.fun:.3f}; got mean {stats[0]:.4f} std {stats[1]:.4f} "
        f"less {stats[2]:.3f} over {stats[3]:.3f}; "
        f"want {goal[0]:.4f} {goal[1]:.4f} {goal[2]:.3f} {goal[3]:.3f}"
    )
    return profile


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=8000, help="simulated lane changes per evaluation")
    parser.add_argument(
        "--table",
        required=True,
        help="the paper's Table 1 of real highD as JSON (fixed_window.rows: per vehicle type and direction)",
    )
    parser.add_argument("--only", default=None, help="fit one row, e.g. truck-left")
    args = parser.parse_args()
    rows = json.loads(Path(args.table).read_text())["fixed_window"]["rows"]
    fitted = {}
    for row in rows:
        key = (row["vehicle_type"], row["direction"])
        if args.only and args.only != "-".join(key):
            continue
        fitted[key] = fit_profile(
            replace(PROFILES[key], count=row["count"]), row["vehicle_type"], row, args.n
        )
        p = fitted[key]
        print(
            f'    ("{key[0]}", "{key[1]}"): ({p.speed_median:.2f}, {p.speed_log_sigma:.3f}, '
            f"{p.slow_share:.3f}, {p.slow_speed_median:.2f}, {p.duration_median:.2f}, "
            f"{p.duration_log_sigma:.3f}),",
            flush=True,
        )


if __name__ == "__main__":
    main()
