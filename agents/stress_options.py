"""The stress test's options, one frozen dataclass checked once, when it is made (before any episode).

Messages name each option as both the Python parameter and the command-line option serve it:
``seed (--seed) must be an int in 0..``; the checks that need the file system (the policies, the
output folder) are agents/stress_test.py's.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from transfusor_env.envs.cut_in import (
    BENCHMARK_EGO,
    BENCHMARK_GAPS,
    BENCHMARK_RELATIVE_SPEEDS,
    CUT_IN_LABELS,
    CUT_IN_SCENARIO_DEFAULTS,
    TransfusorCutInEnv,
    merge_cut_in_scenario,
)
from transfusor_env.limits import (
    MAX_LOCAL_WORKERS_PER_CORE,
    MAX_SEED,
    MAX_STRESS_TEST_EPISODES,
    MAX_STRESS_TEST_GRID_VALUES,
    MAX_STRESS_TEST_WORKERS,
)

CUT_IN_ENV = "transfusor_env:TransfusorCutIn-v0"
# highway-fast-v0's scenes, exactly, on the accelerated core (config["transfusor"]["enabled"] False).
PLAIN_ENV = "transfusor_env:TransfusorHighwayFast-v0"
PLAIN_CONFIG: dict = {"transfusor": {"enabled": False}, **BENCHMARK_EGO}
SUITES = ("cut-in", "plain", "all", "naturalistic")
BACKENDS = ("local", "ray")
ENGINES = ("episode", "batched")  # the cut-in suite's: TransfusorCutIn-v0 (the reference), or batched
GAPS, RELATIVE_SPEEDS = BENCHMARK_GAPS, BENCHMARK_RELATIVE_SPEEDS
DEFAULT_EPISODES = 2  # per cell (and per plain run: N episodes)
DEFAULT_BUDGET = 600  # episodes of the naturalistic suite per policy: about 10 minutes on 2 cores
NATURALISTIC_METHODS = ("adaptive", "crude")


def option_label(name: str) -> str:
    """A parameter with its command-line option, for messages that serve both: 'seed (--seed)'.

    :param name: the Python parameter, e.g. ``plain_episodes``
    """
    flag = "policy" if name == "policies" else name.replace("_", "-")
    return f"{name} (--{flag})"


def _check_count(value: object, name: str, high: int, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{option_label(name)} must be an int in {low}..{high}, got {value!r}")
    return value


def _check_choice(value: object, what: str, valid: Sequence[str]) -> None:
    if value not in valid:
        raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")


def _check_workers(workers: int | None, backend: str, address: str | None) -> int:
    """The pool's size: all cores by default; a pool on this machine at most a few per core."""
    cores = os.cpu_count() or 1
    if workers is None:
        return cores
    if backend == "local" or address is None:
        # Each worker holds a policy, an environment and the sampler's bank: hundreds of them on
        # one machine exhaust its memory and gain nothing on its cores.
        high = min(MAX_STRESS_TEST_WORKERS, MAX_LOCAL_WORKERS_PER_CORE * cores)
        if isinstance(workers, int) and not isinstance(workers, bool) and workers > high:
            raise ValueError(
                f"{option_label('workers')} must be an int in 1..{high} on this machine "
                f"({MAX_LOCAL_WORKERS_PER_CORE} per core, {cores} cores; a Ray cluster given by --address "
                f"may have up to {MAX_STRESS_TEST_WORKERS}), got {workers!r}"
            )
    return _check_count(workers, "workers", MAX_STRESS_TEST_WORKERS)


