"""Lateral acceleration and jerk of the followed lane-change path against the corpus's own.

At the simulation frequency (15 Hz, highway-env's default), for the same trajectories:

- corpus: the synthetic generator's lateral motion of each (vehicle type, direction) profile
  (transfusor_env.data.synthetic: logistic change plus lane-keeping sway, noise-free), over the
  6 s window around the crossing;
- followed: Transfusor samples (the test split's classes and initial speeds) turned into the
  path a TransfusorVehicle follows (transfusor_env.envs.vehicles.follow_path), from lane keeping
  (lateral speed and acceleration 0) on a straight lane 3.75 m wide;
- interpolated: the same samples through the interpolating cubic spline the environment used
  before (first derivative clamped at both ends), for comparison.

Reports percentiles of the peak |lateral acceleration| and peak |lateral jerk| over the
manoeuvre, the lateral-acceleration step at the start and at the hand-over, and the followed
path's miss of the sampled points; writes the figure (CDFs and one example) to --figure.

    python benchmarks/bench_lane_change_path.py [--n 300] [--figure docs/lane_change_path.png]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from scipy.interpolate import CubicSpline

from transfusor_env.data.corpus import build_default_corpus
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.synthetic import DEFAULT_SETTINGS, PROFILES, changer_lateral, sample_changers
from transfusor_env.envs.vehicles import complete_lane_change, follow_path
from transfusor_env.files import atomic_write
from transfusor_env.generation.sampler import TrajectorySampler
from transfusor_env.labels import LABELS, TIME_STEP, Label

DT = 1 / 15  # s, highway-env's default simulation frequency
LANE_WIDTH = 3.75  # m
PERCENTILES = (50, 90, 99)


def lateral_kinematics(lateral: np.ndarray, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """(acceleration, jerk) by finite differences of (n, k) lateral positions at dt."""
    acceleration = np.diff(lateral, 2, axis=-1) / dt**2
    return acceleration, np.diff(acceleration, axis=-1) / dt


def corpus_lateral(n_per_profile: int, seed: int) -> np.ndarray:
    """(n, 91) lateral positions of the corpus's lane changes at 15 Hz over the 6 s window."""
    rng = np.random.default_rng(seed)
    t = np.arange(-3.0, 3.0 + 1e-9, DT)
    rows = []
    for (_, direction), profile in PROFILES.items():
        draws = sample_changers(profile, n_per_profile, DEFAULT_SETTINGS, rng)
        shift = np.full(n_per_profile, LANE_WIDTH if direction == "left" else -LANE_WIDTH)
        position, _ = changer_lateral(draws, shift, t)
        rows.append(position)
    return np.concatenate(rows)


def interpolated_lateral(trajectory: np.ndarray, needed_left: float, speed: float) -> np.ndarray:
    """The environment's former path: an interpolating cubic spline through the knots."""
    times, forward, left = complete_lane_change(trajectory, needed_left)
    end_rate = [(forward[-1] - forward[-2]) / TIME_STEP, 0.0]
    spline = CubicSpline(times, np.stack([forward, left], axis=1), bc_type=((1, [speed, 0.0]), (1, end_rate)))
    return spline(np.arange(0.0, times[-1] + 1e-9, DT))[:, 1]


