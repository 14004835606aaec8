"""Where outputs go: checked before any work starts, and written so that a crash or a second
run never leaves half a file or a mixed folder behind."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from hybriddepth.errors import ConfigError


def out_folder(path: str | os.PathLike, flag: str = "--out", empty: bool = False) -> Path:
    """Checks, before the work that would fill it, that the folder ``path`` can hold outputs: a
    file there or where one of its parents should be, a place that cannot be written, or
    (``empty``) a folder with something in it stops with ``flag`` named. Nothing is created:
    the writers make their folders as they write, so a refused command leaves none behind."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: a file, not a folder; give a folder")
    if empty and path.is_dir() and any(path.iterdir()):
        raise ConfigError(f"{flag} {path}: not empty; give a new folder, so nothing is overwritten")
    _check_writable(path, f"{flag} {path}")
    return path


def out_file(path: str | os.PathLike, flag: str = "--out", suffix: str | None = None) -> Path:
    """Checks that the file ``path`` can be written: a folder there, a file where its folder
    should be, an unwritable place or (``suffix``) another file type stops with ``flag`` named.
    Nothing is created."""
    path = Path(path)
    example = f" such as {path / ('out' + suffix)}" if suffix else ""
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: a folder, not a file; give a file path{example}")
    if suffix and path.suffix != suffix:
        raise ConfigError(f"{flag} {path}: give a {suffix} file")
    _check_writable(path.parent, f"{flag} {path}")
    return path


def _check_writable(folder: Path, given: str) -> None:
    """Writes and removes a file in ``folder``, or in the nearest folder above it that exists
    (where the missing ones would be made): a file in the way, permissions, read-only mounts and
    full quotas all show here (``os.access`` misses the last two, and says yes to root).
    ``given`` (the option and its value) heads the messages."""
    base = next(p for p in (folder.absolute(), *folder.absolute().parents) if p.exists())
    if not base.is_dir():
        raise ConfigError(f"{given}: {base} is a file, so no folder can be made under it")
    try:
        handle, probe = tempfile.mkstemp(dir=base, prefix=".write-test-")
    except OSError as err:
        where = "into" if base == folder.absolute() else "under"
        raise ConfigError(f"{given}: cannot write {where} {base} ({err.strerror})") from err
    os.close(handle)
    os.unlink(probe)


def atomic_write(path: Path, write: Callable[[str], object]) -> None:
    """Calls ``write(temporary_path)`` then renames it onto ``path``: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    try:
        write(temporary)
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_folder(folder: Path, write: Callable[[Path], object]) -> None:
    """Calls ``write(temporary_folder)``, then puts that folder in ``folder``'s place whole, so
    the new one holds nothing of the old (no file of an earlier export beside the new ones). If
    writing fails, the old folder stays as it was; between the two renames of the swap it is
    moved aside to ``.<name>.old-*`` beside it, and put back if the second rename fails (a crash
    of the whole machine at that instant leaves it there)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.new-"))
    try:
        write(temporary)
        temporary.chmod(0o755)
        old = None
        if folder.exists():
            old = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.old-"))
            old = old / folder.name
            os.replace(folder, old)
        try:
            os.replace(temporary, folder)
        except BaseException:
            if old is not None:
                os.replace(old, folder)  # if even this fails, the old folder is at ``old``
                old.parent.rmdir()
            raise
    finally:
        shutil.rmtree(temporary, ignore_errors=True)  # gone already once it took the place
    if old is not None:
        shutil.rmtree(old.parent, ignore_errors=True)
