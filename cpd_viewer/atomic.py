"""The one way cpd_viewer writes a file: to a temporary name beside it, fsynced, then renamed.

A reader never sees a half-written file, a crash leaves the old file (or none) and at most a
hidden ``.<name>.*.tmp`` that the next write of the same name does not trip over. The file gets
the permissions a plain ``open(path, "w")`` would give it (``0o666`` minus the umask), not
``mkstemp``'s ``0600``. The umask is read once, at import, because reading it means setting it
(``os.umask`` is process-wide, so a read-and-restore while viser's callback threads create files
would race): a process that changes its umask after importing cpd_viewer keeps the
permissions of the time of import.

Usage::

    with atomic_write(path) as fh:          # binary; "w" for text (UTF-8)
        fh.write(data)
    write_bytes(path, data); write_text(path, text); write_json(path, obj)
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Literal, overload

from cpd_viewer.jsonable import jsonable


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK: int = _read_umask()
"""The process umask at import (see the module docstring)."""

FILE_MODE: int = 0o666 & ~UMASK
"""Mode of every file written through this module."""


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """Make a rename into ``directory`` durable: fsync the directory entry (a no-op where the OS
    refuses it). The writers here call it; so does anything that renames a whole directory."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@overload
def atomic_write(
    path: str | os.PathLike[str], mode: Literal["wb"] = "wb", *, mkdir: bool = ...
) -> contextlib.AbstractContextManager[IO[bytes]]: ...
@overload
def atomic_write(
    path: str | os.PathLike[str], mode: Literal["w"], *, mkdir: bool = ...
) -> contextlib.AbstractContextManager[IO[str]]: ...


def atomic_write(path: str | os.PathLike[str], mode: str = "wb", *, mkdir: bool = True) -> Any:
    """Open a temporary file beside ``path``; on a clean exit fsync it, rename it to ``path``
    and fsync the directory. On any exception the temporary file is removed and ``path`` is
    left exactly as it was.

    Args:
        path: the destination.
        mode: ``"wb"`` (bytes) or ``"w"`` (UTF-8 text, ``\\n`` line ends).
        mkdir: create missing parent directories first.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    return _atomic(Path(path), mode, mkdir)


@contextmanager
def _beside(path: Path, suffix: str, mkdir: bool) -> Iterator[tuple[int, str]]:
    """A temporary file beside ``path`` (its open descriptor and name) for the body to fill and
    fsync; then it gets ``FILE_MODE``, is renamed to ``path`` and the directory is fsynced. On an
    exception it is removed and ``path`` is untouched."""
    parent = path.parent
    if mkdir:
        parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=parent)
    try:
        yield fd, tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(parent)


@contextmanager
def _atomic(path: Path, mode: str, mkdir: bool) -> Iterator[IO[Any]]:
    with _beside(path, ".tmp", mkdir) as (fd, _):
        if mode == "w":
            fh: IO[Any] = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        else:
            fh = os.fdopen(fd, "wb")
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return Path(path)


def write_json(path: str | os.PathLike[str], data: Any, *, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """Write ``data`` as JSON (through :func:`cpd_viewer.jsonable.jsonable`: numpy values become
    plain numbers, NaN and inf become null) to ``path`` atomically, with a final newline."""
    text = json.dumps(jsonable(data), indent=indent, sort_keys=sort_keys, allow_nan=False)
    return write_text(path, text + "\n")


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, suffix: str = "", mkdir: bool = True) -> Iterator[Path]:
    """A temporary path beside ``path`` for writers that insist on a file name (matplotlib,
    sqlite's backup, ``np.save``): it is renamed to ``path`` on a clean exit (fsynced, normal
    permissions), removed on an exception. ``suffix`` keeps writers that look at the extension
    happy (``".png"``)."""
    with _beside(Path(path), suffix or ".tmp", mkdir) as (fd, tmp):
        os.close(fd)  # the writer opens the name itself
        yield Path(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
