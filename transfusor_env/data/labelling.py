"""Aggressiveness from the speed ratio, and the paper's Table 1 statistics.

speed ratio = mean(|v_lat|) / mean(v_lon) over a lane-change window. The thresholds are
mu - sigma and mu + sigma of the speed ratio per (vehicle type, direction), computed on the
data a model is trained on, so that a test split is labelled with its training split's rules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfusor_env.labels import AGGRESSIVENESS, DIRECTIONS, VEHICLE_TYPES


def speed_ratio(lateral_velocity: np.ndarray, longitudinal_velocity: np.ndarray) -> np.ndarray:
    """mean(|v_lat|) / mean(v_lon) along the last axis."""
    mean_lon = np.mean(longitudinal_velocity, axis=-1)
    if np.any(mean_lon <= 0):
        raise ValueError("mean longitudinal speed must be positive to form a speed ratio")
    return np.mean(np.abs(lateral_velocity), axis=-1) / mean_lon


@dataclass(frozen=True)
class AggressivenessThresholds:
    """mu and sigma of the speed ratio per (vehicle type, direction)."""

    mean: dict[tuple[str, str], float]
    std: dict[tuple[str, str], float]

    @classmethod
    def fit(
        cls, ratios: np.ndarray, vehicle_types: np.ndarray, directions: np.ndarray
    ) -> AggressivenessThresholds:
        """Compute mu and sigma (population std, ddof=0) per group present in the data."""
        mean, std = {}, {}
        for vehicle_type in VEHICLE_TYPES:
            for direction in DIRECTIONS:
                mask = (vehicle_types == vehicle_type) & (directions == direction)
                if mask.any():
                    mean[vehicle_type, direction] = float(np.mean(ratios[mask]))
                    std[vehicle_type, direction] = float(np.std(ratios[mask]))
        return cls(mean, std)

    def classify(self, ratios: np.ndarray, vehicle_types: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Aggressiveness level per lane change: 'less' < mu - sigma <= 'normal' <= mu + sigma < 'over'."""
        levels = np.full(len(ratios), "normal", dtype="<U6")
        for (vehicle_type, direction), mu in self.mean.items():
            sigma = self.std[vehicle_type, direction]
            mask = (vehicle_types == vehicle_type) & (directions == direction)
            levels[mask & (ratios < mu - sigma)] = "less"
            levels[mask & (ratios > mu + sigma)] = "over"
        missing = {
            (str(t), str(d))
            for t, d in zip(vehicle_types, directions, strict=True)
            if (t, d) not in self.mean
        }
        if missing:
            raise ValueError(
                f"no aggressiveness thresholds for {sorted(missing)}; "
                f"thresholds exist for {sorted(self.mean)}"
            )
        return levels

    def to_json(self) -> list[dict]:
        return [
            {"vehicle_type": t, "direction": d, "mean": self.mean[t, d], "std": self.std[t, d]}
            for t, d in sorted(self.mean)
        ]

    @classmethod
    def from_json(cls, rows: list[dict]) -> AggressivenessThresholds:
        mean = {(r["vehicle_type"], r["direction"]): float(r["mean"]) for r in rows}
        std = {(r["vehicle_type"], r["direction"]): float(r["std"]) for r in rows}
        return cls(mean, std)


def table1_rows(
    ratios: np.ndarray, vehicle_types: np.ndarray, directions: np.ndarray, levels: np.ndarray
) -> list[dict]:
    """The rows of the paper's Table 1, in its order (left then right, truck then car)."""
    rows = []
    for direction in DIRECTIONS:
        for vehicle_type in reversed(VEHICLE_TYPES):
            mask = (vehicle_types == vehicle_type) & (directions == direction)
            group = ratios[mask]
            row = {
                "direction": direction,
                "vehicle_type": vehicle_type,
                "mean": float(np.mean(group)) if group.size else float("nan"),
                "std": float(np.std(group)) if group.size else float("nan"),
                "count": int(mask.sum()),
            }
            for level in AGGRESSIVENESS:
                row[level] = int(np.sum(mask & (levels == level)))
            rows.append(row)
    return rows


def format_table1(rows: list[dict], title: str = "") -> str:
    """Markdown table in the layout of the paper's Table 1."""
    lines = [f"**{title}**", ""] if title else []
    lines += [
        "| Direction | Veh. type | Avg. speed ratio | Std. speed ratio | # of trajs "
        "| # by aggressiveness (less, normal, over) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['direction']} | {r['vehicle_type']} | {r['mean']:.4f} | {r['std']:.4f} "
            f"| {r['count']} | ({r['less']}, {r['normal']}, {r['over']}) |"
        )
    return "\n".join(lines)
