"""Rows 45 and 46: ``--overwrite`` removes only what hybrid provably wrote, follows no symlink,
and refuses with the list of the rest; a refused start or resume changes nothing on disk.

Each test hashes the whole tree of the run folder (and of its neighbours) before and after
(:func:`tests.tree.tree_state`): a refusal leaves every byte, folder and link as it was.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import pytest

from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint
from hybrid.errors import CheckpointCorruptError, RunFolderError
from hybrid.training import Trainer, cli
from hybrid.training.run_folder import LOCK, OWNERSHIP, overwrite_plan
from tests.runs import TINY, tiny_flags
from tests.tree import tree_state

pytestmark = pytest.mark.timeout(240)
ONE_ROUND = dataclasses.replace(TINY, iterations=1, calibration_episodes=0)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished one-round run (copied by each test that changes it)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    cli.main(tiny_flags(str(run), ONE_ROUND))
    return run


def copy_of(run: Path, where: Path) -> Path:
    shutil.copytree(run, where, symlinks=True)
    return where


def refused_overwrite(run: Path, *others: Path) -> str:
    """``--overwrite`` into ``run``: refused, with every tree (``run`` and ``others``) unchanged."""
    before = [tree_state(path) for path in (run, *others)]
    with pytest.raises(RunFolderError) as refused:
        Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True, seed=3)).train()
    assert [tree_state(path) for path in (run, *others)] == before
    assert "nothing was removed" in str(refused.value)
    return str(refused.value)


@pytest.mark.reliability(45)
def test_overwrite_refuses_files_with_hybrids_names_that_hybrid_did_not_write(finished, tmp_path) -> None:
    run = copy_of(finished, tmp_path / "run")
    (run / "config.json").write_text('{"mine": true}')  # the user's own, under hybrid's name
    message = refused_overwrite(run)
    assert "config.json" in message
    shutil.copy(finished / "config.json", run / "config.json")
    fake = run / "checkpoints" / "iteration_0042"
    fake.mkdir()
    (fake / "manifest.json").write_text('{"format_version": 2, "files": {}}')
    (fake / "weights.bin").write_bytes(b"\0" * 16)
    (run / "tensorboard" / "events.out.tfevents.1.other-tool").write_bytes(b"another tool's log")
    (run / "result.txt").write_text("my notes")
    message = refused_overwrite(run)
    for name in ("checkpoints/iteration_0042", "tensorboard/events.out.tfevents.1.other-tool", "result.txt"):
        assert name in message
    assert "weights.bin is not in its manifest" in message


@pytest.mark.reliability(45)
def test_overwrite_never_follows_a_symlink_and_load_refuses_one(finished, tmp_path) -> None:
    other = copy_of(finished, tmp_path / "other_run")
    run = tmp_path / "run"
    run.mkdir()
    os.symlink(other / "checkpoints", run / "checkpoints")
    assert "checkpoints: a symlink" in refused_overwrite(run, other)
    with pytest.raises(CheckpointCorruptError, match="symlink"):
        HybridAgent.load(run)
    linked = copy_of(finished, tmp_path / "linked")
    (linked / "result.txt").unlink()
    os.symlink(other / "result.txt", linked / "result.txt")
    assert "result.txt: a symlink" in refused_overwrite(linked, other)


@pytest.mark.reliability(45)
def test_overwrite_removes_exactly_what_hybrid_wrote_and_trains(finished, tmp_path) -> None:
    run = copy_of(finished, tmp_path / "run")
    neighbour = copy_of(finished, tmp_path / "neighbour")
    before = tree_state(neighbour)
    Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True, seed=3)).train()
    assert read_checkpoint(run, parts=()).record["train"]["seed"] == 3  # the old run is gone
    assert tree_state(neighbour) == before
    old_events = set(os.listdir(finished / "tensorboard"))
    assert not old_events & set(os.listdir(run / "tensorboard")), "the old event files were removed"
    assert not (run / LOCK).exists()
    # what the new run wrote is proven hybrid's in its turn (the plan of a second overwrite
    # removes it all; test_run_folders.py overwrites a run it trained, end to end)
    remove, blocked = overwrite_plan(run)
    assert blocked == [] and {p.name for p in remove} >= {"config.json", *os.listdir(run / "tensorboard")}


@pytest.mark.reliability(45)
def test_a_save_killed_mid_write_is_proven_by_its_manifest_and_cleared(finished, tmp_path) -> None:
    """The manifest is written first: a temporary folder whose last file is torn is still
    hybrid's (and cleared by ``--overwrite``); one holding a file its manifest does not list is not."""
    run = copy_of(finished, tmp_path / "run")
    newest = list_checkpoints(run)[-1]
    torn = run / "checkpoints" / f".tmp-{newest.name}-abcd1234"
    shutil.copytree(newest, torn)
    policy = torn / "policy.safetensors"
    policy.write_bytes(policy.read_bytes()[:100])  # the file being written when it was killed
    Trainer(dataclasses.replace(ONE_ROUND, out=str(run), overwrite=True, seed=3)).train()
    assert not torn.exists()
    shutil.copytree(list_checkpoints(run)[-1], torn)
    (torn / "extra.json").write_text("{}")
    assert f"checkpoints/{torn.name}: extra.json is not in its manifest" in refused_overwrite(run)


