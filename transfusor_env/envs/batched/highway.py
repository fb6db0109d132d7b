"""N TransfusorHighwayFast-v0 episodes in lockstep: IDM/MOBIL and Transfusor-driven traffic as arrays.

Each slot keeps its own per-episode environment: its reset places the vehicles from the episode's
seed (trucks, randomised IDM, which vehicles are Transfusor-driven) and builds the episode's
lane-change planner, generator and trajectory bank. From there the arrays drive every vehicle
(the ego's DiscreteMetaAction and controllers, IDM, MOBIL with its timer and abort rule, the
bicycle model, the collision rule with highway-fast-v0's checks: the ego and Transfusor-driven
vehicles only). A Transfusor-driven vehicle's decisions draw from its episode's generator in
the road's order, so they are taken column by column (vectorised over episodes), and where one
asks for a lane change the planner's own code runs on the slot's vehicle objects, brought up to
date from the arrays first (:meth:`BatchedHighwayEngine._sync`): the label, the sampled
trajectory and the fitted path are the per-episode env's. The path is then followed from the
arrays, and cut-ins are measured by the planner. With ``batch_sampling`` the episode's bank samples
only the rows the planner draws (:class:`RowBank`): the same draws, trajectories to float32 rounding.
"""

from __future__ import annotations

import copy
import time

import numpy as np
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle

from transfusor_env.envs.batched.collision import handle_collisions
from transfusor_env.envs.batched.control import steering_control
from transfusor_env.envs.batched.engine import BatchedCutInEngine, EpisodeRecord, EpisodeSource
from transfusor_env.envs.batched.geometry import StraightRoad
from transfusor_env.envs.batched.kinematics import bicycle_step, keep_on_road, update_lanes
from transfusor_env.envs.batched.observation import BatchedKinematics
from transfusor_env.envs.batched.state import EGO, IDM, PATH, VehicleArrays, load_vehicle
from transfusor_env.envs.batched.traffic import (
    aborts,
    check_mobil_constants,
    idm,
    lane_change_targets,
    neighbours,
)
from transfusor_env.envs.planner import LaneChangePlanner
from transfusor_env.envs.transfusor_highway import TransfusorHighwayFastEnv
from transfusor_env.envs.vehicles import CutInEvent, Manoeuvre, TrafficVehicle, TransfusorVehicle
from transfusor_env.generation.sampler import FillCall, RowRequest, TrajectoryBank

# PATH stands for a Transfusor-driven vehicle here (its lane changes follow sampled paths).
HIGHWAY_KINDS: dict[type, int] = {MDPVehicle: EGO, TrafficVehicle: IDM, TransfusorVehicle: PATH}
ROW_OPTIONS = ("steps", "guidance", "sampler")  # the bank options TrajectorySampler.sample_rows takes


class RowBank(TrajectoryBank):
    """A TrajectoryBank that draws what TrajectoryBank draws but samples only the drawn rows.

    A fill keeps, instead of ``per_bin`` trajectories, which row of its sample call each one is;
    a draw samples that row alone (TrajectorySampler.sample_rows: the call's trajectory up to
    float32 rounding). An episode draws most bins once: a fill's other rows are never sampled.
    """

    @classmethod
    def from_bank(cls, bank: TrajectoryBank) -> RowBank:
        """The same sampler, generator, bins and options, with no stock (a fresh episode's bank)."""
        if len(bank):
            raise ValueError("a RowBank replaces a bank before its first draw")
        return cls(bank.sampler, bank.rng, bank.per_bin, bank.speed_bin_width, **bank.sample_options)

    @staticmethod
    def handles(bank: TrajectoryBank) -> bool:
        """Whether a bank's rows can be sampled alone (the numpy backend, sample_rows' options)."""
        return bank.sampler.backend == "numpy" and set(bank.sample_options) <= set(ROW_OPTIONS)

    def sample_fill(self, call: FillCall) -> list:
        return [RowRequest(call.label, call.n, call.seed, row, call.initial_speed) for row in range(call.n)]

    def draw(self, label, speed: float | None = None) -> np.ndarray:
        return self.sampler.sample_rows([super().draw(label, speed)], **self.sample_options)[0]