def _check_grid(values: Sequence[float], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{option_label(what)} must be a list of numbers, got {values!r}") from None
    if not values or len(set(values)) != len(values) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{option_label(what)} must be distinct finite numbers, got {list(values)}")
    if len(values) > MAX_STRESS_TEST_GRID_VALUES:
        raise ValueError(
            f"{option_label(what)} takes at most {MAX_STRESS_TEST_GRID_VALUES} values, got {len(values)}"
        )
    return values


def _check_labels(labels: Sequence[str]) -> tuple[str, ...]:
    labels = (labels,) if isinstance(labels, str) else tuple(labels)
    unknown = sorted({str(label) for label in labels} - set(CUT_IN_LABELS))
    if unknown or not labels:
        raise ValueError(f"unknown cut-in label(s) {unknown or list(labels)!r} in {option_label('labels')}; "
                         f"valid: {', '.join(CUT_IN_LABELS)}")  # fmt: skip
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:  # a repeated label would report its cells twice, each with both copies' episodes
        raise ValueError(f"{option_label('labels')} repeats {repeated}; give each label once")
    return labels


def _check_scenario_grid(env_overrides: dict, gaps: Sequence[float], speeds: Sequence[float]) -> None:
    """Every cell of the grid is a scenario TransfusorCutIn-v0 accepts, before any worker starts."""
    if env_overrides:  # bad overrides fail here too
        env = TransfusorCutInEnv(config=env_overrides)
        scenario = env.config["cut_in_scenario"]
        env.close()
    else:
        scenario = CUT_IN_SCENARIO_DEFAULTS
    for key, name, values in (("onset_gap", "gaps", gaps), ("relative_speed", "relative_speeds", speeds)):
        try:  # the environment's own ranges (relative speeds depend on the ego's speed)
            merge_cut_in_scenario(scenario, {key: [min(values), max(values)]})
        except ValueError as error:
            raise ValueError(f"{option_label(name)} {list(values)} is out of range: {error}") from None


@dataclass(frozen=True)
class StressTestOptions:
    """How the stress test runs; every field is checked when the options are made.

    Made with ``workers`` or ``plain_episodes`` None, the options hold the resolved values (all
    cores; ``episodes``); ``gaps``, ``relative_speeds`` and ``labels`` become tuples,
    ``env_overrides`` a dict and ``out`` an absolute path.

    :param suite: 'cut-in', 'plain', 'all' (both) or 'naturalistic' (cut-ins drawn from the
        naturalistic exposure, crash probability per cut-in by crude or adaptive Monte Carlo)
    :param episodes: episodes per cell (cut-in), and of the plain suite unless plain_episodes says
    :param out: output folder (one sub-folder per policy); None writes nothing
    :param seed: base seed; episode k of cell i has seed + 1000 i + k, whatever the policy
    :param workers: parallel processes (None: all cores)
    :param gaps: bumper gaps of the grid, m
    :param relative_speeds: cutter-minus-ego speeds of the grid, m/s
    :param labels: cut-in labels of the grid (class strings and 'highway-env')
    :param video: record one cut-in per aggressiveness level per policy into out/<policy>/video
    :param progress: show a progress bar over the episodes on stderr
    :param env_overrides: config for TransfusorCutIn-v0 on top of its defaults (e.g. the simulation frequency)
    :param naturalistic: the naturalistic measurement JSON (None: the one shipped in the package);
        used when the grid holds every label
    :param backend: 'local' (a process pool) or 'ray' (Ray actors, on a cluster too)
    :param address: with backend 'ray', the cluster to join ('auto', 'ray://head:10001'); None starts
        a local Ray with ``workers`` CPUs
    :param plain_episodes: episodes of the plain suite (None: ``episodes``)
    :param budget: the naturalistic suite's episodes per policy (adaptive: about, every stage counted)
    :param method: the naturalistic suite's estimator, 'adaptive' (cross-entropy importance
        sampling) or 'crude' (crude Monte Carlo); transfusor_env/evaluation/accelerated.py
    :param exposure: the naturalistic cut-in exposure JSON of the naturalistic suite (None: the
        shipped one, transfusor_env/envs/cut_in_exposure.json)
    :param export_failures: the naturalistic suite writes each policy's first this many failures as
        OpenSCENARIO (transfusor_env/export/openscenario.py) into out/<policy>/openscenario, their
        ``openscenario`` the .xosc's path relative to ``out``; 0: none (``openscenario`` null)
    :param engine: the cut-in suite's engine: 'episode' (TransfusorCutIn-v0, the reference) or
        'batched' (agents/batched_stress.py: the same episodes, many at once per worker)
    :param trust_pickle: accept SB3 ``.zip`` policies: each is unpickled once (this runs code from the
        file: only for files you trust) and converted to a policy folder for the run
    """

    suite: str = "cut-in"
    episodes: int = DEFAULT_EPISODES
    out: str | Path | None = "stress_test"
    seed: int = 0
    workers: int | None = None
    gaps: Sequence[float] = GAPS
    relative_speeds: Sequence[float] = RELATIVE_SPEEDS
    labels: Sequence[str] = CUT_IN_LABELS
    video: bool = False
    progress: bool = True
    env_overrides: dict | None = field(default=None, hash=False)
    naturalistic: str | Path | None = None
    backend: str = "local"
    address: str | None = None
    plain_episodes: int | None = None
    budget: int = DEFAULT_BUDGET
    method: str = "adaptive"
    exposure: str | Path | None = None
    export_failures: int = 0
    engine: str = "episode"
    trust_pickle: bool = False

    def __post_init__(self) -> None:
        _check_choice(self.suite, "suite", SUITES)
        _check_choice(self.engine, "engine", ENGINES)
        _check_choice(self.backend, "backend", BACKENDS)
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address {self.address!r} needs backend 'ray', got backend {self.backend!r}")
        plain_episodes = self.episodes if self.plain_episodes is None else self.plain_episodes
        for name, count in (("episodes", self.episodes), ("plain_episodes", plain_episodes)):
            _check_count(count, name, MAX_STRESS_TEST_EPISODES)
        _check_count(self.seed, "seed", MAX_SEED, low=0)
        _check_choice(self.method, "method", NATURALISTIC_METHODS)
        lowest_budget = 20 if self.method == "adaptive" else 1  # the cross-entropy method's stages need some
        _check_count(self.budget, "budget", MAX_STRESS_TEST_EPISODES, low=lowest_budget)
        workers = _check_workers(self.workers, self.backend, self.address)
        gaps, speeds = _check_grid(self.gaps, "gaps"), _check_grid(self.relative_speeds, "relative_speeds")
        labels = _check_labels(self.labels)
        env_overrides = dict(self.env_overrides or {})
        _check_scenario_grid(env_overrides, gaps, speeds)
        out = None if self.out is None else Path(os.path.abspath(self.out))
        self._check_outputs(out)
        resolved = {
            "plain_episodes": plain_episodes, "workers": workers, "gaps": gaps, "relative_speeds": speeds,
            "labels": labels, "env_overrides": env_overrides, "out": out,
        }  # fmt: skip
        for name, value in resolved.items():  # a frozen dataclass normalises its own fields, once, here
            object.__setattr__(self, name, value)

    def _check_outputs(self, out: Path | None) -> None:
        _check_count(self.export_failures, "export_failures", MAX_STRESS_TEST_EPISODES, low=0)
        if self.export_failures and out is None:
            raise ValueError("export_failures (--export-failures) writes into --out: give one")
        if self.export_failures:
            from transfusor_env.export.openscenario import _xosc

            _xosc()  # the optional extra is missing: say so before any episode runs
        if out is not None and not out.name:  # the run folder's lock lies beside it, in its parent
            raise ValueError(f"--out {out} is the root folder; give a folder inside it")

    @property
    def cells(self) -> list[tuple[str, float, float]]:
        """(label, gap, relative speed) of every cell of the grid, label by label."""
        return [(label, gap, speed) for label in self.labels for gap in self.gaps
                for speed in self.relative_speeds]  # fmt: skip

    @property
    def runs_grid(self) -> bool:
        """Whether the cut-in grid runs."""
        return self.suite in ("cut-in", "all")

    @property
    def runs_plain(self) -> bool:
        """Whether the plain suite runs."""
        return self.suite in ("plain", "all")

    def episodes_per_policy(self) -> int:
        """Episodes each policy runs in all suites (the naturalistic suite's budget)."""
        grid = len(self.cells) * self.episodes * self.runs_grid
        return grid + self.plain_episodes * self.runs_plain + self.budget * (self.suite == "naturalistic")
