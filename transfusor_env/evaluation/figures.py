"""The paper's figures as PNG: 3 (speed ratio), 4 (the dataset), 6 and 7 (generated), 8 (diffusion).

Figures are drawn on ``matplotlib.figure.Figure`` objects, not through pyplot, so that no
global backend or figure state is touched. Densities are ``scipy.stats.gaussian_kde``.
Trajectories are drawn from the origin (0, 0) in the vehicle frame (+y to the driver's left).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from scipy.stats import gaussian_kde

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.files import atomic_savefig
from transfusor_env.labels import AGGRESSIVENESS, DIRECTIONS, LABELS, VEHICLE_TYPES, Label, level_colour

LEVEL_COLOURS = {level: level_colour(level) for level in AGGRESSIVENESS}
GROUP_COLOURS = {
    ("car", "left"): "tab:blue",
    ("car", "right"): "tab:orange",
    ("truck", "left"): "tab:green",
    ("truck", "right"): "tab:red",
}
FIGURE8_STEPS: tuple[int, ...] = (100, 75, 50, 25, 10, 0)
DEFAULT_DPI = 100
FIGURE_FILES = {
    "figure3": "figure3_speed_ratio.png",
    "figure4": "figure4_dataset_lane_changes.png",
    "figure6": "figure6_transfusor_generated.png",
    "figure7": "figure7_cvae_generated.png",
    "figure8": "figure8_diffusion_steps.png",
}


def _with_origin(positions: np.ndarray) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[2] != 2:
        raise ValueError(f"positions must have shape (n, 15, 2) in metres, got {positions.shape}")
    return np.concatenate([np.zeros_like(positions[:, :1]), positions], axis=1)


def _save(figure: Figure, path: str | os.PathLike, dpi: int) -> Path:
    return atomic_savefig(figure, path, dpi=dpi)


def _level_legend(axes, title: str = "aggressiveness") -> None:
    handles = [Line2D([], [], color=LEVEL_COLOURS[level], label=level) for level in AGGRESSIVENESS]
    axes.legend(handles=handles, title=title, loc="best", fontsize="small")


def figure3(dataset: LaneChangeDataset, path: str | os.PathLike, dpi: int = DEFAULT_DPI) -> Path:
    """Speed-ratio density (KDE) and box plots per vehicle type and direction.

    :param dataset: labelled lane changes (e.g. the whole default corpus)
    :param path: PNG file to write
    :param dpi: resolution
    """
    if not len(dataset):
        raise ValueError("figure 3 needs a dataset with lane changes")
    figure = Figure(figsize=(11, 4), layout="constrained")
    density, boxes = figure.subplots(1, 2)
    groups = [(t, d) for t in VEHICLE_TYPES for d in DIRECTIONS]
    ratios = {
        g: dataset.speed_ratio[(dataset.vehicle_type == g[0]) & (dataset.direction == g[1])] for g in groups
    }
    present = [g for g in groups if len(ratios[g]) >= 2]
    upper = float(np.quantile(dataset.speed_ratio, 0.995))
    grid = np.linspace(0, upper * 1.1, 400)
    for group in present:
        density.plot(
            grid,
            gaussian_kde(ratios[group])(grid),
            color=GROUP_COLOURS[group],
            label=f"{group[0]} {group[1]} (n={len(ratios[group])})",
        )
    density.set_xlabel("speed ratio mean(|v_lat|) / mean(v_lon)")
    density.set_ylabel("density")
    density.set_title("(a) kernel density")
    density.legend(fontsize="small")
    plot = boxes.boxplot(
        [ratios[g] for g in present],
        tick_labels=[f"{t}\n{d}" for t, d in present],
        patch_artist=True,
        flierprops={"markersize": 2},
    )
    for patch, group in zip(plot["boxes"], present, strict=True):
        patch.set_facecolor(GROUP_COLOURS[group])
        patch.set_alpha(0.5)
    boxes.set_xlabel("vehicle type and direction")
    boxes.set_ylabel("speed ratio")
    boxes.set_title("(b) box plot")
    figure.suptitle(f"Speed ratio of {len(dataset)} lane changes ({dataset.window} window)")
    return _save(figure, path, dpi)


def figure4(dataset: LaneChangeDataset, path: str | os.PathLike, dpi: int = DEFAULT_DPI) -> Path:
    """All lane changes of a dataset, coloured by aggressiveness, cars and trucks side by side.

    :param dataset: labelled lane changes
    :param path: PNG file to write
    :param dpi: resolution
    """
    if not len(dataset):
        raise ValueError("figure 4 needs a dataset with lane changes")
    figure = Figure(figsize=(12, 4.5), layout="constrained")
    panels = figure.subplots(1, 2, sharey=True)
    lines = _with_origin(dataset.positions)
    for axes, vehicle_type, letter in zip(panels, VEHICLE_TYPES, "ab", strict=True):
        mine = dataset.vehicle_type == vehicle_type
        # Normal lane changes first, so that the rarer levels stay visible on top.
        for level in ("normal", "less", "over"):
            chosen = mine & (dataset.aggressiveness == level)
            axes.add_collection(
                LineCollection(lines[chosen], colors=LEVEL_COLOURS[level], linewidths=0.4, alpha=0.35)
            )
        axes.autoscale()
        counts = ", ".join(
            f"{level} {np.sum(mine & (dataset.aggressiveness == level))}" for level in AGGRESSIVENESS
        )
        axes.set_title(f"({letter}) {vehicle_type} lane changes ({counts})")
        axes.set_xlabel("x along the road (m)")
        _level_legend(axes)
    panels[0].set_ylabel("y to the driver's left (m)")
    return _save(figure, path, dpi)


def _class_grid(
    positions_by_label: dict[str, np.ndarray], title: str, path: str | os.PathLike, dpi: int
) -> Path:
    figure = Figure(figsize=(12, 11), layout="constrained")
    grid = figure.subplots(4, 3, sharex=True, sharey=True)
    for label, positions in positions_by_label.items():
        parsed = Label.parse(label)
        row = VEHICLE_TYPES.index(parsed.vehicle_type) * 2 + DIRECTIONS.index(parsed.direction)
        axes = grid[row, AGGRESSIVENESS.index(parsed.aggressiveness)]
        axes.add_collection(
            LineCollection(
                _with_origin(positions), colors=LEVEL_COLOURS[parsed.aggressiveness], linewidths=0.7
            )
        )
        axes.autoscale()
        axes.set_title(label, fontsize="medium")
    for axes in grid[-1]:
        axes.set_xlabel("x along the road (m)")
    for axes in grid[:, 0]:
        axes.set_ylabel("y to the left (m)")
    handles = [Line2D([], [], color=LEVEL_COLOURS[level], label=level) for level in AGGRESSIVENESS]
    figure.legend(handles=handles, title="aggressiveness", loc="outside lower center", ncols=3)
    figure.suptitle(title)
    return _save(figure, path, dpi)


def figure_generated(
    sampler,
    path: str | os.PathLike,
    name: str,
    n: int = 20,
    seed: int = 0,
    dpi: int = DEFAULT_DPI,
) -> Path:
    """Figures 6 and 7: ``n`` generated trajectories for each of the 12 classes.

    :param sampler: a :class:`transfusor_env.generation.sampler.TrajectorySampler`
    :param path: PNG file to write
    :param name: model name for the title
    :param n: trajectories per class
    :param seed: sampling seed (class c uses seed + c)
    :param dpi: resolution
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    positions = {label: sampler.sample(label, n=int(n), seed=seed + i) for i, label in enumerate(LABELS)}
    speeds = (
        "initial speeds drawn from each class's training distribution" if sampler.speed_conditioned else ""
    )
    return _class_grid(
        positions,
        f"{n} trajectories per class generated by {name}" + (f" ({speeds})" if speeds else ""),
        path,
        dpi,
    )


