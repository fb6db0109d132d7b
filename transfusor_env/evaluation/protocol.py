"""The evaluation protocol, the whole report of a set of checkpoints, and its markdown and CSV forms.

Protocol (fixed, so that numbers are comparable between runs and models):

- reference = the test split (by recording) of the default synthetic corpus, or ``--data``;
- per class, as many generated trajectories as the class has reference ones, at least
  ``min_per_class`` (20); classes without reference trajectories get none and "n/a" cells;
- one seeded call of the sampler (seed 0) over all classes, with the sampler settings stored in
  the checkpoint's config.json (shipped diffusion ones: DPM-Solver++, 10 steps, their guidance);
- a speed-conditioned checkpoint gets the reference trajectories' initial speeds (cycled when a
  class needs more generated trajectories than it has reference ones);
- the data ceiling: the training split as the "generator", the same count per class drawn
  without replacement (seed 0), or all of a class when it has fewer.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.evaluation.coverage import (
    CURVE_THRESHOLDS,
    DEFAULT_THRESHOLDS,
    ceiling_indices,
    coverage_by_class,
    mean_coverage,
    speed_matched_indices,
    threshold_curve,
    threshold_key,
)
from transfusor_env.evaluation.realism import (
    controllability,
    data_controllability,
    feasibility,
    memorisation,
    wasserstein_by_class,
)
from transfusor_env.labels import LABELS, TIME_STEP, Label

DEFAULT_GUIDANCE_WEIGHTS: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)

# The paper's Table 2, measured on real highD (not on this project's data):
# per class (cvae c1, c2, transfusor c1, c2) at ADE 0.5 m, then the same at 1.0 m.
PAPER_TABLE2: dict[str, tuple[float, ...]] = {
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
PAPER_NOTE = "paper, real highD: measured on different data, for orientation only"


def paper_rows(model: str) -> list[dict]:
    """The paper's Table 2 for ``"cvae"`` or ``"transfusor"`` in this module's row form.

    :param model: ``"cvae"`` or ``"transfusor"``
    """
    if model not in ("cvae", "transfusor"):
        raise ValueError(f"the paper reports 'cvae' and 'transfusor', not {model!r}")
    offset = 0 if model == "cvae" else 2
    return [
        {
            "label": label,
            "c1": {"0.5": values[offset], "1.0": values[4 + offset]},
            "c2": {"0.5": values[offset + 1], "1.0": values[5 + offset]},
        }
        for label, values in PAPER_TABLE2.items()
    ]


@dataclass(frozen=True)
class Protocol:
    """Settings of an evaluation run (see the module docstring).

    :param seed: seed of the generation and of the ceiling's draw
    :param min_per_class: fewest generated trajectories per class that has reference ones
    :param thresholds: ADE thresholds of the table, in metres
    :param curve_thresholds: ADE thresholds of the coverage curves, in metres
    :param guidance_weights: classifier-free guidance weights of the sweep (diffusion models)
    :param chunk: generated trajectories per ADE block (bounds memory)
    """

    seed: int = 0
    min_per_class: int = 20
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    curve_thresholds: tuple[float, ...] = CURVE_THRESHOLDS
    guidance_weights: tuple[float, ...] = DEFAULT_GUIDANCE_WEIGHTS
    chunk: int = 256

    def __post_init__(self) -> None:
        if self.min_per_class < 1:
            raise ValueError(f"min_per_class must be >= 1, got {self.min_per_class}")
        for name in ("thresholds", "curve_thresholds"):
            values = getattr(self, name)
            if not values or any(not t > 0 for t in values):
                raise ValueError(f"{name} must be positive ADE thresholds in metres, got {values}")
        if any(not w >= 0 for w in self.guidance_weights):
            raise ValueError(f"guidance weights must be >= 0, got {self.guidance_weights}")

    def counts(self, reference: LaneChangeDataset) -> list[int]:
        """Generated trajectories per class (LABELS order) for a reference set."""
        n_reference = np.bincount(reference.labels, minlength=len(LABELS))
        return [max(int(n), self.min_per_class) if n else 0 for n in n_reference]


def _check_dataset(dataset: LaneChangeDataset, what: str) -> None:
    if not isinstance(dataset, LaneChangeDataset):
        raise ValueError(f"{what} must be a LaneChangeDataset, got {type(dataset).__name__}")
    if not len(dataset):
        raise ValueError(f"{what} has no lane changes")
    if not np.allclose(dataset.time_step, TIME_STEP):
        raise ValueError(f"{what} must have {TIME_STEP} s between points (the fixed 6 s window)")


def _protocol_speeds(reference: LaneChangeDataset, protocol: Protocol) -> tuple[np.ndarray, np.ndarray]:
    """Class indices and initial speeds of the generated slots: each class's reference speeds, cycled."""
    counts = protocol.counts(reference)
    classes = np.repeat(np.arange(len(LABELS)), counts)
    speeds = np.concatenate(
        [
            np.resize(reference.initial_speed[reference.labels == index], count)
            for index, count in enumerate(counts)
        ]
    )
    return classes, speeds


