"""Rows 28 and 29: a save killed half-way, and training interrupted, then loaded or resumed.

Each fault is a real signal to a real process (``tests/reliability/fault_driver.py``); the
tests read what it left on disk.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint, write_checkpoint
from tests.reliability.fault_driver import CHECKPOINT_TENSORS, record
from tests.runs import assert_same_run

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parents[2]


def drive(mode: str, run: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tests.reliability.fault_driver", mode, str(run)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=200,
    )


def leftovers(run: Path) -> list[str]:
    return sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.startswith("."))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The run the interrupted ones must reproduce: the same flags, in its own process."""
    run = tmp_path_factory.mktemp("uninterrupted")
    finished = drive("train", run)
    assert finished.returncode == 0, finished.stderr
    return run


@pytest.mark.reliability(29)
@pytest.mark.parametrize("received", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_mid_epoch_saves_what_resume_needs_and_resume_equals_the_uninterrupted_run(
    uninterrupted, tmp_path, received
) -> None:
    run = tmp_path / "run"
    interrupted = drive(f"train-{received.name}", run)
    assert interrupted.returncode == 128 + received.value, interrupted.stderr
    assert f"interrupted ({received.name})" in interrupted.stderr
    assert f"hybrid-train --resume {run}" in interrupted.stderr
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001"]  # the round it stopped in is redone
    assert leftovers(run) == []
    resumed = drive("resume", run)
    assert resumed.returncode == 0, resumed.stderr
    assert_same_run(run, uninterrupted)


@pytest.mark.reliability(28, 29)
def test_training_killed_in_the_middle_of_a_save_loads_and_resumes_to_the_same_run(
    uninterrupted, tmp_path
) -> None:
    run = tmp_path / "run"
    killed = drive("train-SIGKILL", run)
    assert killed.returncode == -signal.SIGKILL
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001"]
    assert [name.split("-")[0] for name in leftovers(run)] == [".tmp"]  # the half-written save
    HybridAgent.from_checkpoint(run)  # the previous checkpoint loads
    resumed = drive("resume", run)
    assert resumed.returncode == 0, resumed.stderr
    assert leftovers(run) == []
    assert_same_run(run, uninterrupted)


@pytest.mark.reliability(28)
@pytest.mark.parametrize(
    ("point", "loads"),
    [("file", 1), ("rename", 1), ("renamed", 2), ("prune", 2), ("overwrite", 1)],
)
def test_a_save_killed_at_any_point_leaves_the_old_or_the_new_checkpoint(tmp_path, point, loads) -> None:
    run = tmp_path / "run"
    killed = drive(f"save-{point}", run)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    for listed in list_checkpoints(run):
        read_checkpoint(listed)  # every listed checkpoint is complete
    newest = read_checkpoint(run)
    assert newest.record["number"] == loads
    assert torch.equal(newest.tensors["weights"]["w"], CHECKPOINT_TENSORS["weights"]["w"])
    write_checkpoint(run, "iteration_0003", record(3), CHECKPOINT_TENSORS, keep=3)
    assert leftovers(run) == []  # the next save clears what the killed one left
    names = [p.name for p in list_checkpoints(run)]
    assert names[-1] == "iteration_0003" and (
        point != "overwrite" or names == ["iteration_0001", "iteration_0003"]
    )
