"""The environment family's own knobs, ``config["transfusor"]`` (and TransfusorCutIn-v0's
``config["cut_in_scenario"]``, envs/cut_in.py), as typed frozen dataclasses.

A knob is one field: :func:`setting` gives its default, its meaning (with its unit) and its check
in one place, and everything else is derived from the fields: the default config dict
(:meth:`Section.default_config`, what ``TransfusorHighwayEnv.default_config()["transfusor"]``
holds), the validation (each field's check, in ``__post_init__``), the merge of a partial
override (:func:`merge_transfusor_config`) and the README's table (:func:`knobs_table`, printed
by ``python scripts/knobs_table.py``). Users and highway-env's ``configure()`` still see
a dict; the environment builds :class:`TransfusorSettings` once from the merged dict and reads
attributes from it.

The checks of highway-env's own settings that an episode cannot run with are here too
(:func:`validate_highway_config`, :func:`vehicle_class`), and the config checks every section
shares (:func:`check_number`, :func:`check_count`, :func:`number_range`, :func:`refuse_unknown_keys`),
so that one bad value reads the same wherever it is.

A knob renamed keeps its old name for one release (:attr:`Section.RENAMED`,
:func:`with_current_names`): the old key is read as the new one with a ``DeprecationWarning``
naming the new key, and both at once is an error.
"""

from __future__ import annotations

import copy
import importlib
import sys
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import Field, dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import numpy as np

from transfusor_env.envs.label_mix import parse_label_mix
from transfusor_env.limits import (
    MAX_EPISODE_DURATION,
    MAX_LANES,
    MAX_PER_BIN,
    MAX_SIMULATION_FREQUENCY,
    MAX_THREADS,
    MAX_VEHICLES,
    MAX_VEHICLES_DENSITY,
)

# A field's check: (value, the section's name in messages, the field's name) -> the value as the
# settings hold it (a [min, max] pair as a tuple); raises ValueError for a bad value.
Check = Callable[[Any, str, str], Any]
SectionType = TypeVar("SectionType", bound="Section")