@pytest.mark.reliability(46)
def test_a_refused_resume_rewrites_nothing(finished, tmp_path, capsys) -> None:
    run = copy_of(finished, tmp_path / "run")
    before = tree_state(run)
    for flags in (["--seed", "5", "--allow-changes"], ["--iterations", "2", "--sampling.population", "50"]):
        with pytest.raises(SystemExit) as exited:
            cli.main(["--resume", str(run), *flags, "--no-progress"])
        assert exited.value.code != 0
        assert tree_state(run) == before, f"--resume with {flags} changed the run folder"
    assert json.loads((run / "config.json").read_text())["seed"] == 0


@pytest.mark.reliability(46)
@pytest.mark.parametrize(
    "flags",
    [
        ["--threads", "0"],
        ["--seed", "-1"],
        ["--env", "NoSuchEnv-v0"],
        ["--env-kwargs", '{"bogus": 1}'],
        ["--sampling.population", "0"],
    ],
    ids=["threads", "seed", "env", "env_kwargs", "population"],
)
def test_a_refused_start_leaves_no_folder_lock_or_event_file(tmp_path, flags) -> None:
    parent = tmp_path / "runs"
    with pytest.raises(SystemExit) as exited:
        cli.main(["--out", str(parent / "new" / "run"), *flags, "--no-progress"])
    assert exited.value.code != 0
    assert not parent.exists(), "a refused start left folders behind"
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(SystemExit):
        cli.main(["--out", str(existing), *flags, "--no-progress"])
    assert tree_state(existing) == {".": "folder"}, "a refused start wrote into an empty --out"


@pytest.mark.reliability(46)
def test_a_folder_that_is_not_empty_is_refused_before_any_file_is_made(tmp_path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    (root / "mine.txt").write_text("x")
    before = tree_state(root)
    with pytest.raises(RunFolderError, match="not empty"):
        Trainer(dataclasses.replace(ONE_ROUND, out=str(root))).train()
    assert tree_state(root) == before
    assert not (root / LOCK).exists() and not (root / OWNERSHIP).exists()


@pytest.mark.reliability(46)
def test_hybrid_eval_refusals_leave_no_folder(finished, tmp_path) -> None:
    from hybrid.eval import cli as eval_cli

    not_a_run = tmp_path / "notes"
    not_a_run.mkdir()
    cases = [
        ["--run", str(not_a_run)],
        ["--run", str(finished), "--perturb", "hybrid/NoSuchWorld-v0", "--out", str(tmp_path / "p")],
        ["--run", str(finished), "--seeds", "-1", "1", "--out", str(tmp_path / "s")],
    ]
    before = tree_state(finished)
    for flags in cases:
        with pytest.raises(SystemExit) as exited:
            eval_cli.main(flags)
        assert exited.value.code != 0
    assert tree_state(not_a_run) == {".": "folder"}
    assert not (tmp_path / "p").exists() and not (tmp_path / "s").exists()
    assert tree_state(finished) == before
