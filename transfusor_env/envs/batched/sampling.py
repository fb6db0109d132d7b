"""The cutters' trajectories of many episodes in one model batch, the rows each episode draws only.

A TransfusorCutIn-v0 reset fills a fresh bank bin with ``per_bin`` trajectories (one
``TrajectorySampler.sample`` call with a seed from the env's generator) and draws one of them;
the rest are thrown away with the bank at the next seeded reset. :class:`LazyTrajectoryBank`
makes the same draws from the same generator but keeps, instead of trajectories, which row of
which sampling call each one is (:class:`LazyRow`); :func:`generate_rows` then samples just those
rows, for many episodes in one batch, with each call's own initial and fresh noise (its stream
gives the whole call's noise, of which the row's part is kept). The diffusion is the same; the
floats of a row can differ in their last bits from the per-episode call's, since the network runs
on other batch shapes (float32 matrix products).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from transfusor_env.generation.sampler import MAX_SPEED, TrajectoryBank, TrajectorySampler, _parse_label
from transfusor_env.generation.schedule import SamplingOptions
from transfusor_env.labels import LABELS

_BATCH_SIZE = 256  # TrajectorySampler.sample's default model batch: one per bank fill below it


@dataclass(frozen=True)
class FillRequest:
    """One bank fill: ``sampler.sample(LABELS[label], n, initial_speed=speeds, seed=seed, **options)``."""

    label: int
    n: int
    speeds: np.ndarray | None
    seed: int
    options: tuple[tuple[str, object], ...]


@dataclass(frozen=True)
class LazyRow:
    """Row ``row`` of a fill's output, not generated yet."""

    request: FillRequest
    row: int


class LazyTrajectoryBank(TrajectoryBank):
    """A TrajectoryBank whose fills draw what TrajectoryBank.fill draws, and hold LazyRows."""

    @classmethod
    def from_bank(cls, bank: TrajectoryBank) -> LazyTrajectoryBank:
        return cls(bank.sampler, bank.rng, bank.per_bin, bank.speed_bin_width, **bank.sample_options)

    def fill(self, label, speed: float | None = None) -> None:
        # TrajectoryBank.fill's draws from the generator, in its order; the sampling is left for later.
        index = _parse_label(label)
        speed_bin = self._bin(speed)
        speeds = None
        if speed_bin >= 0:
            low = speed_bin * self.speed_bin_width
            speeds = np.clip(self.rng.uniform(low, low + self.speed_bin_width, self.per_bin), 0, MAX_SPEED)
        request = FillRequest(
            index,
            self.per_bin,
            speeds,
            int(self.rng.integers(2**62)),
            tuple(sorted(self.sample_options.items())),
        )
        self._stock.setdefault((index, speed_bin), []).extend(
            LazyRow(request, k) for k in range(self.per_bin)
        )


def _exact(sampler: TrajectorySampler, row: LazyRow) -> np.ndarray:
    """The row from the whole fill, as TrajectoryBank.fill samples it."""
    request = row.request
    return sampler.sample(
        LABELS[request.label],
        n=request.n,
        initial_speed=request.speeds,
        seed=request.seed,
        **dict(request.options),
    )[row.row]


def generate_rows(sampler: TrajectorySampler, rows: list[LazyRow]) -> list[np.ndarray]:
    """(15, 2) float32 trajectories of the rows, their fills' rows sampled together in one batch.

    Rows whose fills sample differently (the torch backend, a fill beyond one model batch, a
    non-diffusion checkpoint, fills with different options) are sampled whole, one fill each.
    """
    if not rows:
        return []
    options = {r.request.options for r in rows}
    batchable = (
        sampler.backend == "numpy"
        and sampler.is_diffusion
        and len(options) == 1
        and all(r.request.n <= _BATCH_SIZE for r in rows)
        and all((r.request.speeds is None) != sampler.speed_conditioned for r in rows)
    )
    if not batchable:
        return [_exact(sampler, r) for r in rows]
    chosen = dict(next(iter(options)))
    settings = sampler._with_defaults(SamplingOptions(**chosen))
    runtime, diffusion = sampler._runtime, sampler.diffusion
    streams, noise, speeds = [], [], []
    for r in rows:
        # TrajectorySampler._generate's generators: a seeded one, then the noise stream it seeds.
        rng = np.random.default_rng(r.request.seed)
        stream = runtime.stream(int(rng.integers(2**62)))
        streams.append(stream)
        noise.append(runtime.noise(stream, r.request.n)[r.row])
        if r.request.speeds is not None:
            normalised = (
                r.request.speeds - sampler.normalisation.speed_mean
            ) / sampler.normalisation.speed_std
            speeds.append(normalised.astype(np.float32)[r.row])
    shape = (len(rows), *runtime.noise_shape)

    def fresh_noise() -> np.ndarray:
        # Each fill's stream draws the noise of its whole batch; its row's part is this row's.
        return np.stack([s.standard_normal((r.request.n, *shape[1:]), dtype=np.float32)[r.row]
                         for s, r in zip(streams, rows, strict=True)])  # fmt: skip

    classes = np.array([r.request.label for r in rows], dtype=np.int64)
    plan = diffusion.schedule.sampling_plan(settings.sampler, settings.steps, (), settings.spacing)
    terms = diffusion.guided_terms(
        classes, np.array(speeds, dtype=np.float32) if speeds else None, settings.guidance
    )
    x, denoised_before = np.stack(noise), None
    for i, t in enumerate(plan.timesteps):
        predicted = diffusion.guided_noise(x, terms + diffusion.step_terms(t), settings.guidance)
        x, denoised_before = plan.update(i, x, predicted, denoised_before, fresh_noise)
    positions = sampler._to_positions(x)
    sampler._check_output(positions, {})  # the garbage check of every sample call
    return list(positions)
