"""A process for the interruption tests to kill: ``python -m tests.reliability.fault_driver MODE RUN``.

Modes:

- ``train``: ``hybrid-train`` with the flags of :data:`tests.runs.TINY_VALUE`, undisturbed.
- ``resume``: the same flags with ``--resume RUN``.
- ``train-SIGINT`` / ``train-SIGTERM``: training that sends itself the signal in the middle
  of the dynamics fit of the second round (after the first round's checkpoint is on disk).
- ``train-SIGKILL``: training killed half-way through writing ``buffer.npz`` of the second
  round's checkpoint.
- ``save-POINT``: writes checkpoint ``iteration_0001`` with ``keep=1`` and then
  ``iteration_0002``, killed (SIGKILL) at ``POINT`` of the second save: ``file`` (half of a
  file written), ``rename`` (just before the rename into place), ``renamed`` (just after it),
  ``prune`` (the first checkpoint unlisted, not yet deleted); ``save-overwrite`` rewrites
  ``iteration_0001`` and is killed after the old one was unlisted, before the new one arrives.

The kill points are patched into this process only; what the tests check is what a real
signal leaves on disk.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import torch

import hybrid.checkpoint as checkpoint
from hybrid.training import cli
from tests.runs import TINY_VALUE, tiny_flags

CHECKPOINT_TENSORS = {"weights": {"w": torch.arange(6.0).reshape(2, 3)}}


def record(number: int) -> dict[str, int]:
    """The record of test checkpoint ``number`` (what the tests read back)."""
    return {"number": number}


def _kill() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _signal_during_second_fit(run: Path, received: signal.Signals) -> None:
    """Send ``received`` from inside an optimiser step once the first round is saved. SIGINT
    gets Python's default handler first: a process started in the background by a
    non-interactive shell inherits SIGINT as ignored, and would never see the Ctrl-C this stands
    for."""
    if received == signal.SIGINT:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    step, steps_after_save = torch.optim.Adam.step, [0]

    def stepping(self, *args, **kwargs):
        if (run / checkpoint.CHECKPOINTS / "iteration_0001").exists():
            steps_after_save[0] += 1
            if steps_after_save[0] == 5:
                os.kill(os.getpid(), received)
        return step(self, *args, **kwargs)

    torch.optim.Adam.step = stepping


def _kill_while_writing(file_name: str, save_number: int) -> None:
    """SIGKILL after half of ``file_name`` of the ``save_number``-th save from now reached the disk."""
    write, saves = checkpoint._write_file, [0]

    def writing(path: Path, data: bytes) -> None:
        if path.name == checkpoint.MANIFEST:  # a save's first file
            saves[0] += 1
        if path.name == file_name and saves[0] == save_number:
            write(path, data[: len(data) // 2])
            _kill()
        write(path, data)

    checkpoint._write_file = writing


def _kill_at_rename(point: str) -> None:
    """SIGKILL around the ``os.replace`` calls of the second save."""
    replace = os.replace

    def replacing(source, target) -> None:
        source, target = Path(source), Path(target)
        moves_into_place = source.name.startswith(".tmp-") and target.name == "iteration_0002"
        if point == "rename" and moves_into_place:
            _kill()
        unlisting = target.name.startswith((".trash-", ".replaced-"))
        replace(source, target)
        if (point == "renamed" and moves_into_place) or (point in ("prune", "overwrite") and unlisting):
            _kill()

    checkpoint.os.replace = replacing


def main(mode: str, run: Path) -> None:
    if mode.startswith("save-"):
        point = mode.removeprefix("save-")
        checkpoint.write_checkpoint(run, "iteration_0001", record(1), CHECKPOINT_TENSORS, keep=1)
        if point == "file":
            _kill_while_writing("weights.safetensors", 1)  # the next save
        else:
            _kill_at_rename(point)
        name = "iteration_0001" if point == "overwrite" else "iteration_0002"
        checkpoint.write_checkpoint(run, name, record(2), CHECKPOINT_TENSORS, keep=1)
        return
    if mode in ("train-SIGINT", "train-SIGTERM"):
        _signal_during_second_fit(run, signal.Signals[mode.removeprefix("train-")])
    elif mode == "train-SIGKILL":
        _kill_while_writing("buffer.npz", 2)
    elif mode not in ("train", "resume"):
        raise SystemExit(f"unknown mode {mode!r}")
    flags = tiny_flags(str(run), TINY_VALUE)
    cli.main([*flags, "--resume", str(run)] if mode == "resume" else flags)


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]))
