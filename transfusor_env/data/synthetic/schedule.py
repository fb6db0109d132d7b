"""When each scene of a recording happens: scenes are placed per carriageway so that, in every
lane, vehicles enter and leave the observed section in order with a time headway (vehicles
never overlap)."""

from __future__ import annotations

import numpy as np

from transfusor_env.data.highd import LOWER, UPPER
from transfusor_env.data.synthetic.scenes import SceneMotion
from transfusor_env.data.synthetic.settings import CorpusSettings


def schedule_scenes(
    motion: SceneMotion,
    grid: np.ndarray,
    settings: CorpusSettings,
    rng: np.random.Generator,
    scene_step: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Global time of each scene's CBT so that every lane's vehicles enter and leave in order.

    Returns (scene CBT time per vehicle, in-view mask on the scene grid per vehicle).

    :param motion: every vehicle of the recording on the scene grid
    :param grid: s, the scene grid
    :param settings: the corpus settings (section length, headway, scene gap)
    :param rng: the random generator
    :param scene_step: s, scenes start on multiples of it (a congested recording's wave period);
        None: of a frame
    """
    in_view = (motion.longitudinal >= 0) & (motion.longitudinal <= settings.section_length)
    if in_view[:, [0, -1]].any():
        raise RuntimeError("a vehicle is in view at the edge of the scene grid: raise scene_half_span")
    has_view = in_view.any(axis=1)
    first = np.where(has_view, in_view.argmax(axis=1), 0)
    last = np.where(has_view, len(grid) - 1 - in_view[:, ::-1].argmax(axis=1), 0)
    entry, exit_ = grid[first], grid[last]
    scene, carriageway = motion.scene, motion.carriageway
    lanes = np.array([motion.lane_before, motion.lane_after]).T
    last_entry: dict[tuple[int, int], float] = {}
    last_exit: dict[tuple[int, int], float] = {}
    previous_start = {UPPER: 0.0, LOWER: 0.0}
    scene_time = np.zeros(scene.max() + 1)
    step = scene_step or 1.0 / settings.frame_rate
    for number in range(scene.max() + 1):
        members = np.flatnonzero((scene == number) & has_view)
        side = int(carriageway[members[0]]) if members.size else UPPER
        start = previous_start[side] + rng.exponential(settings.scene_gap_mean)
        # Late enough that each member enters and leaves its lanes a headway after the last vehicle there.
        for vehicle in members:
            for lane in set(lanes[vehicle].tolist()):
                key = (side, lane)
                if key in last_entry:
                    start = max(
                        start,
                        last_entry[key] + settings.headway - entry[vehicle],
                        last_exit[key] + settings.headway - exit_[vehicle],
                    )
        start = np.ceil(start / step) * step
        for vehicle in members:
            for lane in set(lanes[vehicle].tolist()):
                key = (side, lane)
                last_entry[key] = max(last_entry.get(key, -np.inf), start + entry[vehicle])
                last_exit[key] = max(last_exit.get(key, -np.inf), start + exit_[vehicle])
        previous_start[side] = start
        scene_time[number] = start
    return scene_time[scene], in_view
