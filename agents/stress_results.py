"""The stress test's results: per-cell and pooled summaries, progress, the grid's naturalistic estimate.

Each result is a dataclass; ``to_json`` gives the keys, in the order, of the stress test's JSON
document (an interface: agents/ego_report.py and users' scripts read it). The progress floor
(:func:`apply_progress_floor`) and the reports (agents/stress_report.py) read that document.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from transfusor_env.envs.cut_in import (
    CUT_IN_LABELS,
    HIGHWAY_ENV_LABEL,
    LEVELS,
    label_level,
    label_vehicle_type,
)
from transfusor_env.evaluation.accelerated import Z95, Estimate, final_stage, wilson
from transfusor_env.evaluation.accelerated import summary as accelerated_summary
from transfusor_env.evaluation.exposure import CutInExposure
from transfusor_env.labels import VEHICLE_TYPES

QUANTILES = ("0.1", "0.5", "0.9")
# Progress (issue 22 item 6): every suite reports each policy's mean speed, share of time below
# SLOW_SPEED and distance, and a policy whose mean speed is below PROGRESS_FLOOR of the idm
# driver's in the same suite (of the ego's mean starting speed, idm's desired speed, where idm is
# not in the run) is flagged "not comparable" rather than ranked: standing still is no safety.
SLOW_SPEED = 10.0  # m/s (36 km/h)
PROGRESS_FLOOR = 0.5


@dataclass(frozen=True)
class CutInSummary:
    """Crash probability, minimum-TTC quantiles and peak deceleration over cut-in episodes.

    :param episodes: episodes summarised
    :param crashes: of them, those in which the ego crashed
    :param crashes_with_cutter: of the crashes, those with the cutter
    :param crash_probability: crashes / episodes with its 95 % Wilson interval (value, low, high)
    :param min_ttc: the minimum TTC's quantiles (QUANTILES), s; infinite where never on a collision course
    :param peak_deceleration: the ego's peak deceleration, mean and 0.9 quantile, m/s^2
    :param time_ttc_below_1_5: mean time with a TTC below 1.5 s, s
    """

    episodes: int
    crashes: int
    crashes_with_cutter: int
    crash_probability: dict
    min_ttc: dict
    peak_deceleration: dict
    time_ttc_below_1_5: float

    def to_json(self) -> dict:
        """The summary's keys in the JSON document."""
        return asdict(self)


@dataclass(frozen=True)
class Cell:
    """One grid cell's cut-ins and their summary.

    :param label: the cut-in label
    :param gap: the bumper gap at the start, m
    :param relative_speed: cutter minus ego at the start of the lateral movement, m/s
    :param summary: the cell's episodes summarised
    """

    label: str
    gap: float
    relative_speed: float
    summary: CutInSummary

    def to_json(self) -> dict:
        """The cell's keys in the JSON document: its coordinates, then its summary's."""
        return {"label": self.label, "gap": self.gap, "relative_speed": self.relative_speed,
                **self.summary.to_json()}  # fmt: skip


@dataclass(frozen=True)
class PlainSummary:
    """Crash probability and mean speed over the plain suite's episodes.

    :param episodes: episodes summarised
    :param crashes: of them, those in which the ego crashed
    :param crash_probability: crashes / episodes with its 95 % Wilson interval
    :param mean_speed: the ego's mean speed, m/s
    """

    episodes: int
    crashes: int
    crash_probability: dict
    mean_speed: float

    def to_json(self) -> dict:
        """The summary's keys in the JSON document."""
        return asdict(self)


