"""highD-format recordings from a calibrated stochastic lane-change model.

Real highD is licensed and cannot be shipped; this generator writes recordings in its exact
format (three CSV files, every column, highD's units and conventions) whose lane changes,
once extracted with the fixed window, reproduce the paper's Table 1 (count, mean and std of the
speed ratio, shares of less/normal/over per direction and vehicle type).

The model, per lane change ("scene"):

- the lane changer drives at a speed drawn per (vehicle type, direction) from a log-normal
  free-flow distribution, or with a small probability from a slow dense-traffic one, with a
  small constant acceleration (:mod:`.vehicles`);
- its lateral motion is a logistic curve from the origin lane's centre (plus an offset) to the
  target lane's centre (plus an offset): smooth, with a 10-90 % duration drawn log-normally,
  which gives the heavy tail of slow lane changes real drivers show; a slow lane-keeping
  sway is added (:mod:`.motion`);
- a leader and a follower in the target lane, which follows with the Intelligent Driver Model
  and reacts to the cut-in (:mod:`.scenes`);
- measurement noise of a few cm on positions and of a few cm/s on velocities (:mod:`.tracks`).

Scenes are scheduled per carriageway so that, in every lane, vehicles enter and leave the
420 m section in order with a time headway: vehicles never overlap (:mod:`.schedule`).

Every parameter lives in :class:`LaneChangeProfile` (per direction and vehicle type, fitted
by ``scripts/fit_synthetic_profiles.py``), :class:`CorpusSettings` (:mod:`.settings`) or, for
the facts of vehicles and of highD's recordings, a named constant of the module that uses it.
:mod:`.generate` ties them together: :func:`write_corpus` writes a corpus.
"""

from transfusor_env.data.synthetic.generate import corpus_lane_changes, generate_recording, write_corpus
from transfusor_env.data.synthetic.motion import changer_lateral, fixed_window_speed_ratio
from transfusor_env.data.synthetic.settings import (
    DEFAULT_SETTINGS,
    PROFILES,
    CorpusSettings,
    LaneChangeProfile,
)
from transfusor_env.data.synthetic.vehicles import ChangerDraws, sample_changers, sample_dimensions

__all__ = [
    "DEFAULT_SETTINGS",
    "PROFILES",
    "ChangerDraws",
    "CorpusSettings",
    "LaneChangeProfile",
    "changer_lateral",
    "corpus_lane_changes",
    "fixed_window_speed_ratio",
    "generate_recording",
    "sample_changers",
    "sample_dimensions",
    "write_corpus",
]