def percentiles(values: np.ndarray) -> dict:
    return {f"p{p}": round(float(np.percentile(values, p)), 3) for p in PERCENTILES}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="sampled lane changes")
    parser.add_argument("--checkpoint", default=None, help="checkpoint (default: the shipped default)")
    parser.add_argument("--corpus", default=None, help="default corpus folder (None: the cache)")
    parser.add_argument("--figure", default=None, help="PNG to write (CDFs and an example)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    test = LaneChangeDataset.load(build_default_corpus(args.corpus)["test"])
    chosen = np.random.default_rng(0).choice(len(test), min(args.n, len(test)), replace=False)
    sampler = TrajectorySampler.from_checkpoint(args.checkpoint)
    speeds = test.initial_speed[chosen]
    samples = sampler.sample(
        [LABELS[c] for c in test.labels[chosen]],
        initial_speed=speeds if sampler.speed_conditioned else None,
        seed=0,
    )
    followed, interpolated, misses, start_steps, end_steps = [], [], [], [], []
    for trajectory, label_index, speed in zip(samples, test.labels[chosen], speeds, strict=True):
        direction = Label.from_index(int(label_index)).direction
        needed = LANE_WIDTH if direction == "left" else -LANE_WIDTH
        speed = float(trajectory[0, 0] / TIME_STEP) if not sampler.speed_conditioned else float(speed)
        grid, path, _ = follow_path(trajectory, needed, np.array([speed, 0.0]), 0.0, DT)
        knots_t, _, knots_left = complete_lane_change(trajectory, needed)
        misses.append(np.abs(np.interp(knots_t, grid, path[:, 1]) - knots_left).max())
        # Lane keeping before (lateral 0) and after (the target centre): the lateral accelerations
        # at the start and at the hand-over instants are the steps a follower would feel.
        lateral = np.concatenate([[0.0, 0.0], path[:, 1], [needed, needed]])
        acceleration, jerk = lateral_kinematics(lateral)
        followed.append((np.abs(acceleration).max(), np.abs(jerk).max()))
        start_steps.append(abs(acceleration[1]))
        end_steps.append(abs(acceleration[-2]))
        old = interpolated_lateral(trajectory, needed, speed)
        old_acceleration, old_jerk = lateral_kinematics(np.concatenate([[0.0, 0.0], old, [needed, needed]]))
        interpolated.append(
            (
                np.abs(old_acceleration).max(),
                np.abs(old_jerk).max(),
                abs(old_acceleration[1]),
                abs(old_acceleration[-2]),
            )
        )
    followed, interpolated = np.array(followed), np.array(interpolated)
    corpus = corpus_lateral(max(args.n // 4, 1), seed=0)
    corpus_acceleration, corpus_jerk = lateral_kinematics(corpus)
    corpus_peaks = np.stack(
        [np.abs(corpus_acceleration).max(axis=1), np.abs(corpus_jerk).max(axis=1)], axis=1
    )
    report = {
        "simulation_frequency_hz": round(1 / DT),
        "checkpoint": str(sampler.checkpoint.path),
        "n": len(samples),
        "peak_lateral_acceleration_m_s2": {
            "corpus": percentiles(corpus_peaks[:, 0]),
            "followed": percentiles(followed[:, 0]),
            "interpolated (before)": percentiles(interpolated[:, 0]),
        },
        "peak_lateral_jerk_m_s3": {
            "corpus": percentiles(corpus_peaks[:, 1]),
            "followed": percentiles(followed[:, 1]),
            "interpolated (before)": percentiles(interpolated[:, 1]),
        },
        "lateral_acceleration_step_at_start_m_s2": {
            "followed": percentiles(np.array(start_steps)),
            "interpolated (before)": percentiles(interpolated[:, 2]),
        },
        "lateral_acceleration_step_at_hand_over_m_s2": {
            "followed": percentiles(np.array(end_steps)),
            "interpolated (before)": percentiles(interpolated[:, 3]),
        },
        "followed_path_max_miss_of_sampled_points_m": percentiles(np.array(misses)),
    }
    print(json.dumps(report, indent=2))
    if args.figure:
        write_figure(
            args.figure, corpus_peaks, followed, interpolated, samples[0], speeds[0], test.labels[chosen][0]
        )


def write_figure(figure_path, corpus_peaks, followed, interpolated, trajectory, speed, label_index) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    for column, (axis, title) in enumerate(
        zip(axes[:2], ("peak |lateral acceleration| (m/s$^2$)", "peak |lateral jerk| (m/s$^3$)"), strict=True)
    ):
        for values, name in (
            (corpus_peaks[:, column], "corpus"),
            (followed[:, column], "followed (now)"),
            (interpolated[:, column], "interpolated (before)"),
        ):
            ordered = np.sort(values)
            axis.plot(ordered, np.linspace(0, 1, len(ordered)), label=name)
        axis.set_xscale("log")
        axis.set_xlabel(title)
        axis.set_ylabel("share of lane changes")
        axis.legend()
    direction = Label.from_index(int(label_index)).direction
    needed = LANE_WIDTH if direction == "left" else -LANE_WIDTH
    grid, path, _ = follow_path(trajectory, needed, np.array([float(speed), 0.0]), 0.0, DT)
    acceleration, _ = lateral_kinematics(np.concatenate([[0.0, 0.0], path[:, 1]]))
    old = interpolated_lateral(trajectory, needed, float(speed))
    old_acceleration, _ = lateral_kinematics(np.concatenate([[0.0, 0.0], old]))
    time_axis = np.arange(-1, len(grid) - 1) * DT
    axes[2].plot(time_axis, acceleration, label="followed (now)")
    axes[2].plot(time_axis, old_acceleration, label="interpolated (before)")
    axes[2].set_xlabel("time from the start of the manoeuvre (s)")
    axes[2].set_ylabel("lateral acceleration (m/s$^2$), 15 Hz")
    axes[2].legend()
    figure.tight_layout()
    atomic_write(figure_path, lambda temporary: figure.savefig(temporary, dpi=100))
    plt.close(figure)


if __name__ == "__main__":
    main()
