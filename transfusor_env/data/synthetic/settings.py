"""What a synthetic corpus is made of: a lane-change profile per (vehicle type, direction) and
the corpus settings (road, scenes, car following, measurement noise)."""

from __future__ import annotations

from dataclasses import dataclass, field

from transfusor_env.data.highd import FRAME_RATE
from transfusor_env.labels import DIRECTIONS, VEHICLE_TYPES
from transfusor_env.limits import MAX_SYNTH_RECORDINGS
from transfusor_env.paper import table1_count


@dataclass(frozen=True)
class LaneChangeProfile:
    """How one (vehicle type, direction) changes lanes.

    :param count: lane changes of this kind in the default corpus (the paper's Table 1 count)
    :param speed_median: m/s, median free-flow speed of the lane changer
    :param speed_log_sigma: log-normal sigma of the free-flow speed
    :param slow_share: probability that the change happens in dense, slow traffic
    :param slow_speed_median: m/s, median speed in dense traffic (log-normal sigma
        :data:`SLOW_SPEED_LOG_SIGMA`)
    :param duration_median: s, median 10-90 % duration of the lateral motion
    :param duration_log_sigma: log-normal sigma of that duration
    """

    count: int
    speed_median: float
    speed_log_sigma: float
    slow_share: float
    slow_speed_median: float
    duration_median: float
    duration_log_sigma: float


SLOW_SPEED_LOG_SIGMA = 0.35
MIN_SPEED = 8.0  # m/s: in free-flowing recordings, slower than this drivers rarely change lanes
CONGESTED_SPEED_RANGE = (3.0, 15.0)  # m/s: lane changes in a congested recording
MAX_SPEED = 55.0  # m/s: the fastest lane changer
TRUCK_SPEED = (23.5, 1.5)  # m/s, mean and std of a truck's own speed when it is a leader or follower

# Fitted by scripts/fit_synthetic_profiles.py to the paper's Table 1 (fixed window), with the
# congested recordings' lane changes (CorpusSettings.congested_change_share) in the mix; the fields of
# LaneChangeProfile after count: (speed_median, speed_log_sigma, slow_share, slow_speed_median,
# duration_median, duration_log_sigma). The counts are Table 1's. truck-left's slow_share is the
# fit's 0.065 raised to 0.078: the full pipeline (benchmarks/bench_data.py) spreads its ratios less
# than the fit's model does (std 0.0102 against 0.0124, at the tolerance's edge), its 17 or so
# congested lane changes being a random draw.
FITTED_PROFILES: dict[tuple[str, str], tuple[float, ...]] = {
    ("car", "left"): (32.91, 0.108, 0.044, 16.24, 3.88, 0.503),
    ("car", "right"): (32.63, 0.094, 0.082, 21.72, 4.03, 0.447),
    ("truck", "left"): (26.16, 0.107, 0.078, 6.00, 4.64, 0.383),
    ("truck", "right"): (21.53, 0.084, 0.000, 6.52, 6.50, 0.194),
}
PROFILES: dict[tuple[str, str], LaneChangeProfile] = {
    key: LaneChangeProfile(table1_count(*key), *fitted) for key, fitted in FITTED_PROFILES.items()
}


