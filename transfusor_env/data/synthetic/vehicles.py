"""The random draws of synthetic vehicles: their dimensions, and a lane changer's speed,
acceleration, lane-change duration, lane offsets and lane-keeping sway."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfusor_env.data.synthetic.settings import (
    CONGESTED_SPEED_RANGE,
    MAX_SPEED,
    MIN_SPEED,
    SLOW_SPEED_LOG_SIGMA,
    CorpusSettings,
    LaneChangeProfile,
)


@dataclass(frozen=True)
class ClippedNormal:
    """A normal distribution clipped to [low, high], in the quantity's unit.

    :param mean: mean before clipping
    :param std: standard deviation before clipping
    :param low: smallest value
    :param high: largest value
    """

    mean: float
    std: float
    low: float
    high: float

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n draws.

        :param rng: the random generator
        :param n: how many
        """
        return np.clip(rng.normal(self.mean, self.std, n), self.low, self.high)


# m; cars are 3.8-5.6 m long, trucks rigid (~11.5 m) or articulated (~16.5 m).
CAR_LENGTH = ClippedNormal(4.6, 0.35, 3.8, 5.6)
ARTICULATED_TRUCK_SHARE = 0.6
ARTICULATED_TRUCK_LENGTH = ClippedNormal(16.5, 0.8, 14.5, 18.75)
RIGID_TRUCK_LENGTH = ClippedNormal(11.5, 1.5, 8.0, 14.0)
CAR_WIDTH = ClippedNormal(1.9, 0.1, 1.6, 2.2)
TRUCK_WIDTH = ClippedNormal(2.5, 0.04, 2.35, 2.6)


def sample_dimensions(vehicle_type: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(length, width) in m, rounded to cm as highD's.

    :param vehicle_type: 'car' or 'truck' per vehicle
    :param rng: the random generator
    """
    n = len(vehicle_type)
    is_truck = vehicle_type == "truck"
    car_length = CAR_LENGTH.draw(rng, n)
    articulated = rng.random(n) < ARTICULATED_TRUCK_SHARE
    articulated_length = ARTICULATED_TRUCK_LENGTH.draw(rng, n)
    truck_length = np.where(articulated, articulated_length, RIGID_TRUCK_LENGTH.draw(rng, n))
    length = np.where(is_truck, truck_length, car_length)
    truck_width = TRUCK_WIDTH.draw(rng, n)
    width = np.where(is_truck, truck_width, CAR_WIDTH.draw(rng, n))
    return np.round(length, 2), np.round(width, 2)


@dataclass(frozen=True)
class Sway:
    """The lane-keeping sway of n vehicles: a sine of the lateral offset.

    :param amplitude: m, per vehicle
    :param frequency: Hz, per vehicle
    :param phase: rad, per vehicle
    """

    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray

    @classmethod
    def draw(cls, n: int, settings: CorpusSettings, rng: np.random.Generator) -> Sway:
        """The sway of n vehicles.

        :param n: how many
        :param settings: the corpus settings (sway ranges)
        :param rng: the random generator
        """
        return cls(
            amplitude=rng.uniform(*settings.sway_amplitude, n),
            frequency=rng.uniform(*settings.sway_frequency, n),
            phase=rng.uniform(0, 2 * np.pi, n),
        )

    def on(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(offset in m, rate in m/s) on time grid t, one row per vehicle.

        :param t: s, the time grid
        """
        angle = 2 * np.pi * self.frequency[:, None] * t + self.phase[:, None]
        rate = self.amplitude[:, None] * 2 * np.pi * self.frequency[:, None] * np.cos(angle)
        return self.amplitude[:, None] * np.sin(angle), rate


@dataclass(frozen=True)
class ChangerDraws:
    """Random draws of n lane changers of one profile (all per lane change).

    :param speed: m/s, speed at the CBT
    :param acceleration: m/s^2, constant acceleration
    :param duration: s, 10-90 % duration of the lateral motion
    :param start_offset: m, offset to the left of the origin lane's centre before the change
    :param end_offset: m, offset to the left of the target lane's centre after it
    :param sway: the lane-keeping sway
    """

    speed: np.ndarray
    acceleration: np.ndarray
    duration: np.ndarray
    start_offset: np.ndarray
    end_offset: np.ndarray
    sway: Sway


def sample_changers(
    profile: LaneChangeProfile,
    n: int,
    settings: CorpusSettings,
    rng: np.random.Generator,
    congested: bool = False,
) -> ChangerDraws:
    """Speed, acceleration, duration, lane offsets and sway of n lane changers.

    In congested traffic the speed comes from ``settings.congested_speed`` and the lateral motion
    keeps the heading of a free-flowing change: its duration grows as profile.speed_median / speed
    (which is what keeps the paper's narrow Table 1 spread of speed ratios with slow lane changes in it).

    :param profile: how they change lanes
    :param n: how many
    :param settings: the corpus settings
    :param rng: the random generator
    :param congested: whether they change lanes in a congested recording
    """
    duration = profile.duration_median * np.exp(profile.duration_log_sigma * rng.standard_normal(n))
    if congested:
        median, log_sigma = settings.congested_speed
        speed = np.clip(median * np.exp(log_sigma * rng.standard_normal(n)), *CONGESTED_SPEED_RANGE)
        duration = duration * profile.speed_median / speed
    else:
        slow = rng.random(n) < profile.slow_share
        slow_speed = profile.slow_speed_median * np.exp(SLOW_SPEED_LOG_SIGMA * rng.standard_normal(n))
        free_speed = profile.speed_median * np.exp(profile.speed_log_sigma * rng.standard_normal(n))
        speed = np.clip(np.where(slow, slow_speed, free_speed), MIN_SPEED, MAX_SPEED)
    return ChangerDraws(
        speed=speed,
        acceleration=settings.acceleration_sigma * rng.standard_normal(n),
        duration=duration,
        start_offset=settings.lane_offset_sigma * rng.standard_normal(n),
        end_offset=settings.lane_offset_sigma * rng.standard_normal(n),
        sway=Sway.draw(n, settings, rng),
    )
