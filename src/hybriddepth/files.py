"""Where outputs go: checked before any work starts, and written so that a crash or a second
run never leaves half a file or a mixed folder behind."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from hybriddepth.errors import ConfigError


def out_folder(
    path: str | os.PathLike, flag: str = "--out", empty: bool = False, create: bool = True
) -> Path:
    """Checks that ``path`` can hold outputs, and creates it (or, not ``create``, only its
    parent): a file there, or a file where one of its parents should be, an unwritable place,
    or (``empty``) a folder with something in it stops with ``flag`` named, before the work
    that would fill it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: a file, not a folder; give a folder")
    if empty and path.is_dir() and any(path.iterdir()):
        raise ConfigError(f"{flag} {path}: not empty; give a new folder, so nothing is overwritten")
    _make_writable_folder(path if create or path.exists() else path.parent, f"{flag} {path}")
    return path


def out_file(path: str | os.PathLike, flag: str = "--out", suffix: str | None = None) -> Path:
    """Checks that the file ``path`` can be written (its folder is created): a folder there, a
    file where its folder should be, an unwritable folder or (``suffix``) another file type
    stops with ``flag`` named."""
    path = Path(path)
    example = f" such as {path / ('out' + suffix)}" if suffix else ""
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: a folder, not a file; give a file path{example}")
    if suffix and path.suffix != suffix:
        raise ConfigError(f"{flag} {path}: give a {suffix} file")
    _make_writable_folder(path.parent, f"{flag} {path}")
    return path


def _make_writable_folder(folder: Path, given: str) -> None:
    """Creates ``folder`` and writes and removes a file in it: a file in the way, permissions,
    read-only mounts and full quotas all show here (``os.access`` misses the last two, and
    says yes to root). ``given`` (the option and its value) heads the messages."""
    for parent in (folder, *folder.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{given}: {parent} is a file, so no folder can be made under it")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{given}: {folder} cannot be created ({err.strerror})") from err
    try:
        handle, probe = tempfile.mkstemp(dir=folder, prefix=".write-test-")
    except OSError as err:
        raise ConfigError(f"{given}: cannot write into {folder} ({err.strerror})") from err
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
    """Calls ``write(temporary_folder)``, then puts that folder in ``folder``'s place whole: a
    crash leaves the old folder as it was, and a new one holds nothing of the old (no file of an
    earlier export beside the new ones)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    old = None
    try:
        write(temporary)
        temporary.chmod(0o755)
        if folder.exists():
            old = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.old."))
            os.replace(folder, old / folder.name)
        os.replace(temporary, folder)
    except BaseException:
        if old is not None and not folder.exists():  # the old folder back where it was
            os.replace(old / folder.name, folder)
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
