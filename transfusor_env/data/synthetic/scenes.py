"""The scenes of a synthetic recording: per lane change, the changer, a leader and a follower.

A leader drives in the origin lane for a left change (the overtaken vehicle) or in the target
lane for a right change; a follower in the target lane follows with the Intelligent Driver Model
and reacts to the cut-in. The vehicles that never change lanes are only those that car
following around the changer needs. Every vehicle's motion is scene-local: on a common time
grid around its scene's CBT; :mod:`.schedule` places the scenes in time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from transfusor_env.data.highd import LOWER, UPPER
from transfusor_env.data.synthetic.motion import (
    SpeedWave,
    changer_lateral,
    idm_follow,
    kinematic,
    wave_motion,
)
from transfusor_env.data.synthetic.road import Road
from transfusor_env.data.synthetic.settings import (
    CONGESTED_SPEED_RANGE,
    MIN_SPEED,
    TRUCK_SPEED,
    CorpusSettings,
)
from transfusor_env.data.synthetic.vehicles import Sway, sample_changers, sample_dimensions

# Half of the partial lane changes lie near the view's entry, half near its exit.
PARTIAL_NEAR_ENTRY_SHARE = 0.5
MIN_LEADER_SPEED = 0.9 * MIN_SPEED  # m/s
MIN_CONGESTED_LEADER_SPEED = 0.9 * CONGESTED_SPEED_RANGE[0]  # m/s, a mean speed


@dataclass(frozen=True)
class SceneVehicle:
    """One vehicle of a scene, its motion on the scene grid.

    :param vehicle_type: 'car' or 'truck'
    :param length: m
    :param width: m
    :param carriageway: UPPER or LOWER
    :param scene: the scene's number
    :param lane_before: lane index from the driver's left before the scene's CBT
    :param lane_after: the same after it
    :param longitudinal: m, position along the driving direction per grid time
    :param speed: m/s, speed along the driving direction per grid time
    :param lateral: m, offset to the left of lane_before's centre per grid time
    :param lateral_speed: m/s, its rate
    """

    vehicle_type: str
    length: float
    width: float
    carriageway: int
    scene: int
    lane_before: int
    lane_after: int
    longitudinal: np.ndarray
    speed: np.ndarray
    lateral: np.ndarray
    lateral_speed: np.ndarray


@dataclass
class SceneMotion:
    """Every vehicle of a recording, one row each; the motion arrays are (vehicles, grid).

    The fields are those of :class:`SceneVehicle`, stacked.
    """

    vehicle_type: np.ndarray
    length: np.ndarray
    width: np.ndarray
    carriageway: np.ndarray
    scene: np.ndarray
    lane_before: np.ndarray
    lane_after: np.ndarray
    longitudinal: np.ndarray
    speed: np.ndarray
    lateral: np.ndarray
    lateral_speed: np.ndarray

    @classmethod
    def stack(cls, vehicles: list[SceneVehicle]) -> SceneMotion:
        """The vehicles as arrays.

        :param vehicles: the scene vehicles, in row order
        """
        names = cls.__dataclass_fields__
        return cls(**{name: np.array([getattr(vehicle, name) for vehicle in vehicles]) for name in names})


class FollowerPlan(NamedTuple):
    """A follower to simulate: it is ``gap_at_cbt`` behind the changer at the CBT had it driven freely."""

    index: int  # its row
    leader_before_cbt: int  # row of the vehicle it follows before the CBT, or -1
    changer: int  # row of the changer it follows after the CBT
    gap_at_cbt: float  # m
    desired_speed: float  # m/s


@dataclass(frozen=True)
class _Scene:
    number: int
    vehicle_type: str
    direction: str
    carriageway: int
    origin: int
    target: int


@dataclass(frozen=True)
class _Changer:
    index: int
    speed: np.ndarray  # (1,) m/s at the CBT
    longitudinal: np.ndarray  # (1, grid)
    length: float


@dataclass
class SceneBuilder:
    """Draws the scenes of one recording, vehicle by vehicle, in the random stream's order.

    :param road: the recording's road
    :param grid: s, the scene grid around the CBT
    :param settings: the corpus settings
    :param rng: the random generator
    :param wave: a congested recording's stop-and-go wave, which every scene rides; None in free flow
    """

    road: Road
    grid: np.ndarray
    settings: CorpusSettings
    rng: np.random.Generator
    wave: SpeedWave | None = None
    vehicles: list[SceneVehicle] = field(default_factory=list)
    followers: list[FollowerPlan] = field(default_factory=list)

    def add_scene(self, number: int, vehicle_type: str, direction: str, partial: bool) -> None:
        """One lane change with its leader and follower (each drawn with its share).

        :param number: the scene's number
        :param vehicle_type: the changer's type
        :param direction: 'left' or 'right'
        :param partial: whether its CBT lies too close to the view's edge for a 6 s window
        """
        settings, rng = self.settings, self.rng
        carriageway = UPPER if rng.random() < settings.upper_share else LOWER
        origin, target = _scene_lanes(vehicle_type, direction, self.road.n_lanes, rng)
        scene = _Scene(number, vehicle_type, direction, carriageway, origin, target)
        changer = self._add_changer(scene, partial)
        leader = -1
        if rng.random() < settings.leader_share:
            leader = self._add_leader(scene, changer)
        if rng.random() < settings.follower_share:
            self._add_follower(scene, changer, leader if direction == "right" else -1)

    def _add_changer(self, scene: _Scene, partial: bool) -> _Changer:
        settings, rng, grid = self.settings, self.rng, self.grid
        centres = self.road.centres(scene.carriageway)
        # + to the driver's left: lane index grows toward the right.
        shift = abs(centres[scene.origin] - centres[scene.target])
        shift = shift if scene.direction == "left" else -shift
        profile = settings.profiles[scene.vehicle_type, scene.direction]
        draws = sample_changers(profile, 1, settings, rng, congested=self.wave is not None)
        view_time = settings.section_length / draws.speed[0]
        since_entry = self._time_in_view_before_cbt(view_time, partial)
        if self.wave is None:
            s, v = kinematic(draws.speed * since_entry, draws.speed, draws.acceleration, grid)
            lateral, lateral_speed = changer_lateral(draws, np.array([shift]), grid)
        else:
            s, v = wave_motion(draws.speed * since_entry, draws.speed, self.wave, grid)
            lateral, lateral_speed = changer_lateral(draws, np.array([shift]), self.wave.clock(grid))
            lateral_speed = lateral_speed * self.wave.factor(grid)
        length, width = sample_dimensions(np.array([scene.vehicle_type]), rng)
        lanes = (scene.origin, scene.target)
        index = self._append(
            scene, scene.vehicle_type, (length, width), lanes, (s, v, lateral, lateral_speed)
        )
        return _Changer(index, draws.speed, s, length[0])

    def _time_in_view_before_cbt(self, view_time: float, partial: bool) -> float:
        """s from the changer's entry into the view to its CBT, on the scene's clock.

        A wave's clock runs between 1 - amplitude and 1 + amplitude times as fast as real time,
        so the margins, which are real seconds, are widened or narrowed to hold whatever the wave.
        """
        settings, rng = self.settings, self.rng
        wave = self.wave
        fastest, slowest = (1.0, 1.0) if wave is None else (1 + wave.amplitude, 1 - wave.amplitude)
        if not partial:
            margin = settings.window_margin * fastest
            return rng.uniform(margin, view_time - margin)
        low, high = settings.partial_margin
        edge = rng.uniform(low * fastest, high * slowest)
        return edge if rng.random() < PARTIAL_NEAR_ENTRY_SHARE else view_time - edge

    def _add_leader(self, scene: _Scene, changer: _Changer) -> int:
        settings, rng, grid = self.settings, self.rng, self.grid
        if scene.direction == "left":  # the slower vehicle being overtaken, in the origin lane
            ratio, lane = settings.leader_speed_ratio_left, scene.origin
        else:  # the vehicle the changer merges behind, in the target lane
            ratio, lane = settings.leader_speed_ratio_right, scene.target
        slowest = MIN_LEADER_SPEED if self.wave is None else MIN_CONGESTED_LEADER_SPEED
        speed = np.maximum(changer.speed * rng.uniform(*ratio), slowest)
        vehicle_type, speed = self._context_vehicle(lane, speed, may_be_slower=scene.direction == "left")
        size = sample_dimensions(np.array([vehicle_type]), rng)
        gap = changer.speed * rng.uniform(*settings.leader_headway) + (changer.length + size[0][0]) / 2
        s_at_cbt = changer.longitudinal[:, len(grid) // 2] + gap
        if self.wave is None:
            s, v = kinematic(s_at_cbt, speed, np.zeros(1), grid)
        else:
            s, v = wave_motion(s_at_cbt, speed, self.wave, grid)
        return self._append_lane_keeper(scene, vehicle_type, size, lane, (s, v))

    def _add_follower(self, scene: _Scene, changer: _Changer, leader_before_cbt: int) -> None:
        settings, rng = self.settings, self.rng
        left = scene.direction == "left"
        ratio = settings.follower_speed_ratio_left if left else settings.follower_speed_ratio_right
        speed = changer.speed * rng.uniform(*ratio)
        vehicle_type, speed = self._context_vehicle(scene.target, speed, may_be_slower=True)
        size = sample_dimensions(np.array([vehicle_type]), rng)
        # Its longitudinal motion is simulated once every scene is drawn (simulate_followers).
        unknown = np.zeros((1, len(self.grid)))
        index = self._append_lane_keeper(scene, vehicle_type, size, scene.target, (unknown, unknown))
        gap = float(speed[0] * rng.uniform(*settings.follower_headway))
        self.followers.append(FollowerPlan(index, leader_before_cbt, changer.index, gap, speed[0]))

    def _context_vehicle(self, lane: int, speed: np.ndarray, may_be_slower: bool) -> tuple[str, np.ndarray]:
        """(type, speed) of a leader or follower: trucks keep to the rightmost lane and to truck speeds.

        A truck replaces the car only where its own speed is allowed to differ from the one asked
        (may_be_slower) or is not below it, so that the scene's gaps stay safe.
        """
        rng = self.rng
        if lane == self.road.n_lanes - 1 and rng.random() < self.settings.truck_share_context:
            truck_speed = np.minimum(speed, rng.normal(*TRUCK_SPEED, 1))
            if may_be_slower or truck_speed[0] >= speed[0]:
                return "truck", truck_speed
        return "car", speed

    def _append_lane_keeper(
        self, scene: _Scene, vehicle_type: str, size: tuple, lane: int, motion: tuple[np.ndarray, np.ndarray]
    ) -> int:
        sway = Sway.draw(1, self.settings, self.rng)
        offset = self.settings.lane_offset_sigma * self.rng.standard_normal()
        lateral, lateral_speed = sway.on(self.grid)
        return self._append(
            scene, vehicle_type, size, (lane, lane), (*motion, lateral + offset, lateral_speed)
        )

    def _append(
        self, scene: _Scene, vehicle_type: str, size: tuple, lanes: tuple[int, int], motion: tuple
    ) -> int:
        """Row of the new vehicle.

        size is (length, width), (1,) each; lanes (before, after) the CBT; motion (longitudinal,
        speed, lateral, lateral speed), (1, grid) each.
        """
        (length, width), (lane_before, lane_after) = size, lanes
        s, v, lateral, lateral_speed = (values[0] for values in motion)
        self.vehicles.append(
            SceneVehicle(
                vehicle_type=vehicle_type,
                length=length[0],
                width=width[0],
                carriageway=scene.carriageway,
                scene=scene.number,
                lane_before=lane_before,
                lane_after=lane_after,
                longitudinal=s,
                speed=v,
                lateral=lateral,
                lateral_speed=lateral_speed,
            )
        )
        return len(self.vehicles) - 1


def _scene_lanes(
    vehicle_type: str, direction: str, n_lanes: int, rng: np.random.Generator
) -> tuple[int, int]:
    """(origin, target) lane indices from the driver's left; trucks keep to the right lanes."""
    step = -1 if direction == "left" else 1
    if vehicle_type == "truck":
        origin = n_lanes - 1 if direction == "left" else n_lanes - 2
    else:
        choices = np.arange(1, n_lanes) if direction == "left" else np.arange(0, n_lanes - 1)
        origin = int(rng.choice(choices))
    return origin, origin + step


