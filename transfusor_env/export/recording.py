"""A TransfusorCutIn-v0 episode recorded at every simulation step: the road and every vehicle's states.

What an export (:mod:`transfusor_env.export.openscenario`) writes: the straight multi-lane
highway (its lanes' widths and count), and for each vehicle its size, type and role (ego, cutter,
background) with its position, heading and speed after reset and after every simulation step
(10 Hz in the benchmark, not only at the 2.5 Hz decisions), in highway-env's frame (+x along the
road, +y to the driver's right, heading clockwise from +x).

:func:`record_cut_in` runs (or, with a recorded ``"trajectory"`` in the scenario, replays) one
seeded episode with an ego policy and records it; :class:`SimulationRecorder` records any
highway-env environment's episode while it runs.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

CUT_IN_ENV = "TransfusorCutIn-v0"
Actor = Callable[[Any], Any]  # observation -> action
ActorFactory = Callable[[gym.Env], Actor]  # the environment -> its ego's policy


@dataclass(frozen=True)
class Lane:
    """A straight lane of the road, in highway-env's frame (m)."""

    start: tuple[float, float]
    end: tuple[float, float]
    width: float


@dataclass
class Track:
    """One vehicle's states at the recorded times (highway-env's frame).

    :param name: the entity's name in an export ("Ego", "Cutter", "Vehicle3")
    :param role: "ego", "cutter" or "background"
    :param vehicle_type: "car" or "truck"
    :param length: m
    :param width: m
    """

    name: str
    role: str
    vehicle_type: str
    length: float
    width: float
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    heading: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    crashed: list[bool] = field(default_factory=list)


@dataclass
class EpisodeRecording:
    """An episode: its road, the times of its states and every vehicle's track.

    :param lanes: the road's lanes, highway-env's lane 0 (the leftmost) first
    :param times: s from the reset, one per recorded state (0 first)
    :param tracks: the vehicles, the ego first
    :param metadata: what the episode was (scenario, seed, outcome), for the export's header
    """

    lanes: list[Lane]
    times: list[float]
    tracks: list[Track]
    metadata: dict = field(default_factory=dict)

    def track(self, role: str) -> Track | None:
        """The first track of a role ("ego", "cutter"), None if there is none."""
        return next((track for track in self.tracks if track.role == role), None)


def road_lanes(env: gym.Env) -> list[Lane]:
    """The lanes of the environment's road: highway-env's straight road (one edge, parallel lanes)."""
    network = env.unwrapped.road.network
    edges = [(start, end) for start, ends in network.graph.items() for end in ends]
    if len(edges) != 1:
        raise ValueError(f"the export writes a straight road of one section; this road has edges {edges}")
    lanes = network.graph[edges[0][0]][edges[0][1]]
    return [
        Lane(tuple(map(float, lane.start)), tuple(map(float, lane.end)), float(lane.width)) for lane in lanes
    ]


class SimulationRecorder:
    """Records every vehicle of an environment's road after the reset and after each simulation step.

    It wraps the road's ``step`` (highway-env's ``_simulate`` calls it once per simulation step) on
    this road object only; :meth:`close` restores it. Start it right after ``reset``.
    """

    def __init__(self, env: gym.Env, cutter=None) -> None:
        core = env.unwrapped
        self.road = core.road
        self.time = 0.0
        self.times: list[float] = []
        ego = core.vehicle
        # The ego first, then the cutter, then the background in the road's order.
        self._order = sorted(self.road.vehicles, key=lambda v: (v is not ego, v is not cutter))
        self.tracks: list[Track] = []
        for vehicle in self._order:
            if vehicle is ego:
                name, role = "Ego", "ego"
            elif vehicle is cutter:
                name, role = "Cutter", "cutter"
            else:
                name, role = f"Vehicle{len(self.tracks) - (cutter is not None)}", "background"
            kind = getattr(vehicle, "vehicle_type", "car")
            self.tracks.append(Track(name, role, kind, float(vehicle.LENGTH), float(vehicle.WIDTH)))
        self._step = self.road.step
        self.road.step = self._recording_step  # an instance attribute: this road only
        self._record()

    def _recording_step(self, dt: float) -> None:
        self._step(dt)
        self.time += dt
        self._record()

    def _record(self) -> None:
        self.times.append(self.time)
        for vehicle, track in zip(self._order, self.tracks, strict=True):
            track.x.append(float(vehicle.position[0]))
            track.y.append(float(vehicle.position[1]))
            track.heading.append(float(vehicle.heading))
            track.speed.append(float(vehicle.speed))
            track.crashed.append(bool(vehicle.crashed))

    def close(self) -> None:
        """Stop recording: the road's own ``step`` again."""
        if self.road.__dict__.get("step") == self._recording_step:
            del self.road.step


def idle_actor(env: gym.Env) -> Actor:
    """An ego that keeps its lane and target speed (DiscreteMetaAction's IDLE)."""
    indexes = getattr(env.unwrapped.action_type, "actions_indexes", None)
    if not indexes or "IDLE" not in indexes:
        raise ValueError(
            "the ego's action type has no IDLE action: pass make_actor, a function of the environment "
            "returning the ego's policy (observation -> action)"
        )
    idle = indexes["IDLE"]
    return lambda observation: idle


def record_cut_in(
    scenario: Mapping,
    seed: int,
    *,
    env_config: Mapping | None = None,
    make_actor: ActorFactory | None = None,
) -> EpisodeRecording:
    """Run one seeded TransfusorCutIn-v0 episode and record it at every simulation step.

    With ``scenario["trajectory"]`` (a recorded cutter trajectory) it is a replay: the same
    scenario, seed, configuration and policy give the same states bit for bit.

    :param scenario: the episode's ``config["cut_in_scenario"]`` (keys left out keep
        ``env_config``'s or the defaults)
    :param seed: the reset's seed
    :param env_config: the rest of the environment's config (e.g. the stress test's overrides)
    :param make_actor: the environment -> the ego's policy (observation -> action); None: the ego
        keeps its lane and target speed (:func:`idle_actor`)
    :returns: the recording; ``metadata`` holds the scenario as run (with the label, gap and relative
        speed drawn and the cutter's trajectory), the seed and ``info["cut_in"]``
    """
    config = copy.deepcopy(dict(env_config or {}))
    config["cut_in_scenario"] = {**config.get("cut_in_scenario", {}), **copy.deepcopy(dict(scenario))}
    env = gym.make(CUT_IN_ENV, config=config)
    try:
        observation, info = env.reset(seed=seed)
        core = env.unwrapped
        actor = (make_actor or idle_actor)(env)
        recorder = SimulationRecorder(env, cutter=core.cutter)
        try:
            done = False
            while not done:
                observation, _, terminated, truncated, info = env.step(actor(observation))
                done = terminated or truncated
        finally:
            recorder.close()
        metadata = {
            "env_id": CUT_IN_ENV,
            "seed": int(seed),
            "cut_in_scenario": core.replay_scenario(),
            "cut_in": dict(info.get("cut_in", {})),
            "simulation_frequency": float(core.config["simulation_frequency"]),
        }
        return EpisodeRecording(road_lanes(env), recorder.times, recorder.tracks, metadata)
    finally:
        env.close()
