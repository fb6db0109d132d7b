"""Facts from the Transfusor paper that the project reproduces or reports beside its own numbers.

Each is measured on real highD, which the project cannot ship: Table 1 shapes the synthetic
corpus and the naturalistic label mix, Table 2 is printed beside the evaluation's coverage for
orientation only.
"""

from __future__ import annotations

# Table 1 (real highD, fixed window): lane changes per (vehicle type, direction) and their
# (less, normal, over) split.
TABLE1_COUNTS: dict[tuple[str, str], tuple[int, int, int]] = {
    ("truck", "left"): (2, 384, 24),
    ("car", "left"): (130, 2733, 188),
    ("truck", "right"): (58, 260, 51),
    ("car", "right"): (206, 3271, 268),
}

# Table 2: per class (cvae c1, c2, transfusor c1, c2) at ADE 0.5 m, then the same at 1.0 m.
TABLE2: dict[str, tuple[float, ...]] = {
    "car-left-less": (0.02, 1.00, 0.18, 0.34, 0.02, 1.00, 0.58, 0.74),
    "car-left-normal": (0.01, 1.00, 0.61, 0.94, 0.05, 1.00, 0.71, 0.98),
    "car-left-over": (0.01, 0.94, 0.06, 0.50, 0.03, 1.00, 0.41, 0.74),
    "car-right-less": (0.01, 1.00, 0.28, 0.68, 0.07, 1.00, 0.73, 0.90),
    "car-right-normal": (0.02, 1.00, 0.27, 0.96, 0.07, 1.00, 0.72, 0.98),
    "car-right-over": (0.00, 0.00, 0.14, 0.40, 0.01, 1.00, 0.19, 0.52),
    "truck-left-less": (0.00, 0.00, 0.50, 0.16, 0.00, 0.00, 1.00, 0.12),
    "truck-left-normal": (0.07, 1.00, 0.73, 0.78, 0.21, 1.00, 0.88, 0.98),
    "truck-left-over": (0.00, 0.00, 0.25, 0.54, 0.08, 1.00, 0.58, 0.62),
    "truck-right-less": (0.02, 1.00, 0.29, 0.26, 0.03, 1.00, 0.69, 0.82),
    "truck-right-normal": (0.10, 1.00, 0.79, 0.88, 0.22, 1.00, 0.93, 1.00),
    "truck-right-over": (0.10, 1.00, 0.63, 0.62, 0.25, 1.00, 0.90, 0.84),
}
TABLE2_NOTE = "paper, real highD: measured on different data, for orientation only"


def table1_count(vehicle_type: str, direction: str) -> int:
    """Lane changes of a (vehicle type, direction) in the paper's Table 1.

    :param vehicle_type: 'car' or 'truck'
    :param direction: 'left' or 'right'
    """
    return sum(TABLE1_COUNTS[vehicle_type, direction])