def check_number(value: object, where: str, low: float, high: float) -> float:
    """A finite number (not a bool) in [low, high], as a float; ValueError naming ``where`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{where} must be a finite number, got {value!r}")
    if value < low or value > high:
        raise ValueError(f"{where} must be in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def check_count(value: object, where: str, high: int | None = None, low: int = 1) -> int:
    """An int (not a bool) in low..high (no upper bound for None); ValueError naming ``where`` otherwise."""
    too_high = high is not None and isinstance(value, int) and value > high
    if isinstance(value, bool) or not isinstance(value, int) or value < low or too_high:
        shown_high = "inf" if high is None else high
        raise ValueError(f"{where} must be an int in {low}..{shown_high}, got {value!r}")
    return value


def number_range(
    value: object, where: str, low: float, high: float, scalar: bool = False
) -> tuple[float, float]:
    """A [min, max] pair of numbers in [low, high] with min <= max, as floats.

    :param scalar: a single number is accepted too, as [value, value]
    """
    if scalar and not isinstance(value, (list, tuple)):
        number = check_number(value, where, low, high)
        return number, number
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        kind = "a number or [min, max]" if scalar else "[min, max]"
        raise ValueError(f"{where} must be {kind}, got {value!r}")
    pair = check_number(value[0], f"{where}[0]", low, high), check_number(value[1], f"{where}[1]", low, high)
    if pair[0] > pair[1]:
        raise ValueError(f"{where} must be [min, max] with min <= max, got {value!r}")
    return pair


def refuse_unknown_keys(given: Iterable, valid: Iterable[str], where: str) -> None:
    """ValueError listing the keys of ``given`` that are not in ``valid``, and the valid ones."""
    valid = list(valid)
    unknown = sorted(set(given) - set(valid), key=repr)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; valid: {', '.join(valid)}")


def number_in(low: float, high: float) -> Check:
    """A finite number in [low, high] (not a bool)."""

    def check(value: object, section: str, name: str) -> object:
        check_number(value, f'{section}["{name}"]', low, high)
        return value

    return check


def count_in(high: int | None = None, optional: bool = False) -> Check:
    """An int in 1..high (no upper bound for None); None passes too where ``optional``."""

    def check(value: object, section: str, name: str) -> object:
        if not (optional and value is None):
            check_count(value, f"{section}[{name!r}]", high)
        return value

    return check


def flag(value: object, section: str, name: str) -> object:
    """True or False."""
    if not isinstance(value, bool):
        raise ValueError(f'{section}["{name}"] must be True or False, got {value!r}')
    return value


def checkpoint_name(value: object, section: str, name: str) -> object:
    """None or a checkpoint folder / shipped name (whether it exists is checked with the sampler)."""
    if value is not None and not isinstance(value, str):
        raise ValueError(f'{section}["{name}"] must be None or a path/name, got {value!r}')
    return value


def label_mix_spec(value: object, section: str, name: str) -> object:
    """A label mix :func:`~transfusor_env.envs.label_mix.parse_label_mix` accepts."""
    parse_label_mix(value)
    return value


def range_in(low: float, high: float, scalar: bool = False) -> Check:
    """A [min, max] pair of numbers in [low, high] with min <= max, held as a tuple (:func:`number_range`).

    :param low: the lowest value either end may take
    :param high: the highest value either end may take
    :param scalar: a single number is accepted too, as [value, value]
    """

    def check(value: object, section: str, name: str) -> tuple[float, float]:
        return number_range(value, f'{section}["{name}"]', low, high, scalar=scalar)

    return check


def setting(default: object, meaning: str, check: Check | None = None, compare: bool = True) -> Any:
    """A knob: its default, what it means (with its unit) and how a value is checked.

    :param default: the default value (an immutable one: a tuple for a [min, max] pair)
    :param meaning: one line for the documentation's table of knobs
    :param check: returns the value as the settings hold it, raises ValueError for a bad value;
        None: any value, held as given
    :param compare: whether the settings' equality compares this knob (False for one that may be an array)
    """
    return field(default=default, compare=compare, metadata={"meaning": meaning, "check": check})


def subsection(kind: type[Section]) -> Any:
    """A nested section of knobs (a dict in the config), with its own defaults and checks."""
    return field(default_factory=kind, metadata={"check": None})


def knobs(kind: type[Section] | Section) -> tuple[Field, ...]:
    """The fields of a section that are knobs (config keys), in order; derived fields are left out."""
    return tuple(knob for knob in fields(kind) if knob.init)


def _subsection_kind(knob: Field) -> type[Section] | None:
    kind = knob.default_factory
    return kind if isinstance(kind, type) and issubclass(kind, Section) else None


def _config_value(value: object) -> object:
    # The config dict spells a [min, max] pair as a list, as JSON and highway-env's configs do.
    return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True)
class Section:
    """A config section: every init field a knob, checked (once) in ``__post_init__``."""

    PATH: ClassVar[str]  # how error messages name the section
    # Deprecated key -> the knob it was renamed to; the old key is still read for one release.
    RENAMED: ClassVar[Mapping[str, str]] = {}

    def __post_init__(self) -> None:
        for knob in knobs(self):
            check = knob.metadata["check"]
            if check is not None:
                object.__setattr__(self, knob.name, check(getattr(self, knob.name), self.PATH, knob.name))

    @classmethod
    def from_config(cls: type[SectionType], section: Mapping) -> SectionType:
        """The settings of a complete section dict (every key of :meth:`default_config`), checked."""
        values = {}
        for knob in knobs(cls):
            kind = _subsection_kind(knob)
            values[knob.name] = kind.from_config(section[knob.name]) if kind else section[knob.name]
        return cls(**values)

    @classmethod
    def default_config(cls) -> dict:
        """The section's default config dict, from the fields' defaults (a new dict each call)."""
        config = {}
        for knob in knobs(cls):
            kind = _subsection_kind(knob)
            config[knob.name] = kind.default_config() if kind else _config_value(knob.default)
        return config


def with_current_names(section: Mapping, kind: type[Section], edited_from: Mapping | None = None) -> dict:
    """``section`` (and its subsections) with each deprecated key of ``kind.RENAMED`` under its new name.

    Each old key read warns (``DeprecationWarning``) with the new key's name; a section giving both
    names is a ValueError. Any other value is kept as it is (a subsection that is not a dict too: its
    check names it).

    :param section: a config section dict, or some of its keys
    :param kind: the section's settings class
    :param edited_from: for a complete section edited in place (which holds the new key already), the
        section as it was before the edit: an old key added then replaces the new key's value, unless
        the new key was edited as well
    """
    renamed = dict(section)
    for old, new in kind.RENAMED.items():
        if old not in renamed:
            continue
        where = f'{kind.PATH}["{old}"]'
        new_edited = edited_from is None or new not in edited_from or renamed.get(new) != edited_from[new]
        if new in renamed and new_edited:
            raise ValueError(
                f'{where} and {kind.PATH}["{new}"] are both given: {old!r} is the deprecated name of '
                f"{new!r}; give only {new!r}"
            )
        warnings.warn(
            f'{where} is deprecated: it is now {kind.PATH}["{new}"] (the old name is read for one release)',
            DeprecationWarning,
            stacklevel=3,
        )
        renamed[new] = renamed.pop(old)
    for knob in knobs(kind):
        sub = _subsection_kind(knob)
        if sub is not None and isinstance(renamed.get(knob.name), Mapping):
            before = edited_from.get(knob.name) if isinstance(edited_from, Mapping) else None
            renamed[knob.name] = with_current_names(
                renamed[knob.name], sub, before if isinstance(before, Mapping) else None
            )
    return renamed


@dataclass(frozen=True)
class CutInSettings(Section):
    """``config["transfusor"]["cut_in"]``: Transfusor-driven vehicles cutting in ahead of the ego."""

    PATH: ClassVar[str] = 'config["transfusor"]["cut_in"]'
    RENAMED: ClassVar[Mapping[str, str]] = {"gap": "trigger_gap"}

    enabled: bool = setting(True, "Transfusor-driven vehicles cut in ahead of the ego", flag)
    probability_per_second: float = setting(
        0.3,
        "cut-ins per second per Transfusor-driven vehicle in a lane next to the ego, in the trigger gap "
        "range",
        number_in(0, 100),
    )
    trigger_gap: tuple[float, float] = setting(
        (10.0, 40.0),
        "m, [min, max] bumper gap ahead of the ego within which a naturalistic cut-in may be triggered "
        "(was `gap`)",
        range_in(-50, 500),
    )
    measure_after: float = setting(
        2.0, "s, TTC and gap are measured during the manoeuvre and this long after", number_in(0, 60)
    )


@dataclass(frozen=True)
class SamplerSettings(Section):
    """``config["transfusor"]["sampler"]``: how the trajectory bank samples lane changes."""

    PATH: ClassVar[str] = 'config["transfusor"]["sampler"]'

    steps: int | None = setting(
        None,
        "sampler steps; `None`: the checkpoint's own (10 for `transfusor`, 1 for `transfusor_distilled`)",
        count_in(optional=True),
    )
    # Checked against the checkpoint (TransfusorSettings), as the sampler itself checks it.
    guidance: float | None = setting(None, "classifier-free guidance weight; `None`: the checkpoint's")
    per_bin: int = setting(
        4, "trajectories sampled at once per (label, speed bin) of the bank", count_in(MAX_PER_BIN)
    )
    speed_bin_width: float = setting(2.0, "m/s, width of the bank's initial-speed bins", number_in(0.1, 20))
    threads: int = setting(
        1, "CPU threads of the sampler (1 suits vectorised environments)", count_in(MAX_THREADS)
    )


@dataclass(frozen=True)
class TransfusorSettings(Section):
    """``config["transfusor"]``: the environment's own knobs (see :func:`knobs_table`).

    Where ``enabled``, the checkpoint is also checked to be a diffusion checkpoint that accepts
    the sampler settings, from its config.json (no weights are loaded).
    """

    PATH: ClassVar[str] = 'config["transfusor"]'

    checkpoint: str | None = setting(
        None,
        "checkpoint folder or shipped name; `None`: the shipped speed-conditioned `transfusor`",
        checkpoint_name,
    )
    share: float = setting(0.3, "share of background vehicles that are Transfusor-driven", number_in(0, 1))
    label_mix: Mapping | None = setting(
        None,
        "the lane changes' labels: `None`: naturalistic (the paper's Table 1 frequencies); per class "
        '`{"car-left-over": 1}` or per factor `{"aggressiveness": {"over": 1}}` (unnamed factors keep '
        "naturalistic proportions)",
        label_mix_spec,
    )
    truck_share: float = setting(
        0.1,
        "share of background vehicles that are trucks (11.5-16.5 m x 2.5 m; gentler, slower IDM, "
        "2 s headway)",
        number_in(0, 1),
    )
    lane_change_rate: float = setting(
        0.02, "spontaneous lane changes per second per Transfusor-driven vehicle", number_in(0, 10)
    )
    mobil: bool = setting(
        True, "Transfusor-driven vehicles also perform the lane changes MOBIL decides on", flag
    )
    min_side_gap: float = setting(
        3.0, "m, bumper gap needed in the target lane (the ego is exempt for cut-ins)", number_in(0, 100)
    )
    cooldown: float = setting(
        3.0, "s after a lane change before the vehicle may change lanes again", number_in(0, 1000)
    )
    cut_in: CutInSettings = subsection(CutInSettings)
    sampler: SamplerSettings = subsection(SamplerSettings)
    enabled: bool = setting(
        True,
        "`False`: exactly highway-v0's / highway-fast-v0's scene and traffic (same episodes for the same "
        "seed and actions), still on the accelerated core; the other knobs are then unused",
        flag,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.enabled:
            self._check_checkpoint()

    @property
    def label_probabilities(self) -> np.ndarray:
        """Probabilities over the 12 classes of :data:`~transfusor_env.labels.LABELS` under ``label_mix``."""
        return parse_label_mix(self.label_mix)

    def _check_checkpoint(self) -> None:
        """The checkpoint is a diffusion checkpoint that accepts the sampler settings, within the
        limits the sampler applies itself (read from its config.json: no weights are loaded)."""
        from transfusor_env.generation.checkpoint_files import check_sampling, read_config

        where = f'{self.PATH}["checkpoint"]'
        try:
            config = read_config(self.checkpoint)
        except (ValueError, FileNotFoundError) as error:
            raise type(error)(f"{where} {self.checkpoint!r}: {error}") from None
        if config["kind"] != "transfusor":
            raise ValueError(
                f"{where} {self.checkpoint!r} is a {config['kind']} checkpoint; the environment "
                "samples lane changes with a diffusion sampler (steps, guidance): use a transfusor checkpoint"
            )
        check_sampling(config, self.sampler.steps, self.sampler.guidance, SamplerSettings.PATH + "[{!r}]")


def merge_transfusor_config(base: Mapping, override: Mapping) -> dict:
    """``base`` with ``override`` merged in key by key (nested sections too); unknown keys are errors.

    The values are checked by :meth:`TransfusorSettings.from_config` of the result.

    :param base: a complete ``config["transfusor"]``, under the current names
    :param override: some of its keys (a nested section may be given partially too); deprecated
        names are read as their new ones (:func:`with_current_names`)
    """
    if not isinstance(override, Mapping):
        raise ValueError(f'config["transfusor"] must be a dict, got {override!r}')
    by_name = {knob.name: knob for knob in knobs(TransfusorSettings)}
    override = with_current_names(override, TransfusorSettings)
    refuse_unknown_keys(override, by_name, 'config["transfusor"]')
    merged = copy.deepcopy(dict(base))
    for key, value in override.items():
        kind = _subsection_kind(by_name[key])
        if kind is None:
            merged[key] = copy.deepcopy(value)
            continue
        if not isinstance(value, Mapping):
            raise ValueError(f'config["transfusor"][{key!r}] must be a dict, got {value!r}')
        refuse_unknown_keys(value, [knob.name for knob in knobs(kind)], f'config["transfusor"][{key!r}]')
        merged[key] = {**merged[key], **copy.deepcopy(dict(value))}
    return merged


def knob_rows(kind: type[Section] = TransfusorSettings, prefix: str = "") -> list[tuple[str, str, str]]:
    """(key, default, meaning) of every knob of a section, nested ones as ``cut_in.trigger_gap``."""
    rows = []
    for knob in knobs(kind):
        name = prefix + knob.name
        sub = _subsection_kind(knob)
        if sub is None:
            rows.append((name, repr(_config_value(knob.default)), knob.metadata["meaning"]))
        else:
            rows += knob_rows(sub, f"{name}.")
    return rows


def knobs_table() -> str:
    """The knobs of ``config["transfusor"]`` as a markdown table: key, default, meaning."""
    lines = ['| `config["transfusor"]` key | default | meaning |', "| --- | --- | --- |"]
    escaped = r"\|"  # a | inside a cell would end it
    lines += [
        f"| `{name}` | `{default}` | {meaning.replace('|', escaped)} |"
        for name, default, meaning in knob_rows()
    ]
    return "\n".join(lines)


# highway-env settings that gym.make accepts but an episode crashes on, hangs on or silently mis-runs:
# key -> (kind, lowest value, highest value); the count keys must be integers. The upper bounds and
# their reasons are in transfusor_env/limits.py.
HIGHWAY_LIMITS: dict[str, tuple[type, float, float]] = {
    "lanes_count": (int, 1, MAX_LANES),
    "vehicles_count": (int, 0, MAX_VEHICLES),
    "controlled_vehicles": (int, 1, MAX_VEHICLES),
    "simulation_frequency": (float, 1, MAX_SIMULATION_FREQUENCY),
    "policy_frequency": (float, 0.01, MAX_SIMULATION_FREQUENCY),
    "duration": (float, 0.01, MAX_EPISODE_DURATION),
    "vehicles_density": (float, 0.01, MAX_VEHICLES_DENSITY),
}
# Modules an ``other_vehicles_type`` may be imported from; a class elsewhere must be imported by
# its user first (a config names a class, it does not get to import arbitrary modules).
VEHICLE_MODULES = ("highway_env", "transfusor_env")


def vehicle_class(path: object, base: type, key: str = "other_vehicles_type") -> type:
    """The class ``config[key]`` names by import path ("module.Class"), a subclass of ``base``.

    A module is imported only if it belongs to highway-env or transfusor-env (:data:`VEHICLE_MODULES`);
    one elsewhere must already be imported (the user's own vehicle class). Anything that is not a
    subclass of ``base`` (a function such as ``os.system``, a module, a missing name) is a ValueError.
    """
    where = f"config[{key!r}]"
    wanted = f"{base.__module__}.{base.__qualname__}"
    if not isinstance(path, str) or "." not in path.strip("."):
        raise ValueError(
            f"{where} must be the import path 'module.Class' of a subclass of {wanted}, got {path!r}"
        )
    module_name, name = path.rsplit(".", 1)
    module = sys.modules.get(module_name)
    if module is None:
        if module_name.split(".")[0] not in VEHICLE_MODULES:
            raise ValueError(
                f"{where} {path!r}: module {module_name!r} is not imported; a config imports vehicle "
                f"classes only from {' or '.join(VEHICLE_MODULES)} (import your own module first)"
            )
        try:
            module = importlib.import_module(module_name)
        except (ImportError, ValueError, TypeError) as error:  # a malformed module name too
            raise ValueError(f"{where} {path!r}: cannot import {module_name!r}: {error}") from None
    named = getattr(module, name, None)
    if not (isinstance(named, type) and issubclass(named, base)):
        if named is None:
            what = f"{module_name} has no {name}"
        elif isinstance(named, type):
            what = "a class of another kind"
        else:
            what = f"a {type(named).__name__}, not a class"
        raise ValueError(f"{where} must name a subclass of {wanted}, got {path!r} ({what})")
    return named


# config["reward"]: which reward an episode pays. "highway-env" is highway-env's own (its keys
# collision_reward, high_speed_reward, right_lane_reward, reward_speed_range, normalize_reward);
# "benchmark" is :data:`BENCHMARK_REWARD`, and highway-env's reward keys are then not read.
REWARDS = ("highway-env", "benchmark")


@dataclass(frozen=True)
class BenchmarkReward:
    """The project's benchmark reward, ``config["reward"] = "benchmark"``: a crash costs more than
    any speed it buys.

    Per decision of ``decision_time`` s (0.4 s for the benchmark's ego), an ego that has not crashed
    earns ``decision_time * (speed_rate * speed term - headway_rate * headway term)`` (times
    highway-env's on-road flag), and a crash earns ``collision`` and ends the episode:

    - speed term: the forward speed mapped linearly from ``speed_range`` onto [0, 1], clipped. The
      range is the benchmark ego's whole target-speed range, 0..30 m/s (highway-env's 20..30 pays
      nothing below 20 m/s, so a stopped ego would be as good as one at 19 m/s);
    - headway term: ``1 - gap / (headway * speed)`` clipped to [0, 1], with ``gap`` the bumper gap
      to the vehicle ahead in the ego's lane (``Road.neighbour_vehicles``' front vehicle): 0 at a
      time gap of ``headway`` s or more, 1 bumper to bumper. ``headway`` is 1.5 s, the time gap the
      IDM traffic keeps (highway-env's ``IDMVehicle.TIME_WANTED``); following closer than the traffic
      does costs up to what full speed earns;
    - ``collision``: -40. With the benchmark's discount of 0.95 per 0.4 s decision (the benchmark
      entries of ``agents/hyperparams/*.yml``) the horizon is 1 / (1 - 0.95) = 20 decisions, 8 s,
      which covers the ego's stop from 30 m/s (about 4.8 s and 68 m by the benchmark ego's SLOWER
      steps, ``tests/envs/test_reward.py``) and the seconds of a cut-in before it. The most speed
      reward a policy can buy over that horizon is ``speed_rate * 0.4 / (1 - 0.95)`` = 8 (30 m/s
      instead of standing still throughout); a crash costs five times that. A risk p of crashing
      within the horizon then pays only where 40 p is below the speed it buys: p < 20 % for that
      largest gain, p < 3.3 % for driving at 30 rather than 25 m/s. A crash also forfeits the rest
      of the episode.

    highway-env's reward (``normalize_reward`` on, ``collision_reward`` -1, 0.4 for speed in
    20..30 m/s, 0.1 for the right lane) maps every decision's reward into [0, 1], at least 0.67
    without a crash. With the old discount of 0.915 per decision (11.8 decisions) a crash costs
    at least 0.67 x 11.8 = 7.9 of reward, and full speed buys up to 0.27 x 11.8 = 3.1: a risk of
    crashing pays up to p = 40 %, which is what the policies trained on it take.

    :param speed_range: m/s, the forward speeds mapped onto [0, 1]
    :param speed_rate: reward per second at the top of ``speed_range``
    :param headway: s, the time gap below which the headway term is paid
    :param headway_rate: reward per second taken bumper to bumper
    :param collision: the reward of the decision that crashes
    """

    speed_range: tuple[float, float] = (0.0, 30.0)
    speed_rate: float = 1.0
    headway: float = 1.5
    headway_rate: float = 1.0
    collision: float = -40.0

    def max_speed_return(self, gamma: float, decision_time: float) -> float:
        """The discounted sum of the largest speed reward over an infinite horizon, ``gamma`` per decision.

        :param gamma: the discount per decision
        :param decision_time: s per decision
        """
        return self.speed_rate * decision_time / (1.0 - gamma)

    def rewards(
        self,
        crashed: np.ndarray,
        on_road: np.ndarray,
        forward_speed: np.ndarray,
        speed: np.ndarray,
        gap: np.ndarray,
        decision_time: float,
    ) -> np.ndarray:
        """The rewards of a batch of egos after a decision (the per-episode env passes a batch of one).

        :param crashed: (N,) bool, the ego has crashed
        :param on_road: (N,) float, highway-env's on-road flag (1 or 0)
        :param forward_speed: (N,) m/s, speed times cos(heading)
        :param speed: (N,) m/s, the ego's speed
        :param gap: (N,) m, bumper gap to the vehicle ahead in the ego's lane (inf where none)
        :param decision_time: s per decision
        """
        low, high = self.speed_range
        speed_term = np.clip((forward_speed - low) / (high - low), 0.0, 1.0)
        wanted = self.headway * np.maximum(speed, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            headway_term = np.where(wanted > 0, np.clip(1.0 - gap / wanted, 0.0, 1.0), 0.0)
        driving = on_road * decision_time * (self.speed_rate * speed_term - self.headway_rate * headway_term)
        return np.where(crashed, self.collision, driving)


BENCHMARK_REWARD = BenchmarkReward()


def validate_highway_config(config: Mapping) -> None:
    """Raise ValueError naming the first highway-env setting an episode cannot run with."""
    for key, (kind, low, high) in HIGHWAY_LIMITS.items():
        if key not in config:
            continue
        if kind is int:
            check_count(config[key], f"config[{key!r}]", int(high), int(low))
        else:
            check_number(config[key], f"config[{key!r}]", low, high)
    if config.get("policy_frequency", 1) > config.get("simulation_frequency", 1):
        raise ValueError(
            f"config['policy_frequency'] ({config['policy_frequency']}) must not exceed "
            f"config['simulation_frequency'] ({config['simulation_frequency']}): each action is simulated "
            "for simulation_frequency / policy_frequency steps"
        )
    if "reward" in config and config["reward"] not in REWARDS:
        raise ValueError(
            f"config['reward'] must be one of {', '.join(map(repr, REWARDS))}, got {config['reward']!r}"
        )
    lane = config.get("initial_lane_id")
    lanes = config["lanes_count"]
    if lane is not None and (isinstance(lane, bool) or not isinstance(lane, int) or not 0 <= lane < lanes):
        raise ValueError(
            f"config['initial_lane_id'] must be None or a lane index in 0..{lanes - 1}, got {lane!r}"
        )
