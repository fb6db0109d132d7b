"""The default synthetic corpus: synth -> extract (fixed window) -> split by recording, cached.

Later stages (training, evaluation) use its training and test splits; building it takes about
a minute on 2 cores and is done once per cache folder. Processes that want it at the same time
take turns under a file lock; a build happens in a private temporary folder whose complete files
are then renamed into place, so a reader never sees half a file and no build deletes another's
work. A cached split that does not load (e.g. a truncated file) is rebuilt, with a warning.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

from filelock import FileLock

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.extract import extract_lane_changes
from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus
from transfusor_env.files import atomic_write_text

DEFAULT_SEED = 0
# Raised whenever the generator or its settings change what the default corpus holds, so that a
# cache built by an earlier version is rebuilt, not taken for the current corpus (2: congested
# recordings). The build stamps its folder with it.
CORPUS_VERSION = 2
STAMP_FILE = "corpus.json"
TEST_FRACTION = 0.2
SPLIT_SEED = 0
SPLITS = ("all", "train", "test")


def cache_folder() -> Path:
    """``$TRANSFUSOR_CACHE`` or ``~/.cache/transfusor-env``."""
    return Path(os.environ.get("TRANSFUSOR_CACHE", Path.home() / ".cache" / "transfusor-env"))


def split_paths(folder: Path) -> dict[str, Path]:
    return {split: folder / f"{split}.npz" for split in SPLITS}


def _stamp() -> dict:
    return {
        "corpus_version": CORPUS_VERSION,
        "seed": DEFAULT_SEED,
        "test_fraction": TEST_FRACTION,
        "split_seed": SPLIT_SEED,
    }


def _cache_problem(folder: Path, paths: dict[str, Path]) -> str | None:
    """Why the cached splits cannot be used, or None when they are this version's and all load."""
    stamp = folder / STAMP_FILE
    try:
        built = json.loads(stamp.read_text())
    except (OSError, ValueError):
        built = None
    if built != _stamp():
        return f"{stamp} does not say it is corpus version {CORPUS_VERSION}: built by another version"
    for path in paths.values():
        try:
            LaneChangeDataset.load(path)
        except (ValueError, FileNotFoundError) as error:
            return str(error)
    return None


def _usable(folder: Path, paths: dict[str, Path], keep_recordings: bool) -> bool:
    return (
        all(path.is_file() for path in paths.values())
        and _cache_problem(folder, paths) is None
        and (not keep_recordings or (folder / "highd").is_dir())
    )


def _build(folder: Path, keep_recordings: bool) -> None:
    """Build the corpus in a private folder beside ``folder``, then rename its files into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    private = Path(tempfile.mkdtemp(prefix=f".{folder.name}-build-", dir=folder.parent))
    try:
        recordings = private / "highd"
        write_corpus(recordings, DEFAULT_SETTINGS, seed=DEFAULT_SEED)
        dataset = extract_lane_changes(recordings, window="fixed")
        train, test = dataset.split_by_recording(TEST_FRACTION, seed=SPLIT_SEED)
        built = split_paths(private)
        dataset.save(built["all"])
        train.save(built["train"])
        test.save(built["test"])
        if keep_recordings:
            shutil.rmtree(folder / "highd", ignore_errors=True)
            os.replace(recordings, folder / "highd")
        for split, path in split_paths(folder).items():
            os.replace(built[split], path)
        # Last: a build cut short leaves no stamp, so the next call builds again.
        atomic_write_text(folder / STAMP_FILE, json.dumps(_stamp(), indent=2) + "\n")
    finally:
        shutil.rmtree(private, ignore_errors=True)


def build_default_corpus(folder: str | Path | None = None, keep_recordings: bool = False) -> dict[str, Path]:
    """Write the default corpus's lane changes (all, train, test npz) into ``folder`` unless present.

    :param folder: where the npz files go; None uses ``cache_folder() / 'default-corpus'``
    :param keep_recordings: keep the highD-format CSV files (about 0.7 GB) in ``folder/highd``
    """
    folder = Path(folder) if folder is not None else cache_folder() / "default-corpus"
    paths = split_paths(folder)
    if _usable(folder, paths, keep_recordings):
        return paths
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(folder.with_name(f".{folder.name}.lock")):
        # Another process may have built it while this one waited for the lock.
        if _usable(folder, paths, keep_recordings):
            return paths
        if any(path.exists() for path in paths.values()):
            problem = _cache_problem(folder, paths)
            if problem is not None:
                warnings.warn(
                    f"the cached default corpus in {folder} is unusable ({problem}); rebuilding it",
                    stacklevel=2,
                )
        _build(folder, keep_recordings)
    return paths
