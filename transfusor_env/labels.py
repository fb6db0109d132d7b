"""The 12 lane-change classes: vehicle type x direction x aggressiveness.

The class index order is fixed (it is stored in every dataset and checkpoint):
vehicle type, then direction, then aggressiveness, each in the order below.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

VEHICLE_TYPES: tuple[str, ...] = ("car", "truck")
DIRECTIONS: tuple[str, ...] = ("left", "right")
AGGRESSIVENESS: tuple[str, ...] = ("less", "normal", "over")

# s between the points of a lane-change sample: highD's 25 Hz, every 10th frame.
TIME_STEP = 0.4

# One colour per aggressiveness level everywhere (renders, figures, stress-test plots), RGB 0-255.
AGGRESSIVENESS_COLOURS: dict[str, tuple[int, int, int]] = {
    "less": (60, 180, 75),
    "normal": (70, 130, 230),
    "over": (230, 60, 40),
}

# The paper also calls the levels low/normal/high.
AGGRESSIVENESS_ALIASES: dict[str, str] = {"low": "less", "high": "over"}


@dataclass(frozen=True, order=True)
class Label:
    """One lane-change class, e.g. ``Label("car", "left", "over")``."""

    vehicle_type: str
    direction: str
    aggressiveness: str

    def __post_init__(self) -> None:
        for value, choices, what in (
            (self.vehicle_type, VEHICLE_TYPES, "vehicle type"),
            (self.direction, DIRECTIONS, "direction"),
            (self.aggressiveness, AGGRESSIVENESS, "aggressiveness"),
        ):
            if value not in choices:
                raise ValueError(f"unknown {what} {value!r}; valid choices: {', '.join(choices)}")

    @classmethod
    def parse(cls, text: str | Label) -> Label:
        """Parse ``"car-left-over"`` (aliases ``low``/``high`` accepted) into a Label."""
        if isinstance(text, Label):
            return text
        parts = str(text).strip().lower().split("-")
        if len(parts) != 3:
            raise ValueError(
                f"bad label {text!r}: expected 'vehicle_type-direction-aggressiveness', "
                f"one of: {', '.join(LABELS)}"
            )
        vehicle_type, direction, aggressiveness = parts
        aggressiveness = AGGRESSIVENESS_ALIASES.get(aggressiveness, aggressiveness)
        try:
            return cls(vehicle_type, direction, aggressiveness)
        except ValueError as error:
            raise ValueError(f"bad label {text!r}: {error}") from None

    @property
    def index(self) -> int:
        """Position of this class in :data:`LABELS`."""
        return LABELS.index(str(self))

    @classmethod
    def from_index(cls, index: int) -> Label:
        if not 0 <= int(index) < len(LABELS):
            raise ValueError(f"class index {index} out of range 0..{len(LABELS) - 1}")
        return cls.parse(LABELS[int(index)])

    def __str__(self) -> str:
        return f"{self.vehicle_type}-{self.direction}-{self.aggressiveness}"


LABELS: tuple[str, ...] = tuple(
    "-".join(parts) for parts in itertools.product(VEHICLE_TYPES, DIRECTIONS, AGGRESSIVENESS)
)


def level_colour(level: str) -> str:
    """Matplotlib colour (hex) of an aggressiveness level.

    :param level: 'less', 'normal' or 'over'
    """
    red, green, blue = AGGRESSIVENESS_COLOURS[level]
    return f"#{red:02x}{green:02x}{blue:02x}"


def class_indices(labels: Sequence[str | int] | np.ndarray, what: str = "labels") -> np.ndarray:
    """Class indices into LABELS from class strings or indices; unknown classes are an error.

    The one translation of labels into class indices: :attr:`Label.index` for one label, this
    for many.

    :param labels: class strings such as ``"car-left-over"`` or integer class indices
    :param what: name of the argument, for error messages
    """
    labels = np.asarray(labels)
    if labels.dtype.kind in "iu":
        bad = sorted(set(labels[(labels < 0) | (labels >= len(LABELS))].tolist()))
        if bad:
            raise ValueError(f"{what} has class indices {bad} outside 0..{len(LABELS) - 1}")
        return labels.astype(np.int64)
    indices = np.empty(len(labels), dtype=np.int64)
    for value in set(labels.tolist()):
        try:
            index = Label.parse(value).index
        except ValueError:
            raise ValueError(
                f"{what} has the unknown class {value!r}; valid classes: {', '.join(LABELS)}"
            ) from None
        indices[labels == value] = index
    return indices
