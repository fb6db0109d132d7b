"""Atomic file writes: every file the project writes goes to a temporary name and is renamed into place.

A write cut short (disk full, a signal, an exception in the writer) leaves the previous file as it
was and no temporary file behind. The temporary file lies in the destination's folder, so the
final ``os.replace`` is a rename within one file system, which POSIX and Windows make atomic.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path


def _fsync_file(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _fsync_folder(folder: Path) -> None:
    # A rename is durable once its folder is synced; not every platform can open a folder.
    with contextlib.suppress(OSError):
        _fsync_file(folder)


def temporary_path(path: str | os.PathLike) -> Path:
    """A new, empty file next to ``path``, keeping its suffix (savefig reads the format there).

    Created with the permissions of an ordinary new file (0666 less the umask), unlike
    ``tempfile.mkstemp``'s 0600, since it becomes the file the user asked for. An error names
    ``path``, the file the user asked for, not the temporary name they never gave.
    """
    path = Path(path)
    while True:
        temporary = path.with_name(f".{path.stem}-{secrets.token_hex(6)}.tmp{path.suffix}")
        try:
            os.close(os.open(temporary, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        except FileExistsError:
            continue
        except OSError as error:
            raise _naming(error, path) from None
        return temporary


def _naming(error: OSError, path: Path) -> OSError:
    """The same error (its type and errno kept, so callers catch it as before) naming ``path``."""
    if error.errno is None:
        return type(error)(f"{path}: {error}")
    return type(error)(error.errno, error.strerror or str(error), str(path))


def _about_destination(error: OSError, temporary: Path, path: Path) -> OSError:
    """An error met while writing ``temporary``, naming ``path`` instead: a failed write() (a full
    disk, a file size limit) names no file at all, and the temporary name is not one the user gave."""
    if error.filename in (None, str(temporary), os.fspath(temporary)):
        return _naming(error, path)
    return error


def _keep_mode(temporary: Path, mode: int) -> None:
    """Give the written temporary file back the mode it was created with (0666 less the umask).

    Some writers replace the file at the path they are given instead of writing into it
    (safetensors writes its own 0600 temporary and renames it there), which would make every
    weights file private whatever the user's umask.
    """
    if os.stat(temporary).st_mode & 0o7777 != mode:
        os.chmod(temporary, mode)


@contextlib.contextmanager
def staged(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is synced and renamed onto ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched. The file keeps
    the permissions of an ordinary new file (0666 less the umask), whatever the writer did.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder; give a file name", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_path(path)
    mode = os.stat(temporary).st_mode & 0o7777
    try:
        yield temporary
        _keep_mode(temporary, mode)
        _fsync_file(temporary)
        os.replace(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        named = _about_destination(error, temporary, path)
        if named is error:
            raise
        raise named from error
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def atomic_write(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Call ``write(temporary_path)`` and rename the result onto ``path``; returns ``path``.

    :param path: destination file (its folder is created)
    :param write: writes the whole file at the path it is given
    """
    path = Path(path)
    with staged(path) as temporary:
        write(temporary)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda temporary: temporary.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda temporary: temporary.write_text(text, encoding="utf-8"))


def replace_together(files: dict[str | os.PathLike, Callable[[Path], object]]) -> None:
    """Write several files that belong together (weights + config), all or none replaced.

    Every file is first written to its temporary name; only when all have been written are they
    renamed into place, in the order given, so put the file a reader checks last (the config)
    last. A failure while writing leaves every old file as it was; the renames themselves do not
    allocate, so they do not fail for a full disk.

    A kill between two renames leaves a journal beside the last file, with which the next
    :func:`read_json` of the group's folder (or :func:`complete_replacements`) finishes the renames.

    :param files: destination path -> writer called with a temporary path, all in one folder
    """
    if len({Path(path).parent for path in files}) > 1:
        raise ValueError(f"files replaced together must share a folder, got {sorted(map(str, files))}")
    staged_files: list[tuple[Path, Path]] = []
    try:
        for path, write in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            temporary = temporary_path(path)
            mode = os.stat(temporary).st_mode & 0o7777
            staged_files.append((temporary, path))
            try:
                write(temporary)
                _keep_mode(temporary, mode)  # as in staged: the user's umask, not the writer's 0600
                _fsync_file(temporary)
            except OSError as error:
                named = _about_destination(error, temporary, path)
                if named is error:
                    raise
                raise named from error
    except BaseException:
        for temporary, _ in staged_files:
            temporary.unlink(missing_ok=True)
        raise
    # The renames are one after the other: a kill between two would pair new weights with an old
    # config. The journal, written once every file is complete, lets the next reader finish them.
    last = staged_files[-1][1]
    journal = last.with_name(f".{last.name}{JOURNAL_SUFFIX}")
    pairs = [[t.name, d.name] for t, d in staged_files]
    atomic_write_text(journal, json.dumps(pairs))
    _finish(journal, pairs)