@dataclass(frozen=True)
class Progress:
    """How far and fast a policy drove in one suite (before the progress floor is applied).

    :param episodes: episodes summarised
    :param mean_speed: mean speed, m/s (None where an outcome lacks it)
    :param share_below_slow_speed: share of the time below ``slow_speed``
    :param slow_speed: SLOW_SPEED, m/s
    :param distance_km_per_episode: mean distance per episode, km
    :param distance_km: distance of all episodes, km
    :param start_speed: mean speed at the start, m/s
    :param weighted: whether the means are naturalistic (importance-weighted) ones
    """

    episodes: int
    mean_speed: float | None
    share_below_slow_speed: float | None
    slow_speed: float
    distance_km_per_episode: float | None
    distance_km: float
    start_speed: float | None
    weighted: bool

    def to_json(self) -> dict:
        """The progress' keys in the JSON document (apply_progress_floor adds the floor's)."""
        return asdict(self)


@dataclass(frozen=True)
class GridNaturalisticEstimate:
    """The grid suite's crash probability per naturalistic cut-in and per km (importance sampling).

    :param crash_probability_per_cut_in: the estimate with its 95 % interval (value, low, high)
    :param crashes_per_km: the estimate times the measured cut-in rate, with its 95 % interval
    :param acceleration_factor: naturalistic km for the same interval / the benchmark's km
    :param naturalistic_km_for_same_interval: naturalistic distance for as wide an interval, km
    :param benchmark_km: the distance the benchmark drove, km
    :param share_of_variance_from_weights: the measured weights' share of the estimate's variance
    :param cut_ins_per_km: the measured naturalistic cut-in rate
    :param cut_ins_measured: cut-ins in the measurement
    :param share_beyond_grid: share of measured cut-ins beyond the grid (they take its edge cells)
    :param measurement: the command that made the measurement
    """

    crash_probability_per_cut_in: dict
    crashes_per_km: dict
    acceleration_factor: float
    naturalistic_km_for_same_interval: float
    benchmark_km: float
    share_of_variance_from_weights: float
    cut_ins_per_km: float
    cut_ins_measured: int
    share_beyond_grid: float
    measurement: str

    def to_json(self) -> dict:
        """The estimate's keys in the JSON document."""
        return asdict(self)


@dataclass(frozen=True)
class PolicyResults:
    """One policy's results; a section absent from its suites is None and left out of its document.

    :param cells: the grid's cells (cut-in suite)
    :param by_aggressiveness: the cut-ins pooled per aggressiveness level
    :param by_vehicle_type: the cut-ins pooled per cutter vehicle type (highway-env's left out)
    :param naturalistic: the grid's naturalistic estimate (a grid of every label), or the
        naturalistic suite's summary (accelerated.summary's document)
    :param plain: the plain suite's summary
    :param progress: suite -> the policy's progress there
    """

    cells: list[Cell] | None = None
    by_aggressiveness: dict[str, CutInSummary] | None = None
    by_vehicle_type: dict[str, CutInSummary] | None = None
    naturalistic: GridNaturalisticEstimate | dict | None = None
    plain: PlainSummary | None = None
    progress: dict[str, Progress] = field(default_factory=dict)

    def to_json(self) -> dict:
        """The policy's JSON document: its sections in order, those of suites not run left out."""
        document: dict = {}
        if self.cells is not None:
            document["cells"] = [cell.to_json() for cell in self.cells]
            document["by_aggressiveness"] = {k: v.to_json() for k, v in self.by_aggressiveness.items()}
            document["by_vehicle_type"] = {k: v.to_json() for k, v in self.by_vehicle_type.items()}
        if self.naturalistic is not None:
            estimate = self.naturalistic  # the naturalistic suite's is accelerated.summary's document
            document["naturalistic"] = estimate if isinstance(estimate, dict) else estimate.to_json()
        if self.plain is not None:
            document["plain"] = self.plain.to_json()
        document["progress"] = {suite: row.to_json() for suite, row in self.progress.items()}
        return document


def _quantiles(values: Sequence[float]) -> dict:
    # Order statistics (inverted CDF): a quantile that falls on "never on a collision course"
    # stays infinite (null in JSON) rather than becoming an interpolated nan.
    values = np.asarray(values, dtype=np.float64)
    return {q: float(np.quantile(values, float(q), method="inverted_cdf")) for q in QUANTILES}


