"""The default synthetic corpus: synth -> extract (fixed window) -> split by recording, cached.

Later stages (training, evaluation) use its training and test splits; building it takes about
a minute on 2 cores and is done once per cache folder.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus

DEFAULT_SEED = 0
TEST_FRACTION = 0.2
SPLIT_SEED = 0
SPLITS = ("all", "train", "test")


def cache_folder() -> Path:
    """``$TRANSFUSOR_CACHE`` or ``~/.cache/transfusor-env``."""
    return Path(os.environ.get("TRANSFUSOR_CACHE", Path.home() / ".cache" / "transfusor-env"))


def split_paths(folder: Path) -> dict[str, Path]:
    return {split: folder / f"{split}.npz" for split in SPLITS}


def build_default_corpus(folder: str | Path | None = None, keep_recordings: bool = False) -> dict[str, Path]:
    """Write the default corpus's lane changes (all, train, test npz) into ``folder`` unless present.

    :param folder: where the npz files go; None uses ``cache_folder() / 'default-corpus'``
    :param keep_recordings: keep the highD-format CSV files (about 0.7 GB) in ``folder/highd``
    """
    folder = Path(folder) if folder is not None else cache_folder() / "default-corpus"
    paths = split_paths(folder)
    if all(path.is_file() for path in paths.values()):
        return paths
    recordings = folder / "highd"
    write_corpus(recordings, DEFAULT_SETTINGS, seed=DEFAULT_SEED)
    dataset = extract_lane_changes(recordings, window="fixed")
    train, test = dataset.split_by_recording(TEST_FRACTION, seed=SPLIT_SEED)
    dataset.save(paths["all"])
    train.save(paths["train"])
    test.save(paths["test"])
    if not keep_recordings:
        shutil.rmtree(recordings)
    return paths


def default_dataset(split: str = "train", folder: str | Path | None = None) -> LaneChangeDataset:
    """A split ('all', 'train' or 'test') of the default corpus, built on first use."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    return LaneChangeDataset.load(build_default_corpus(folder)[split])
