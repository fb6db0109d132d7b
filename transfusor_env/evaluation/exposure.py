"""Naturalistic cut-in exposure: the density of cut-ins over (label, gap, relative speed, ego speed).

The cut-ins of a highD-format corpus (:func:`transfusor_env.data.cut_ins.find_cut_ins`: gap and
relative speed at the start of the cutter's lateral movement, the benchmark's convention, and the
follower's speed) give

- the exposure rate, cut-ins per km of follower travel;
- each label's naturalistic share (its count over all cut-ins);
- per label, a Gaussian mixture over x = (gap, relative_speed, ego_speed) (scikit-learn's
  GaussianMixture, full covariances, the number of components chosen by BIC up to ``components``
  and at most one per :data:`EVENTS_PER_COMPONENT` cut-ins), truncated to the support and
  normalised on it: p(x | label) = N_mix(x) / Z for x in the support, 0 outside.

The support is the box the data spans (each dimension's [min, max], widened by ``margin`` of its
range on both sides) intersected with what TransfusorCutIn-v0's ``cut_in_scenario`` accepts
(:data:`SCENARIO_LIMITS`, and the cutter's speed ego_speed + relative_speed in
:data:`CUTTER_SPEED_RANGE`). Cut-ins outside what the environment accepts (e.g. a negative gap: the
cutter was still beside the follower when it started to move over) cannot be simulated: they are
counted under ``excluded`` and left out of the density and of the rate, so that the rate times a
crash probability per simulated cut-in is crashes per km from the cut-ins the environment can play
(in the default corpus 515 of 5,335 are excluded, 293 of them because the follower drove faster than
the environment's 40 m/s). Nothing is clipped to an edge: a draw lies where the data lies.

Z = P_mix(support) is estimated once, by Monte Carlo with :data:`NORMALISER_SAMPLES` draws (its
standard error is about 2e-4), and stored with the fit; :meth:`CutInExposure.load` checks it with
:data:`CHECK_SAMPLES` draws.

A label with fewer than ``min_events`` cut-ins keeps its own share but borrows the shape of its
density from a pool: the cut-ins of the same vehicle type and direction (all aggressiveness
levels), else of the same vehicle type, else all cut-ins; ``fitted_on`` in the JSON says which.

The shipped default (``transfusor_env/envs/cut_in_exposure.json``) is fitted from the default
synthetic corpus by::

    transfusor exposure --out transfusor_env/envs/cut_in_exposure.json

(``transfusor exposure --highd DIR --out FILE`` fits a real highD corpus's.)
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular
from scipy.special import logsumexp

from transfusor_env.data.cut_ins import DIMENSIONS, CutInEvents, find_cut_ins
from transfusor_env.files import atomic_write_text, read_json
from transfusor_env.labels import LABELS, Label
from transfusor_env.limits import MAX_EXPOSURE_COMPONENTS, MAX_EXPOSURE_SAMPLES, MAX_SEED

__all__ = [
    "CUTTER_SPEED_RANGE",
    "DEFAULT_PATH",
    "DIMENSIONS",
    "SCENARIO_LIMITS",
    "CutInDraws",
    "CutInEvents",
    "CutInExposure",
    "LabelDensity",
    "exposure_from_corpus",
    "find_cut_ins",
    "fit_exposure",
    "load_exposure",
    "scenario_of",
]

FORMAT = "transfusor-cut-in-exposure"
FORMAT_VERSION = 1
DEFAULT_PATH = Path(__file__).resolve().parents[1] / "envs" / "cut_in_exposure.json"
UNITS: tuple[str, ...] = ("m", "m/s", "m/s")
# What TransfusorCutIn-v0's CutInScenario.from_config accepts (envs/cut_in.py): gap, relative_speed
# and ego_speed ranges, and the cutter's speed ego_speed + relative_speed (tests check they agree).
SCENARIO_LIMITS: tuple[tuple[float, float], ...] = ((0.0, 200.0), (-40.0, 20.0), (1.0, 40.0))
CUTTER_SPEED_RANGE: tuple[float, float] = (1.0, 45.0)
NORMALISER_SAMPLES = 1_000_000
CHECK_SAMPLES = 20_000  # draws with which load() checks each stored normaliser
EVENTS_PER_COMPONENT = 25  # cut-ins per mixture component at least
MIN_FIT_EVENTS = 4  # a full 3 x 3 covariance needs 4 points
MIN_EVENTS = 30  # fewer cut-ins than this: the label's density is fitted on a pool
DEFAULT_COMPONENTS = 4
DEFAULT_MARGIN = 0.05
MIN_SPREAD = 1.0  # m or m/s: the box and the fitted scale of data that hardly vary (a handful of cut-ins)
_PROBABILITY_TOLERANCE = 1e-9  # numpy's choice accepts probabilities summing to 1 within 1.5e-8


@dataclass(frozen=True)
class CutInDraws:
    """Cut-ins drawn from an exposure: ``labels`` (n,) class strings, ``x`` (n, 3) (gap,
    relative_speed, ego_speed)."""

    labels: np.ndarray
    x: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def scenario(self, i: int) -> dict:
        """The ``config["cut_in_scenario"]`` keys that replay draw ``i`` in TransfusorCutIn-v0."""
        return scenario_of(str(self.labels[i]), self.x[i])


def scenario_of(label: str, x: Sequence[float]) -> dict:
    """``{"label", "onset_gap", "relative_speed", "ego_speed"}`` of one cut-in, for ``cut_in_scenario``."""
    onset_gap, relative_speed, ego_speed = (float(v) for v in x)
    return {
        "label": str(label),
        "onset_gap": onset_gap,
        "relative_speed": relative_speed,
        "ego_speed": ego_speed,
    }


@dataclass(frozen=True, eq=False)
class LabelDensity:
    """One label's Gaussian mixture over (gap, relative_speed, ego_speed), truncated to the support.

    :param weights: (K,) component weights, sum 1
    :param means: (K, 3)
    :param covariances: (K, 3, 3), positive definite
    :param normaliser: Z, the mixture's probability of the support (the truncated density is N_mix / Z)
    :param cut_ins: the label's own cut-ins
    :param fitted_on: the labels whose cut-ins the mixture was fitted on (the label itself unless pooled)
    """

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    normaliser: float
    cut_ins: int
    fitted_on: tuple[str, ...]
    cholesky: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cholesky", np.linalg.cholesky(self.covariances))

    def mixture_log_pdf(self, x: np.ndarray) -> np.ndarray:
        """log N_mix(x), (n,), untruncated."""
        d = x.shape[1]
        terms = np.empty((len(x), len(self.weights)))
        for k, (weight, mean, chol) in enumerate(zip(self.weights, self.means, self.cholesky, strict=True)):
            z = solve_triangular(chol, (x - mean).T, lower=True)
            terms[:, k] = (
                math.log(weight) - 0.5 * np.sum(z**2, axis=0) - np.sum(np.log(np.diag(chol)))
                - 0.5 * d * math.log(2 * math.pi)
            )  # fmt: skip
        return logsumexp(terms, axis=1)

    def draw_mixture(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) draws of the untruncated mixture."""
        component = rng.choice(len(self.weights), size=n, p=self.weights)
        x = rng.standard_normal((n, self.means.shape[1]))
        for k, (mean, chol) in enumerate(zip(self.means, self.cholesky, strict=True)):
            rows = component == k
            x[rows] = mean + x[rows] @ chol.T
        return x


