"""The road of a synthetic recording: two carriageways of two or three lanes, their markings,
lane centres and highD laneIds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfusor_env.data.highd import UPPER
from transfusor_env.data.synthetic.settings import CorpusSettings


@dataclass(frozen=True)
class Road:
    """The lanes of a recording.

    :param n_lanes: lanes per carriageway
    :param upper: m, y of the upper carriageway's lane markings, top to bottom
    :param lower: m, y of the lower carriageway's lane markings, top to bottom
    """

    n_lanes: int
    upper: np.ndarray
    lower: np.ndarray

    @classmethod
    def draw(cls, settings: CorpusSettings, rng: np.random.Generator) -> Road:
        """A road with the settings' lane count share, lane and median widths and top margin.

        :param settings: the corpus settings
        :param rng: the random generator
        """
        n_lanes = 3 if rng.random() < settings.three_lane_share else 2
        top = rng.uniform(*settings.top_margin)
        upper = np.round(top + _cumulative_widths(settings, n_lanes, rng), 2)
        lower_top = upper[-1] + rng.uniform(*settings.median_width)
        lower = np.round(lower_top + _cumulative_widths(settings, n_lanes, rng), 2)
        return cls(n_lanes, upper, lower)

    def markings(self, carriageway: int) -> np.ndarray:
        """y of a carriageway's markings.

        :param carriageway: UPPER or LOWER
        """
        return self.upper if carriageway == UPPER else self.lower

    def centres(self, carriageway: int) -> np.ndarray:
        """y of a carriageway's lane centres indexed from the driver's left (0 = next to the median).

        :param carriageway: UPPER or LOWER
        """
        markings = self.markings(carriageway)
        centres = (markings[:-1] + markings[1:]) / 2
        # The upper carriageway drives toward -x: its driver's left (the median) is at larger y.
        return centres[::-1] if carriageway == UPPER else centres

    def lane_ids(self, y: np.ndarray, carriageway: np.ndarray) -> np.ndarray:
        """highD laneId from y: 1 above the upper carriageway, its lanes from 2, the median, the lower lanes.

        :param y: m, image y per row
        :param carriageway: UPPER or LOWER per row
        """
        n_upper = len(self.upper) - 1
        upper_id = 1 + np.searchsorted(self.upper, y)
        lower_id = n_upper + 2 + np.searchsorted(self.lower, y)
        return np.where(carriageway == UPPER, upper_id, lower_id)


def _cumulative_widths(settings: CorpusSettings, n_lanes: int, rng: np.random.Generator) -> np.ndarray:
    """m, offsets of a carriageway's markings from its first one."""
    return np.concatenate([[0], np.cumsum(rng.uniform(*settings.lane_width, n_lanes))])
