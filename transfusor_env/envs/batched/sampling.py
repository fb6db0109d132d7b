"""The cutters' trajectories of many episodes in one model batch, the rows each episode draws only.

A TransfusorCutIn-v0 reset fills a fresh bank bin with ``per_bin`` trajectories (one
``TrajectorySampler.sample`` call with a seed from the env's generator) and draws one of them;
the rest are thrown away with the bank at the next seeded reset. :class:`LazyTrajectoryBank`
makes the same draws from the same generator (TrajectoryBank.fill) but keeps, instead of
trajectories, which row of which sampling call each one is (:class:`LazyRow`);
:func:`generate_rows` then samples just those rows, for many episodes in one batch, with each
call's own initial and fresh noise (:meth:`TrajectorySampler.sample_rows`). The diffusion is the
same; the floats of a row can differ in their last bits from the per-episode call's, since the
network runs on other batch shapes (float32 matrix products).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfusor_env.generation.sampler import FillCall, RowRequest, TrajectoryBank, TrajectorySampler


@dataclass(frozen=True)
class LazyRow:
    """Row ``row`` of a bank fill's sample call, not generated yet; ``options`` are the bank's."""

    call: FillCall
    row: int
    options: tuple[tuple[str, object], ...]


class LazyTrajectoryBank(TrajectoryBank):
    """A TrajectoryBank whose fills make TrajectoryBank.fill's draws and hold LazyRows."""

    @classmethod
    def from_bank(cls, bank: TrajectoryBank) -> LazyTrajectoryBank:
        return cls(bank.sampler, bank.rng, bank.per_bin, bank.speed_bin_width, **bank.sample_options)

    def sample_fill(self, call: FillCall) -> list:
        options = tuple(sorted(self.sample_options.items()))
        return [LazyRow(call, k, options) for k in range(call.n)]


def generate_rows(sampler: TrajectorySampler, rows: list[LazyRow]) -> list[np.ndarray]:
    """(15, 2) float32 trajectories of the rows, their fills' rows sampled together
    (:meth:`TrajectorySampler.sample_rows`).

    On the torch backend, whose noise streams are not split by row, each row's fill is sampled whole.
    """
    if not rows:
        return []
    groups: dict[tuple, list[int]] = {}
    for k, r in enumerate(rows):
        groups.setdefault(r.options, []).append(k)
    trajectories: list[np.ndarray | None] = [None] * len(rows)
    for options, members in groups.items():
        # A numpy sampler samples in float32 only: its precision option is that or an error already.
        chosen = {name: value for name, value in options if name != "precision"}
        if sampler.backend == "numpy":
            requests = [_row_request(rows[k]) for k in members]
            sampled = list(sampler.sample_rows(requests, **chosen))
        else:
            sampled = [_whole_fill(sampler, rows[k]) for k in members]
        for k, trajectory in zip(members, sampled, strict=True):
            trajectories[k] = trajectory
    return trajectories


def _row_request(row: LazyRow) -> RowRequest:
    call = row.call
    return RowRequest(call.label, call.n, call.seed, row.row, call.initial_speed)


def _whole_fill(sampler: TrajectorySampler, row: LazyRow) -> np.ndarray:
    """The row from the whole fill, as TrajectoryBank.fill samples it."""
    call = row.call
    options = dict(row.options)
    return sampler.sample(call.label, n=call.n, initial_speed=call.initial_speed, seed=call.seed, **options)[
        row.row
    ]