class BatchedHighwayEngine(BatchedCutInEngine):
    """N TransfusorHighwayFast-v0 episodes in lockstep (see the module docstring).

    The ego's decision, the observation and the reward are the cut-in engine's (the same ego,
    observation and HighwayEnv reward); the traffic and the episode are this class's.

    :param n: episodes at once (slots)
    :param source: slot -> the next (seed, reset options) for it, or None
    :param config: TransfusorHighwayFast-v0's config (its defaults under it)
    :param batch_sampling: sample only the trajectories the planner draws (:class:`RowBank`: the
        same draws, floats that may differ in the last bits); False: the per-episode env's bank,
        bit for bit
    """

    def __init__(
        self, n: int, source: EpisodeSource, config: dict | None = None, batch_sampling: bool = True
    ) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.source = n, source
        self.batch_sampling = batch_sampling
        self._config = copy.deepcopy(config) if config else None
        self.env = TransfusorHighwayFastEnv(config=copy.deepcopy(self._config))
        self.env.reset(seed=0)  # sets the observation's lazily defined feature ranges
        cfg = self.env.config
        action_type = self.env.action_type
        if not isinstance(action_type, DiscreteMetaAction) or not (
            action_type.lateral and action_type.longitudinal
        ):
            raise ValueError("the batched engine's ego acts through a full DiscreteMetaAction")
        if cfg["manual_control"] or cfg["offroad_terminal"] or cfg["controlled_vehicles"] != 1:
            raise ValueError(
                "the batched engine has one controlled vehicle, no manual control and no off-road termination"
            )
        if not self.env.settings.enabled:
            raise ValueError(
                'config["transfusor"]["enabled"] must be True: the batched engine drives its traffic'
            )
        self.actions = dict(action_type.actions)
        self.target_speeds = np.array(action_type.target_speeds, dtype=float)
        self.road = StraightRoad.from_network(self.env.road.network)
        self.observation = BatchedKinematics(self.env.observation_type, self.env.PERCEPTION_DISTANCE)
        self.frames = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
        self.dt = 1 / cfg["simulation_frequency"]
        self.decision_time = 1 / cfg["policy_frequency"]
        self.duration = cfg["duration"]
        self.config = cfg
        m = cfg["vehicles_count"] + 1  # the ego and the traffic
        self.vehicles = VehicleArrays.empty(n, m)
        self.timer = np.zeros((n, m))  # IDMVehicle.timer (MOBIL's decisions every LANE_CHANGE_DELAY)
        self.cooldown = np.zeros((n, m))  # TransfusorVehicle.cooldown
        self.following = np.zeros((n, m), dtype=bool)  # a Transfusor-driven vehicle follows its path
        self.checks = np.zeros((n, m), dtype=bool)  # check_collisions
        self.action_target = np.zeros((n, m), dtype=np.int64)  # the target lane each act steered to
        self.manoeuvres: dict[tuple[int, int], Manoeuvre] = {}
        self.measured: dict[tuple[int, int], list] = {}  # (slot, column) -> [CutInEvent, s left]
        self.envs: list[TransfusorHighwayFastEnv | None] = [None] * n
        self.speed_index = np.zeros(n, dtype=np.int64)
        self.time = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)
        self.records = [EpisodeRecord() for _ in range(n)]
        self.speeds: list[list[float]] = [[] for _ in range(n)]
        self.reset_s = 0.0

    # --- episodes -------------------------------------------------------------------------
    def start(self, slots) -> np.ndarray:
        """Reset each slot's env to its next episode and load it (idle where none); the started slots."""
        started_at = time.process_time()
        started = []
        for slot in slots:
            for key in [key for key in self.manoeuvres if key[0] == slot]:
                del self.manoeuvres[key]
            for key in [key for key in self.measured if key[0] == slot]:
                del self.measured[key]
            self.following[slot] = False
            task = self.source(slot)
            if task is None:
                self.active[slot] = False
                self.vehicles.present[slot] = False
                continue
            seed, options = task
            if self.envs[slot] is None:
                self.envs[slot] = TransfusorHighwayFastEnv(config=copy.deepcopy(self._config))
            env = self.envs[slot]
            env.reset(seed=seed, options=options)
            self._load(slot, env, seed)
            started.append(slot)
        self.reset_s += time.process_time() - started_at
        return np.array(started, dtype=np.int64)

    def _load(self, slot: int, env: TransfusorHighwayFastEnv, seed: int) -> None:
        on_road = env.road.vehicles
        v = self.vehicles
        if len(on_road) > v.x.shape[1]:
            raise ValueError(f"{len(on_road)} vehicles do not fit {v.x.shape[1]} columns")
        if on_road[0] is not env.vehicle:
            raise ValueError("the batched engine expects the ego first on the road")
        for name in ("present", "crashed", "has_impact"):
            getattr(v, name)[slot] = False
        for column, vehicle in enumerate(on_road):
            kind = HIGHWAY_KINDS.get(type(vehicle))
            if kind is None:
                raise ValueError(f"the batched traffic has no model of {type(vehicle).__name__}")
            if vehicle.lane_index[:2] != self.road.edge or vehicle.target_lane_index[:2] != self.road.edge:
                raise ValueError("the batched engine drives on one edge of the road")
            if not (vehicle.collidable and vehicle.solid):
                raise ValueError("the batched engine's vehicles are collidable and solid")
            load_vehicle(v, slot, column, vehicle, kind)
            self.checks[slot, column] = vehicle.check_collisions
            if kind != EGO:
                if not vehicle.enable_lane_change or getattr(vehicle, "manoeuvre", None) is not None:
                    raise ValueError("the batched traffic starts with MOBIL on and no lane change under way")
                check_mobil_constants(vehicle)
                self.timer[slot, column] = vehicle.timer
                self.cooldown[slot, column] = getattr(vehicle, "cooldown", 0.0)
        v.present[slot, len(on_road) :] = False
        self.speed_index[slot] = env.vehicle.speed_index
        self.time[slot] = env.time
        self.active[slot] = True
        self.records[slot] = EpisodeRecord(seed)
        self.speeds[slot] = []
        if self.batch_sampling and RowBank.handles(env.planner.bank):
            env._bank = env.planner.bank = RowBank.from_bank(env.planner.bank)

    # --- the planner's code on the slot's objects ----------------------------------------------
    def _sync(self, slot: int, columns, accelerations: dict | None = None) -> None:
        """Write the arrays' state of ``columns`` into the slot's vehicle objects (and the env's time)."""
        env, v = self.envs[slot], self.vehicles
        env.time = float(self.time[slot])
        network, (start, end) = env.road.network, self.road.edge
        accelerations = accelerations or {}
        for column in columns:
            vehicle = env.road.vehicles[column]
            vehicle.position = np.array([v.x[slot, column], v.y[slot, column]])
            vehicle.heading = float(v.heading[slot, column])
            vehicle.speed = float(v.speed[slot, column])
            vehicle.lane_index = (start, end, int(v.lane[slot, column]))
            vehicle.lane = network.get_lane(vehicle.lane_index)
            vehicle.target_lane_index = (start, end, int(v.target_lane[slot, column]))
            vehicle.crashed = bool(v.crashed[slot, column])
            acceleration = accelerations.get(column, v.acceleration[slot, column])
            steering = float(v.steering[slot, column])
            vehicle.action = {"steering": steering, "acceleration": float(acceleration)}

    def _request(self, slot: int, column: int, lane: int, reason: str) -> bool:
        """The planner's lane change of (slot, column) to ``lane``; True if a manoeuvre started.

        MOBIL asks inside the vehicle's act, before its action is computed (the plan starts from the
        previous action); consider() asks after it (from this step's action).
        """
        v = self.vehicles
        accelerations = {}
        if reason != "mobil":
            accelerations[column] = self._idm_actions(np.array([slot]), np.array([column]))[0]
        self._sync(slot, range(int(v.present[slot].sum())), accelerations)
        env = self.envs[slot]
        vehicle = env.road.vehicles[column]
        target = (*self.road.edge, int(lane))
        if not LaneChangePlanner.request_lane_change(env.planner, vehicle, target, reason):
            return False
        manoeuvre = vehicle.manoeuvre
        self.manoeuvres[(slot, column)] = manoeuvre
        self.following[slot, column] = True
        v.target_lane[slot, column] = manoeuvre.target_lane_index[2]
        if manoeuvre.cut_in is not None:
            self.measured[(slot, column)] = [manoeuvre.cut_in, float("inf")]
        return True

    def _cut_in_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, M) what ``_may_cut_in`` tests of every vehicle: whether the ego is not crashed and in
        a lane next to it, and the bumper gap along the ego's lane (highway-env's
        ``lane_distance_to`` in its order). Positions, lanes and crashes do not change within an act.
        """
        v = self.vehicles
        ego_lane = v.lane[:, :1]
        next_to_ego = ~v.crashed[:, :1] & (np.abs(v.lane - ego_lane) == 1)
        along_vehicle, _ = self.road.local_coordinates(ego_lane, v.x, v.y)
        along_ego, _ = self.road.local_coordinates(ego_lane, v.x[:, :1], v.y[:, :1])
        return next_to_ego, (along_vehicle - along_ego) - (v.length + v.length[:, :1]) / 2

    def _consider(self, rows: np.ndarray, column: int, next_to_ego: np.ndarray, gaps: np.ndarray) -> None:
        """LaneChangePlanner.consider of the column's vehicle in each of ``rows``: its draws in its order.

        The cut-in test runs on the arrays (:meth:`_cut_in_gaps`, for ``rows``); the draws need no
        objects.
        """
        v, lanes = self.vehicles, self.road.lanes
        for row, near, row_gap in zip(rows.tolist(), next_to_ego.tolist(), gaps.tolist(), strict=True):
            planner = self.envs[row].planner
            settings = planner.settings
            cut_in = settings.cut_in
            if cut_in.enabled and near:
                low, high = cut_in.trigger_gap
                chance = cut_in.probability_per_second * planner.dt
                if low <= row_gap <= high and planner.rng.random() < chance:
                    self._request(row, column, int(v.lane[row, 0]), "cut_in")
                    continue
            rate = settings.lane_change_rate
            if rate > 0 and planner.rng.random() < rate * planner.dt:
                lane = int(v.lane[row, column])
                sides = [side for side in (lane - 1, lane + 1) if 0 <= side < lanes]  # side_lanes
                if sides:
                    self._request(row, column, sides[int(planner.rng.integers(len(sides)))], "spontaneous")

    # --- one simulation step -----------------------------------------------------------------
    def _idm_actions(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """IDMVehicle.act's acceleration of (rows, cols): IDM on the lane, and on the target lane too."""
        v, road = self.vehicles, self.road
        target = self.action_target[rows, cols]
        front, _ = neighbours(road, v, rows, cols, v.lane[rows, cols])
        acceleration = idm(road, v, rows, cols, cols, front)
        changing = np.flatnonzero(v.lane[rows, cols] != target)
        if len(changing):
            r, c = rows[changing], cols[changing]
            front, _ = neighbours(road, v, r, c, target[changing])
            toward = idm(road, v, r, c, c, front)
            # Python's min(a, b): b only where b < a.
            acceleration[changing] = np.where(toward < acceleration[changing], toward, acceleration[changing])
        acc_max = v.acc_max[rows, cols]
        return np.minimum(np.maximum(acceleration, -acc_max), acc_max)

    def _act(self) -> None:
        """Road.act: the ego's controllers; every traffic vehicle's change_lane_policy (and a
        Transfusor-driven one's planner) in the road's order, then its steering and IDM."""
        v, road = self.vehicles, self.road
        live = v.present & self.active[:, None]
        transfusor = v.kind == PATH
        deciding = live & (v.kind != EGO) & ~v.crashed & ~self.following
        policy = deciding & ~(transfusor & (self.cooldown > 0))
        changing = policy & (v.lane != v.target_lane)
        fires = policy & ~changing & (self.timer > IDMVehicle.LANE_CHANGE_DELAY)  # utils.do_every
        self.timer[fires] = 0.0
        wanted = v.target_lane.copy()
        rows, cols = np.nonzero(fires)
        wanted[rows, cols] = lane_change_targets(road, v, rows, cols)
        consider = deciding & transfusor
        next_to_ego, gaps = self._cut_in_gaps()
        self.action_target = v.target_lane.copy()
        # MOBIL's own results depend on positions only; what depends on the order is the abort rule
        # (others' target lanes) and the generator's draws of Transfusor-driven vehicles.
        for column in np.flatnonzero((changing | (fires & (wanted != v.target_lane)) | consider).any(axis=0)):
            rows = np.flatnonzero(changing[:, column] & ~transfusor[:, column])
            # A Transfusor-driven vehicle's abort is undone by its change_lane_policy (its planner refuses
            # a change to its own lane): only IDM vehicles abort.
            if len(rows):
                stop = rows[aborts(road, v, rows, np.full(len(rows), column), live)]
                v.target_lane[stop, column] = v.lane[stop, column]
            rows = np.flatnonzero(fires[:, column] & (wanted[:, column] != v.target_lane[:, column]))
            plain = rows[~transfusor[rows, column]]
            v.target_lane[plain, column] = wanted[plain, column]
            for row in rows[transfusor[rows, column]]:
                self._request(int(row), int(column), int(wanted[row, column]), "mobil")
            self.action_target[:, column] = v.target_lane[:, column]
            eligible = consider[:, column] & ~self.following[:, column] & (self.cooldown[:, column] <= 0)
            if eligible.any():
                rows = np.flatnonzero(eligible)
                self._consider(rows, int(column), next_to_ego[rows, column], gaps[rows, column])
        steering = steering_control(
            road, v, self.action_target, ControlledVehicle.KP_LATERAL, ControlledVehicle.KP_HEADING
        )
        ego = live & (v.kind == EGO)
        v.steering[ego] = steering[ego]
        v.acceleration[ego] = ControlledVehicle.KP_A * (v.target_speed[ego] - v.speed[ego])
        rows, cols = np.nonzero(deciding)
        if len(rows):
            v.steering[rows, cols] = np.minimum(
                np.maximum(steering[rows, cols], -v.max_steering[rows, cols]), v.max_steering[rows, cols]
            )
            v.acceleration[rows, cols] = self._idm_actions(rows, cols)

    def _end_manoeuvre(self, slot: int, column: int, crashed: bool) -> None:
        """TransfusorVehicle._end_manoeuvre."""
        manoeuvre = self.manoeuvres.pop((slot, column))
        self.following[slot, column] = False
        planner = self.envs[slot].planner
        self.envs[slot].road.vehicles[column].manoeuvre = None
        if manoeuvre.cut_in is not None:
            manoeuvre.cut_in.crashed = manoeuvre.cut_in.crashed or crashed
            manoeuvre.cut_in.finished = True
            self.measured[(slot, column)][1] = planner.measure_after
        if not crashed:
            self.vehicles.target_lane[slot, column] = manoeuvre.target_lane_index[2]
            self.cooldown[slot, column] = planner.settings.cooldown

    def _move(self) -> None:
        """Road.step's vehicle steps: paths followed, everyone else by the bicycle model; cut-ins measured."""
        v, dt = self.vehicles, self.dt
        live = v.present & self.active[:, None]
        traffic = live & (v.kind != EGO)
        driven = live & (v.kind == PATH)
        self.cooldown[driven] = np.maximum(0.0, self.cooldown[driven] - dt)
        on_path = np.zeros_like(live)
        for (slot, column), manoeuvre in list(self.manoeuvres.items()):
            if v.crashed[slot, column] or v.has_impact[slot, column]:
                # The trajectory no longer describes it: it brakes to a stop along its lane.
                self._end_manoeuvre(slot, column, crashed=True)
                v.heading[slot, column] = self.road.heading[v.lane[slot, column]]
                v.steering[slot, column] = v.acceleration[slot, column] = 0.0
                continue
            manoeuvre.step += 1
            k = manoeuvre.step
            speed = float(manoeuvre.speeds[k])
            v.steering[slot, column] = 0.0
            v.acceleration[slot, column] = (speed - v.speed[slot, column]) / dt
            v.x[slot, column], v.y[slot, column] = manoeuvre.positions[k]
            v.heading[slot, column], v.speed[slot, column] = float(manoeuvre.headings[k]), speed
            on_path[slot, column] = True
            if k >= len(manoeuvre.positions) - 1:
                self._end_manoeuvre(slot, column, crashed=False)
        update_lanes(self.road, v, on_path)
        rolling = live & ~on_path
        bicycle_step(self.road, v, rolling, dt)
        keep_on_road(self.road, v, rolling & traffic)
        self.timer[traffic] += dt
        for (slot, column), entry in list(self.measured.items()):
            self._measure_cut_in(slot, column, entry)

    def _measure_cut_in(self, slot: int, column: int, entry: list) -> None:
        """TransfusorVehicle.step's measurement of its cut-in (the planner's, on the objects)."""
        event: CutInEvent = entry[0]
        self._sync(slot, (0, column))
        env = self.envs[slot]
        env.planner.measure_cut_in(env.road.vehicles[column], event)
        entry[1] -= self.dt
        if entry[1] <= 0:
            del self.measured[(slot, column)]

    def _simulate(self, actions: np.ndarray) -> None:
        """AbstractEnv._simulate and TransfusorHighwayEnv's crashed ego kept on the road."""
        for frame in range(self.frames):
            if frame == 0:
                self._apply_actions(actions)
            self._act()
            self._move()
            saved = self.vehicles.present
            self.vehicles.present = saved & self.active[:, None]
            handle_collisions(self.vehicles, self.dt, self.checks)
            self.vehicles.present = saved
        ego = np.zeros_like(self.vehicles.present)
        ego[:, 0] = self.active
        keep_on_road(self.road, self.vehicles, ego)

    # --- the environment's step ---------------------------------------------------------------
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """One decision of every active episode; ended ones restart in place.

        :returns: observations (the new episode's where one ended; the last one is in
            ``info["final_observation"]``), rewards, terminated, truncated, infos (per slot:
            ``info["cut_ins"]`` and, at the end, ``info["episode_summary"]`` as the per-episode env
            gives them; ``info["idle"]`` True for idle slots)
        """
        active, _, observations, reward, terminated = self.decide(actions)
        v = self.vehicles
        truncated = active & (self.time >= self.duration)
        infos: list[dict] = []
        for slot in range(self.n):
            if not active[slot]:
                infos.append({"idle": True})
                continue
            record, planner = self.records[slot], self.envs[slot].planner
            record.decisions += 1
            crashed = bool(v.crashed[slot, 0])
            self.speeds[slot].append(float(v.speed[slot, 0]))
            info = {
                "cut_ins": [event.to_dict() for event in planner.cut_ins],
                "crashed": crashed,
                "is_success": not crashed,
                "speed": float(v.speed[slot, 0]),
                "x": float(v.x[slot, 0]),
                "seed": record.seed,
                "decisions": record.decisions,
            }
            if terminated[slot] or truncated[slot]:
                info["episode_summary"] = {
                    **planner.summary(),
                    "crashed": crashed,
                    "mean_speed": float(np.mean(self.speeds[slot])),
                    "steps": len(self.speeds[slot]),
                }
            infos.append(info)
        self.reset_ended(observations, infos, terminated | truncated)
        return observations, reward, terminated, truncated, infos
