"""The evaluation's results as small dataclasses; each one's ``to_dict()`` is its JSON form.

The JSON of ``transfusor evaluate --json`` is :meth:`EvaluationReport.to_dict`. Per-class
coverage rows, means and curves keep their JSON shape (``{"c1": {"0.5": ..}, ..}``, from
:mod:`transfusor_env.evaluation.coverage`) inside :class:`CoverageSummary`, which reads them
by threshold.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Feasibility:
    """Shares of trajectories that are physically plausible.

    :param feasible_share: all three checks below pass
    :param no_reversing_share: longitudinal speed > 0 everywhere
    :param lateral_acceleration_share: |lateral acceleration| within its limit everywhere
    :param longitudinal_acceleration_share: |longitudinal acceleration| within its limit everywhere
    """

    feasible_share: float
    no_reversing_share: float
    lateral_acceleration_share: float
    longitudinal_acceleration_share: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Controllability:
    """Whether trajectories show the direction and aggressiveness they were asked for.

    :param direction_accuracy: share with the requested direction
    :param aggressiveness_accuracy: share with the requested aggressiveness level
    :param aggressiveness_balanced_accuracy: mean recall of the three levels
    :param direction_confusion: ``{"levels", "matrix"}``, rows requested, columns measured
    :param aggressiveness_confusion: the same for the aggressiveness levels
    :param per_class: per class, ``{"direction", "aggressiveness"}`` shares right, or None
    """

    direction_accuracy: float
    aggressiveness_accuracy: float
    aggressiveness_balanced_accuracy: float
    direction_confusion: dict
    aggressiveness_confusion: dict
    per_class: dict

    def to_dict(self) -> dict:
        return asdict(self)

    def details(self) -> dict:
        """Everything but the two accuracies (which a report states beside it)."""
        return {
            "aggressiveness_balanced_accuracy": self.aggressiveness_balanced_accuracy,
            "direction_confusion": self.direction_confusion,
            "aggressiveness_confusion": self.aggressiveness_confusion,
            "per_class": self.per_class,
        }


@dataclass(frozen=True)
class Memorisation:
    """Nearest-training-trajectory ADE of generated trajectories beside that of test ones.

    :param quantiles: the quantiles reported
    :param generated: m, those quantiles of the generated trajectories' nearest training ADE
    :param test: m, the same of the test trajectories
    :param share_below_test_p05: share of generated trajectories nearer to training than the
        test's 5 % quantile
    :param median_to_train_subset: m, median nearest ADE of the generated ones to a training
        subset of the test split's size
    :param median_to_test: m, the same to the test split
    :param train_to_test_ratio: the ratio of the two medians
    :param memorised: the verdict (the ratio below its limit)
    """

    quantiles: list[float]
    generated: list[float]
    test: list[float]
    share_below_test_p05: float
    median_to_train_subset: float
    median_to_test: float
    train_to_test_ratio: float
    memorised: bool

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class CoverageSummary:
    """Coverage of one generator: per class, its class mean, and its curve over thresholds.

    :param rows: per class (LABELS order), ``{"label", "n_reference", "n_generated", "c1", "c2"}``
    :param mean: per threshold key, ``{"c1", "c2", "classes"}`` over the classes with both sides
    :param curve: ``{"thresholds", "mean": {"c1", "c2"}, LABEL: ..}``
    """

    rows: list[dict]
    mean: dict[str, dict]
    curve: dict

    def mean_c1(self, threshold: str) -> float | None:
        """Class-mean c1 at a threshold key such as ``"1.0"``."""
        return self.mean[threshold]["c1"]

    def mean_c2(self, threshold: str) -> float | None:
        """Class-mean c2 at a threshold key such as ``"1.0"``."""
        return self.mean[threshold]["c2"]

    @property
    def thresholds(self) -> list[str]:
        """The threshold keys of the table."""
        return list(self.mean)

    def to_dict(self) -> dict:
        return {"rows": self.rows, "mean": self.mean, "curve": self.curve}


@dataclass(frozen=True)
class SpeedBand:
    """Coverage (class mean) and control in one initial-speed band.

    :param band: the band's name, e.g. ``"15-25"`` (m/s)
    :param n_reference: reference trajectories in the band
    :param n_generated: generated trajectories in the band
    :param c1: per threshold key, class-mean c1 (None: n/a)
    :param c2: per threshold key, class-mean c2
    :param direction_accuracy: None where no generated trajectory lies in the band
    :param aggressiveness_accuracy: likewise
    :param wasserstein: per realism feature, the class-mean Wasserstein-1 to the band's reference
        (None: no class has trajectories on both sides)
    """

    band: str
    n_reference: int
    n_generated: int
    c1: dict[str, float | None]
    c2: dict[str, float | None]
    direction_accuracy: float | None
    aggressiveness_accuracy: float | None
    wasserstein: dict[str, float | None]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Measures:
    """Everything measured on one set of generated trajectories (a model's or the ceiling's).

    :param coverage: coverage against the reference
    :param controllability: direction and aggressiveness control
    :param feasibility: physical plausibility
    :param wasserstein: per class, Wasserstein-1 distance of each feature to the reference
    :param speed_bands: coverage and control per initial-speed band
    :param memorisation: nearness to the training split; None where it is not measured
    """

    coverage: CoverageSummary
    controllability: Controllability
    feasibility: Feasibility
    wasserstein: list[dict]
    speed_bands: list[SpeedBand]
    memorisation: Memorisation | None = None

    @property
    def direction_accuracy(self) -> float:
        return self.controllability.direction_accuracy

    @property
    def aggressiveness_accuracy(self) -> float:
        return self.controllability.aggressiveness_accuracy

    def to_dict(self) -> dict:
        result = {
            **self.coverage.to_dict(),
            "direction_accuracy": self.direction_accuracy,
            "aggressiveness_accuracy": self.aggressiveness_accuracy,
            **self.feasibility.to_dict(),
            "controllability": self.controllability.details(),
            "wasserstein": self.wasserstein,
            "speed_bands": [band.to_dict() for band in self.speed_bands],
        }
        if self.memorisation is not None:
            result["memorisation"] = self.memorisation.to_dict()
        return result


@dataclass(frozen=True)
class GuidanceSweep:
    """Coverage and control of a diffusion checkpoint over classifier-free guidance weights.

    Every list has one entry per weight.

    :param weights: the guidance weights
    :param mean_c1: per threshold key, class-mean c1 per weight
    :param mean_c2: per threshold key, class-mean c2 per weight
    :param direction_accuracy: per weight
    :param aggressiveness_accuracy: per weight
    :param feasible_share: per weight
    :param rows: per weight, the per-class coverage rows
    :param best: ``{"weight", "criterion"}``: the recommended weight and why
    """

    weights: list[float]
    mean_c1: dict[str, list[float | None]]
    mean_c2: dict[str, list[float | None]]
    direction_accuracy: list[float]
    aggressiveness_accuracy: list[float]
    feasible_share: list[float]
    rows: list[list[dict]]
    best: dict

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class SpeedFollowing:
    """How closely a speed-conditioned model's initial speed follows the one it is asked for.

    At each asked speed every class is sampled alike; the generated initial speed is the first
    point over 0.4 s, as the dataset's.

    :param speeds: m/s, the asked initial speeds
    :param per_class: trajectories per class and speed
    :param median_relative_error: per asked speed, median over its trajectories of
        |generated / asked - 1|
    :param p90_relative_error: the same, 90th percentile
    """

    speeds: list[float]
    per_class: int
    median_relative_error: list[float]
    p90_relative_error: list[float]

    @property
    def worst_median(self) -> float:
        return max(self.median_relative_error)

    def to_dict(self) -> dict:
        return {**asdict(self), "worst_median_relative_error": self.worst_median}


@dataclass
class ModelResult:
    """Everything measured for one checkpoint.

    :param checkpoint: the checkpoint's folder
    :param kind: the model kind
    :param speed_conditioned: whether it is given the reference's initial speeds
    :param sampling: the sampler settings of its config (diffusion checkpoints), else empty
    :param built_in_guidance: the guidance a distilled student has built in, else None
    :param measures: what its trajectories score
    :param guidance_sweep: the sweep over guidance weights, where run
    :param speed_following: how its initial speed follows the asked one (speed-conditioned models)
    :param seconds: wall time of its evaluation
    :param default: whether it is the checkpoint loaded by default (set by :func:`evaluate`)
    :param distilled: whether it was distilled from a teacher
    :param teacher: name of its evaluated teacher (None where the teacher was not evaluated)
    """

    checkpoint: str
    kind: str
    speed_conditioned: bool
    sampling: dict
    built_in_guidance: float | None
    measures: Measures
    guidance_sweep: GuidanceSweep | None = None
    speed_following: SpeedFollowing | None = None
    seconds: float = 0.0
    default: bool | None = None
    distilled: bool = False
    teacher: str | None = None

    def to_dict(self) -> dict:
        result = {
            "checkpoint": self.checkpoint,
            "kind": self.kind,
            "speed_conditioned": self.speed_conditioned,
            "sampling": self.sampling,
            "built_in_guidance": self.built_in_guidance,
            **self.measures.to_dict(),
        }
        if self.guidance_sweep is not None:
            result["guidance_sweep"] = self.guidance_sweep.to_dict()
        if self.speed_following is not None:
            result["speed_following"] = self.speed_following.to_dict()
        result["seconds"] = self.seconds
        if self.default is not None:
            result["default"] = self.default
        if self.distilled:
            result["teacher"] = self.teacher
        return result


@dataclass(frozen=True)
class ReferenceCheck:
    """The measuring rules applied to the reference's own positions.

    :param direction_accuracy: share given their stored direction
    :param aggressiveness_accuracy: share given their stored aggressiveness
    :param feasibility: their physical plausibility
    """

    direction_accuracy: float
    aggressiveness_accuracy: float
    feasibility: Feasibility

    def to_dict(self) -> dict:
        return {
            "direction_accuracy": self.direction_accuracy,
            "aggressiveness_accuracy": self.aggressiveness_accuracy,
            **self.feasibility.to_dict(),
        }


@dataclass(frozen=True)
class CeilingResult:
    """The training split as the "generator": what a model that learnt the data perfectly scores.

    :param measures: what its trajectories score
    :param speed_matched: the ceiling of a speed-conditioned model; None when the training split
        lacks a class the reference has
    :param reference_controllability: the measuring rules on the reference's own positions
    """

    measures: Measures
    speed_matched: CoverageSummary | None
    reference_controllability: ReferenceCheck

    def to_dict(self) -> dict:
        return {
            **self.measures.to_dict(),
            "speed_matched": None if self.speed_matched is None else self.speed_matched.to_dict(),
            "reference_controllability": self.reference_controllability.to_dict(),
        }


@dataclass(frozen=True)
class Target:
    """One of the project's quality targets, and whether it is met (evaluation and ego_report alike).

    :param target: what is required, in words
    :param value: what was measured: a number, or in words where it is several (intervals, speeds)
    :param met: whether it is met
    :param margin: for a number held to a bound, how far it lies on the passing side of it
        (negative: missed by that much); None otherwise
    :param key: the target without its bound's value, which moves with the seed and the split:
        what names the same target across runs; None: ``target`` itself
    """

    target: str
    value: float | str
    met: bool
    margin: float | None = None
    key: str | None = None

    def to_dict(self) -> dict:
        fields = asdict(self)
        for name in ("margin", "key"):
            if fields[name] is None:
                del fields[name]
        return fields


@dataclass
class EvaluationReport:
    """The whole evaluation of a set of checkpoints.

    :param protocol: the protocol's settings and the reference and training sizes (and, from
        the command line, their files)
    :param models: per model name, its result
    :param ceiling: the data ceiling
    :param paper: the paper's Table 2, ``{"note", "cvae": rows, "transfusor": rows}``
    :param targets: the project's targets for the default model, then those of each distilled
        student that is not the default, named after it
    """

    protocol: dict
    models: dict[str, ModelResult]
    ceiling: CeilingResult
    paper: dict
    targets: list[Target] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "protocol": self.protocol,
            "models": {name: result.to_dict() for name, result in self.models.items()},
            "ceiling": self.ceiling.to_dict(),
            "paper": self.paper,
            "targets": [target.to_dict() for target in self.targets],
        }