def summarise(episodes: list[dict]) -> CutInSummary:
    """Crash probability, minimum-TTC quantiles and peak deceleration over cut-in episodes."""
    n, crashes = len(episodes), sum(e["crashed"] for e in episodes)
    peak = np.array([e["peak_deceleration"] for e in episodes])
    return CutInSummary(
        episodes=n,
        crashes=crashes,
        crashes_with_cutter=sum(e["collided_with_cutter"] for e in episodes),
        crash_probability=wilson(crashes, n),
        min_ttc=_quantiles([e["min_ttc"] for e in episodes]),
        peak_deceleration={"mean": float(peak.mean()), "0.9": float(np.quantile(peak, 0.9))},
        time_ttc_below_1_5=float(np.mean([e["time_ttc_below_1_5"] for e in episodes])),
    )


def summarise_plain(episodes: list[dict]) -> PlainSummary:
    """Crash probability and mean speed over plain-suite episodes."""
    crashes = sum(e["crashed"] for e in episodes)
    return PlainSummary(
        episodes=len(episodes),
        crashes=crashes,
        crash_probability=wilson(crashes, len(episodes)),
        mean_speed=float(np.mean([e["mean_speed"] for e in episodes])),
    )


def progress(episodes: Sequence[dict], weights: Sequence[float] | None = None) -> Progress:
    """Mean speed, share of time below SLOW_SPEED, distance (per episode and in all), start speed.

    :param episodes: run_episode's outcomes
    :param weights: importance weights p/q (the naturalistic suite's final stage): naturalistic
        means, self-normalised; None: plain means
    """
    weights = None if weights is None else np.asarray(weights, dtype=np.float64)

    def mean(key: str) -> float | None:  # None where an outcome lacks the key (a stand-in runner's)
        if not episodes or any(key not in e for e in episodes):
            return None
        return float(np.average([e[key] for e in episodes], weights=weights))

    return Progress(
        episodes=len(episodes),
        mean_speed=mean("mean_speed"),
        share_below_slow_speed=mean("share_below_slow_speed"),
        slow_speed=SLOW_SPEED,
        distance_km_per_episode=mean("distance_km"),
        distance_km=float(sum(e.get("distance_km", 0.0) for e in episodes)),
        start_speed=mean("start_speed"),
        weighted=weights is not None,
    )


def apply_progress_floor(documents: dict[str, dict]) -> None:
    """Mark each policy's progress per suite against the floor; ``comparable`` False below it.

    The floor is PROGRESS_FLOOR times the ``idm`` driver's mean speed in the same suite where idm
    runs, else times the policy's own mean starting speed (idm's desired speed, which it holds
    where nothing cuts in). A policy below the floor in any suite is not comparable: its crash
    rate is reported, not ranked (comparison_table says so).

    :param documents: policy name -> its JSON document (:meth:`PolicyResults.to_json`), marked in place
    """
    reference = documents.get("idm", {}).get("progress", {})
    for document in documents.values():
        for suite, row in document.get("progress", {}).items():
            if suite in reference and reference[suite]["mean_speed"] is not None:
                row["floor_speed"] = PROGRESS_FLOOR * reference[suite]["mean_speed"]
                row["floor_from"] = f"{PROGRESS_FLOOR:g} x idm's mean speed"
            elif row["start_speed"] is not None:
                row["floor_speed"] = PROGRESS_FLOOR * row["start_speed"]
                row["floor_from"] = f"{PROGRESS_FLOOR:g} x the mean starting speed"
            else:  # outcomes without speeds: nothing to judge, nothing flagged
                row["floor_speed"], row["floor_from"] = None, "unknown"
            row["comparable"] = (
                row["floor_speed"] is None
                or row["mean_speed"] is None
                or row["mean_speed"] >= row["floor_speed"]
            )
        document["comparable"] = all(row["comparable"] for row in document.get("progress", {}).values())


def _nearest(values: Sequence[float], grid: Sequence[float]) -> np.ndarray:
    grid = np.asarray(grid)
    return grid[np.abs(np.asarray(values, dtype=np.float64)[:, None] - grid[None, :]).argmin(axis=1)]


