"""A run folder is owned: one ``hybrid-train`` writes it at a time, only what hybrid provably
wrote there is ever removed, and a refused start leaves it as it was.

:class:`RunFolder` holds an exclusive ``fcntl.flock`` on ``RUN/.hybrid-train.lock`` for the life
of a training run, so a second writer refuses at once (the lock dies with its process: a
killed run never leaves a stale lock, only, at worst, its empty file). On entry it checks the
folder against the mode:

- ``"new"``: the folder must be empty (or absent);
- ``"resume"``: it must hold a checkpoint hybrid wrote;
- ``"overwrite"``: everything in it must be provably hybrid's (:func:`overwrite_plan`), else it
  refuses with the list of what it would not touch; what is removed is removed only at
  :meth:`RunFolder.start`, after every other check of the run has passed.

The proof: a checkpoint (and what a killed save left) by its own manifest, every file listed
with its sha256 (:func:`hybrid.checkpoint.unproven_folder`); the result files and the
TensorBoard event files by the ownership record ``RUN/.hybrid-owned.json``
(:class:`Ownership`), which holds the sha256 of each as hybrid wrote it. Nothing is followed
through a symlink anywhere in the folder. A start that fails before :meth:`RunFolder.start`
(a refused resume, a bad env) removes the lock file and every folder it created: the disk is
as it was.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import stat
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Literal

from hybrid.checkpoint import CHECKPOINTS, list_checkpoints, remove_checkpoint, unproven_folder
from hybrid.errors import ConfigError, RunFolderError
from hybrid.json_limits import parse_object
from hybrid.outputs import write_atomic

LOCK = ".hybrid-train.lock"
OWNERSHIP = ".hybrid-owned.json"
RESULT_FILES = ("config.json", "result.txt", "evaluation.json")
"""What a run writes beside its checkpoints (the settings at its start, its final table)."""
TENSORBOARD = "tensorboard"
_HASH_CHUNK = 1 << 20

Mode = Literal["new", "resume", "overwrite"]


def _prefix_sha256(path: Path, size: int) -> str | None:
    """The sha256 of the first ``size`` bytes of the regular file ``path`` (never followed
    through a symlink), ``None`` if it is not a regular file or is shorter."""
    try:
        descriptor = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    with os.fdopen(descriptor, "rb") as handle:
        if not stat.S_ISREG(os.fstat(handle.fileno()).st_mode):
            return None
        digest, left = hashlib.sha256(), size
        while left > 0:
            chunk = handle.read(min(left, _HASH_CHUNK))
            if not chunk:
                return None
            digest.update(chunk)
            left -= len(chunk)
    return digest.hexdigest()


class Ownership:
    """The record of the files hybrid wrote in a run folder besides its checkpoints:
    ``{"format": 1, "files": {relative path: {"sha256": [hex, ...], "size": bytes, "append": bool}}}``.

    A whole file (``append`` false: written atomically) is hybrid's when its sha256 is one of
    those listed (the old and the new one while a write is in flight, so a kill between the two
    writes leaves it provable). An appended file (a TensorBoard event file) is hybrid's when its
    first ``size`` bytes have the listed sha256: what was appended after the last record is part
    of the same file. The record is untrusted input too: a record that does not parse proves
    nothing.
    """

    def __init__(self, run: str | Path) -> None:
        self.run = Path(run)
        self.path = self.run / OWNERSHIP

    def entries(self) -> dict[str, dict[str, object]] | None:
        """The recorded files (``{}`` without a record), ``None`` for a record that is not one."""
        if not os.path.lexists(self.path):
            return {}
        try:
            if not stat.S_ISREG(os.lstat(self.path).st_mode) or os.lstat(self.path).st_size > 1 << 20:
                return None
            document = parse_object(self.path.read_bytes(), str(self.path))
        except (OSError, ConfigError):
            return None
        files = document.get("files")
        if document.get("format") != 1 or not isinstance(files, dict):
            return None
        return {str(name): entry for name, entry in files.items() if isinstance(entry, dict)}

    def proves(self, entries: dict[str, dict[str, object]], relative: str) -> bool:
        """Whether ``RUN/relative`` is a file hybrid wrote, by its entry in ``entries`` (what
        :meth:`entries` read; see the class docstring)."""
        entry = entries.get(relative)
        size = entry.get("size") if entry else None
        hashes = entry.get("sha256") if entry else None
        if not (entry and isinstance(size, int) and isinstance(hashes, list)):
            return False
        path = self.run / relative
        try:
            actual = os.lstat(path).st_size
        except OSError:
            return False
        if not entry.get("append"):
            return _prefix_sha256(path, actual) in hashes
        return actual >= size and _prefix_sha256(path, size) in hashes

    def write(self, relative: str, data: str | bytes) -> None:
        """Write ``RUN/relative`` atomically and record it (the new sha256 recorded before the
        write, the old one dropped after)."""
        payload = data.encode() if isinstance(data, str) else data
        digest = hashlib.sha256(payload).hexdigest()
        entries = self.entries() or {}
        kept = list(entries[relative]["sha256"])[:1] if self.proves(entries, relative) else []  # type: ignore[call-overload]
        entry = {"sha256": [*kept, digest], "size": len(payload), "append": False}
        self._save({**entries, relative: entry})
        write_atomic(self.run / relative, payload)
        self._save({**entries, relative: {**entry, "sha256": [digest]}})

    def record_appended(self, relatives: Iterable[str]) -> None:
        """Record each ``RUN/relative`` of ``relatives``, files hybrid created and appends to,
        as they are now (one read and one write of the record for all of them)."""
        entries = self.entries() or {}
        for relative in relatives:
            path = self.run / relative
            try:
                size = os.lstat(path).st_size
            except OSError:
                continue
            digest = _prefix_sha256(path, size)
            if digest is not None:
                entries[relative] = {"sha256": [digest], "size": size, "append": True}
        self._save(entries)

    def forget(self, relatives: list[str]) -> None:
        """Drop the entries of files removed."""
        entries = {k: v for k, v in (self.entries() or {}).items() if k not in relatives}
        self._save(entries)

    def _save(self, entries: dict[str, dict[str, object]]) -> None:
        write_atomic(self.path, json.dumps({"format": 1, "files": entries}, indent=1))


def overwrite_plan(run: Path) -> tuple[list[Path], list[str]]:
    """What ``--overwrite`` removes from ``run`` (checkpoint folders and files, each proven
    hybrid's) and what blocks it (``"path: why"``, each a thing hybrid cannot prove it wrote).
    Reads only; follows no symlink."""
    ownership = Ownership(run)
    remove: list[Path] = []
    blocked: list[str] = []
    read = ownership.entries()
    if read is None:
        blocked.append(f"{OWNERSHIP}: not an ownership record hybrid wrote")
    entries = read or {}
    for entry in sorted(os.scandir(run), key=lambda e: e.name):
        path = Path(entry.path)
        if entry.name in (LOCK, OWNERSHIP):
            continue
        if entry.is_symlink():
            blocked.append(f"{entry.name}: a symlink (never followed)")
        elif entry.name == CHECKPOINTS and entry.is_dir(follow_symlinks=False):
            for inner in sorted(os.scandir(path), key=lambda e: e.name):
                why = unproven_folder(Path(inner.path))
                if why is None:
                    remove.append(Path(inner.path))
                else:
                    blocked.append(f"{CHECKPOINTS}/{inner.name}: {why}")
        elif entry.name == TENSORBOARD and entry.is_dir(follow_symlinks=False):
            for inner in sorted(os.scandir(path), key=lambda e: e.name):
                relative = f"{TENSORBOARD}/{inner.name}"
                if ownership.proves(entries, relative):
                    remove.append(Path(inner.path))
                else:
                    blocked.append(
                        f"{relative}: not an event file hybrid wrote (its record does not prove it)"
                    )
        elif entry.name in RESULT_FILES and ownership.proves(entries, entry.name):
            remove.append(path)
        else:
            blocked.append(f"{entry.name}: not written by this run's hybrid-train (no proof it is hybrid's)")
    return remove, blocked


class RunFolder:
    """Exclusive ownership of a run folder (a context manager); see the module docstring.

    Raises :class:`~hybrid.errors.RunFolderError` when another process holds the folder, when
    a new run's folder is not empty, when a folder to resume holds no checkpoint, or when
    ``--overwrite`` finds anything it cannot prove hybrid's. :meth:`start` marks the run as
    begun (and does the overwrite's removal): a run that never started leaves no trace.
    """

    def __init__(self, path: str | Path, mode: Mode) -> None:
        self.path, self.mode = Path(path), mode
        self.ownership = Ownership(self.path)
        self._handle: int | None = None
        self._created: list[Path] = []
        self.started = False

    def __enter__(self) -> RunFolder:
        self._check()  # before anything is created: a refusal writes nothing
        try:
            missing = [p for p in (self.path, *self.path.parents) if not os.path.lexists(p)]
            self.path.mkdir(parents=True, exist_ok=True)
            self._created = missing  # innermost first
        except OSError as error:
            self._undo()
            raise RunFolderError(f"cannot write the run folder {self.path}: {error}") from error
        self._handle = self._lock()
        try:
            os.ftruncate(self._handle, 0)
            os.pwrite(self._handle, f"{os.getpid()}\n".encode(), 0)
            self._check()  # again, now that no other writer can change the folder
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self._release()

    def _lock(self) -> int:
        """Open and ``flock`` the lock file (never through a symlink). A releasing run unlinks
        it while holding it, so a lock taken on a file that is no longer the one at the path is
        let go and taken again on the new one."""
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
        for _ in range(3):
            try:
                handle = os.open(self.path / LOCK, flags, 0o644)
            except OSError as error:
                self._undo()
                raise RunFolderError(f"cannot write the run folder {self.path}: {error}") from error
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                holder = os.pread(handle, 32, 0).decode(errors="replace").strip() or "unknown"
                os.close(handle)
                raise RunFolderError(
                    f"another hybrid-train (pid {holder}) is writing {self.path}; wait for it or "
                    "choose another --out"
                ) from error
            try:
                if os.fstat(handle).st_ino == os.stat(self.path / LOCK, follow_symlinks=False).st_ino:
                    return handle
            except OSError:
                pass
            fcntl.flock(handle, fcntl.LOCK_UN)
            os.close(handle)
        self._undo()
        raise RunFolderError(f"{self.path / LOCK} kept changing while it was taken: try again")

    @property
    def held(self) -> bool:
        return self._handle is not None

    def start(self) -> None:
        """The run begins writing: with ``"overwrite"``, remove what the plan proved hybrid's
        (checked again under the lock). Call once every check of the run has passed."""
        if self.started:
            return
        if self.mode == "overwrite":
            remove, blocked = overwrite_plan(self.path)
            if blocked:
                raise RunFolderError(self._refusal(blocked))
            for path in remove:
                if path.parent.name == CHECKPOINTS:
                    remove_checkpoint(path)
                else:
                    path.unlink()
            self.ownership.forget([str(path.relative_to(self.path)) for path in remove])
        self.started = True

    def _release(self) -> None:
        if self._handle is not None:
            with contextlib.suppress(OSError):  # under the lock: a waiter re-checks the inode
                os.unlink(self.path / LOCK)
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            os.close(self._handle)
            self._handle = None
        if not self.started:
            self._undo()

    def _undo(self) -> None:
        """Remove the folders this start created (innermost first), each only while empty."""
        for folder in self._created:
            try:
                os.rmdir(folder)
            except OSError:
                break
        self._created = []

    def _check(self) -> None:
        holder = self._holder()
        if holder is not None:
            raise RunFolderError(
                f"another hybrid-train (pid {holder}) is writing {self.path}; wait for it or "
                "choose another --out"
            )
        if self.mode == "resume":
            if (self.path / CHECKPOINTS).is_symlink():
                raise RunFolderError(
                    f"--resume {self.path}: {self.path / CHECKPOINTS} is a symlink (never followed)"
                )
            if not list_checkpoints(self.path):
                what = "does not exist" if not self.path.exists() else "holds no hybrid checkpoint"
                raise RunFolderError(
                    f"--resume {self.path}: the folder {what}, so there is no run to resume (a typo? "
                    f"a new run goes to --out {self.path})"
                )
            return
        if (os.path.lexists(self.path) and not self.path.is_dir()) or self.path.is_symlink():
            raise RunFolderError(
                f"--out {self.path} is not a folder (a file or a symlink): choose another --out"
            )
        if not self.path.exists():
            return
        if self.mode == "overwrite":
            _, blocked = overwrite_plan(self.path)
            if blocked:
                raise RunFolderError(self._refusal(blocked))
            return
        others = sorted(entry.name for entry in self.path.iterdir() if entry.name != LOCK)
        if others:
            shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
            raise RunFolderError(
                f"{self.path} is not empty ({shown}): --resume {self.path} continues the run "
                f"in it, --overwrite replaces a run hybrid wrote there, or choose another --out"
            )

    def _holder(self) -> str | None:
        """The pid another process holding the folder's lock wrote, ``None`` when none holds it
        (read only: a shared ``flock`` tried and let go; nothing is created)."""
        if self._handle is not None:
            return None
        try:
            handle = os.open(
                self.path / LOCK, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
            )
        except OSError:
            return None
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return os.pread(handle, 32, 0).decode(errors="replace").strip() or "unknown"
        else:
            fcntl.flock(handle, fcntl.LOCK_UN)
            return None
        finally:
            os.close(handle)

    def _refusal(self, blocked: list[str]) -> str:
        shown = "; ".join(blocked[:8]) + (f"; and {len(blocked) - 8} more" if len(blocked) > 8 else "")
        return (
            f"--overwrite {self.path}: refused, nothing was removed. It holds what hybrid cannot "
            f"prove it wrote, and never touches: {shown}. Move those away, or choose another --out"
        )
