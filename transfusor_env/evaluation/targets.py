"""The project's quality targets for a generator, checked on an evaluation report.

A model is held, per class with enough reference trajectories and per initial-speed band, to
0.9 x the data ceiling's c1 and c2 at 1.0 m (a speed-conditioned one also to the speed-matched
ceiling); a distilled student, per class and per band, to within 0.02 of its teacher; its mean
c1 must beat the baseline's; its W1 of peak jerk and of peak lateral acceleration may be at most
2x the ceiling's; and its direction, aggressiveness, feasibility and memorisation must pass
fixed bars.
"""

from __future__ import annotations

from collections.abc import Callable

from transfusor_env.evaluation.realism import MEMORISED_BELOW, class_mean
from transfusor_env.evaluation.results import EvaluationReport, ModelResult, SpeedBand, Target

TARGET_MIN_REFERENCE = 50  # reference trajectories a class needs to be held to a coverage target
TARGET_MIN_BAND_REFERENCE = 30  # the same for an initial-speed band
TARGET_THRESHOLD = "1.0"  # m, the ADE threshold of the coverage targets
TARGET_CEILING_SHARE = 0.9  # of the data ceiling's coverage
TARGET_TEACHER_GAP = 0.02  # coverage a distilled student may lose against its teacher
TARGET_DIRECTION_ACCURACY = 0.99
TARGET_AGGRESSIVENESS_ACCURACY = 0.95
TARGET_FEASIBLE_SHARE = 0.99
TARGET_SPEED_FOLLOWING = 0.05  # median relative error of the initial speed, at every asked speed
TARGET_REALISM_SHARE = 2.0  # class-mean W1 of a realism feature, at most this times the ceiling's
TARGET_REALISM_FEATURES = ("peak_jerk", "peak_lateral_acceleration")

# A coverage source: {"c1": {threshold key: value}, "c2": {...}}, as a row of a CoverageSummary.
_Coverage = dict[str, dict[str, float | None]]


def _default_model(models: dict[str, ModelResult]) -> str:
    marked = [name for name, result in models.items() if result.default]
    return marked[0] if marked else "transfusor"


def _band_coverage(band: SpeedBand) -> _Coverage:
    return {"c1": band.c1, "c2": band.c2}


def _coverage_targets(
    pairs: list[tuple[str, _Coverage, _Coverage]], against: str, floor: Callable[[float], float]
) -> list[Target]:
    """c1 and c2 at the target threshold of each (name, ours, bound) pair held to ``floor(bound)``.

    A value or bound of None (no generated or no training trajectories of the class) is no target.
    """
    results = []
    for name, row, bound_row in pairs:
        for key in ("c1", "c2"):
            value, bound = row[key][TARGET_THRESHOLD], bound_row[key][TARGET_THRESHOLD]
            if value is None or bound is None:
                continue
            required = floor(bound)
            stable = f"{name} {key}@{TARGET_THRESHOLD} m >= {against}"
            results.append(
                Target(
                    target=f"{stable} ({required:.3f})",
                    value=value,
                    met=bool(value >= required),
                    margin=value - required,
                    key=stable,
                )
            )
    return results


def _ceiling_share(bound: float) -> float:
    return TARGET_CEILING_SHARE * bound


def _ceiling_targets(report: EvaluationReport, ours: ModelResult) -> list[Target]:
    """Per class and per speed band, coverage against the data ceiling (and the speed-matched one)."""
    ceiling = report.ceiling
    ceilings = {"ceiling": ceiling.measures.coverage.rows}
    # A speed-conditioned model is also held to the stricter speed-matched ceiling (information).
    if ours.speed_conditioned and ceiling.speed_matched:
        ceilings["speed-matched ceiling"] = ceiling.speed_matched.rows
    labelled = [row for row in ours.measures.coverage.rows if row["n_reference"] >= TARGET_MIN_REFERENCE]
    share = f"{TARGET_CEILING_SHARE:g}"
    results = []
    for ceiling_name, rows in ceilings.items():
        bounds = {row["label"]: row for row in rows}
        pairs = [(row["label"], row, bounds[row["label"]]) for row in labelled]
        results += _coverage_targets(pairs, f"{share} x {ceiling_name}", _ceiling_share)
    ceiling_bands = {band.band: band for band in ceiling.measures.speed_bands}
    pairs = [
        (f"speed band {band.band} m/s", _band_coverage(band), _band_coverage(ceiling_bands[band.band]))
        for band in ours.measures.speed_bands
        if band.n_reference >= TARGET_MIN_BAND_REFERENCE and band.band in ceiling_bands
    ]
    return results + _coverage_targets(pairs, f"{share} x ceiling", _ceiling_share)


def _class_mean_w1(measures, feature: str) -> float:
    mean = class_mean([row.get(feature) for row in measures.wasserstein])
    return float("nan") if mean is None else mean