def _in_support(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    cutter = x[:, 1] + x[:, 2]
    return (
        np.all((x >= bounds[:, 0]) & (x <= bounds[:, 1]), axis=1)
        & (cutter >= CUTTER_SPEED_RANGE[0])
        & (cutter <= CUTTER_SPEED_RANGE[1])
    )


def _check_x(x: object, what: str = "x") -> np.ndarray:
    try:
        array = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"{what} must be an (n, 3) array of numbers (gap, relative_speed, ego_speed)"
        ) from None
    if array.ndim == 1 and array.shape == (3,):
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{what} must have shape (n, 3) (gap, relative_speed, ego_speed), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{what} must be finite")
    return array


def _canonical(label: object, what: str = "label") -> str:
    try:
        return str(Label.parse(label))
    except ValueError:
        raise ValueError(f"{what} {label!r} is not a class; valid: {', '.join(LABELS)}") from None


@dataclass(frozen=True, eq=False)
class CutInExposure:
    """Naturalistic cut-in exposure: rate, label shares and each label's density (module docstring).

    :param labels: labels with cut-ins, in LABELS order
    :param label_probabilities: (L,) naturalistic share per label, sum 1
    :param cut_ins: cut-ins within the support (behind the rate and the shares)
    :param follower_km: km of follower travel they happened in
    :param bounds: (3, 2) (low, high) of gap, relative_speed, ego_speed
    :param densities: one LabelDensity per label
    :param excluded: cut-ins found but outside what the environment accepts, by reason
    :param source: where the cut-ins came from, and how they were fitted
    """

    labels: tuple[str, ...]
    label_probabilities: np.ndarray
    cut_ins: int
    follower_km: float
    bounds: np.ndarray
    densities: tuple[LabelDensity, ...]
    excluded: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)

    @property
    def cut_ins_per_km(self) -> float:
        """Cut-ins within the support per km of follower travel."""
        return self.cut_ins / self.follower_km

    @property
    def counts(self) -> dict[str, int]:
        """Cut-ins per label."""
        return {label: d.cut_ins for label, d in zip(self.labels, self.densities, strict=True)}

    def density(self, label: str) -> LabelDensity:
        return self.densities[self.labels.index(_canonical(label))]

    def in_support(self, x: np.ndarray) -> np.ndarray:
        """(n,) whether each (gap, relative_speed, ego_speed) lies in the support."""
        return _in_support(_check_x(x), self.bounds)

    # --- sampling and densities ----------------------------------------------------------------

    def sample(self, n: int, rng: np.random.Generator) -> CutInDraws:
        """``n`` naturalistic cut-ins: a label by its share, then x from its truncated density."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_EXPOSURE_SAMPLES:
            raise ValueError(f"n must be an integer in [0, {MAX_EXPOSURE_SAMPLES}], got {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        n = int(n)
        which = rng.choice(len(self.labels), size=n, p=self.label_probabilities)
        x = np.empty((n, 3))
        for k, density in enumerate(self.densities):
            rows = np.flatnonzero(which == k)
            x[rows] = self._draw_truncated(density, len(rows), rng)
        return CutInDraws(labels=np.asarray(self.labels, dtype=str)[which], x=x)

    def sample_label(self, label: str, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) draws of x from one label's truncated density."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_EXPOSURE_SAMPLES:
            raise ValueError(f"n must be an integer in [0, {MAX_EXPOSURE_SAMPLES}], got {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        label = _canonical(label)
        if label not in self.labels:
            raise ValueError(
                f"label {label!r} has no cut-ins in this exposure; it has {', '.join(self.labels)}"
            )
        return self._draw_truncated(self.density(label), int(n), rng)

    def _draw_truncated(self, density: LabelDensity, n: int, rng: np.random.Generator) -> np.ndarray:
        kept: list[np.ndarray] = []
        have = drawn = 0
        enough = 20 * n / density.normaliser + 100_000  # far beyond what Z promises
        while have < n:
            if drawn > enough:
                raise ValueError(
                    f"{have} of {drawn} draws of {'+'.join(density.fitted_on)}'s mixture lie in the support, "
                    f"but its stored normaliser says {density.normaliser:g}: the exposure is inconsistent"
                )
            batch = min(int((n - have) / density.normaliser * 1.1) + 16, 1_000_000)
            draws = density.draw_mixture(batch, rng)
            draws = draws[_in_support(draws, self.bounds)]
            kept.append(draws)
            have, drawn = have + len(draws), drawn + batch
        return np.concatenate(kept)[:n] if kept else np.empty((0, 3))

    def _label_indices(self, labels: Sequence[str], n: int) -> np.ndarray:
        """Index into self.labels per entry, -1 for a class with no cut-ins (or 'highway-env')."""
        if isinstance(labels, str):
            labels = [labels] * n
        values = np.asarray(labels, dtype=object).reshape(-1)
        if len(values) != n:
            raise ValueError(f"labels has {len(values)} entries, x has {n} rows")
        indices = np.full(n, -1, dtype=np.int64)
        for value in set(values.tolist()):
            if value == "highway-env":
                continue  # no naturalistic cut-in is highway-env's controller
            label = _canonical(value, "labels has")
            if label in self.labels:
                indices[values == value] = self.labels.index(label)
        return indices

    def conditional_log_density(self, labels: Sequence[str], x: np.ndarray) -> np.ndarray:
        """log p(x | label), (n,); -inf outside the support or for a label without cut-ins."""
        x = _check_x(x)
        indices = self._label_indices(labels, len(x))
        out = np.full(len(x), -np.inf)
        inside = _in_support(x, self.bounds)
        for k, density in enumerate(self.densities):
            rows = np.flatnonzero((indices == k) & inside)
            if rows.size:
                out[rows] = density.mixture_log_pdf(x[rows]) - math.log(density.normaliser)
        return out

    def log_density(self, labels: Sequence[str], x: np.ndarray) -> np.ndarray:
        """Joint log p(label, x) = log share(label) + log p(x | label), (n,); -inf outside the support."""
        x = _check_x(x)
        indices = self._label_indices(labels, len(x))
        log_share = np.where(indices >= 0, np.log(self.label_probabilities[np.maximum(indices, 0)]), -np.inf)
        return log_share + self.conditional_log_density(labels, x)

    # --- files -----------------------------------------------------------------------------------

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "dimensions": list(DIMENSIONS),
            "units": list(UNITS),
            "bounds": self.bounds.tolist(),
            "cutter_speed": list(CUTTER_SPEED_RANGE),
            "cut_ins": int(self.cut_ins),
            "follower_km": float(self.follower_km),
            "cut_ins_per_km": float(self.cut_ins_per_km),
            "excluded": dict(self.excluded),
            "source": dict(self.source),
            "labels": [
                {
                    "label": label,
                    "probability": float(p),
                    "cut_ins": int(d.cut_ins),
                    "fitted_on": list(d.fitted_on),
                    "weights": d.weights.tolist(),
                    "means": d.means.tolist(),
                    "covariances": d.covariances.tolist(),
                    "normaliser": float(d.normaliser),
                }
                for label, p, d in zip(self.labels, self.label_probabilities, self.densities, strict=True)
            ],
        }

    @classmethod
    def from_json(cls, document: Mapping, where: str = "exposure") -> CutInExposure:
        """Validate a :meth:`to_json` document; errors name ``where`` (e.g. the file) and the key."""
        return _from_json(document, where)

    def save(self, path: str | Path) -> Path:
        """Write the JSON document to ``path`` atomically."""
        return atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path | None = None) -> CutInExposure:
        """The exposure in ``path``; None: the shipped default, fitted from the default corpus."""
        path = Path(path) if path is not None else DEFAULT_PATH
        if path.is_dir():
            raise ValueError(f"{path} is a folder, not an exposure JSON file")
        return _from_json(read_json(path), str(path))


def load_exposure(path: str | Path | None = None) -> CutInExposure:
    """:meth:`CutInExposure.load`."""
    return CutInExposure.load(path)


# --- validation of a stored exposure -----------------------------------------------------------


def _fail(where: str, key: str, message: str) -> ValueError:
    return ValueError(f"{where}: key {key}: {message}")


def _array(
    document: Mapping, key: str, where: str, shape: tuple | None = None, at: str | None = None
) -> np.ndarray:
    name = at or key
    if key not in document:
        raise _fail(where, name, "is missing")
    try:
        array = np.asarray(document[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(where, name, "must be numbers") from None
    if shape is not None and (
        array.ndim != len(shape)
        or any(s is not None and a != s for a, s in zip(array.shape, shape, strict=True))
    ):
        raise _fail(
            where, name, f"must have shape {tuple('K' if s is None else s for s in shape)}, got {array.shape}"
        )
    if not np.isfinite(array).all():
        raise _fail(where, name, "must be finite")
    return array


def _from_json(document: object, where: str) -> CutInExposure:
    if not isinstance(document, Mapping):
        raise ValueError(f"{where}: must be a JSON object, got {type(document).__name__}")
    if document.get("format") != FORMAT:
        raise _fail(where, "format", f"must be {FORMAT!r}, got {document.get('format')!r}")
    if document.get("version") != FORMAT_VERSION:
        raise _fail(where, "version", f"must be {FORMAT_VERSION}, got {document.get('version')!r}")
    if list(document.get("dimensions", [])) != list(DIMENSIONS):
        raise _fail(where, "dimensions", f"must be {list(DIMENSIONS)}, got {document.get('dimensions')!r}")
    bounds = _array(document, "bounds", where, (3, 2))
    limits = np.asarray(SCENARIO_LIMITS)
    if (
        np.any(bounds[:, 0] >= bounds[:, 1])
        or np.any(bounds[:, 0] < limits[:, 0])
        or np.any(bounds[:, 1] > limits[:, 1])
    ):
        raise _fail(
            where,
            "bounds",
            f"each (low, high) must have low < high within {limits.tolist()}, got {bounds.tolist()}",
        )
    cut_ins = document.get("cut_ins")
    if isinstance(cut_ins, bool) or not isinstance(cut_ins, int) or cut_ins < 1:
        raise _fail(where, "cut_ins", f"must be an integer >= 1, got {cut_ins!r}")
    follower_km = document.get("follower_km")
    if (
        isinstance(follower_km, bool)
        or not isinstance(follower_km, (int, float))
        or not (math.isfinite(follower_km) and follower_km > 0)
    ):
        raise _fail(where, "follower_km", f"must be a finite number > 0, got {follower_km!r}")
    for key in ("excluded", "source"):
        if not isinstance(document.get(key, {}), Mapping):
            raise _fail(where, key, "must be a JSON object")
    rows = document.get("labels")
    if not isinstance(rows, list) or not rows:
        raise _fail(where, "labels", "must be a non-empty list")
    labels, probabilities, densities = [], [], []
    for i, row in enumerate(rows):
        at = f"labels[{i}]"
        if not isinstance(row, Mapping):
            raise _fail(where, at, "must be a JSON object")
        label = row.get("label")
        if label not in LABELS:
            raise _fail(where, f"{at}.label", f"must be a class ({', '.join(LABELS)}), got {label!r}")
        if label in labels:
            raise _fail(where, f"{at}.label", f"repeats {label!r}")
        probability = float(_array(row, "probability", where, (), f"{at}.probability"))
        if not 0 < probability <= 1:
            raise _fail(where, f"{at}.probability", f"must be in (0, 1], got {probability!r}")
        count = row.get("cut_ins")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise _fail(where, f"{at}.cut_ins", f"must be an integer >= 1, got {count!r}")
        fitted_on = row.get("fitted_on")
        if not isinstance(fitted_on, list) or not fitted_on or any(name not in LABELS for name in fitted_on):
            raise _fail(where, f"{at}.fitted_on", f"must be a non-empty list of classes, got {fitted_on!r}")
        weights = _array(row, "weights", where, (None,), f"{at}.weights")
        k = len(weights)
        if not 1 <= k <= MAX_EXPOSURE_COMPONENTS:
            raise _fail(
                where, f"{at}.weights", f"must hold 1 to {MAX_EXPOSURE_COMPONENTS} components, got {k}"
            )
        if np.any(weights <= 0) or abs(weights.sum() - 1) > _PROBABILITY_TOLERANCE:
            raise _fail(where, f"{at}.weights", f"must be > 0 and sum to 1, got {weights.tolist()}")
        means = _array(row, "means", where, (k, 3), f"{at}.means")
        covariances = _array(row, "covariances", where, (k, 3, 3), f"{at}.covariances")
        if not np.allclose(covariances, np.swapaxes(covariances, 1, 2), rtol=1e-9, atol=1e-12):
            raise _fail(where, f"{at}.covariances", "must be symmetric")
        try:
            np.linalg.cholesky(covariances)
        except np.linalg.LinAlgError:
            raise _fail(where, f"{at}.covariances", "must be positive definite") from None
        normaliser = float(_array(row, "normaliser", where, (), f"{at}.normaliser"))
        if not 1e-6 <= normaliser <= 1:
            raise _fail(
                where,
                f"{at}.normaliser",
                f"must be in [1e-6, 1] (the mixture's mass in the support), got {normaliser!r}",
            )
        labels.append(label)
        probabilities.append(probability)
        densities.append(LabelDensity(weights, means, covariances, normaliser, count, tuple(fitted_on)))
    probabilities = np.asarray(probabilities)
    if abs(probabilities.sum() - 1) > _PROBABILITY_TOLERANCE:
        raise _fail(where, "labels[*].probability", f"must sum to 1, sum to {probabilities.sum()!r}")
    if sum(d.cut_ins for d in densities) != cut_ins:
        raise _fail(
            where,
            "cut_ins",
            f"is {cut_ins}, but the labels' cut_ins sum to {sum(d.cut_ins for d in densities)}",
        )
    # The stored normaliser is the mixture's mass in the support: a quick Monte Carlo check.
    for i, (label, density) in enumerate(zip(labels, densities, strict=True)):
        mass = float(
            np.mean(_in_support(density.draw_mixture(CHECK_SAMPLES, np.random.default_rng(i)), bounds))
        )
        z = density.normaliser
        if abs(mass - z) > 6 * math.sqrt(max(z * (1 - z), 1e-4) / CHECK_SAMPLES) + 1e-3:
            raise _fail(
                where, f"labels[{i}].normaliser",
                f"{label}'s is {z!r}, but its mixture puts {mass:.4f} of its mass in the support",
            )  # fmt: skip
    order = np.argsort([LABELS.index(label) for label in labels], kind="stable")
    return CutInExposure(
        labels=tuple(labels[i] for i in order),
        label_probabilities=probabilities[order],
        cut_ins=cut_ins,
        follower_km=float(follower_km),
        bounds=bounds,
        densities=tuple(densities[i] for i in order),
        excluded=dict(document.get("excluded", {})),
        source=dict(document.get("source", {})),
    )


# --- fitting -----------------------------------------------------------------------------------


def _pool(label: str, labels: np.ndarray, min_events: int) -> tuple[str, ...]:
    """The labels whose cut-ins a label's density is fitted on (module docstring)."""
    parsed = Label.parse(label)
    present = [name for name in LABELS if np.any(labels == name)]
    for keep in (
        lambda other: other == parsed,
        lambda other: (other.vehicle_type, other.direction) == (parsed.vehicle_type, parsed.direction),
        lambda other: other.vehicle_type == parsed.vehicle_type,
        lambda other: True,
    ):
        pool = tuple(name for name in present if keep(Label.parse(name)))
        if sum(int(np.sum(labels == name)) for name in pool) >= min_events:
            return pool
    return tuple(present)


