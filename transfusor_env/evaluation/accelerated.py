"""Accelerated evaluation: a policy's crash probability per naturalistic cut-in, from few episodes.

Two estimators of p = P_p(crash), p the naturalistic exposure over (label, gap, relative_speed,
ego_speed) (:class:`~transfusor_env.evaluation.exposure.CutInExposure`), an episode of
TransfusorCutIn-v0 per draw:

- :func:`crude_monte_carlo`: draws from p, the crash share with its 95 % Wilson interval. The
  reference every other estimate is checked against, and the denominator of the acceleration factor.
- :func:`adaptive_importance_sampling`: the cross-entropy (CE) method (Rubinstein & Kroese, "The
  Cross-Entropy Method", Springer 2004; as Zhao et al., IEEE T-ITS 2017, use it for cut-ins) fits
  a proposal q to the policy's failure region in stages, then one final stage estimates
  p = E_q[1{crash} p(X)/q(X)] with likelihood-ratio weights.

The proposal (:class:`Proposal`) is a categorical over the exposure's labels times one Gaussian
per label over x = (gap, relative_speed, ego_speed), mixed with a defensive component of the
naturalistic density itself: q = a p + (1 - a) sum_l pi_l N(x; mu_l, S_l). The defensive share a
(Hesterberg 1995; Owen & Zhou, JASA 2000, "Safe and effective importance sampling") bounds every
weight: p/q <= 1/a, so that one draw where the Gaussians are thin (a failure region CE missed, a
label CE dropped) cannot blow the variance up, and q > 0 wherever p > 0, which unbiasedness needs.

The Gaussians are not truncated to the exposure's support: a draw outside it has p = 0, so its
term 1{crash} p/q is exactly 0 whatever the episode would do, and it is not simulated (the
environment could not play it). That is the truncated proposal's estimate without its normaliser,
which would have to be estimated and would bias the weights. Only simulated draws count as
episodes; every draw counts in the estimate's denominator.

CE stages rank the simulated draws by a continuous importance score (:func:`danger_score`: a
crash above any near miss, near misses by their minimum TTC, then by their minimum gap), take the
top ``elite_share`` of the stage as the level, take every episode so far at or above it as an
elite (all crashes once at least that share crashed: the last level), and refit pi_l and each
(mu_l, S_l) to the elites, each weighted by p over its own stage's q (the CE update for a rare
event under p, with the earlier stages' samples reused), the covariance widened
(:data:`COVARIANCE_INFLATION`) so that the proposal covers the failure region rather than its
elites. The final estimate uses only the final stage's draws, which are independent of the
stages that chose q: it is unbiased, its variance the sample variance of the weighted crash
indicators over n. Its 95 % interval is the normal one; with no crash in the final stage it is
[0, U] with U = (1/a) times the upper end of the exact (Clopper-Pearson) 95 % interval of q's
crash probability, since p = E_q[1{crash} p/q] <= P_q(crash)/a.

Limits (measured, benchmarks/bench_accelerated.py): one Gaussian per label follows one failure
mode per label; with a small budget (60 episodes for ``constant``) CE can lock onto a minor mode
and leave the main one to the defensive draws, whose rare hits make the estimate low with an
interval that misses (where defensive draws hit it, ``defensive_share_of_estimate`` near 1 flags it;
where none does, nothing in the run can). For a policy that crashes
in more than a few percent of cut-ins importance sampling gains nothing (acceleration below 1):
crude Monte Carlo is the better method there.

Per km: the crash probability times the exposure's rate (cut-ins per km of follower travel), with
the rate's Poisson uncertainty (its count of cut-ins) added by the delta method. The acceleration
factor is the episodes crude Monte Carlo would need for the same relative half-width,
z^2 (1 - p) / (p r^2) for relative half-width r, divided by the episodes this estimate simulated
(every stage counted).

Episodes are run by an :data:`EpisodeRunner`: a callable taking a list of (``cut_in_scenario``
dict, seed) and returning one outcome mapping per item, in order, with at least ``crashed`` and,
for the score, ``min_ttc`` and ``min_gap`` (TransfusorCutIn-v0's ``info["cut_in"]``). The stress
test's process pool is one (agents/stress_test.py), a batched engine can be another, and tests use
a synthetic crash function of x.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp
from scipy.stats import binomtest, multivariate_normal, norm

from transfusor_env.evaluation.exposure import CutInDraws, CutInExposure, scenario_of
from transfusor_env.limits import MAX_SEED

__all__ = [
    "EpisodeRunner",
    "Estimate",
    "Proposal",
    "acceleration_factor",
    "adaptive_importance_sampling",
    "crashes_per_km",
    "crude_monte_carlo",
    "danger_score",
    "effective_sample_size",
    "failure_list",
    "final_stage",
    "wilson",
]

EpisodeRunner = Callable[[Sequence[tuple[dict, int]]], Sequence[Mapping]]
Z95 = float(norm.ppf(0.975))
CRASH_SCORE = 2.0  # above any near miss's danger_score (< 1.01)
DEFENSIVE_SHARE = 0.1  # a: weights <= 1/a = 10
ELITE_SHARE = 0.1  # rho of the CE method
MIN_ELITES = 8  # elites per stage at least: a Gaussian in 3 dimensions needs a few more than 4 points
MIN_ELITES_PER_LABEL = 5  # fewer: the label's Gaussian takes the shape of all elites
LABEL_SMOOTHING = 0.7  # beta: pi_t = beta pi_hat + (1 - beta) pi_(t-1), so no label drops out at once
LABEL_FLOOR = 0.1  # share of pi spread evenly over the labels: a label CE saw few elites of keeps draws
# Variance factor on each fitted Gaussian: the elites' weighted covariance underestimates the
# failure region's spread (a few dozen elites, uneven weights), and a proposal thinner than the
# region leaves part of it to the defensive component, whose rare hits make the estimate skewed
# (intervals that undercover). Wider costs a little efficiency, thinner costs coverage: on a
# synthetic failure region (tests/evaluation/test_accelerated.py) 2 covered the truth in 7 of 10 runs, 4 in 7
# and 9 of 10, 9 in 9 and 9 of 10 at about the same acceleration.
COVARIANCE_INFLATION = 9.0
# Added to each fitted covariance (m, m/s, m/s): elites that nearly coincide (one crash corner)
# must not give a degenerate Gaussian that samples a point.
COVARIANCE_FLOOR = np.diag([1.0, 0.5, 0.5]) ** 2
MAX_ADAPTIVE_STAGES = 4
ADAPTIVE_SHARE = 0.5  # of the budget the adaptive stages may use; the final stage has the rest
PILOT_DRAWS = 100_000  # draws (no episodes) that measure the final proposal's share in the support
MAX_FAILURES = 200  # failures listed, most naturalistic first


def wilson(successes: int, trials: int) -> dict:
    """A proportion with its 95 % Wilson interval (scipy's binomtest)."""
    interval = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return {"value": successes / trials, "low": float(interval.low), "high": float(interval.high)}


def danger_score(outcome: Mapping) -> float:
    """How close an episode came to a crash, larger is closer: the CE method's ranking.

    A crash scores :data:`CRASH_SCORE`; otherwise 1 / (1 + minimum TTC) (0 when never on a
    collision course) plus 0.01 / (1 + minimum gap), which orders the many episodes that share an
    infinite TTC by how close they came. A negative minimum gap is an ego that drove past the
    cutter before it moved over (much slower cutters): no near miss, no gap term.
    """
    if outcome["crashed"]:
        return CRASH_SCORE
    ttc = outcome.get("min_ttc")
    ttc = math.inf if ttc is None else float(ttc)
    gap = outcome.get("min_gap")
    gap = math.inf if gap is None or gap < 0 else float(gap)
    return (0.0 if math.isinf(ttc) else 1.0 / (1.0 + max(ttc, 0.0))) + (
        0.0 if math.isinf(gap) else 0.01 / (1.0 + gap)
    )


@dataclass(frozen=True)
class Estimate:
    """A crash probability per naturalistic cut-in and what it cost.

    :param method: 'crude' or 'adaptive'
    :param value: the estimate
    :param low: 95 % interval, low
    :param high: 95 % interval, high
    :param standard_error: of ``value`` (the normal approximation's)
    :param episodes: episodes simulated, every stage counted
    :param draws: draws of the final stage (its denominator, simulated or not)
    :param crashes: crashes in the final stage
    :param effective_sample_size: Kish's (sum w)^2 / sum w^2 of the final stage's weights
    :param max_weight: the final stage's largest weight p/q
    :param stages: per stage: draws, episodes, crashes, level gamma, elites
    :param defensive_share_of_estimate: the share of ``value`` from crashes where the Gaussians
        hardly reach (weight above half its bound 1/a): near 1, the proposal missed the failure
        region and the estimate rests on the defensive draws alone, its interval not to be trusted
    :param records: every simulated episode: label, x, seed, stage, log p, log q, outcome
    """

    method: str
    value: float
    low: float
    high: float
    standard_error: float
    episodes: int
    draws: int
    crashes: int
    effective_sample_size: float
    max_weight: float
    stages: list[dict] = field(default_factory=list)
    records: list[dict] = field(default_factory=list, repr=False)
    defensive_share_of_estimate: float = 0.0

    @property
    def interval(self) -> dict:
        return {"value": self.value, "low": self.low, "high": self.high}

    @property
    def relative_half_width(self) -> float:
        """Half the interval's width over the estimate (inf for an estimate of 0)."""
        return (self.high - self.low) / 2 / self.value if self.value > 0 else math.inf


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's effective sample size (sum w)^2 / sum w^2 (0 for no weight)."""
    weights = np.asarray(weights, dtype=np.float64)
    total = float(np.sum(weights**2))
    return float(np.sum(weights) ** 2 / total) if total > 0 else 0.0


def acceleration_factor(estimate: Estimate) -> float | None:
    """Episodes crude Monte Carlo needs for ``estimate``'s relative half-width, over the episodes it used.

    Crude Monte Carlo's half-width with n episodes is z sqrt(p (1 - p) / n): a relative half-width
    r needs n = z^2 (1 - p) / (p r^2). None where the estimate is 0 (no relative width).
    """
    p, r = estimate.value, estimate.relative_half_width
    if not p > 0 or not math.isfinite(r) or r <= 0 or estimate.episodes == 0:
        return None
    return Z95**2 * (1 - p) / (p * r**2) / estimate.episodes


def crashes_per_km(estimate: Estimate, exposure: CutInExposure) -> dict:
    """Crashes per km of follower travel: the probability times the exposure's rate, 95 % interval.

    The rate is a Poisson count of cut-ins over the follower km (variance count / km^2); its and
    the probability's uncertainty combine by the delta method. The interval's upper end takes the
    probability's own upper end where that is not normal (no crash in the final stage).
    """
    count, km = exposure.cut_ins, exposure.follower_km
    rate, rate_variance = count / km, count / km**2
    p = estimate.value
    value = rate * p
    half = Z95 * math.sqrt(rate**2 * estimate.standard_error**2 + p**2 * rate_variance)
    high = max(value + half, rate * estimate.high)
    return {"value": value, "low": max(0.0, value - half), "high": high}


# --- proposal ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Proposal:
    """q = a p + (1 - a) sum_l pi_l N(x; mu_l, S_l) over the exposure's labels (module docstring).

    :param exposure: p, the naturalistic exposure
    :param label_probabilities: (L,) pi, over ``exposure.labels``
    :param means: (L, 3) mu_l
    :param covariances: (L, 3, 3) S_l
    :param defensive: a, the naturalistic share; 1 is crude Monte Carlo
    """

    exposure: CutInExposure
    label_probabilities: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    defensive: float = DEFENSIVE_SHARE

    @classmethod
    def naturalistic(cls, exposure: CutInExposure) -> Proposal:
        """q = p: the first CE stage (the Gaussians are placeholders with no share)."""
        means = np.array([_mixture_moments(d)[0] for d in exposure.densities])
        covariances = np.array([_mixture_moments(d)[1] for d in exposure.densities])
        shares = np.asarray(exposure.label_probabilities, dtype=np.float64)
        return cls(exposure, shares, means, covariances, 1.0)

    def sample(self, n: int, rng: np.random.Generator) -> CutInDraws:
        """``n`` draws, in random order (naturalistic and Gaussian draws interleaved)."""
        natural = int(rng.binomial(n, self.defensive))
        draws = self.exposure.sample(natural, rng)
        labels, x = [draws.labels], [draws.x]
        which = rng.choice(len(self.exposure.labels), size=n - natural, p=self.label_probabilities)
        for k, label in enumerate(self.exposure.labels):
            count = int(np.sum(which == k))
            if count:
                labels.append(np.full(count, label))
                x.append(rng.multivariate_normal(self.means[k], self.covariances[k], size=count))
        order = rng.permutation(n)
        return CutInDraws(labels=np.concatenate(labels).astype(str)[order], x=np.concatenate(x)[order])

    def log_density(self, labels: np.ndarray, x: np.ndarray, log_p: np.ndarray | None = None) -> np.ndarray:
        """log q(label, x), (n,); ``log_p`` is the exposure's, where already computed."""
        log_p = self.exposure.log_density(labels, x) if log_p is None else log_p
        terms = [np.log(self.defensive) + log_p] if self.defensive > 0 else []
        if self.defensive < 1:
            gaussian = np.full(len(x), -np.inf)
            for k, label in enumerate(self.exposure.labels):
                rows = np.flatnonzero(labels == label)
                if rows.size and self.label_probabilities[k] > 0:
                    gaussian[rows] = math.log(self.label_probabilities[k]) + multivariate_normal.logpdf(
                        x[rows], self.means[k], self.covariances[k], allow_singular=False
                    ).reshape(-1)
            terms.append(math.log(1 - self.defensive) + gaussian)
        return logsumexp(np.stack(terms), axis=0)

    def to_json(self) -> dict:
        return {
            "defensive_share": float(self.defensive),
            "labels": {
                label: {"probability": float(p), "mean": m.tolist(), "covariance": c.tolist()}
                for label, p, m, c in zip(
                    self.exposure.labels, self.label_probabilities, self.means, self.covariances, strict=True
                )
            },
        }


def _mixture_moments(density) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a label's (untruncated) Gaussian mixture."""
    mean = density.weights @ density.means
    spread = density.means - mean
    covariance = np.einsum("k,kij->ij", density.weights, density.covariances) + np.einsum(
        "k,ki,kj->ij", density.weights, spread, spread
    )
    return mean, covariance


def _weighted_gaussian(x: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = np.average(x, axis=0, weights=weights)
    covariance = np.cov(x, rowvar=False, aweights=weights, bias=True) if len(x) > 1 else np.zeros((3, 3))
    return mean, COVARIANCE_INFLATION * np.atleast_2d(covariance) + COVARIANCE_FLOOR


def ce_update(
    previous: Proposal, labels: np.ndarray, x: np.ndarray, likelihood_ratio: np.ndarray, defensive: float
) -> Proposal:
    """The CE update to elites (labels, x) weighted by p/q_t (Rubinstein & Kroese, ch. 3).

    pi_l is the elites' weight share of label l, smoothed with the previous stage's
    (:data:`LABEL_SMOOTHING`); each label's Gaussian is the elites' weighted mean and covariance,
    or, with fewer than :data:`MIN_ELITES_PER_LABEL` elites of the label, all elites' covariance
    about the label's own mean (its previous mean where it has no elite).
    """
    exposure = previous.exposure
    pooled_mean, pooled_cov = _weighted_gaussian(x, likelihood_ratio)
    shares = np.array([likelihood_ratio[labels == label].sum() for label in exposure.labels])
    shares = shares / shares.sum()
    pi = LABEL_SMOOTHING * shares + (1 - LABEL_SMOOTHING) * previous.label_probabilities
    pi = (1 - LABEL_FLOOR) * pi / pi.sum() + LABEL_FLOOR / len(pi)
    means, covariances = previous.means.copy(), previous.covariances.copy()
    for k, label in enumerate(exposure.labels):
        rows = labels == label
        if rows.sum() >= MIN_ELITES_PER_LABEL:
            means[k], covariances[k] = _weighted_gaussian(x[rows], likelihood_ratio[rows])
        else:
            if rows.any():
                means[k] = np.average(x[rows], axis=0, weights=likelihood_ratio[rows])
            elif previous.defensive >= 1:  # the first stage's placeholders: take the elites' place
                means[k] = pooled_mean
            covariances[k] = pooled_cov
    return Proposal(exposure, pi / pi.sum(), means, covariances, defensive)


# --- running draws -------------------------------------------------------------------------------


def _run(
    draws: CutInDraws, proposal: Proposal, runner: EpisodeRunner, first_seed: int, stage: int
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Simulate the draws inside the support: (log p, log q) of every draw and a record per episode."""
    log_p = proposal.exposure.log_density(draws.labels, draws.x)
    log_q = proposal.log_density(draws.labels, draws.x, log_p)
    inside = np.flatnonzero(np.isfinite(log_p))
    items = [(scenario_of(draws.labels[i], draws.x[i]), _seed(first_seed + int(i))) for i in inside]
    outcomes = list(runner(items)) if items else []
    if len(outcomes) != len(items):
        raise RuntimeError(f"the episode runner returned {len(outcomes)} outcomes for {len(items)} episodes")
    records = [
        {
            "index": int(i), "label": str(draws.labels[i]), "x": draws.x[i].tolist(), "seed": seed,
            "stage": stage, "log_p": float(log_p[i]), "log_q": float(log_q[i]), "outcome": dict(outcome),
            "cut_in_scenario": scenario,
        }
        for i, (scenario, seed), outcome in zip(inside, items, outcomes, strict=True)
    ]  # fmt: skip
    return log_p, log_q, records


def _seed(value: int) -> int:
    # Seeds stay in numpy's range however large the base seed and the budget.
    return value % (MAX_SEED + 1)


def _check_budget(budget: object, low: int) -> int:
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < low:
        raise ValueError(f"budget must be an integer >= {low}, got {budget!r}")
    return int(budget)


def crude_monte_carlo(exposure: CutInExposure, runner: EpisodeRunner, budget: int, seed: int = 0) -> Estimate:
    """Crude Monte Carlo: ``budget`` naturalistic draws, each an episode; the crash share (Wilson).

    :param exposure: the naturalistic exposure
    :param runner: runs the episodes (module docstring)
    :param budget: episodes
    :param seed: seeds the draws; draw i's episode has seed + i
    """
    budget = _check_budget(budget, 1)
    draws = exposure.sample(budget, np.random.default_rng([seed, 0]))
    proposal = Proposal.naturalistic(exposure)
    _, _, records = _run(draws, proposal, runner, seed, 0)
    crashes = sum(bool(r["outcome"]["crashed"]) for r in records)
    interval = wilson(crashes, budget)
    p = crashes / budget
    return Estimate(
        method="crude", value=p, low=interval["low"], high=interval["high"],
        standard_error=math.sqrt(max(p * (1 - p), 0.25 / budget) / budget), episodes=len(records),
        draws=budget, crashes=crashes, effective_sample_size=float(budget), max_weight=1.0,
        stages=[{"stage": 0, "draws": budget, "episodes": len(records), "crashes": crashes}], records=records,
    )  # fmt: skip


def adaptive_importance_sampling(
    exposure: CutInExposure,
    runner: EpisodeRunner,
    budget: int,
    seed: int = 0,
    *,
    stage_size: int | None = None,
    elite_share: float = ELITE_SHARE,
    defensive: float = DEFENSIVE_SHARE,
    max_stages: int = MAX_ADAPTIVE_STAGES,
    score: Callable[[Mapping], float] = danger_score,
) -> Estimate:
    """CE-fitted importance sampling of the crash probability per naturalistic cut-in (module docstring).

    :param exposure: the naturalistic exposure p
    :param runner: runs the episodes (module docstring)
    :param budget: episodes in all, about (the final stage's draws are fixed in advance so that
        the estimate stays unbiased, and the number of them inside the support is random: it
        lands within a few percent of what is left)
    :param seed: seeds the draws; the episodes have seed + a running draw index
    :param stage_size: episodes per CE stage (default budget / 8, at least 40)
    :param elite_share: rho, the share of a stage's episodes taken as elites
    :param defensive: a, the naturalistic share of the final proposal (weights <= 1/a)
    :param max_stages: CE stages at most before the final one
    :param score: episode outcome -> importance score (larger is closer to a crash)
    """
    budget = _check_budget(budget, 20)
    if not 0 < defensive < 1:
        raise ValueError(f"defensive must be in (0, 1), got {defensive!r}")
    if not 0 < elite_share < 1:
        raise ValueError(f"elite_share must be in (0, 1), got {elite_share!r}")
    stage_size = max(40, budget // 8) if stage_size is None else _check_budget(stage_size, MIN_ELITES)
    stage_size = min(stage_size, budget // 2)
    rng = np.random.default_rng([seed, 1])
    proposal = Proposal.naturalistic(exposure)
    stages: list[dict] = []
    records: list[dict] = []
    next_seed, used = seed, 0
    for stage in range(max_stages):
        if used + stage_size > budget * ADAPTIVE_SHARE:
            break
        # Draw until the stage holds stage_size playable draws (draws are cheap, episodes are not).
        stage_records: list[dict] = []
        drawn = 0
        while len(stage_records) < stage_size:
            want = stage_size - len(stage_records)
            draws = _first_inside(proposal.sample(4 * want + 16, rng), exposure, want)
            _, _, new = _run(draws, proposal, runner, next_seed, stage)
            drawn += len(draws)
            next_seed += len(draws)
            stage_records += new
        used += len(stage_records)
        records += stage_records
        scores = np.array([score(r["outcome"]) for r in stage_records])
        crashes = int(np.sum([bool(r["outcome"]["crashed"]) for r in stage_records]))
        n_elite = max(MIN_ELITES, math.ceil(elite_share * len(stage_records)))
        level = float(np.sort(scores)[-n_elite])
        final_level = crashes >= n_elite
        # Elites from every stage so far, each weighted by p over its own stage's q: a sum of
        # importance-sampling estimates of the CE objective, with more elites than one stage has.
        elites = [r for r in records if score(r["outcome"]) >= (CRASH_SCORE if final_level else level)]
        labels = np.array([r["label"] for r in elites])
        x = np.array([r["x"] for r in elites])
        ratio = np.exp(np.array([r["log_p"] - r["log_q"] for r in elites]))
        stages.append({
            "stage": stage, "draws": drawn, "episodes": len(stage_records), "crashes": crashes,
            "level": CRASH_SCORE if final_level else level, "elites": len(elites),
        })  # fmt: skip
        proposal = ce_update(proposal, labels, x, ratio, defensive)
        if final_level:
            break
    if proposal.defensive >= 1:  # no stage ran (a budget too small to adapt): a defensive proposal still
        proposal = Proposal(
            exposure, proposal.label_probabilities, proposal.means, proposal.covariances, defensive
        )
    # The final stage: a fixed number of draws (chosen from a pilot of draws, no episodes), so that
    # the estimate is a plain mean over draws independent of everything that chose q.
    left = max(budget - used, 1)
    pilot = proposal.sample(PILOT_DRAWS, np.random.default_rng([seed, 2]))
    inside_share = max(float(np.mean(exposure.in_support(pilot.x))), 1.0 / PILOT_DRAWS)
    n = max(1, int(left / inside_share))
    draws = proposal.sample(n, rng)
    log_p, log_q, final = _run(draws, proposal, runner, next_seed, len(stages))
    records += final
    weights = np.where(np.isfinite(log_p), np.exp(log_p - log_q), 0.0)
    crashed = np.zeros(n, dtype=bool)
    crashed[[r["index"] for r in final if r["outcome"]["crashed"]]] = True
    y = crashed * weights
    value = float(np.mean(y))
    missed = float(np.sum(y[weights > 0.5 / defensive]) / np.sum(y)) if value > 0 else 0.0
    crashes = int(crashed.sum())
    se = float(np.std(y, ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    if crashes > 0:
        low, high = max(0.0, value - Z95 * se), value + Z95 * se
    else:
        # p = E_q[1{crash} p/q] <= P_q(crash) / a; P_q(crash)'s exact bound after 0 crashes in n.
        bound = binomtest(0, n).proportion_ci(confidence_level=0.95, method="exact").high
        low, high = 0.0, min(1.0, float(bound) / defensive)
        se = high / Z95
    stages.append({"stage": len(stages), "final": True, "draws": n, "episodes": len(final),
                   "crashes": crashes, "proposal": proposal.to_json()})  # fmt: skip
    return Estimate(
        method="adaptive", value=value, low=low, high=min(high, 1.0), standard_error=se,
        episodes=used + len(final), draws=n, crashes=crashes,
        effective_sample_size=effective_sample_size(weights), max_weight=float(weights.max(initial=0.0)),
        stages=stages, records=records, defensive_share_of_estimate=missed,
    )  # fmt: skip


def _first_inside(draws: CutInDraws, exposure: CutInExposure, want: int) -> CutInDraws:
    """The draws up to and including the ``want``-th inside the support (the adaptive stages only)."""
    inside = np.flatnonzero(exposure.in_support(draws.x))
    end = int(inside[want - 1]) + 1 if len(inside) >= want else len(draws)
    return CutInDraws(draws.labels[:end], draws.x[:end])


# --- failures ------------------------------------------------------------------------------------


def failure_list(estimates: Sequence[Estimate], limit: int = MAX_FAILURES) -> list[dict]:
    """The crashes of every stage, distinct, most naturalistic first (by the exposure's density).

    Each holds its exact ``cut_in_scenario`` and ``seed``: ``gym.make("TransfusorCutIn-v0",
    config={"cut_in_scenario": ...}).reset(seed=...)`` with the same policy replays it.
    ``openscenario`` is left for the OpenSCENARIO export to fill.
    """
    seen: dict[tuple, dict] = {}
    for estimate in estimates:
        for record in estimate.records:
            if not record["outcome"]["crashed"]:
                continue
            scenario = record["cut_in_scenario"]
            key = (*scenario.values(), record["seed"])
            if key in seen:
                continue
            outcome = record["outcome"]
            seen[key] = {
                "cut_in_scenario": scenario,
                "seed": record["seed"],
                "naturalistic_density": math.exp(record["log_p"]),
                "log_naturalistic_density": record["log_p"],
                "method": estimate.method,
                "stage": record["stage"],
                **{k: outcome[k] for k in ("collided_with_cutter", "min_ttc", "min_gap") if k in outcome},
                "openscenario": None,
            }
    return sorted(seen.values(), key=lambda f: -f["log_naturalistic_density"])[:limit]


def summary(estimate: Estimate, exposure: CutInExposure, failures: int = MAX_FAILURES) -> dict:
    """The JSON of an estimate: probability, per km, acceleration, episodes, ESS, failures, stages."""
    return {
        "method": estimate.method,
        "crash_probability_per_cut_in": estimate.interval,
        "crashes_per_km": crashes_per_km(estimate, exposure),
        "acceleration_factor": acceleration_factor(estimate),
        "episodes": estimate.episodes,
        "effective_sample_size": estimate.effective_sample_size,
        "relative_half_width": estimate.relative_half_width,
        "defensive_share_of_estimate": estimate.defensive_share_of_estimate,
        "final_stage": {
            "draws": estimate.draws,
            "crashes": estimate.crashes,
            "max_weight": estimate.max_weight,
        },  # fmt: skip
        "stages": estimate.stages,
        "cut_ins_per_km": exposure.cut_ins_per_km,
        "failures": failure_list([estimate], failures),
    }


def final_stage(estimate: Estimate) -> tuple[list[dict], np.ndarray]:
    """The final stage's episode outcomes and their weights p/q (crude Monte Carlo: all 1).

    Averages of any outcome with these weights, self-normalised, are naturalistic means
    (consistent, not unbiased): the stress test's progress of the naturalistic suite.
    """
    last = estimate.stages[-1]["stage"]
    final = [r for r in estimate.records if r["stage"] == last]
    return [r["outcome"] for r in final], np.exp(np.array([r["log_p"] - r["log_q"] for r in final]))