def _covered_cut_ins(cells: list[Cell], measurement: dict) -> list[dict]:
    """The measured cut-ins of a benchmark label, every one of whose labels the grid ran."""
    known = [e for e in measurement["cut_ins"] if e["label"] in CUT_IN_LABELS]
    if not known:
        raise ValueError("the naturalistic measurement holds no cut-in with a benchmark label")
    labels_run = {c.label for c in cells}
    covered = [e for e in known if e["label"] in labels_run]
    if len(covered) < len(known):
        missing = sorted({e["label"] for e in known} - labels_run)
        raise ValueError(
            f"the naturalistic estimate needs every label with naturalistic cut-ins; missing {missing}"
        )
    return covered


def _cell_counts(covered: list[dict], gaps: Sequence[float], speeds: Sequence[float]) -> dict[tuple, int]:
    """(label, gap, relative speed) of the nearest grid cell -> the measured cut-ins it stands for."""
    near_gap = _nearest([e["gap"] for e in covered], gaps)
    near_speed = _nearest([e["relative_speed"] for e in covered], speeds)
    counts: dict[tuple, int] = {}
    for event, gap, speed in zip(covered, near_gap, near_speed, strict=True):
        key = (event["label"], float(gap), float(speed))
        counts[key] = counts.get(key, 0) + 1
    return counts


def naturalistic_estimate(
    cells: list[Cell], episodes: list[dict], measurement: dict, gaps: Sequence[float], speeds: Sequence[float]
) -> GridNaturalisticEstimate:
    """Crash probability per naturalistic cut-in and per km, by importance sampling of the grid.

    Each measured naturalistic cut-in stands for the grid cell of its label and nearest gap and
    relative speed (those beyond the grid take the edge cell); a cell's weight is its share of
    them. The estimate sum_c w_c p_c has the variance of the benchmark's per-cell proportions
    (smoothed, so that cells without a crash still carry uncertainty) plus that of the weights
    (multinomial over the measured cut-ins). Per km it is multiplied by the measured cut-in rate
    (Poisson). The acceleration factor is the naturalistic distance a crash count would need for
    an interval as wide as the benchmark's own sampling error gives (the weights are measured once
    for every policy), divided by the distance the benchmark drove.
    """
    covered = _covered_cut_ins(cells, measurement)
    counts = _cell_counts(covered, gaps, speeds)
    index = {(c.label, c.gap, c.relative_speed): c.summary for c in cells}
    total = sum(counts.values())
    w = np.array([counts[k] / total for k in counts])
    x = np.array([index[k].crashes for k in counts], dtype=np.float64)
    n = np.array([index[k].episodes for k in counts], dtype=np.float64)
    p = x / n
    estimate = float(w @ p)
    smoothed = (x + 0.5) / (n + 1.0)
    sampling = float(np.sum(w**2 * smoothed * (1 - smoothed) / n))  # the benchmark's proportions
    weighting = max(float(w @ p**2 - estimate**2), 0.0) / total  # the measured weights
    variance = sampling + weighting
    half = Z95 * math.sqrt(variance)
    events = measurement["cut_ins"]
    km = float(measurement["distance_km"])
    rate, rate_var = len(events) / km, len(events) / km**2  # cut-ins per km, Poisson
    per_km = rate * estimate
    per_km_half = Z95 * math.sqrt(rate**2 * variance + estimate**2 * rate_var)
    benchmark_km = float(sum(e["distance_km"] for e in episodes))
    # A naturalistic crash count over K km gives per_km +- z sqrt(per_km / K): solve for the
    # benchmark's sampling half-width. With no crash at all, the smoothed rate stands in.
    sampling_half = Z95 * rate * math.sqrt(sampling)
    naturalistic_rate = per_km if per_km > 0 else rate * float(w @ smoothed)
    naturalistic_km = Z95**2 * naturalistic_rate / sampling_half**2
    beyond = np.mean(
        [not (min(gaps) <= e["gap"] <= max(gaps) and min(speeds) <= e["relative_speed"] <= max(speeds))
         for e in covered]
    )  # fmt: skip
    return GridNaturalisticEstimate(
        crash_probability_per_cut_in={
            "value": estimate, "low": max(0.0, estimate - half), "high": min(1.0, estimate + half)
        },
        crashes_per_km={"value": per_km, "low": max(0.0, per_km - per_km_half), "high": per_km + per_km_half},
        acceleration_factor=naturalistic_km / benchmark_km,
        naturalistic_km_for_same_interval=naturalistic_km,
        benchmark_km=benchmark_km,
        share_of_variance_from_weights=weighting / variance,
        cut_ins_per_km=rate,
        cut_ins_measured=len(events),
        share_beyond_grid=float(beyond),
        measurement=measurement.get("command", ""),
    )  # fmt: skip


