"""Result files that are either complete or absent: checked before the work, written atomically."""

from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
from collections.abc import Iterator
from pathlib import Path

from hybrid.errors import OutputError


def check_writable(directory: str | Path) -> Path:
    """Create ``directory`` (and its parents) and prove a file can be written in it, before
    any work whose results go there; else :class:`OutputError` naming the folder."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        descriptor, probe = tempfile.mkstemp(prefix=".write-check-", dir=directory)
        os.close(descriptor)
        os.unlink(probe)
    except OSError as error:
        raise OutputError(f"cannot write into {directory}: {error}; choose another --out") from error
    return directory


@contextlib.contextmanager
def output_folder(directory: str | Path) -> Iterator[Path]:
    """:func:`check_writable` for the life of a ``with`` block: if the block raises, the folders
    it created (``directory`` and missing parents) are removed again while still empty, so a
    failed start leaves no empty folder behind."""
    directory = Path(directory)
    created = [p for p in (directory, *directory.parents) if not os.path.lexists(p)]
    try:
        yield check_writable(directory)
    except BaseException:
        for folder in created:
            try:
                os.rmdir(folder)
            except OSError:
                break
        raise


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``path`` complete or not at all: a temporary file beside it, flushed and fsynced,
    then renamed over it (a full disk or a kill leaves the old file, or none, never a part).
    The file gets the mode a plain ``open`` would give it (``0o666`` less the umask)."""
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    temporary = str(path.parent / f".{path.name}-{secrets.token_hex(8)}")
    # 0o666 less the umask, as open() gives a new file (mkstemp's 0o600 hid results from others)
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def append_line(path: str | Path, line: str) -> None:
    """Append one line to ``path`` and fsync it (rows of a sweep kept as each finishes)."""
    with open(path, "a") as handle:
        handle.write(line.rstrip("\n") + "\n")
        handle.flush()
        os.fsync(handle.fileno())