def _fit_mixture(x: np.ndarray, components: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weights, means, covariances) in x's units; BIC picks the number of components."""
    from sklearn.mixture import GaussianMixture

    centre, scale = x.mean(axis=0), x.std(axis=0)
    scale = np.maximum(scale, MIN_SPREAD / 10)
    z = (x - centre) / scale
    most = max(1, min(components, len(x) // EVENTS_PER_COMPONENT))
    best, best_bic = None, np.inf
    for k in range(1, most + 1):
        mixture = GaussianMixture(
            n_components=k, covariance_type="full", reg_covar=1e-4, n_init=2, random_state=seed, max_iter=500
        ).fit(z)
        bic = mixture.bic(z)
        if bic < best_bic:
            best, best_bic = mixture, bic
    means = best.means_ * scale + centre
    covariances = best.covariances_ * np.outer(scale, scale)[None]
    covariances = (covariances + np.swapaxes(covariances, 1, 2)) / 2
    return best.weights_ / best.weights_.sum(), means, covariances


def _check_int(value: object, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return int(value)


def fit_exposure(
    events: CutInEvents,
    follower_km: float,
    *,
    components: int = DEFAULT_COMPONENTS,
    seed: int = 0,
    margin: float = DEFAULT_MARGIN,
    min_events: int = MIN_EVENTS,
    normaliser_samples: int = NORMALISER_SAMPLES,
    source: Mapping | None = None,
) -> CutInExposure:
    """Fit the exposure of the cut-ins (module docstring).

    :param events: the cut-ins (:func:`~transfusor_env.data.cut_ins.find_cut_ins`)
    :param follower_km: km of follower travel they happened in (``events.follower_km``)
    :param components: most mixture components per label (BIC picks up to this, and at most one per
        EVENTS_PER_COMPONENT cut-ins)
    :param seed: seed of the mixture fits and of the normalisers' Monte Carlo
    :param margin: the box is the data's [min, max] widened by this share of its range each side
    :param min_events: a label with fewer cut-ins is fitted on a pool (module docstring)
    :param normaliser_samples: Monte Carlo draws of each normaliser
    :param source: what to record about where the cut-ins came from
    """
    if not isinstance(events, CutInEvents):
        raise ValueError(f"events must be CutInEvents (find_cut_ins), got {type(events).__name__}")
    if (
        isinstance(follower_km, bool)
        or not isinstance(follower_km, (int, float, np.floating))
        or not (math.isfinite(follower_km) and follower_km > 0)
    ):
        raise ValueError(f"follower_km must be a finite number > 0, got {follower_km!r}")
    components = _check_int(components, "components", 1, MAX_EXPOSURE_COMPONENTS)
    seed = _check_int(seed, "seed", 0, MAX_SEED)
    min_events = _check_int(min_events, "min_events", 1, 10**9)
    normaliser_samples = _check_int(normaliser_samples, "normaliser_samples", 1000, MAX_EXPOSURE_SAMPLES)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin <= 1:
        raise ValueError(f"margin must be a number in [0, 1], got {margin!r}")
    x = events.x
    limits = np.asarray(SCENARIO_LIMITS)
    cutter = x[:, 1] + x[:, 2]
    reasons = {
        "gap_below_0_m": x[:, 0] < limits[0, 0],
        f"gap_above_{limits[0, 1]:g}_m": x[:, 0] > limits[0, 1],
        "relative_speed_outside": (x[:, 1] < limits[1, 0]) | (x[:, 1] > limits[1, 1]),
        "ego_speed_outside": (x[:, 2] < limits[2, 0]) | (x[:, 2] > limits[2, 1]),
        "cutter_speed_outside": (cutter < CUTTER_SPEED_RANGE[0]) | (cutter > CUTTER_SPEED_RANGE[1]),
    }
    outside = np.zeros(len(x), dtype=bool)
    excluded = {}
    for reason, mask in reasons.items():
        excluded[reason] = int(np.sum(mask & ~outside))
        outside |= mask
    inside = ~outside
    if not inside.any():
        raise ValueError(
            f"none of the {len(x)} cut-ins lies where TransfusorCutIn-v0 can play it "
            f"(gap, relative_speed, ego_speed within {limits.tolist()}); excluded: {excluded}"
        )
    x, labels = x[inside], events.label[inside]
    if len(x) < MIN_FIT_EVENTS:
        raise ValueError(
            f"only {len(x)} of the {len(events)} cut-ins lie where TransfusorCutIn-v0 can play them "
            f"(excluded: {excluded}); a density needs at least {MIN_FIT_EVENTS}"
        )
    if len(x) < MIN_EVENTS:
        warnings.warn(
            f"only {len(x)} cut-ins to fit the exposure on: its density is a rough sketch", stacklevel=2
        )
    low, high = x.min(axis=0), x.max(axis=0)
    spread = np.maximum(high - low, MIN_SPREAD)
    bounds = np.stack(
        [np.maximum(low - margin * spread, limits[:, 0]), np.minimum(high + margin * spread, limits[:, 1])],
        axis=1,
    )
    bounds[:, 1] = np.maximum(bounds[:, 1], bounds[:, 0] + 1e-3)
    present = tuple(name for name in LABELS if np.any(labels == name))
    densities = []
    for i, label in enumerate(present):
        pool = _pool(label, labels, min_events)
        weights, means, covariances = _fit_mixture(x[np.isin(labels, pool)], components, seed)
        probe = LabelDensity(weights, means, covariances, 1.0, int(np.sum(labels == label)), pool)
        rng = np.random.default_rng([seed, i])
        normaliser = float(np.mean(_in_support(probe.draw_mixture(normaliser_samples, rng), bounds)))
        if normaliser < 1e-3:
            raise ValueError(
                f"the mixture of {label} puts {normaliser:.2g} of its mass in the support: refit"
            )
        densities.append(LabelDensity(weights, means, covariances, normaliser, probe.cut_ins, pool))
    counts = np.array([d.cut_ins for d in densities], dtype=np.float64)
    return CutInExposure(
        labels=present,
        label_probabilities=counts / counts.sum(),
        cut_ins=int(counts.sum()),
        follower_km=float(follower_km),
        bounds=bounds,
        densities=tuple(densities),
        excluded=excluded,
        source={
            **dict(source or {}),
            "cut_ins_found": len(events),
            "lane_changes": int(events.lane_changes),
            "total_km": float(events.total_km) if math.isfinite(events.total_km) else None,
            "skipped": dict(events.skipped),
            "components": components,
            "seed": seed,
            "margin": margin,
            "min_events": min_events,
            "normaliser_samples": normaliser_samples,
        },
    )


def exposure_from_corpus(
    highd: str | Path | None = None,
    *,
    components: int = DEFAULT_COMPONENTS,
    seed: int = 0,
    normaliser_samples: int = NORMALISER_SAMPLES,
) -> CutInExposure:
    """The exposure of a highD-format folder (or one recording); None: the default synthetic corpus.

    :param highd: folder of highD recordings, or one recording; None builds (or reuses) the default
        corpus with its recordings kept (:func:`transfusor_env.data.corpus.build_default_corpus`)
    :param components: most mixture components per label
    :param seed: seed of the fits
    :param normaliser_samples: Monte Carlo draws of each label's normaliser
    """
    if highd is None:
        from transfusor_env.data.corpus import CORPUS_VERSION, DEFAULT_SEED, build_default_corpus

        folder = build_default_corpus(keep_recordings=True)["all"].parent / "highd"
        source = {
            "corpus": "default synthetic",
            "corpus_version": CORPUS_VERSION,
            "corpus_seed": DEFAULT_SEED,
        }
    else:
        folder = Path(highd)
        source = {"corpus": str(highd)}
    import sklearn

    events = find_cut_ins(folder)
    source["versions"] = {"numpy": np.__version__, "scikit-learn": sklearn.__version__}
    source["command"] = "transfusor exposure" + ("" if highd is None else f" --highd {highd}")
    source["counts_found"] = events.counts()
    source["extrapolated_followers"] = int(np.sum(events.extrapolated))
    return fit_exposure(
        events, events.follower_km, components=components, seed=seed,
        normaliser_samples=normaliser_samples, source=source,
    )  # fmt: skip


def summary(exposure: CutInExposure) -> str:
    """A few lines: the rate, and each label's cut-ins, share and components."""
    lines = [
        f"{exposure.cut_ins} cut-ins in {exposure.follower_km:.1f} km of follower travel: "
        f"{exposure.cut_ins_per_km:.3f} cut-ins per km",
        f"excluded (the environment cannot play them): {exposure.excluded}",
        "bounds: "
        + ", ".join(
            f"{name} [{low:.2f}, {high:.2f}]"
            for name, (low, high) in zip(DIMENSIONS, exposure.bounds, strict=True)
        ),
    ]
    for label, p, d in zip(exposure.labels, exposure.label_probabilities, exposure.densities, strict=True):
        pooled = "" if d.fitted_on == (label,) else f", fitted on {'+'.join(d.fitted_on)}"
        lines.append(f"  {label}: {d.cut_ins} cut-ins, share {p:.4f}, {len(d.weights)} components{pooled}")
    return "\n".join(lines)


# --- command line (``transfusor exposure``; also ``python -m transfusor_env.evaluation.exposure``) ----


def add_arguments(parser) -> None:
    """The options of ``transfusor exposure`` (defaults None: :func:`run` fills in its own)."""
    parser.add_argument(
        "--highd", default=None,
        help="folder of highD recordings, or one recording (default: the default synthetic corpus)",
    )  # fmt: skip
    parser.add_argument("--out", required=True, help="JSON file for the fitted exposure")
    parser.add_argument("--components", type=int, default=None, help="most mixture components per label")
    parser.add_argument("--seed", type=int, default=None, help="seed of the fits and of the normalisers")
    parser.add_argument("--normaliser-samples", type=int, default=None, help="draws of each normaliser")
    parser.add_argument("--json", action="store_true", help="print the fitted exposure as JSON")


def run(args) -> int:
    """``transfusor exposure``: fit and write the exposure, print its summary."""
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a JSON file name")
    if (
        args.highd is not None
        and not Path(args.highd).exists()
        and not Path(f"{args.highd}_recordingMeta.csv").exists()
    ):
        raise FileNotFoundError(f"--highd {args.highd} does not exist")

    def given(value, default):
        return default if value is None else value

    # Checked before the corpus is read (minutes for the default one).
    components = _check_int(
        given(args.components, DEFAULT_COMPONENTS), "--components", 1, MAX_EXPOSURE_COMPONENTS
    )
    seed = _check_int(given(args.seed, 0), "--seed", 0, MAX_SEED)
    samples = _check_int(
        given(args.normaliser_samples, NORMALISER_SAMPLES), "--normaliser-samples", 1000, MAX_EXPOSURE_SAMPLES
    )
    if args.highd is not None:
        from transfusor_env.data.highd import recording_files

        if out.resolve() in {path.resolve() for path in recording_files(args.highd)}:
            raise ValueError(f"--out would overwrite the input {out}; choose another file")
    exposure = exposure_from_corpus(args.highd, components=components, seed=seed, normaliser_samples=samples)
    exposure.save(out)
    if args.json:
        json.dump(exposure.to_json(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(summary(exposure))
    print(f"wrote {out}", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m transfusor_env.evaluation.exposure", description=__doc__.split("\n")[0]
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as error:
        print(f"exposure: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