@dataclass(frozen=True)
class CorpusSettings:
    """Everything about a synthetic corpus that is not a lane-change profile.

    :param recordings: number of recordings (highD has 60); lane-change counts scale with it
    :param frame_rate: frames per second
    :param section_length: m, length of the observed road section
    :param three_lane_share: share of recordings with three lanes per carriageway (else two)
    :param lane_width: m, (low, high) of the uniform lane width
    :param median_width: m, (low, high) of the gap between the carriageways
    :param top_margin: m, (low, high) of the y of the first marking
    :param lane_offset_sigma: m, std of a vehicle's offset from its lane centre
    :param sway_amplitude: m, (low, high) of the lane-keeping sway
    :param sway_frequency: Hz, (low, high) of the lane-keeping sway
    :param acceleration_sigma: m/s^2, std of a vehicle's constant acceleration
    :param partial_share: extra lane changes whose 6 s window leaves the view (extraction skips them)
    :param upper_share: probability that a scene is on the upper carriageway
    :param window_margin: s, least time between a full lane change's CBT and the view's edges
        (the 6 s window's half plus a margin)
    :param partial_margin: s, (low, high) of the time between a partial lane change's CBT and
        the view's edge it lies near
    :param leader_share: probability that a scene has a leader
    :param leader_speed_ratio_left: (low, high) of the leader's speed over the changer's in a
        left change (the slower vehicle being overtaken, in the origin lane)
    :param leader_speed_ratio_right: the same in a right change (the vehicle the changer merges
        behind, in the target lane)
    :param leader_headway: s, (low, high) of the time gap from the changer to the leader at the CBT
    :param follower_share: probability that a scene has a follower in the target lane
    :param follower_speed_ratio_left: (low, high) of the follower's desired speed over the
        changer's in a left change
    :param follower_speed_ratio_right: the same in a right change
    :param follower_headway: s, (low, high) of the time gap from the follower to the changer at
        the CBT, had it driven freely
    :param truck_share_context: probability that a leader or follower in the rightmost lane is a truck
    :param headway: s, minimum time gap between consecutive vehicles of a lane at entry and exit
    :param scene_gap_mean: s, mean extra time between scenes of a carriageway
    :param position_noise: m, std of the AR(1) position noise
    :param position_noise_correlation: AR(1) coefficient per frame of the position noise
    :param velocity_noise: m/s, std of the white velocity noise
    :param idm_time_headway: s, IDM desired time headway (car, truck)
    :param idm_jam_distance: m, IDM jam distance
    :param idm_max_acceleration: m/s^2, IDM maximum acceleration (car, truck)
    :param idm_comfortable_deceleration: m/s^2, IDM comfortable deceleration
    :param scene_half_span: s, scene-local time grid covers -span..+span around the CBT (longer than
        the slowest vehicle's time in view)
    :param congested_share: share of recordings in congested traffic: slow lanes with stop-and-go
        waves, lane changes at 3-15 m/s (:data:`CONGESTED_SPEED_RANGE`)
    :param congested_change_rate: lane changes in a congested recording relative to a free-flowing one
    :param congested_speed: (median in m/s, log sigma) of a lane changer's speed at the CBT in a
        congested recording, clipped to :data:`CONGESTED_SPEED_RANGE`
    :param stop_and_go_amplitude: (low, high) of a congested scene's speed wave, a share of its
        mean speed (near 1 is stop-and-go)
    :param stop_and_go_period: s, (low, high) of the wave's period
    :param congested_scene_half_span: s, scene_half_span of a congested recording (slow vehicles
        stay long in view)
    :param profiles: the lane-change profile per (vehicle type, direction)
    """

    recordings: int = 60
    frame_rate: float = float(FRAME_RATE)
    section_length: float = 420.0
    three_lane_share: float = 0.5
    lane_width: tuple[float, float] = (3.75, 4.10)
    median_width: tuple[float, float] = (3.0, 5.0)
    top_margin: tuple[float, float] = (7.5, 10.0)
    lane_offset_sigma: float = 0.15
    sway_amplitude: tuple[float, float] = (0.02, 0.10)
    sway_frequency: tuple[float, float] = (0.05, 0.20)
    acceleration_sigma: float = 0.08
    partial_share: float = 0.03
    upper_share: float = 0.5
    window_margin: float = 3.4
    partial_margin: tuple[float, float] = (0.4, 2.8)
    leader_share: float = 0.8
    leader_speed_ratio_left: tuple[float, float] = (0.8, 0.95)
    leader_speed_ratio_right: tuple[float, float] = (1.0, 1.1)
    leader_headway: tuple[float, float] = (1.0, 2.5)
    follower_share: float = 0.7
    follower_speed_ratio_left: tuple[float, float] = (1.0, 1.12)
    follower_speed_ratio_right: tuple[float, float] = (0.95, 1.08)
    follower_headway: tuple[float, float] = (0.9, 2.0)
    truck_share_context: float = 0.4
    headway: float = 2.0
    scene_gap_mean: float = 2.0
    position_noise: float = 0.03
    position_noise_correlation: float = 0.9
    velocity_noise: float = 0.02
    idm_time_headway: tuple[float, float] = (1.2, 1.6)
    idm_jam_distance: float = 2.0
    idm_max_acceleration: tuple[float, float] = (1.2, 0.6)
    idm_comfortable_deceleration: float = 2.0
    scene_half_span: float = 95.0
    congested_share: float = 0.15
    congested_change_rate: float = 0.25
    congested_speed: tuple[float, float] = (8.0, 0.4)
    stop_and_go_amplitude: tuple[float, float] = (0.3, 0.7)
    stop_and_go_period: tuple[float, float] = (40.0, 90.0)
    congested_scene_half_span: float = 480.0
    profiles: dict[tuple[str, str], LaneChangeProfile] = field(default_factory=lambda: dict(PROFILES))

    def __post_init__(self) -> None:
        if (
            isinstance(self.recordings, bool)
            or not isinstance(self.recordings, int)
            or not (1 <= self.recordings <= MAX_SYNTH_RECORDINGS)
        ):
            raise ValueError(
                f"recordings (--recordings) must be an integer in 1..{MAX_SYNTH_RECORDINGS}, "
                f"got {self.recordings!r}"
            )
        missing = {(t, d) for t in VEHICLE_TYPES for d in DIRECTIONS} - set(self.profiles)
        if missing:
            raise ValueError(f"profiles lack {sorted(missing)}")
        if not 0 <= self.congested_share <= 1:
            raise ValueError(f"congested_share must be in [0, 1], got {self.congested_share}")
        if not self.congested_change_rate > 0:
            raise ValueError(f"congested_change_rate must be > 0, got {self.congested_change_rate}")
        if not 0 <= self.stop_and_go_amplitude[0] <= self.stop_and_go_amplitude[1] < 1:
            raise ValueError(
                f"stop_and_go_amplitude must be 0 <= low <= high < 1 (speeds stay >= 0), "
                f"got {self.stop_and_go_amplitude}"
            )

    @property
    def congested_recordings(self) -> int:
        """How many of the recordings are congested."""
        return round(self.recordings * self.congested_share)

    @property
    def congested_change_share(self) -> float:
        """Share of all lane changes that happen in congested recordings."""
        congested = self.congested_recordings * self.congested_change_rate
        return congested / (congested + self.recordings - self.congested_recordings)


DEFAULT_SETTINGS = CorpusSettings()
