"""highD's neighbour columns of a recording's tracks (preceding, following, alongside; dhw, thw, ttc).

Computed per row with pandas merges, with no loop over frames.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from transfusor_env.data.highd.columns import UPPER


def compute_neighbours(
    tracks: pd.DataFrame, *, along: np.ndarray, length: np.ndarray, speed: np.ndarray, carriageway: np.ndarray
) -> dict[str, np.ndarray]:
    """highD's neighbour columns and precedingXVelocity, per row of ``tracks``.

    Preceding/following are the nearest vehicles wholly ahead/behind in a lane (bumper to
    bumper); alongside is the nearest one whose extent overlaps. dhw is the bumper-to-bumper gap.

    :param tracks: the rows, with highD's frame, id and laneId columns
    :param along: m, per row, the vehicle centre's true position along its driving direction
    :param length: m, per row, the vehicle's length
    :param speed: m/s, per row, its true speed along its driving direction
    :param carriageway: per row, highD's drivingDirection (UPPER or LOWER)
    """
    frame, track_id, lane_id = (tracks[column].to_numpy() for column in ("frame", "id", "laneId"))
    rows = pd.DataFrame(
        {
            "row": np.arange(len(frame)),
            "frame": frame,
            "lane": lane_id,
            "id": track_id,
            "front": along + length / 2,
            "rear": along - length / 2,
            "centre": along,
            "speed": speed,
        }
    )
    # Driver's left is laneId + 1 on the upper carriageway (image y grows to its left), - 1 on the lower.
    left_step = np.where(carriageway == UPPER, 1, -1)
    result: dict[str, np.ndarray] = {}
    for side, offset in (("", 0), ("left", left_step), ("right", -left_step)):
        query = rows.assign(lane=rows["lane"] + offset)
        ahead = _nearest(query, rows, "front", "rear", "forward")
        behind = _nearest(query, rows, "rear", "front", "backward")
        result[f"{side}PrecedingId" if side else "precedingId"] = ahead["id"]
        result[f"{side}FollowingId" if side else "followingId"] = behind["id"]
        if side:
            alongside = _nearest(query, rows, "centre", "centre", "nearest")
            overlaps = (
                np.abs(alongside["centre"] - rows["centre"].to_numpy())
                < (rows["front"].to_numpy() - rows["rear"].to_numpy()) / 2 + alongside["half_length"]
            )
            result[f"{side}AlongsideId"] = np.where(overlaps, alongside["id"], 0)
        else:
            gap = np.where(ahead["id"] > 0, ahead["rear"] - rows["front"].to_numpy(), 0.0)
            closing = rows["speed"].to_numpy() - ahead["speed"]
            result["dhw"] = gap
            result["thw"] = np.where(ahead["id"] > 0, gap / np.maximum(rows["speed"].to_numpy(), 0.1), 0.0)
            result["ttc"] = np.where((ahead["id"] > 0) & (closing > 0), gap / np.maximum(closing, 1e-6), 0.0)
            # highD's precedingXVelocity is along x: negative on the upper carriageway.
            x_sign = np.where(carriageway == UPPER, -1.0, 1.0)
            result["precedingXVelocity"] = np.where(ahead["id"] > 0, x_sign * ahead["speed"], 0.0)
    return result


def _nearest(
    query: pd.DataFrame, table: pd.DataFrame, query_key: str, table_key: str, direction: str
) -> dict[str, np.ndarray]:
    """For each query row, the nearest table row of the same (frame, lane) by key, in query order."""
    left = query[["row", "frame", "lane", "id", query_key]].rename(columns={query_key: "key", "id": "self"})
    right = table[["frame", "lane", "id", "front", "rear", "centre", "speed"]].assign(key=table[table_key])
    merged = pd.merge_asof(
        left.sort_values("key", kind="stable"),
        right.sort_values("key", kind="stable"),
        on="key",
        by=["frame", "lane"],
        direction=direction,
    ).sort_values("row")
    # Only the nearest-centre search can find the vehicle itself (its rear never reaches its front).
    found = (merged["id"].notna() & (merged["id"] != merged["self"])).to_numpy()
    return {
        "id": np.where(found, merged["id"].fillna(0).to_numpy(), 0).astype(np.int64),
        "rear": merged["rear"].to_numpy(),
        "centre": merged["centre"].to_numpy(),
        "speed": merged["speed"].fillna(0).to_numpy(),
        "half_length": ((merged["front"] - merged["rear"]) / 2).fillna(0).to_numpy(),
    }