def _cells(cut_in: list[dict], gaps, speeds, labels) -> list[Cell]:
    """Every cell of the grid, label by label, with its episodes summarised."""
    by_cell: dict[tuple, list[dict]] = {}
    for row in cut_in:
        by_cell.setdefault((row["label"], row["gap"], row["relative_speed"]), []).append(row)
    return [
        Cell(label, gap, speed, summarise(by_cell.get((label, gap, speed), [])))
        for label in labels
        for gap in gaps
        for speed in speeds
    ]


def policy_results(
    results: list[dict], gaps: Sequence[float], speeds: Sequence[float], labels: Sequence[str],
    naturalistic: dict | None,
) -> PolicyResults:  # fmt: skip
    """One policy's results from its episodes: cells, pools, naturalistic estimate, plain traffic.

    :param results: the policy's episode outcomes (run_episode's), both suites
    :param gaps: the grid's gaps, m
    :param speeds: the grid's relative speeds, m/s
    :param labels: the grid's labels
    :param naturalistic: the naturalistic measurement (load_naturalistic's); None: no estimate
    """
    by_suite = {suite: [r for r in results if r["suite"] == suite] for suite in ("cut-in", "plain")}
    sections: dict = {"progress": {suite: progress(rows) for suite, rows in by_suite.items() if rows}}
    cut_in = by_suite["cut-in"]
    if by_suite["plain"]:
        sections["plain"] = summarise_plain(by_suite["plain"])
    if not cut_in:
        return PolicyResults(**sections)
    cells = _cells(cut_in, gaps, speeds, labels)
    by_level = {level: summarise(rows) for level in LEVELS
                if (rows := [r for r in cut_in if label_level(r["label"]) == level])}  # fmt: skip
    by_type = {kind: summarise(rows) for kind in VEHICLE_TYPES
               if (rows := [r for r in cut_in if r["label"] != HIGHWAY_ENV_LABEL
                            and label_vehicle_type(r["label"]) == kind])}  # fmt: skip
    if naturalistic is not None:
        sections["naturalistic"] = naturalistic_estimate(cells, cut_in, naturalistic, gaps, speeds)
    return PolicyResults(cells=cells, by_aggressiveness=by_level, by_vehicle_type=by_type, **sections)


def policy_document(
    results: list[dict], gaps: Sequence[float], speeds: Sequence[float], labels: Sequence[str],
    naturalistic: dict | None,
) -> dict:  # fmt: skip
    """The JSON document of one policy: :func:`policy_results`' serialised."""
    return policy_results(results, gaps, speeds, labels, naturalistic).to_json()


def naturalistic_document(estimate: Estimate, exposure: CutInExposure, exposure_path: str) -> dict:
    """A policy's naturalistic suite: the estimate, its failures, its naturalistic progress."""
    outcomes, weights = final_stage(estimate)
    results = PolicyResults(
        naturalistic={**accelerated_summary(estimate, exposure), "exposure": exposure_path},
        progress={"naturalistic": progress(outcomes, weights)} if outcomes else {},
    )
    return results.to_json()
