"""Realism, controllability, feasibility and memorisation of lane changes given as positions.

Kinematics come from finite differences of the 15 positions at 0.4 s steps, the origin (0, 0)
prepended, exactly as the dataset's increments are defined: v_k = (p_k - p_{k-1}) / dt
(15 values), a_k = (v_k - v_{k-1}) / dt (14), jerk likewise (13).

Controllability labels a trajectory with the dataset's own rules: direction = sign of the final
lateral displacement (as extraction does), aggressiveness = the dataset's thresholds
(mu +- sigma per vehicle type and direction) applied to mean(|v_lat|) / mean(v_lon) from the
velocities above. The stored ratio is measured on the 25 Hz velocities over all 151 frames; the
position-derived one differs from it by a median 1 % and gives the stored aggressiveness for
99.1 % of the default corpus's test split (and train split), so about 1 % of "errors" is the
measuring rule itself, not the model (`data_controllability` reports it for any data).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.stats import wasserstein_distance

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.labelling import AggressivenessThresholds
from transfusor_env.evaluation.coverage import nearest_ade
from transfusor_env.evaluation.results import Controllability, Feasibility, Memorisation
from transfusor_env.labels import AGGRESSIVENESS, DIRECTIONS, LABELS, TIME_STEP, Label, class_indices

MAX_LATERAL_ACCELERATION = 4.0  # m/s^2
MAX_LONGITUDINAL_ACCELERATION = 8.0  # m/s^2
FEATURES: tuple[str, ...] = (
    "lateral_displacement",
    "peak_lateral_speed",
    "peak_lateral_acceleration",
    "mean_longitudinal_speed",
    "peak_jerk",
)
FEATURE_UNITS = {
    "lateral_displacement": "m",
    "peak_lateral_speed": "m/s",
    "peak_lateral_acceleration": "m/s^2",
    "mean_longitudinal_speed": "m/s",
    "peak_jerk": "m/s^3",
}
MEMORISATION_QUANTILES: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)
MEMORISED_BELOW = 0.8  # train_to_test_ratio below which a generator has memorised its training data


def _positions(positions: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1] < 4 or positions.shape[2] != 2:
        raise ValueError(f"positions must have shape (n, 15, 2) in metres, got {positions.shape}")
    return positions


def derivatives(positions: np.ndarray, time_step: float = TIME_STEP) -> tuple[np.ndarray, ...]:
    """(velocity, acceleration, jerk), each (n, k, 2) along (longitudinal, lateral), from positions.

    :param positions: (n, 15, 2) positions in metres, origin excluded
    :param time_step: seconds between points
    """
    positions = _positions(positions)
    velocity = np.diff(positions, axis=1, prepend=np.zeros_like(positions[:, :1])) / time_step
    acceleration = np.diff(velocity, axis=1) / time_step
    jerk = np.diff(acceleration, axis=1) / time_step
    return velocity, acceleration, jerk


def trajectory_speed_ratio(positions: np.ndarray, time_step: float = TIME_STEP) -> np.ndarray:
    """(n,) mean(|v_lat|) / mean(v_lon); +inf where the mean longitudinal speed is not positive.

    :param positions: (n, 15, 2) positions in metres
    :param time_step: seconds between points
    """
    velocity, _, _ = derivatives(positions, time_step)
    mean_lon = velocity[..., 0].mean(axis=1)
    mean_lat = np.abs(velocity[..., 1]).mean(axis=1)
    # A trajectory that does not move forward has no meaningful ratio; +inf labels it "over".
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mean_lon > 0, mean_lat / np.where(mean_lon > 0, mean_lon, 1.0), np.inf)


def features(positions: np.ndarray, time_step: float = TIME_STEP) -> dict[str, np.ndarray]:
    """Per trajectory: the five realism features (see FEATURES and FEATURE_UNITS).

    :param positions: (n, 15, 2) positions in metres
    :param time_step: seconds between points
    """
    positions = _positions(positions)
    velocity, acceleration, jerk = derivatives(positions, time_step)
    return {
        "lateral_displacement": positions[:, -1, 1],
        "peak_lateral_speed": np.abs(velocity[..., 1]).max(axis=1),
        "peak_lateral_acceleration": np.abs(acceleration[..., 1]).max(axis=1),
        "mean_longitudinal_speed": velocity[..., 0].mean(axis=1),
        "peak_jerk": np.linalg.norm(jerk, axis=-1).max(axis=1),
    }


def class_mean(values: Sequence[float | None]) -> float | None:
    """The mean over the classes that have a value (None, "n/a", where none has).

    :param values: one value per class, None where the class has none
    """
    present = [value for value in values if value is not None]
    return float(np.mean(present)) if present else None


def wasserstein_by_class(
    generated: np.ndarray,
    generated_labels: Sequence[str | int] | np.ndarray,
    reference: np.ndarray,
    reference_labels: Sequence[str | int] | np.ndarray,
) -> list[dict]:
    """Per class, the Wasserstein-1 distance of each feature (None = "n/a": a side is empty).

    :param generated: (n, 15, 2) generated positions in metres
    :param generated_labels: (n,) their classes
    :param reference: (m, 15, 2) reference positions in metres
    :param reference_labels: (m,) their classes
    """
    generated_classes = class_indices(generated_labels, "generated labels")
    reference_classes = class_indices(reference_labels, "reference labels")
    mine, theirs = features(generated), features(reference)
    rows = []
    for index, label in enumerate(LABELS):
        g, r = generated_classes == index, reference_classes == index
        rows.append(
            {
                "label": label,
                **{
                    name: float(wasserstein_distance(mine[name][g], theirs[name][r]))
                    if g.any() and r.any()
                    else None
                    for name in FEATURES
                },
            }
        )
    return rows


def label_trajectories(
    positions: np.ndarray,
    vehicle_types: Sequence[str] | np.ndarray,
    thresholds: AggressivenessThresholds,
    time_step: float = TIME_STEP,
) -> tuple[np.ndarray, np.ndarray]:
    """(direction, aggressiveness) per trajectory by the dataset's rules (see module docstring).

    :param positions: (n, 15, 2) positions in metres
    :param vehicle_types: (n,) 'car' or 'truck' (not observable from a trajectory: the requested one)
    :param thresholds: the dataset's aggressiveness thresholds
    :param time_step: seconds between points
    """
    positions = _positions(positions)
    vehicle_types = np.asarray(vehicle_types)
    if len(vehicle_types) != len(positions):
        raise ValueError(f"{len(vehicle_types)} vehicle types for {len(positions)} trajectories")
    direction = np.where(positions[:, -1, 1] > 0, "left", "right")
    ratio = trajectory_speed_ratio(positions, time_step)
    return direction, thresholds.classify(ratio, vehicle_types, direction)


def _confusion(intended: np.ndarray, measured: np.ndarray, levels: Sequence[str]) -> list[list[int]]:
    return [[int(np.sum((intended == a) & (measured == b))) for b in levels] for a in levels]


def controllability(
    positions: np.ndarray,
    labels: Sequence[str | int] | np.ndarray,
    thresholds: AggressivenessThresholds,
    time_step: float = TIME_STEP,
) -> Controllability:
    """Confusion matrices (rows requested, columns measured) and accuracies of direction and aggressiveness.

    ``aggressiveness_accuracy`` counts a trajectory right when its measured level equals the
    requested one; ``aggressiveness_balanced_accuracy`` is the mean recall of the three levels
    (the normal level dominates the counts); ``per_class`` gives the share right per class.

    :param positions: (n, 15, 2) positions in metres
    :param labels: (n,) requested classes
    :param thresholds: the dataset's aggressiveness thresholds
    :param time_step: seconds between points
    """
    classes = class_indices(labels, "labels")
    if len(classes) != len(positions):
        raise ValueError(f"{len(classes)} labels for {len(positions)} trajectories")
    if not len(classes):
        raise ValueError("controllability needs at least one trajectory")
    requested = [Label.from_index(c) for c in classes]
    vehicle_type = np.array([r.vehicle_type for r in requested])
    want_direction = np.array([r.direction for r in requested])
    want_level = np.array([r.aggressiveness for r in requested])
    direction, level = label_trajectories(positions, vehicle_type, thresholds, time_step)
    level_confusion = _confusion(want_level, level, AGGRESSIVENESS)
    recalls = [row[i] / sum(row) for i, row in enumerate(level_confusion) if sum(row)]
    per_class = {}
    for index, label in enumerate(LABELS):
        mine = classes == index
        per_class[label] = (
            {
                "direction": float(np.mean(direction[mine] == want_direction[mine])),
                "aggressiveness": float(np.mean(level[mine] == want_level[mine])),
            }
            if mine.any()
            else None
        )
    return Controllability(
        direction_accuracy=float(np.mean(direction == want_direction)),
        aggressiveness_accuracy=float(np.mean(level == want_level)),
        aggressiveness_balanced_accuracy=float(np.mean(recalls)),
        direction_confusion={
            "levels": list(DIRECTIONS),
            "matrix": _confusion(want_direction, direction, DIRECTIONS),
        },
        aggressiveness_confusion={"levels": list(AGGRESSIVENESS), "matrix": level_confusion},
        per_class=per_class,
    )


def data_controllability(dataset: LaneChangeDataset) -> Controllability:
    """Controllability of a dataset's own trajectories against its stored labels (the rule's ceiling).

    :param dataset: labelled lane changes
    """
    return controllability(dataset.positions, dataset.labels, dataset.thresholds, float(dataset.time_step[0]))


def feasibility(positions: np.ndarray, time_step: float = TIME_STEP) -> Feasibility:
    """Shares with no reversing (v_lon > 0 everywhere), |a_lat| <= 4 m/s^2, |a_lon| <= 8 m/s^2, and all three.

    :param positions: (n, 15, 2) positions in metres
    :param time_step: seconds between points
    """
    velocity, acceleration, _ = derivatives(positions, time_step)
    forward = (velocity[..., 0] > 0).all(axis=1)
    lateral = (np.abs(acceleration[..., 1]) <= MAX_LATERAL_ACCELERATION).all(axis=1)
    longitudinal = (np.abs(acceleration[..., 0]) <= MAX_LONGITUDINAL_ACCELERATION).all(axis=1)
    return Feasibility(
        feasible_share=float(np.mean(forward & lateral & longitudinal)),
        no_reversing_share=float(np.mean(forward)),
        lateral_acceleration_share=float(np.mean(lateral)),
        longitudinal_acceleration_share=float(np.mean(longitudinal)),
    )


def memorisation(
    generated: np.ndarray,
    test: np.ndarray,
    train: np.ndarray,
    quantiles: Sequence[float] = MEMORISATION_QUANTILES,
    seed: int = 0,
) -> Memorisation:
    """Nearest-training-trajectory ADE of generated trajectories beside that of test trajectories.

    ``generated`` and ``test`` are the quantiles of the two distributions of the ADE to the
    nearest training trajectory. The verdict compares like with like: a model that memorised
    its training data lies much nearer to training trajectories than to unseen ones, so
    ``train_to_test_ratio`` = median nearest ADE of the generated set to a random training
    subset of the test split's size / the same to the test split; ``memorised`` is True when it
    is below :data:`MEMORISED_BELOW` (0.8). ``share_below_test_p05`` (share of generated
    trajectories nearer to training than the test's 5 % quantile; 0.05 for a copy of the test
    distribution) is for information.

    :param generated: (n, 15, 2) generated positions in metres
    :param test: (m, 15, 2) held-out positions in metres
    :param train: (k, 15, 2) training positions in metres
    :param quantiles: quantiles of the two distributions to report
    :param seed: seed of the size-matched training subset
    """
    generated_nearest, _ = nearest_ade(generated, train)
    test_nearest, _ = nearest_ade(test, train)
    test_p05 = float(np.quantile(test_nearest, 0.05))
    size = min(len(test), len(train))
    subset = np.asarray(train)[np.random.default_rng(seed).choice(len(train), size, replace=False)]
    to_subset = float(np.median(nearest_ade(generated, subset)[0]))
    to_test = float(np.median(nearest_ade(generated, test)[0]))
    ratio = to_subset / to_test if to_test > 0 else float("inf")
    return Memorisation(
        quantiles=[float(q) for q in quantiles],
        generated=np.quantile(generated_nearest, quantiles).tolist(),
        test=np.quantile(test_nearest, quantiles).tolist(),
        share_below_test_p05=float(np.mean(generated_nearest < test_p05)),
        median_to_train_subset=to_subset,
        median_to_test=to_test,
        train_to_test_ratio=ratio,
        memorised=bool(ratio < MEMORISED_BELOW),
    )
