"""Which lane-change labels Transfusor-driven vehicles use: weights over the 12 classes.

A mix is given either per class (``{"car-left-over": 2.0, "truck-right-normal": 1.0}``) or per
factor (``{"aggressiveness": {"over": 1.0}}``): a factor mix multiplies the naturalistic weights
by the given level weights (levels left out weigh 0), so unspecified factors keep their
naturalistic proportions. ``None`` is the naturalistic mix itself.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from transfusor_env.labels import (
    AGGRESSIVENESS,
    AGGRESSIVENESS_ALIASES,
    DIRECTIONS,
    LABELS,
    VEHICLE_TYPES,
    Label,
)
from transfusor_env.paper import TABLE1_COUNTS

# The naturalistic mix weighs each class by its count in the paper's Table 1.
NATURALISTIC_WEIGHTS = np.array(
    [TABLE1_COUNTS[label.vehicle_type, label.direction][AGGRESSIVENESS.index(label.aggressiveness)]
     for label in map(Label.parse, LABELS)],
    dtype=np.float64,
)  # fmt: skip
FACTORS: dict[str, tuple[str, ...]] = {
    "vehicle_type": VEHICLE_TYPES,
    "direction": DIRECTIONS,
    "aggressiveness": AGGRESSIVENESS,
}


def check_weight(value: object, where: str) -> float:
    """A label weight: a finite number >= 0 (not a bool), as a float; ValueError naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
        raise ValueError(f"{where} must be a finite number >= 0, got {value!r}")
    return float(value)


def check_weight_total(total: float, what: str, item: str = "class") -> None:
    """The sum of finite weights >= 0 is finite (weights near the float maximum overflow) and > 0.

    :param what: the setting, for the message (e.g. ``label_mix {...}``)
    :param item: what a weight belongs to, for the message
    """
    if not np.isfinite(total):
        raise ValueError(
            f"{what}: the weights sum to {total} (float overflow); only their ratios "
            "matter, so scale them down"
        )
    if total <= 0:
        raise ValueError(f"{what} gives every {item} weight 0")


def parse_label_mix(spec: Mapping | None) -> np.ndarray:
    """Probabilities over :data:`LABELS` (summing to 1) from a per-class or per-factor mix (see the
    module docstring)."""
    if spec is None:
        return NATURALISTIC_WEIGHTS / NATURALISTIC_WEIGHTS.sum()
    if not isinstance(spec, Mapping) or not spec:
        raise ValueError(f"label_mix must be None or a non-empty dict, got {spec!r}")
    keys = set(spec)
    if keys <= set(FACTORS):
        weights = NATURALISTIC_WEIGHTS.copy()
        for factor, levels in spec.items():
            if not isinstance(levels, Mapping):
                raise ValueError(f"label_mix[{factor!r}] must be a dict of level -> weight, got {levels!r}")
            level_weight = {}
            for level, value in levels.items():
                name = AGGRESSIVENESS_ALIASES.get(level, level) if factor == "aggressiveness" else level
                if name not in FACTORS[factor]:
                    raise ValueError(
                        f"unknown {factor} {level!r} in label_mix; valid: {', '.join(FACTORS[factor])}"
                    )
                level_weight[name] = check_weight(value, f"label_mix weight for {factor}={level}")
            factor_of_class = [getattr(Label.parse(label), factor) for label in LABELS]
            with np.errstate(over="ignore"):  # an overflow is reported below, as an error
                weights *= np.array([level_weight.get(level, 0.0) for level in factor_of_class])
    else:
        weights = np.zeros(len(LABELS))
        for label, value in spec.items():
            try:
                index = Label.parse(label).index
            except ValueError:
                raise ValueError(
                    f"label_mix key {label!r} is neither a class ({', '.join(LABELS)}) "
                    f"nor a factor ({', '.join(FACTORS)})"
                ) from None
            weights[index] = check_weight(value, f"label_mix weight for {label}")
    with np.errstate(over="ignore"):  # an overflow is reported below, as an error
        total = weights.sum()
    check_weight_total(total, f"label_mix {spec!r}")
    # Only ratios matter: normalised, the weights' partial sums cannot overflow either.
    return weights / total


def aggressiveness_probabilities(weights: np.ndarray, vehicle_type: str, direction: str) -> np.ndarray | None:
    """P(less, normal, over) for a vehicle type and direction under a mix; None where all weigh 0."""
    indices = [Label(vehicle_type, direction, level).index for level in AGGRESSIVENESS]
    conditional = weights[indices]
    total = conditional.sum()
    return conditional / total if total > 0 else None
