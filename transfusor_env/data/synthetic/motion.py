"""Kinematics and car following of synthetic vehicles on a scene's time grid.

The lane changer's lateral motion is a logistic curve between lane centres (plus offsets and a
lane-keeping sway); longitudinally every vehicle drives at a speed with a small, capped
constant acceleration, except followers, which follow the Intelligent Driver Model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import expit, logit

from transfusor_env.data.extract import DEFAULT_HALF_WIDTH
from transfusor_env.data.synthetic.settings import CorpusSettings, LaneChangeProfile
from transfusor_env.data.synthetic.vehicles import ChangerDraws, sample_changers

# 10-90 % of a logistic step takes 2 ln 9 scale units.
LOGISTIC_10_90 = 2.0 * np.log(9.0)
# Where along the lateral motion the centre may cross the marking: not in its flat tails.
CROSSING_FRACTION_RANGE = (0.05, 0.95)
# Largest speed change over a scene, as a share of the speed at the CBT: drivers hold a speed
# rather than accelerate for a minute.
MAX_SPEED_CHANGE_SHARE = 0.15
IDM_EXPONENT = 4  # the IDM's acceleration exponent delta
IDM_MIN_GAP = 0.5  # m: smaller gaps count as this much in the IDM's interaction term
IDM_MAX_BRAKING = 8.0  # m/s^2


@dataclass(frozen=True)
class SpeedWave:
    """A congested recording's stop-and-go wave: each vehicle drives at its mean speed times
    ``w(t) = 1 + amplitude * sin(2 pi t / period + phase)``, t from its scene's CBT.

    Every vehicle runs on the warped clock ``tau(t)``, the integral of w, and scenes start a whole
    number of periods apart (``tau(t + period) = tau(t) + period``), so the whole recording runs
    on one clock: vehicles that enter and leave a lane in order never meet in between. The wave
    is in phase along the 420 m section (real waves travel upstream, over kilometres). A lane
    change's lateral motion runs on the clock too, which keeps its ratio of lateral to
    longitudinal speed.

    :param amplitude: share of the mean speed, < 1
    :param period: s, a whole number of frames
    :param phase: rad, at every CBT
    """

    amplitude: float
    period: float
    phase: float

    @classmethod
    def draw(cls, settings: CorpusSettings, rng: np.random.Generator) -> SpeedWave:
        """A wave whose CBTs fall near its mean speed (|sin phase| <= 1/2), not at a standstill.

        :param settings: the corpus settings (amplitude and period ranges, frame rate)
        :param rng: the random generator
        """
        amplitude = rng.uniform(*settings.stop_and_go_amplitude)
        period = round(rng.uniform(*settings.stop_and_go_period) * settings.frame_rate) / settings.frame_rate
        phase = rng.uniform(-np.pi / 6, np.pi / 6) + np.pi * rng.integers(2)
        return cls(float(amplitude), float(period), float(phase))

    def factor(self, t: np.ndarray) -> np.ndarray:
        """w(t), the speed over the mean speed.

        :param t: s, times relative to the CBT
        """
        return 1 + self.amplitude * np.sin(2 * np.pi * t / self.period + self.phase)

    def clock(self, t: np.ndarray) -> np.ndarray:
        """tau(t), s: the integral of w from the CBT to t.

        :param t: s, times relative to the CBT
        """
        omega = 2 * np.pi / self.period
        return t - self.amplitude / omega * (np.cos(omega * t + self.phase) - np.cos(self.phase))


def changer_lateral(draws: ChangerDraws, shift: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, velocity) to the driver's left of the origin lane's centre, CBT at t = 0.

    :param draws: the lane changers
    :param shift: signed distance between origin and target lane centres (+ = left)
    :param t: time grid in s relative to the CBT
    """
    distance = shift + draws.end_offset - draws.start_offset
    scale = draws.duration / LOGISTIC_10_90
    # The centre crosses the marking (half a lane width toward the target) at t = 0.
    crossing_fraction = np.clip((shift / 2 - draws.start_offset) / distance, *CROSSING_FRACTION_RANGE)
    centre_time = -scale * logit(crossing_fraction)
    phase = (t - centre_time[:, None]) / scale[:, None]
    step = expit(phase)
    sway, sway_rate = draws.sway.on(t)
    position = draws.start_offset[:, None] + distance[:, None] * step + sway
    velocity = distance[:, None] * step * (1 - step) / scale[:, None] + sway_rate
    return position, velocity