def figure8(
    sampler,
    path: str | os.PathLike,
    label: str = "car-left-normal",
    n: int = 50,
    seed: int = 0,
    steps: Sequence[int] = FIGURE8_STEPS,
    dpi: int = DEFAULT_DPI,
) -> Path:
    """Figure 8: KDE density contours of ``n`` trajectories at diffusion steps 100 .. 0 of one class.

    :param sampler: a diffusion :class:`transfusor_env.generation.sampler.TrajectorySampler`
    :param path: PNG file to write
    :param label: the class
    :param n: trajectories
    :param seed: sampling seed
    :param steps: diffusion steps k to show (K = the noise, 0 = the result)
    :param dpi: resolution
    """
    label = str(Label.parse(label))
    if int(n) < 2:
        raise ValueError(f"a density needs n >= 2 trajectories, got {n}")
    recorded = sampler.sample_with_intermediates(label, n=int(n), seed=seed, record_steps=tuple(steps))
    points = {k: recorded[k].reshape(-1, 2) for k in steps}
    stacked = np.concatenate(list(points.values()))
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    margin = 0.05 * (high - low) + 1e-6
    xs = np.linspace(low[0] - margin[0], high[0] + margin[0], 160)
    ys = np.linspace(low[1] - margin[1], high[1] + margin[1], 120)
    mesh_x, mesh_y = np.meshgrid(xs, ys)
    columns = 3
    rows = -(-len(steps) // columns)
    figure = Figure(figsize=(13, 3.2 * rows), layout="constrained")
    panels = np.atleast_1d(figure.subplots(rows, columns, sharex=True, sharey=True)).ravel()
    image = None
    for axes, k in zip(panels, steps, strict=False):
        density = gaussian_kde(points[k].T)(np.vstack([mesh_x.ravel(), mesh_y.ravel()])).reshape(mesh_x.shape)
        # Each step on its own scale (relative to its peak): the spread, not the height, is the point.
        image = axes.contourf(
            mesh_x, mesh_y, density / density.max(), levels=np.linspace(0, 1, 11), cmap="Blues"
        )
        axes.set_title(f"diffusion step t = {k}")
        axes.set_xlabel("x along the road (m)")
        axes.set_ylabel("y to the left (m)")
    for axes in panels[len(steps) :]:
        axes.set_visible(False)
    figure.colorbar(image, ax=panels.tolist(), label="density relative to its peak")
    figure.suptitle(f"Diffusion process of {n} {label} trajectories (ancestral DDPM sampler)")
    return _save(figure, path, dpi)


def write_figures(
    out: str | os.PathLike,
    dataset: LaneChangeDataset,
    transfusor: str | None = "transfusor",
    cvae: str | None = "cvae",
    label: str = "car-left-normal",
    seed: int = 0,
    dpi: int = DEFAULT_DPI,
) -> dict[str, Path]:
    """Write figures 3, 4 (dataset), 6 and 8 (Transfusor) and 7 (CVAE) into ``out``.

    :param out: output folder
    :param dataset: the lane changes of figures 3 and 4
    :param transfusor: diffusion checkpoint folder or shipped name; None skips figures 6 and 8
    :param cvae: CVAE checkpoint folder or shipped name; None skips figure 7
    :param label: class of figure 8
    :param seed: sampling seed
    :param dpi: resolution
    """
    from transfusor_env.generation.sampler import TrajectorySampler

    label = str(Label.parse(label))
    out = Path(out)
    # Load the checkpoints first: a bad one fails before any figure is drawn.
    diffusion_sampler = None if transfusor is None else TrajectorySampler.from_checkpoint(transfusor)
    cvae_sampler = TrajectorySampler.from_checkpoint(cvae) if cvae is not None else None
    if diffusion_sampler is not None and diffusion_sampler.kind == "cvae":
        raise ValueError(f"{transfusor} is a CVAE checkpoint; figures 6 and 8 need a diffusion one")
    written = {
        "figure3": figure3(dataset, out / FIGURE_FILES["figure3"], dpi),
        "figure4": figure4(dataset, out / FIGURE_FILES["figure4"], dpi),
    }
    if diffusion_sampler is not None:
        name = Path(str(transfusor)).name
        written["figure6"] = figure_generated(
            diffusion_sampler, out / FIGURE_FILES["figure6"], name, seed=seed, dpi=dpi
        )
        written["figure8"] = figure8(
            diffusion_sampler, out / FIGURE_FILES["figure8"], label, seed=seed, dpi=dpi
        )
    if cvae_sampler is not None:
        name = Path(str(cvae)).name
        written["figure7"] = figure_generated(
            cvae_sampler, out / FIGURE_FILES["figure7"], name, seed=seed, dpi=dpi
        )
    return written