def generate(
    sampler, reference: LaneChangeDataset, protocol: Protocol, guidance: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(positions (n, 15, 2) in metres, class indices (n,)) generated by the protocol.

    :param sampler: a :class:`transfusor_env.generation.sampler.TrajectorySampler`
    :param reference: the reference lane changes (their class counts and initial speeds)
    :param protocol: the protocol
    :param guidance: guidance weight (diffusion checkpoints); None keeps the checkpoint's
    """
    _check_dataset(reference, "reference")
    classes, speeds = _protocol_speeds(reference, protocol)
    if not sampler.speed_conditioned:
        speeds = None
    options = {} if guidance is None else {"guidance": float(guidance)}
    positions = sampler.sample(
        [LABELS[c] for c in classes], initial_speed=speeds, seed=protocol.seed, **options
    )
    return positions, classes


def _coverage_summary(coverages, protocol: Protocol) -> dict:
    return {
        "rows": [c.row(protocol.thresholds) for c in coverages],
        "mean": {threshold_key(t): mean_coverage(coverages, t) for t in protocol.thresholds},
        "curve": threshold_curve(coverages, protocol.curve_thresholds),
    }


# Initial-speed bands of the per-band report, m/s: (name, low inclusive, high exclusive).
SPEED_BANDS: tuple[tuple[str, float, float], ...] = (
    ("<15", 0.0, 15.0),
    ("15-25", 15.0, 25.0),
    ("25-35", 25.0, 35.0),
    (">35", 35.0, float("inf")),
)


def speed_bands(
    positions: np.ndarray, classes: np.ndarray, reference: LaneChangeDataset, protocol: Protocol
) -> list[dict]:
    """Coverage (class mean) and control per initial-speed band.

    Both sides are banded by their own initial speed (the first point over 0.4 s), so the
    same definition serves speed-conditioned models, labels-only ones and the ceiling; c1 and c2
    are None where a band lacks generated or reference trajectories.

    :param positions: (n, 15, 2) generated positions in metres
    :param classes: (n,) their class indices
    :param reference: the reference lane changes
    :param protocol: the protocol (thresholds, chunk)
    """
    generated_speed = positions[:, 0, 0] / TIME_STEP
    bands = []
    for name, low, high in SPEED_BANDS:
        in_reference = (reference.initial_speed >= low) & (reference.initial_speed < high)
        in_generated = (generated_speed >= low) & (generated_speed < high)
        coverages = coverage_by_class(
            positions[in_generated],
            classes[in_generated],
            reference.positions[in_reference],
            reference.labels[in_reference],
            protocol.chunk,
        )
        means = {threshold_key(t): mean_coverage(coverages, t) for t in protocol.thresholds}
        control = {"direction_accuracy": None, "aggressiveness_accuracy": None}
        if in_generated.any():
            measured = controllability(positions[in_generated], classes[in_generated], reference.thresholds)
            control = {key: measured[key] for key in control}
        bands.append(
            {
                "band": name,
                "n_reference": int(in_reference.sum()),
                "n_generated": int(in_generated.sum()),
                "c1": {key: mean["c1"] for key, mean in means.items()},
                "c2": {key: mean["c2"] for key, mean in means.items()},
                **control,
            }
        )
    return bands


def _measure(
    positions: np.ndarray,
    classes: np.ndarray,
    reference: LaneChangeDataset,
    train: LaneChangeDataset | None,
    protocol: Protocol,
) -> dict:
    coverages = coverage_by_class(positions, classes, reference.positions, reference.labels, protocol.chunk)
    result = _coverage_summary(coverages, protocol)
    control = controllability(positions, classes, reference.thresholds)
    result.update(
        direction_accuracy=control.pop("direction_accuracy"),
        aggressiveness_accuracy=control.pop("aggressiveness_accuracy"),
        **feasibility(positions),
        controllability=control,
        wasserstein=wasserstein_by_class(positions, classes, reference.positions, reference.labels),
        speed_bands=speed_bands(positions, classes, reference, protocol),
    )
    if train is not None:
        # Compare like with like: the first n_reference generated slots of each class give the
        # reference's class composition (small classes are oversampled to min_per_class).
        n_reference = np.bincount(reference.labels, minlength=len(LABELS))
        rank = np.zeros(len(classes), dtype=np.int64)
        for index in np.unique(classes):
            members = np.flatnonzero(classes == index)
            rank[members] = np.arange(len(members))
        like_reference = rank < n_reference[classes]
        result["memorisation"] = memorisation(positions[like_reference], reference.positions, train.positions)
    return result


def guidance_sweep(
    sampler,
    reference: LaneChangeDataset,
    protocol: Protocol,
    known: dict[float, tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict:
    """c1 and c2 (mean and per class, ``rows[i]`` for weight i) and controllability over guidance weights.

    :param sampler: a diffusion :class:`transfusor_env.generation.sampler.TrajectorySampler`
    :param reference: the reference lane changes
    :param protocol: the protocol (its guidance_weights)
    :param known: {weight: (positions, classes)} already generated by this protocol, reused
    """
    known = known or {}
    if not sampler.is_diffusion:
        raise ValueError("a guidance sweep needs a diffusion checkpoint; the CVAE has no guidance")
    sweep: dict = {"weights": [float(w) for w in protocol.guidance_weights]}
    for key in ("c1", "c2"):
        sweep[f"mean_{key}"] = {threshold_key(t): [] for t in protocol.thresholds}
    sweep.update(direction_accuracy=[], aggressiveness_accuracy=[], feasible_share=[], rows=[])
    for weight in protocol.guidance_weights:
        if float(weight) in known:
            positions, classes = known[float(weight)]
        else:
            positions, classes = generate(sampler, reference, protocol, guidance=weight)
        coverages = coverage_by_class(
            positions, classes, reference.positions, reference.labels, protocol.chunk
        )
        sweep["rows"].append([c.row(protocol.thresholds) for c in coverages])
        for t in protocol.thresholds:
            mean = mean_coverage(coverages, t)
            sweep["mean_c1"][threshold_key(t)].append(mean["c1"])
            sweep["mean_c2"][threshold_key(t)].append(mean["c2"])
        control = controllability(positions, classes, reference.thresholds)
        sweep["direction_accuracy"].append(control["direction_accuracy"])
        sweep["aggressiveness_accuracy"].append(control["aggressiveness_accuracy"])
        sweep["feasible_share"].append(feasibility(positions)["feasible_share"])
    # The recommended weight balances recall and precision at the widest table threshold.
    widest = threshold_key(max(protocol.thresholds))
    balance = [
        2 * c1 * c2 / (c1 + c2) if c1 is not None and c2 is not None and c1 + c2 > 0 else -1.0
        for c1, c2 in zip(sweep["mean_c1"][widest], sweep["mean_c2"][widest], strict=True)
    ]
    sweep["best"] = {
        "weight": sweep["weights"][int(np.argmax(balance))],
        "criterion": f"largest harmonic mean of mean c1 and mean c2 at {widest} m",
    }
    return sweep


def evaluate_sampler(
    sampler,
    reference: LaneChangeDataset,
    train: LaneChangeDataset | None = None,
    protocol: Protocol | None = None,
    sweep: bool = True,
) -> dict:
    """Everything measured for one checkpoint (coverage, curves, realism, control, feasibility).

    :param sampler: a :class:`transfusor_env.generation.sampler.TrajectorySampler`
    :param reference: the reference lane changes (test split)
    :param train: the training split, for memorisation; None skips it
    :param protocol: the protocol; None is the default one
    :param sweep: also run the guidance sweep (diffusion checkpoints)
    """
    protocol = protocol or Protocol()
    _check_dataset(reference, "reference")
    if train is not None:
        _check_dataset(train, "training split")
    start = time.perf_counter()
    positions, classes = generate(sampler, reference, protocol)
    result = {
        "checkpoint": str(sampler.checkpoint.path),
        "kind": sampler.kind,
        "speed_conditioned": bool(sampler.speed_conditioned),
        "sampling": dict(sampler.checkpoint.config.get("sampling", {})) if sampler.is_diffusion else {},
        "built_in_guidance": sampler.built_in_guidance,
        **_measure(positions, classes, reference, train, protocol),
    }
    # A distilled student has its guidance built in: there is no weight to sweep.
    if sweep and sampler.is_diffusion and sampler.built_in_guidance is None and protocol.guidance_weights:
        # The checkpoint's default weight was just sampled with the same seed: reuse it.
        known = {float(sampler.default_guidance): (positions, classes)}
        result["guidance_sweep"] = guidance_sweep(sampler, reference, protocol, known)
    result["seconds"] = round(time.perf_counter() - start, 2)
    return result


def data_ceiling(
    reference: LaneChangeDataset, train: LaneChangeDataset, protocol: Protocol | None = None
) -> dict:
    """The training split as the "generator": what a model that learnt the data perfectly scores.

    ``speed_matched`` is the ceiling of a speed-conditioned model, which is told every reference
    trajectory's initial speed: per generated slot the same-class training trajectory nearest
    in initial speed (None when the training split lacks a class the reference has). Also
    reports the rules' own controllability on the reference data (stored labels against
    labels measured from positions) and the reference's feasibility.

    :param reference: the reference lane changes (test split)
    :param train: the training split
    :param protocol: the protocol; None is the default one
    """
    protocol = protocol or Protocol()
    _check_dataset(reference, "reference")
    _check_dataset(train, "training split")
    chosen = ceiling_indices(train.labels, protocol.counts(reference), protocol.seed)
    result = _measure(train.positions[chosen], train.labels[chosen], reference, None, protocol)
    wanted_classes, wanted_speeds = _protocol_speeds(reference, protocol)
    absent = [LABELS[c] for c in np.unique(wanted_classes) if not np.any(train.labels == c)]
    if absent:
        result["speed_matched"] = None
    else:
        matched = speed_matched_indices(train.labels, train.initial_speed, wanted_classes, wanted_speeds)
        coverages = coverage_by_class(
            train.positions[matched], wanted_classes, reference.positions, reference.labels, protocol.chunk
        )
        result["speed_matched"] = _coverage_summary(coverages, protocol)
    own = data_controllability(reference)
    result["reference_controllability"] = {
        "direction_accuracy": own["direction_accuracy"],
        "aggressiveness_accuracy": own["aggressiveness_accuracy"],
        **feasibility(reference.positions),
    }
    return result


def model_names(checkpoints: Sequence[str]) -> list[str]:
    """Short unique names: shipped names as they are, folders by their name (suffixed when repeated).

    :param checkpoints: checkpoint folders or shipped names
    """
    names: list[str] = []
    for checkpoint in checkpoints:
        base = Path(str(checkpoint).rstrip("/")).name or str(checkpoint)
        name, copy = base, 2
        while name in names:
            name, copy = f"{base}-{copy}", copy + 1
        names.append(name)
    return names


def evaluate(
    checkpoints: Sequence[str],
    reference: LaneChangeDataset,
    train: LaneChangeDataset,
    protocol: Protocol | None = None,
    sweep: bool = True,
) -> dict:
    """The whole report: ``{"protocol", "models": {NAME: ...}, "ceiling": ..., "paper": ..., "targets"}``.

    :param checkpoints: checkpoint folders or shipped names (transfusor, transfusor_paper, cvae)
    :param reference: the reference lane changes (test split)
    :param train: the training split (ceiling and memorisation)
    :param protocol: the protocol; None is the default one
    :param sweep: run the guidance sweep of diffusion checkpoints
    """
    from transfusor_env.generation.checkpoint import resolve
    from transfusor_env.generation.sampler import TrajectorySampler

    protocol = protocol or Protocol()
    if not checkpoints:
        raise ValueError("give at least one checkpoint folder or shipped name")
    # Load every checkpoint first, so that a bad one fails before minutes of evaluation.
    samplers = {
        name: TrajectorySampler.from_checkpoint(path)
        for name, path in zip(model_names(checkpoints), checkpoints, strict=True)
    }
    document = {
        "protocol": {**asdict(protocol), "reference_size": len(reference), "train_size": len(train)},
        "models": {
            name: evaluate_sampler(sampler, reference, train, protocol, sweep)
            for name, sampler in samplers.items()
        },
        "ceiling": data_ceiling(reference, train, protocol),
        "paper": {"note": PAPER_NOTE, "cvae": paper_rows("cvae"), "transfusor": paper_rows("transfusor")},
    }
    # "default" marks the checkpoint TrajectorySampler.from_checkpoint() loads.
    # "teacher" names the evaluated checkpoint a distilled student was distilled from.
    default_folder = resolve(None).resolve()
    folders = {name: Path(sampler.checkpoint.path).resolve() for name, sampler in samplers.items()}
    for name, sampler in samplers.items():
        result = document["models"][name]
        result["default"] = folders[name] == default_folder
        distilled_from = sampler.checkpoint.config.get("training", {}).get("distillation", {}).get("teacher")
        if distilled_from is not None:
            teacher_folder = resolve(distilled_from).resolve()
            result["teacher"] = next((n for n, f in folders.items() if f == teacher_folder), None)
    document["targets"] = targets(document)
    return document


# --- the targets ---------------------------------------------------------------------

TARGET_MIN_REFERENCE = 50
TARGET_MIN_BAND_REFERENCE = 30
TARGET_THRESHOLD = "1.0"
TARGET_TEACHER_GAP = 0.02


def _default_model(models: dict) -> str:
    marked = [name for name, result in models.items() if result.get("default")]
    return marked[0] if marked else "transfusor"


def _coverage_targets(pairs: list[tuple[str, dict, dict]], against: str, floor) -> list[dict]:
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
            results.append(
                {
                    "target": f"{name} {key}@{TARGET_THRESHOLD} m >= {against} ({required:.3f})",
                    "value": value,
                    "met": bool(value >= required),
                }
            )
    return results


def targets(
    document: dict, model: str | None = None, baseline: str = "cvae", teacher: str | None = None
) -> list[dict]:
    """The issue's targets for ``model`` (when evaluated): ``[{"target", "value", "met"}, ...]``.

    :param document: the output of :func:`evaluate`
    :param model: name of the model the targets are about; None: the one marked ``default``
    :param baseline: name of the baseline whose mean c1 it must beat
    :param teacher: name of the model whose coverage it must stay within 0.02 of; None: the
        evaluated teacher of a distilled ``model``, if there is one
    """
    models = document["models"]
    model = model or _default_model(models)
    if model not in models:
        return []
    teacher = teacher or models[model].get("teacher")
    ours, ceiling = models[model], document["ceiling"]
    results = []
    # A speed-conditioned model is also held to the stricter speed-matched ceiling (information).
    ceilings = {"ceiling": ceiling["rows"]}
    if ours["speed_conditioned"] and ceiling.get("speed_matched"):
        ceilings["speed-matched ceiling"] = ceiling["speed_matched"]["rows"]
    labelled = [row for row in ours["rows"] if row["n_reference"] >= TARGET_MIN_REFERENCE]
    for ceiling_name, rows in ceilings.items():
        bounds = {row["label"]: row for row in rows}
        results += _coverage_targets(
            [(row["label"], row, bounds[row["label"]]) for row in labelled],
            f"0.9 x {ceiling_name}", lambda bound: 0.9 * bound,
        )  # fmt: skip
    ceiling_bands = {band["band"]: band for band in ceiling.get("speed_bands", [])}
    results += _coverage_targets(
        [
            (f"speed band {band['band']} m/s", band, ceiling_bands[band["band"]])
            for band in ours.get("speed_bands", [])
            if band["n_reference"] >= TARGET_MIN_BAND_REFERENCE and band["band"] in ceiling_bands
        ],
        "0.9 x ceiling", lambda bound: 0.9 * bound,
    )  # fmt: skip
    if teacher in models:
        theirs = {row["label"]: row for row in models[teacher]["rows"]}
        results += _coverage_targets(
            [(row["label"], row, theirs[row["label"]]) for row in labelled],
            f"teacher {teacher}'s - {TARGET_TEACHER_GAP}", lambda bound: bound - TARGET_TEACHER_GAP,
        )  # fmt: skip
    if baseline in models and baseline != model:
        mine = ours["mean"][TARGET_THRESHOLD]["c1"]
        theirs = models[baseline]["mean"][TARGET_THRESHOLD]["c1"]
        results.append(
            {
                "target": f"mean c1@{TARGET_THRESHOLD} m above {baseline}'s ({theirs:.3f})",
                "value": mine,
                "met": bool(mine > theirs),
            }
        )
    memorised = ours.get("memorisation", {})
    results += [
        {
            "target": "direction accuracy >= 0.99",
            "value": ours["direction_accuracy"],
            "met": ours["direction_accuracy"] >= 0.99,
        },
        {
            "target": "aggressiveness accuracy >= 0.95",
            "value": ours["aggressiveness_accuracy"],
            "met": ours["aggressiveness_accuracy"] >= 0.95,
        },
        {
            "target": "feasible share >= 0.99",
            "value": ours["feasible_share"],
            "met": ours["feasible_share"] >= 0.99,
        },
    ]
    if memorised:
        results.append(
            {
                "target": "no memorisation: median nearest ADE to training / to test >= 0.8",
                "value": memorised["train_to_test_ratio"],
                "met": not memorised["memorised"],
            }
        )
    return results


# --- markdown and CSV ------------------------------------------------------------------------


def _cell(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def format_markdown(document: dict) -> str:
    """The report as markdown: Table 2 per threshold, summaries, curves, guidance sweep, targets.

    :param document: the output of :func:`evaluate`
    """
    models, ceiling = document["models"], document["ceiling"]
    paper = {name: {row["label"]: row for row in document["paper"][name]} for name in ("cvae", "transfusor")}
    thresholds = list(ceiling["mean"])
    # Our measured sources: each model, the ceiling and (when there is one) the speed-matched ceiling.
    measured = {**models, "data ceiling": ceiling}
    if ceiling.get("speed_matched"):
        measured["speed-matched ceiling"] = ceiling["speed_matched"]
    lines = []
    for t in thresholds:
        columns = [*measured, "paper CVAE*", "paper Transfusor*"]
        lines += [
            f"**Table 2, ADE threshold {t} m** (c1 = recall, c2 = precision; reference: test split, "
            "n_ref trajectories per class)",
            "",
            "| Veh. type | Direction | Aggressiveness | n_ref | "
            + " | ".join(f"{c} c1 | {c} c2" for c in columns)
            + " |",
            "|---|---|---|---:|" + "---:|---:|" * len(columns),
        ]
        sources = [m["rows"] for m in measured.values()]
        for index, label in enumerate(LABELS):
            parsed = Label.parse(label)
            cells = []
            for rows in sources:
                cells += [_cell(rows[index]["c1"][t]), _cell(rows[index]["c2"][t])]
            for name in ("cvae", "transfusor"):
                cells += [_cell(paper[name][label]["c1"].get(t)), _cell(paper[name][label]["c2"].get(t))]
            lines.append(
                f"| {parsed.vehicle_type} | {parsed.direction} | {parsed.aggressiveness} | "
                f"{ceiling['rows'][index]['n_reference']} | " + " | ".join(cells) + " |"
            )
        means = []
        for result in measured.values():
            means += [_cell(result["mean"][t]["c1"]), _cell(result["mean"][t]["c2"])]
        for name in ("cvae", "transfusor"):
            means += [
                _cell_mean([row[key].get(t) for row in paper[name].values()], 2) for key in ("c1", "c2")
            ]
        lines += [f"| **mean over classes** | | | | {' | '.join(means)} |", ""]
    lines += [f"\\* {PAPER_NOTE}.", ""]
    if "speed-matched ceiling" in measured:
        lines += [
            "The data ceiling draws training trajectories of each class at random; the speed-matched "
            "ceiling takes, for each generated slot, the training trajectory of the class nearest in "
            "initial speed to the reference speed a speed-conditioned model is given.",
            "",
        ]

    lines += [
        "**Realism and control** (direction and aggressiveness measured from positions with the "
        "dataset's rules; W1 = Wasserstein-1 to the test split, mean over classes)",
        "",
        "| model | direction acc. | aggressiveness acc. | balanced aggr. acc. | feasible | "
        "W1 lat. displ. (m) | W1 peak lat. speed (m/s) | W1 peak lat. acc. (m/s^2) | "
        "W1 mean lon. speed (m/s) | W1 peak jerk (m/s^3) | nearest-train ADE p05 / p50 (m) | "
        "memorisation ratio |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, result in (*models.items(), ("data ceiling", ceiling)):
        w1 = [
            _cell_mean([row[feature] for row in result["wasserstein"]])
            for feature in (
                "lateral_displacement",
                "peak_lateral_speed",
                "peak_lateral_acceleration",
                "mean_longitudinal_speed",
                "peak_jerk",
            )
        ]
        memorised = result.get("memorisation")
        nearest = (
            f"{memorised['generated'][0]:.2f} / {memorised['generated'][2]:.2f} "
            f"(test {memorised['test'][0]:.2f} / {memorised['test'][2]:.2f})"
            if memorised
            else "-"
        )
        ratio = f"{memorised['train_to_test_ratio']:.2f}" if memorised else "-"
        lines.append(
            f"| {name} | {result['direction_accuracy']:.3f} | {result['aggressiveness_accuracy']:.3f} | "
            f"{result['controllability']['aggressiveness_balanced_accuracy']:.3f} | "
            f"{result['feasible_share']:.3f} | {' | '.join(w1)} | {nearest} | {ratio} |"
        )
    own = ceiling["reference_controllability"]
    lines += [
        "",
        f"**Per initial-speed band** (class-mean c1 / c2 at {TARGET_THRESHOLD} m, direction and "
        "aggressiveness accuracy; each side banded by its own initial speed; n_ref / n_gen trajectories)",
        "",
        "| model | " + " | ".join(f"{band} m/s" for band, _, _ in SPEED_BANDS) + " |",
        "|---|" + "---:|" * len(SPEED_BANDS),
    ]
    for name, result in (*models.items(), ("data ceiling", ceiling)):
        cells = [
            f"{_cell(band['c1'][TARGET_THRESHOLD])} / {_cell(band['c2'][TARGET_THRESHOLD])}, "
            f"{_cell(band['direction_accuracy'])} / {_cell(band['aggressiveness_accuracy'])} "
            f"({band['n_reference']} / {band['n_generated']})"
            for band in result["speed_bands"]
        ]
        marker = " (default)" if result.get("default") else ""
        lines.append(f"| {name}{marker} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Memorisation ratio: median ADE of the generated trajectories to their nearest neighbour in "
        "a random training subset of the test split's size, divided by the same to the test split "
        "(about 1 without memorisation, well below 1 with it).",
        "",
        f"The rules applied to the test split's own positions give its stored direction for "
        f"{own['direction_accuracy']:.1%} and its stored aggressiveness for "
        f"{own['aggressiveness_accuracy']:.1%} of the lane changes; {own['feasible_share']:.1%} of them "
        "are feasible.",
        "",
    ]

    curve_thresholds = ceiling["curve"]["thresholds"]
    lines += [
        "**Mean c1 / c2 over ADE thresholds**",
        "",
        "| threshold (m) | " + " | ".join(measured) + " |",
        "|---:|" + "---:|" * len(measured),
    ]
    for i, t in enumerate(curve_thresholds):
        cells = [
            f"{_cell(r['curve']['mean']['c1'][i])} / {_cell(r['curve']['mean']['c2'][i])}"
            for r in measured.values()
        ]
        lines.append(f"| {t:g} | " + " | ".join(cells) + " |")
    lines.append("")

    for name, result in models.items():
        sweep = result.get("guidance_sweep")
        if not sweep:
            continue
        lines += [
            f"**Guidance sweep, {name}** (mean over classes)",
            "",
            "| w | "
            + " | ".join(f"c1@{t} | c2@{t}" for t in thresholds)
            + " | direction acc. | aggressiveness acc. | feasible |",
            "|---:|" + "---:|---:|" * len(thresholds) + "---:|---:|---:|",
        ]
        for i, weight in enumerate(sweep["weights"]):
            cells = []
            for t in thresholds:
                cells += [_cell(sweep["mean_c1"][t][i]), _cell(sweep["mean_c2"][t][i])]
            lines.append(
                f"| {weight:g} | {' | '.join(cells)} | {sweep['direction_accuracy'][i]:.3f} | "
                f"{sweep['aggressiveness_accuracy'][i]:.3f} | {sweep['feasible_share'][i]:.3f} |"
            )
        lines += ["", f"Best w for {name}: {sweep['best']['weight']:g} ({sweep['best']['criterion']}).", ""]

    if document.get("targets"):
        lines += ["**Targets (issue 4, section 5)**", "", "| target | measured | met |", "|---|---:|---|"]
        for target in document["targets"]:
            lines.append(
                f"| {target['target']} | {target['value']:.3f} | {'yes' if target['met'] else 'NO'} |"
            )
        lines.append("")
    return "\n".join(lines)


def _cell_mean(values: list[float | None], digits: int = 3) -> str:
    present = [v for v in values if v is not None]
    return f"{np.mean(present):.{digits}f}" if present else "n/a"


def format_csv(document: dict) -> str:
    """One row per (source, class): source, label, n_reference, n_generated, c1/c2 per threshold.

    :param document: the output of :func:`evaluate`
    """
    thresholds = list(document["ceiling"]["mean"])
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        ["source", "label", "n_reference", "n_generated"]
        + [f"{key}_{t}" for t in thresholds for key in ("c1", "c2")]
    )
    sources = [*document["models"].items(), ("data ceiling", document["ceiling"])]
    for name, result in sources:
        for row in result["rows"]:
            writer.writerow(
                [name, row["label"], row["n_reference"], row["n_generated"]]
                + [
                    "n/a" if row[key][t] is None else f"{row[key][t]:.4f}"
                    for t in thresholds
                    for key in ("c1", "c2")
                ]
            )
    for name in ("cvae", "transfusor"):
        for row in document["paper"][name]:
            writer.writerow(
                [f"paper {name} (real highD, different data)", row["label"], "", ""]
                + [
                    f"{row[key][t]:.2f}" if t in row[key] else "n/a"
                    for t in thresholds
                    for key in ("c1", "c2")
                ]
            )
    return buffer.getvalue()