JOURNAL_SUFFIX = ".replacing.json"


def _finish(journal: Path, pairs: list[list[str]]) -> None:
    folder = journal.parent
    for temporary, destination in pairs:
        if (folder / temporary).exists():
            os.replace(folder / temporary, folder / destination)
    for parent in {(folder / destination).parent for _, destination in pairs}:
        _fsync_folder(parent)
    journal.unlink()
    _fsync_folder(folder)


def complete_replacements(folder: str | os.PathLike) -> None:
    """Finish the file groups whose renames a kill cut short in ``folder`` (see :func:`replace_together`).

    Every file of such a group was complete before its journal was written, so finishing the
    renames gives the new group whole; readers of grouped files call this first. Nothing is
    written when no journal is there.

    :param folder: the folder of a group's last file (a checkpoint's, a policy's, a resume state's)
    """
    folder = Path(folder)
    if not folder.is_dir():
        return
    for journal in sorted(folder.glob(f".*{JOURNAL_SUFFIX}")):
        try:
            pairs = json.loads(journal.read_text(encoding="utf-8"))
            # Plain names in this folder, the temporaries named as temporary_path names them: a
            # tampered journal cannot move files elsewhere.
            valid = isinstance(pairs, list) and all(
                isinstance(pair, list) and len(pair) == 2 and all(
                    isinstance(n, str) and n == Path(n).name and n not in ("", ".", "..") for n in pair
                ) and pair[0].startswith(".") and ".tmp" in pair[0]
                for pair in pairs
            )  # fmt: skip
        except (OSError, ValueError):
            valid = False
        if not valid:
            raise ValueError(f"{journal} is not a replacement journal: remove it (the files beside it stand)")
        _finish(journal, pairs)


def read_json(path: str | os.PathLike) -> object:
    """The JSON document in a file, or ValueError naming the file (a truncated or foreign file).

    :param path: the JSON file; a missing one is FileNotFoundError as usual
    """
    path = Path(path)
    complete_replacements(path.parent)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from None


def atomic_savefig(figure, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """``figure.savefig`` to ``path`` atomically, in the format of its suffix (PNG without one).

    :param figure: a matplotlib Figure
    :param path: destination image file
    :param savefig_kwargs: passed to ``savefig`` (dpi, ...)
    """
    path = Path(path)
    image_format = path.suffix[1:].lower() or "png"
    with staged(path) as temporary, temporary.open("wb") as handle:
        figure.savefig(handle, format=image_format, **savefig_kwargs)
    return path


class AlreadyTrained(ValueError):
    """A resumed run is already at (or past) the length asked for: nothing is trained or written.

    Re-running a finished command is not a failure: the command lines report it and exit 0.
    """


class FolderBusyError(RuntimeError):
    """Another process holds the run folder's lock."""


@contextlib.contextmanager
def run_folder_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on a run folder while a training or a stress test writes it.

    The lock file lies beside the folder (``.NAME.lock``), so moving the folder aside or replacing
    it does not drop the lock. A second writer fails at once with :class:`FolderBusyError` instead
    of waiting, since two runs writing one folder would interleave their files.

    :param folder: the run folder (created if missing)
    """
    from filelock import FileLock, Timeout

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(folder.with_name(f".{folder.name}.lock"))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise FolderBusyError(
            f"{folder} is being written by another process (lock {lock.lock_file}); "
            "wait for it to finish or choose another folder"
        ) from None
    try:
        yield folder
    finally:
        lock.release()


def move_aside(folder: str | os.PathLike) -> Path | None:
    """Rename an existing ``folder`` to a new ``NAME.replaced-N`` beside it, in one atomic rename.

    The run it held stays whole and readable there until the user removes it; returns the new
    path, or None when ``folder`` does not exist.
    """
    folder = Path(folder)
    if not folder.exists():
        return None
    for number in range(1, 10_000):
        target = folder.with_name(f"{folder.name}.replaced-{number}")
        if not target.exists():
            os.rename(folder, target)
            _fsync_folder(folder.parent)
            return target
    raise FileExistsError(errno.EEXIST, "too many replaced runs beside it; remove some", str(folder))