def wave_motion(
    s_at_zero: np.ndarray, speed: np.ndarray, wave: SpeedWave, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(position, speed) on grid t of vehicles at s_at_zero at t = 0 that ride a stop-and-go wave.

    :param s_at_zero: m, position of each vehicle at t = 0
    :param speed: m/s, mean speed of each
    :param wave: the scene's wave
    :param t: s, the time grid
    """
    return s_at_zero[:, None] + speed[:, None] * wave.clock(t), speed[:, None] * wave.factor(t)


def kinematic(
    s_at_zero: np.ndarray, speed: np.ndarray, acceleration: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(position, speed) on grid t of vehicles at s_at_zero at t = 0, accelerating gently.

    The speed change is capped at :data:`MAX_SPEED_CHANGE_SHARE` of the speed at t = 0.

    :param s_at_zero: m, position of each vehicle at t = 0
    :param speed: m/s, speed of each at t = 0
    :param acceleration: m/s^2, constant acceleration of each
    :param t: s, the time grid (evenly spaced, holding 0)
    """
    cap = MAX_SPEED_CHANGE_SHARE * speed[:, None]
    change = np.clip(acceleration[:, None] * t, -cap, cap)
    velocity = speed[:, None] + change
    dt = t[1] - t[0]
    steps = 0.5 * (velocity[:, 1:] + velocity[:, :-1]) * dt
    travelled = np.concatenate([np.zeros((len(speed), 1)), np.cumsum(steps, axis=1)], axis=1)
    zero = int(np.argmin(np.abs(t)))
    return s_at_zero[:, None] + travelled - travelled[:, zero : zero + 1], velocity


def idm_follow(
    start: tuple[np.ndarray, np.ndarray],
    leader: tuple[np.ndarray, np.ndarray, np.ndarray],
    driver: tuple[np.ndarray, np.ndarray],
    settings: CorpusSettings,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """IDM followers on the scene grid (vectorised over followers, stepping over the grid).

    :param start: (position in m, desired speed in m/s) of each follower at the grid's start;
        it starts at its desired speed
    :param leader: (position, speed, half lengths summed) of each follower's leader, (n, grid)
        each; the position is NaN where a follower has no leader
    :param driver: (desired time headway in s, maximum acceleration in m/s^2) of each follower
    :param settings: the corpus settings (IDM jam distance and comfortable deceleration)
    :param dt: s, the grid's step
    """
    start_s, desired_speed = start
    leader_s, leader_speed, gap_length = leader
    time_headway, max_acceleration = driver
    n, steps = leader_s.shape
    s = np.empty((n, steps))
    v = np.empty((n, steps))
    s[:, 0], v[:, 0] = start_s, desired_speed
    b = settings.idm_comfortable_deceleration
    for k in range(steps - 1):
        free = 1 - (v[:, k] / desired_speed) ** IDM_EXPONENT
        gap = leader_s[:, k] - s[:, k] - gap_length[:, k]
        closing = v[:, k] - leader_speed[:, k]
        desired_gap = settings.idm_jam_distance + np.maximum(
            0.0, v[:, k] * time_headway + v[:, k] * closing / (2 * np.sqrt(max_acceleration * b))
        )
        interaction = np.where(np.isnan(gap), 0.0, (desired_gap / np.maximum(gap, IDM_MIN_GAP)) ** 2)
        acceleration = np.clip(max_acceleration * (free - interaction), -IDM_MAX_BRAKING, max_acceleration)
        v[:, k + 1] = np.maximum(v[:, k] + acceleration * dt, 0.0)
        s[:, k + 1] = s[:, k] + 0.5 * (v[:, k] + v[:, k + 1]) * dt
    return s, v


def fixed_window_speed_ratio(
    profile: LaneChangeProfile, n: int, settings: CorpusSettings, rng: np.random.Generator
) -> np.ndarray:
    """Speed ratios of n lane changers of a profile over the fixed 6 s window, without writing files.

    ``settings.congested_change_share`` of them change lanes in congested traffic, as in a corpus.
    Used to fit the profiles; the full pipeline (files, extraction, stop-and-go waves) is checked
    separately.

    :param profile: how they change lanes
    :param n: how many
    :param settings: the corpus settings
    :param rng: the random generator
    """
    congested = round(n * settings.congested_change_share)
    return np.concatenate(
        [
            _window_speed_ratio(sample_changers(profile, n - congested, settings, rng), settings, rng),
            _window_speed_ratio(sample_changers(profile, congested, settings, rng, True), settings, rng),
        ]
    )


def _window_speed_ratio(
    draws: ChangerDraws, settings: CorpusSettings, rng: np.random.Generator
) -> np.ndarray:
    n = len(draws.speed)
    lane_width = rng.uniform(*settings.lane_width, n)
    t = np.arange(-DEFAULT_HALF_WIDTH, DEFAULT_HALF_WIDTH + 1) / settings.frame_rate
    _, lateral_velocity = changer_lateral(draws, lane_width, t)
    lateral_velocity = lateral_velocity + settings.velocity_noise * rng.standard_normal(
        lateral_velocity.shape
    )
    _, longitudinal_velocity = kinematic(np.zeros(n), draws.speed, draws.acceleration, t)
    return np.mean(np.abs(lateral_velocity), axis=1) / np.mean(longitudinal_velocity, axis=1)
