"""Generate a synthetic highD corpus: which lane changes each recording holds, each recording's
road and scenes, and the files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from transfusor_env.data.highd import HIGHD_FILE, write_recording
from transfusor_env.data.synthetic.motion import SpeedWave
from transfusor_env.data.synthetic.road import Road
from transfusor_env.data.synthetic.scenes import SceneBuilder, SceneMotion, simulate_followers
from transfusor_env.data.synthetic.settings import DEFAULT_SETTINGS, CorpusSettings
from transfusor_env.data.synthetic.tracks import recording_tables
from transfusor_env.limits import MAX_SEED

HIGHD_RECORDINGS = 60  # recordings in highD; the profiles' counts are those of all of them


def scene_grid(settings: CorpusSettings, congested: bool = False) -> np.ndarray:
    """s, the scene-local time grid: every frame within the scene half span of the CBT.

    :param settings: the corpus settings
    :param congested: whether the recording is congested (its slow vehicles need a longer span)
    """
    fps = settings.frame_rate
    span = settings.congested_scene_half_span if congested else settings.scene_half_span
    return np.arange(-span * fps, span * fps + 1) * (1.0 / fps)


def generate_recording(
    recording_id: int,
    scenes: list[tuple[str, str]],
    settings: CorpusSettings,
    rng: np.random.Generator,
    partial: np.ndarray | None = None,
    congested: bool = False,
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(tracks, tracksMeta, recordingMeta) of one recording holding the given lane changes.

    :param recording_id: the recording's id
    :param scenes: (vehicle_type, direction) of each lane change
    :param settings: corpus settings
    :param rng: the random generator
    :param partial: per scene, True where its CBT lies too close to the view's edge for a 6 s window
    :param congested: whether the recording is in congested, stop-and-go traffic
    """
    grid = scene_grid(settings, congested)
    road = Road.draw(settings, rng)
    if partial is None:
        partial = np.zeros(len(scenes), dtype=bool)
    wave = SpeedWave.draw(settings, rng) if congested else None
    builder = SceneBuilder(road, grid, settings, rng, wave)
    for number, scene in enumerate(rng.permutation(len(scenes))):
        vehicle_type, direction = scenes[scene]
        builder.add_scene(number, vehicle_type, direction, bool(partial[scene]))
    motion = SceneMotion.stack(builder.vehicles)
    if builder.followers:
        simulate_followers(builder.followers, motion, grid, settings)
    scene_step = None if wave is None else wave.period
    return recording_tables(recording_id, motion, road, grid, settings, rng, scene_step)


def corpus_lane_changes(
    settings: CorpusSettings, rng: np.random.Generator
) -> tuple[list[list[tuple[str, str, bool]]], np.ndarray]:
    """Per recording, the (vehicle_type, direction, partial) lane changes it holds, and which
    recordings are congested (a congested one holds ``congested_change_rate`` times as many).

    :param settings: the corpus settings (recordings, profiles' counts, partial share, congestion)
    :param rng: the random generator
    """
    scale = settings.recordings / HIGHD_RECORDINGS
    changes = []
    for (vehicle_type, direction), profile in settings.profiles.items():
        count = max(1, round(profile.count * scale))
        partial = round(count * settings.partial_share)
        changes += [(vehicle_type, direction, False)] * count + [(vehicle_type, direction, True)] * partial
    order = rng.permutation(len(changes))
    congested = np.zeros(settings.recordings, dtype=bool)
    congested[rng.choice(settings.recordings, settings.congested_recordings, replace=False)] = True
    weight = np.where(congested, settings.congested_change_rate, 1.0)
    bounds = np.round(np.cumsum(weight)[:-1] / weight.sum() * len(changes)).astype(int)
    return [[changes[i] for i in part] for part in np.split(order, bounds)], congested


def _clear_folder(out: Path, overwrite: bool) -> None:
    """Make ``out`` a folder without highD files (removing them when ``overwrite``)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file; synth writes recordings into a folder")
    existing = sorted(p for p in out.glob("*.csv") if HIGHD_FILE.match(p.name)) if out.is_dir() else []
    if existing and not overwrite:
        raise ValueError(
            f"{out} already holds {len(existing)} highD file(s) such as {existing[0].name}; "
            "choose an empty folder or pass --overwrite to replace them"
        )
    for path in existing:
        path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def write_corpus(
    out: str | Path, settings: CorpusSettings = DEFAULT_SETTINGS, seed: int = 0, overwrite: bool = False
) -> list[Path]:
    """Write ``settings.recordings`` highD-format recordings into ``out``; returns the recording prefixes.

    :param out: folder for the NN_*.csv files
    :param settings: what to generate
    :param seed: random seed
    :param overwrite: replace the highD files ``out`` already holds (else they are an error, since
        old recordings would mix into the new corpus); other files are left alone
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed (--seed) must be an integer in 0..{MAX_SEED}, got {seed!r}")
    out = Path(out)
    _clear_folder(out, overwrite)
    # One stream plans the corpus, one more per recording: a recording does not depend on the others.
    root = np.random.SeedSequence(seed)
    plan, congested = corpus_lane_changes(settings, np.random.default_rng(root.spawn(1)[0]))
    prefixes = []
    for recording_id, (changes, is_congested, sequence) in enumerate(
        zip(plan, congested, root.spawn(settings.recordings), strict=True), 1
    ):
        scenes = [(vehicle_type, direction) for vehicle_type, direction, _ in changes]
        partial = np.array([is_partial for *_, is_partial in changes], dtype=bool)
        rng = np.random.default_rng(sequence)
        tables = generate_recording(recording_id, scenes, settings, rng, partial, bool(is_congested))
        prefixes.append(write_recording(out / f"{recording_id:02d}", *tables))
    return prefixes
