"""Rows 36-39: a run folder is owned. Folders hybrid did not write survive, a second writer is
refused at once, a non-empty ``--out`` needs ``--resume`` or ``--overwrite``, and ``--resume``
resumes the stored run or refuses with the reason."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from hybrid.checkpoint import list_checkpoints, read_checkpoint
from hybrid.errors import RunFolderError
from hybrid.training import Trainer, cli
from hybrid.training.run_folder import LOCK
from tests.runs import TINY, tiny_flags

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[2]
ONE_ROUND = dataclasses.replace(TINY, iterations=1)


def checkpoint_bytes(run: Path) -> dict[str, bytes]:
    """Every checkpoint file of ``run`` by relative path; the record without its paths."""
    files = {}
    for checkpoint in list_checkpoints(run):
        for path in sorted(checkpoint.iterdir()):
            data = path.read_bytes()
            if path.name == "record.json":
                record = json.loads(data)
                record["train"] = {k: v for k, v in record["train"].items() if k not in ("out", "resume")}
                data = json.dumps(record, sort_keys=True).encode()
            if path.name != "manifest.json":  # it hashes the record with its paths
                files[f"{checkpoint.name}/{path.name}"] = data
    return files


@pytest.mark.reliability(36, 38)
def test_overwrite_removes_only_what_hybrid_wrote_and_keeps_the_users_folders(tmp_path) -> None:
    run = tmp_path / "run"
    user_dirs = ["notes", "iteration_0099", ".tmp-mine", "best_model"]
    for name in user_dirs:
        (run / "checkpoints" / name).mkdir(parents=True)
        (run / "checkpoints" / name / "keep.txt").write_text(name)
    (run / "analysis.ipynb").write_text("{}")
    with pytest.raises(RunFolderError, match=r"is not empty .*--resume .*--overwrite"):
        Trainer(dataclasses.replace(ONE_ROUND, out=str(run))).train()
    with pytest.raises(RunFolderError, match="nothing was removed") as refused:
        Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True)).train()
    for name in [*(f"checkpoints/{d}" for d in user_dirs), "analysis.ipynb"]:
        assert name in str(refused.value)  # listed, and kept
    for name in user_dirs:
        assert (run / "checkpoints" / name / "keep.txt").read_text() == name
    assert (run / "analysis.ipynb").read_text() == "{}"
    assert not list_checkpoints(run)
    for name in user_dirs:  # never loaded as the newest, never pruned: moved away by their owner
        (run / "checkpoints" / name / "keep.txt").unlink()
        (run / "checkpoints" / name).rmdir()
    (run / "analysis.ipynb").unlink()
    Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True, keep_checkpoints=1)).train()
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001_calibrated"]
    Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True, seed=3)).train()
    assert read_checkpoint(run, parts=()).record["train"]["seed"] == 3  # the old run is gone
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001", "iteration_0001_calibrated"]


def lock_is_held(run: Path) -> bool:
    path = run / LOCK
    if not path.exists():
        return False
    with open(path, "rb") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
        return False


def hybrid_train(flags: list[str]) -> subprocess.Popen:
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "hybrid.training.cli", *flags]
    return subprocess.Popen(
        command, cwd=ROOT, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


@pytest.mark.reliability(37)
@pytest.mark.timeout(300)
def test_a_second_hybrid_train_on_the_same_folder_refuses_at_once(tmp_path) -> None:
    """The first run is paused (SIGSTOP) as soon as it holds the lock, so the second meets it
    mid-run however fast either is; resumed, the first finishes as a run trained alone does."""
    solo, shared = tmp_path / "solo", tmp_path / "shared"
    alone = hybrid_train(tiny_flags(str(solo), ONE_ROUND))  # the reference, trained alongside
    first = hybrid_train(tiny_flags(str(shared), ONE_ROUND))
    deadline = time.monotonic() + 60
    while not lock_is_held(shared) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert lock_is_held(shared), "the first run never took the lock"
    os.kill(first.pid, signal.SIGSTOP)
    try:
        second = hybrid_train(tiny_flags(str(shared), ONE_ROUND))
        _, error = second.communicate(timeout=60)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert second.returncode != 0
    assert "another hybrid-train" in error.decode()
    assert first.wait(200) == 0, first.stderr.read().decode()
    assert alone.wait(200) == 0, alone.stderr.read().decode()
    assert checkpoint_bytes(shared) == checkpoint_bytes(solo)  # the first is untouched


@pytest.mark.reliability(39)
def test_resume_of_a_path_that_is_not_a_run_is_refused(tmp_path, capsys) -> None:
    typo = tmp_path / "rnus" / "hybrid"
    with pytest.raises(SystemExit) as exited:
        cli.main(["--resume", str(typo), "--no-progress"])
    assert exited.value.code != 0 and "does not exist" in str(exited.value.code)
    assert not typo.exists()
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("x")
    with pytest.raises(RunFolderError, match="holds no hybrid checkpoint"):
        Trainer(dataclasses.replace(TINY, resume=str(tmp_path / "notes"))).train()


@pytest.mark.reliability(39)
@pytest.mark.timeout(300)
def test_resume_takes_the_stored_settings_and_refuses_or_records_changes(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    cli.main([*tiny_flags(str(run), ONE_ROUND), "--calibration-episodes", "0"])
    # the printed command, with nothing else: the settings come from the checkpoint
    cli.main(["--resume", str(run)])
    assert read_checkpoint(run, parts=()).record["changes"] == []
    with pytest.raises(SystemExit) as exited:
        cli.main(["--resume", str(run), "--iterations", "2", "--sampling.population", "50"])
    assert "--allow-changes" in str(exited.value.code) and "sampling.population: 100 -> 50" in str(
        exited.value.code
    )
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001"]
    capsys.readouterr()
    cli.main(["--resume", str(run), "--iterations", "2", "--sampling.population", "50", "--allow-changes"])
    assert "resuming with sampling.population = 50 (the run had 100)" in capsys.readouterr().err
    record = read_checkpoint(run, parts=()).record
    assert record["counters"]["iteration"] == 2
    assert {"iteration": 1, "field": "sampling.population", "from": 100, "to": 50} in record["changes"]
    assert {"iteration": 1, "field": "iterations", "from": 1, "to": 2} in record["changes"]
    assert record["train"]["sampling"]["population"] == 50


@pytest.mark.reliability(39)
def test_the_thread_count_is_recorded_and_a_resume_with_another_warns(tmp_path) -> None:
    threads = torch.get_num_threads()
    run = tmp_path / "run"
    try:
        Trainer(dataclasses.replace(ONE_ROUND, out=str(run), calibration_episodes=0)).train()
        assert read_checkpoint(run, parts=()).record["threads"] == 1
        resumed = dataclasses.replace(ONE_ROUND, resume=str(run), calibration_episodes=0, threads=2)
        with pytest.warns(UserWarning, match="on 2 torch thread.*results will differ"):
            Trainer(resumed).train()
    finally:
        torch.set_num_threads(threads)
