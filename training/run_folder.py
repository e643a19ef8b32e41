"""A run folder is owned: one ``hybrid-train`` writes it at a time, and only what hybrid wrote
there is ever replaced.

:class:`RunFolder` holds an exclusive ``fcntl.flock`` on ``RUN/.hybrid-train.lock`` for the life
of a training run, so a second writer refuses at once (the lock dies with its process: a
killed run never leaves a stale lock). On entry it checks the folder against the mode:

- ``"new"``: the folder must be empty (or absent);
- ``"resume"``: it must hold a checkpoint hybrid wrote;
- ``"overwrite"``: what hybrid wrote (its checkpoints, TensorBoard event files, result files)
  is removed; every other file stays.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path
from types import TracebackType
from typing import Literal

from hybrid.checkpoint import CHECKPOINTS, clear_leftovers, list_checkpoints
from hybrid.errors import RunFolderError

LOCK = ".hybrid-train.lock"
RESULT_FILES = ("config.json", "result.txt", "evaluation.json")
"""What a run writes beside its checkpoints (the settings at its start, its final table)."""
TENSORBOARD = "tensorboard"
_EVENTS_PREFIX = "events.out.tfevents."

Mode = Literal["new", "resume", "overwrite"]


class RunFolder:
    """Exclusive ownership of a run folder (a context manager); see the module docstring.

    Raises :class:`~hybrid.errors.RunFolderError` when another process holds the folder, when
    a new run's folder is not empty, or when a folder to resume holds no checkpoint.
    """

    def __init__(self, path: str | Path, mode: Mode) -> None:
        self.path, self.mode = Path(path), mode
        self._handle: int | None = None

    def __enter__(self) -> RunFolder:
        if self.mode == "resume" and not list_checkpoints(self.path):
            what = "does not exist" if not self.path.exists() else "holds no hybrid checkpoint"
            raise RunFolderError(
                f"--resume {self.path}: the folder {what}, so there is no run to resume (a typo? "
                f"a new run goes to --out {self.path})"
            )
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            handle = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as error:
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
        self._handle = handle
        os.ftruncate(handle, 0)
        os.pwrite(handle, f"{os.getpid()}\n".encode(), 0)
        try:
            self._check()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self._release()

    @property
    def held(self) -> bool:
        return self._handle is not None

    def _release(self) -> None:
        if self._handle is not None:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            os.close(self._handle)
            self._handle = None

    def _check(self) -> None:
        if self.mode == "overwrite":
            self._remove_what_hybrid_wrote()
        elif self.mode == "new":
            others = sorted(entry.name for entry in self.path.iterdir() if entry.name != LOCK)
            if others:
                shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
                raise RunFolderError(
                    f"{self.path} is not empty ({shown}): --resume {self.path} continues the run "
                    f"in it, --overwrite replaces what hybrid wrote there (other files stay), or "
                    "choose another --out"
                )

    def _remove_what_hybrid_wrote(self) -> None:
        """Checkpoints hybrid named and wrote, its TensorBoard event files, its result files."""
        root = self.path / CHECKPOINTS
        if root.is_dir():
            clear_leftovers(root)
            for checkpoint in list_checkpoints(self.path):
                shutil.rmtree(checkpoint)
        events = self.path / TENSORBOARD
        if events.is_dir() and not events.is_symlink():
            for entry in events.iterdir():
                if entry.name.startswith(_EVENTS_PREFIX) and entry.is_file() and not entry.is_symlink():
                    entry.unlink()
        for name in RESULT_FILES:
            path = self.path / name
            if path.is_file() and not path.is_symlink():
                path.unlink()