def simulate_followers(
    followers: list[FollowerPlan], motion: SceneMotion, grid: np.ndarray, settings: CorpusSettings
) -> None:
    """Fill in the followers' longitudinal motion: they drive freely (or behind the scene's leader)
    before the CBT, behind the changer after.

    :param followers: the followers to simulate
    :param motion: every vehicle of the recording; the followers' rows are overwritten
    :param grid: s, the scene grid
    :param settings: the corpus settings (IDM parameters)
    """
    index, pre_leader, changer, gap_at_cbt, desired = (
        np.array(column) for column in zip(*followers, strict=True)
    )
    index, pre_leader, changer = index.astype(int), pre_leader.astype(int), changer.astype(int)
    longitudinal, speed, length = motion.longitudinal, motion.speed, motion.length
    cbt = len(grid) // 2
    changer_half = (length[index] + length[changer]) / 2
    # Start so that, driving freely, the follower is gap_at_cbt behind the changer at the CBT.
    start = longitudinal[changer, cbt] - changer_half - gap_at_cbt - desired * (grid[cbt] - grid[0])
    after_cbt = grid >= 0
    leader_s = np.where(after_cbt, longitudinal[changer], np.nan)
    leader_v = np.where(after_cbt, speed[changer], 0.0)
    leader_half = np.broadcast_to(changer_half[:, None], leader_s.shape).copy()
    rows = np.flatnonzero(pre_leader >= 0)
    if rows.size:
        pre = pre_leader[rows]
        leader_s[rows] = np.where(after_cbt, leader_s[rows], longitudinal[pre])
        leader_v[rows] = np.where(after_cbt, leader_v[rows], speed[pre])
        pre_half = (length[index[rows]] + length[pre]) / 2
        leader_half[rows] = np.where(after_cbt, leader_half[rows], pre_half[:, None])
    is_truck = motion.vehicle_type[index] == "truck"
    car_headway, truck_headway = settings.idm_time_headway
    car_acceleration, truck_acceleration = settings.idm_max_acceleration
    driver = (
        np.where(is_truck, truck_headway, car_headway),
        np.where(is_truck, truck_acceleration, car_acceleration),
    )
    dt = 1.0 / settings.frame_rate
    s, v = idm_follow((start, desired), (leader_s, leader_v, leader_half), driver, settings, dt)
    longitudinal[index], speed[index] = s, v