def _realism_targets(report: EvaluationReport, ours: ModelResult) -> list[Target]:
    """Class-mean W1 of peak jerk and peak lateral acceleration, at most 2x the ceiling's: the
    ceiling's own W1 is the sampling noise of the test split, so 2x of it is a tolerance, not 0."""
    results = []
    for feature in TARGET_REALISM_FEATURES:
        value, bound = (
            _class_mean_w1(ours.measures, feature),
            _class_mean_w1(report.ceiling.measures, feature),
        )
        required = TARGET_REALISM_SHARE * bound
        stable = f"W1 of {feature.replace('_', ' ')} <= {TARGET_REALISM_SHARE:g} x ceiling"
        results.append(
            Target(
                target=f"{stable} ({required:.3f})",
                value=value,
                met=bool(value <= required),
                margin=required - value,
                key=stable,
            )
        )
    return results


def _fixed_bars(ours: ModelResult) -> list[Target]:
    measures = ours.measures
    results = [
        Target(
            target=f"direction accuracy >= {TARGET_DIRECTION_ACCURACY}",
            value=measures.direction_accuracy,
            met=measures.direction_accuracy >= TARGET_DIRECTION_ACCURACY,
            margin=measures.direction_accuracy - TARGET_DIRECTION_ACCURACY,
        ),
        Target(
            target=f"aggressiveness accuracy >= {TARGET_AGGRESSIVENESS_ACCURACY}",
            value=measures.aggressiveness_accuracy,
            met=measures.aggressiveness_accuracy >= TARGET_AGGRESSIVENESS_ACCURACY,
            margin=measures.aggressiveness_accuracy - TARGET_AGGRESSIVENESS_ACCURACY,
        ),
        Target(
            target=f"feasible share >= {TARGET_FEASIBLE_SHARE}",
            value=measures.feasibility.feasible_share,
            met=measures.feasibility.feasible_share >= TARGET_FEASIBLE_SHARE,
            margin=measures.feasibility.feasible_share - TARGET_FEASIBLE_SHARE,
        ),
    ]
    following = ours.speed_following
    if following is not None:
        low, high = min(following.speeds), max(following.speeds)
        results.append(
            Target(
                target=f"speed following: median error <= {TARGET_SPEED_FOLLOWING:.0%} at every "
                f"speed {low:g}-{high:g} m/s (worst)",
                value=following.worst_median,
                met=following.worst_median <= TARGET_SPEED_FOLLOWING,
                margin=TARGET_SPEED_FOLLOWING - following.worst_median,
            )
        )
    memorised = measures.memorisation
    if memorised is not None:
        results.append(
            Target(
                target=f"no memorisation: median nearest ADE to training / to test >= {MEMORISED_BELOW:g}",
                value=memorised.train_to_test_ratio,
                met=not memorised.memorised,
            )
        )
    return results


def targets(
    report: EvaluationReport, model: str | None = None, baseline: str = "cvae", teacher: str | None = None
) -> list[Target]:
    """The project's targets for ``model`` (when evaluated).

    :param report: the output of :func:`transfusor_env.evaluation.protocol.evaluate`
    :param model: name of the model the targets are about; None: the one marked ``default``
    :param baseline: name of the baseline whose mean c1 it must beat
    :param teacher: name of the model whose coverage it must stay within 0.02 of; None: the
        evaluated teacher of a distilled ``model``, if there is one
    """
    models = report.models
    model = model or _default_model(models)
    if model not in models:
        return []
    ours = models[model]
    teacher = teacher or ours.teacher
    results = _ceiling_targets(report, ours)
    if teacher in models:
        theirs = {row["label"]: row for row in models[teacher].measures.coverage.rows}
        labelled = [row for row in ours.measures.coverage.rows if row["n_reference"] >= TARGET_MIN_REFERENCE]
        results += _coverage_targets(
            [(row["label"], row, theirs[row["label"]]) for row in labelled],
            f"teacher {teacher}'s - {TARGET_TEACHER_GAP}",
            lambda bound: bound - TARGET_TEACHER_GAP,
        )
        their_bands = {band.band: band for band in models[teacher].measures.speed_bands}
        results += _coverage_targets(
            [
                (f"speed band {band.band} m/s", _band_coverage(band), _band_coverage(their_bands[band.band]))
                for band in ours.measures.speed_bands
                if band.n_reference >= TARGET_MIN_BAND_REFERENCE and band.band in their_bands
            ],
            f"teacher {teacher}'s - {TARGET_TEACHER_GAP}",
            lambda bound: bound - TARGET_TEACHER_GAP,
        )
    if baseline in models and baseline != model:
        mine = ours.measures.coverage.mean_c1(TARGET_THRESHOLD)
        theirs_c1 = models[baseline].measures.coverage.mean_c1(TARGET_THRESHOLD)
        stable = f"mean c1@{TARGET_THRESHOLD} m above {baseline}'s"
        results.append(
            Target(
                target=f"{stable} ({theirs_c1:.3f})",
                value=mine,
                met=bool(mine > theirs_c1),
                margin=mine - theirs_c1,
                key=stable,
            )
        )
    return results + _realism_targets(report, ours) + _fixed_bars(ours)


def student_targets(report: EvaluationReport) -> list[Target]:
    """The targets of every evaluated distilled student that is not the default (a candidate for
    it), each named after its model."""
    return [
        Target(
            target=f"{name}: {target.target}",
            value=target.value,
            met=target.met,
            margin=target.margin,
            key=f"{name}: {target.key or target.target}",
        )
        for name, result in report.models.items()
        if result.distilled and not result.default
        for target in targets(report, model=name)
    ]
