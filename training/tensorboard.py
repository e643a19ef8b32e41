"""TensorBoard for a run: one ``SummaryWriter`` in ``RUN/tensorboard``, its event files
recorded as hybrid's in the run's ownership record (so ``--overwrite`` may remove them)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from torch.utils.tensorboard import SummaryWriter

from hybrid.configs import flatten_fields
from hybrid.errors import HybridError
from hybrid.training.config import TrainConfig
from hybrid.training.run_folder import TENSORBOARD, Ownership

if TYPE_CHECKING:
    from hybrid.training.evaluation import TrainResult

T = TypeVar("T")


class TensorBoardLog:
    """The run's one ``SummaryWriter``, made at the first metrics (so a start refused before
    them leaves no event file), its files recorded in the run's :class:`Ownership`; a failing
    writer is reported once and training goes on."""

    def __init__(self, run: Path, config: TrainConfig) -> None:
        self.directory = run / TENSORBOARD
        if os.path.lexists(self.directory) and (self.directory.is_symlink() or not self.directory.is_dir()):
            raise HybridError(
                f"the TensorBoard directory {self.directory} is a file or a symlink: choose another --out"
            )
        self.ownership = Ownership(run)
        self.config = config
        self.writer: SummaryWriter | None = None
        self._files: set[str] = set()
        """The event files this log created (recorded again after every write)."""
        self.failed = False

    def _open(self) -> SummaryWriter:
        if self.writer is None:
            self.writer = self._owned(lambda: SummaryWriter(str(self.directory)))
            table = "\n".join(f"|{k}|{v}|" for k, v in flatten_fields(self.config).items())
            self.writer.add_text("config", "|field|value|\n|-|-|\n" + table)
        return self.writer

    def _owned(self, write: Callable[[], T]) -> T:
        """``write()``, then every event file it created or grew recorded as hybrid's."""
        before = set(os.listdir(self.directory)) if self.directory.is_dir() else set()
        result = write()
        mine = set(os.listdir(self.directory)) - before | self._files
        self._files = mine
        self.ownership.record_appended(f"{TENSORBOARD}/{name}" for name in sorted(mine))
        return result

    def __call__(self, metrics: dict[str, float], step: int) -> None:
        if self.failed:
            return
        try:
            writer = self._open()

            def write() -> None:
                for key, value in metrics.items():
                    writer.add_scalar(key, value, step)
                writer.flush()

            self._owned(write)
        except Exception as error:  # a broken log must not stop training or checkpoints
            self._report(error)

    def hparams(self, config: TrainConfig, result: TrainResult) -> None:
        """The run's scalar settings beside its final returns (TensorBoard's HPARAMS tab)."""
        settings = {
            key: value
            for key, value in flatten_fields(config).items()
            if isinstance(value, bool | int | float | str)
        }
        finals = {
            f"final/{name.replace(' ', '_')}": float(report.returns.mean())
            for name, report in result.evaluations.items()
            if len(report.returns)
        }
        if finals and not self.failed:
            try:
                writer = self._open()
                self._owned(lambda: writer.add_hparams(settings, finals, run_name="."))
            except Exception as error:
                self._report(error)

    def close(self) -> None:
        if self.writer is None:
            return
        try:
            writer = self.writer
            self._owned(writer.close)
        except Exception as error:
            self._report(error)

    def _report(self, error: Exception) -> None:
        if not self.failed:
            print(f"hybrid-train: TensorBoard logging stopped: {error}", file=sys.stderr)
        self.failed = True
