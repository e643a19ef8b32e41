"""Rows 22-28: corrupt, incompatible, newer, poisoned and half-written checkpoints."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pickle

import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint, write_checkpoint
from hybrid.errors import (
    CheckpointCorruptError,
    CheckpointIncompatibleError,
    CheckpointWriteError,
)
from tests.runs import TINY
from training.loop import Trainer


def test_truncated_flipped_or_non_finite_checkpoints_are_refused(trained, tmp_path) -> None:
    source = list_checkpoints(trained.run)[-1]
    for damage in ("truncate", "flip", "empty", "missing"):
        copy = tmp_path / damage
        copy.mkdir()
        for file in source.iterdir():
            (copy / file.name).write_bytes(file.read_bytes())
        target = copy / "policy.safetensors"
        data = target.read_bytes()
        if damage == "truncate":
            target.write_bytes(data[: len(data) // 2])
        elif damage == "flip":
            middle = len(data) // 2
            target.write_bytes(data[:middle] + bytes([data[middle] ^ 0x01]) + data[middle + 1 :])
        elif damage == "empty":
            target.write_bytes(b"")
        else:
            target.unlink()
        with pytest.raises(CheckpointCorruptError, match=r"policy\.safetensors"):
            HybridAgent.from_checkpoint(copy)
    state = read_checkpoint(source)
    poisoned = {k: v.clone() for k, v in state.tensors["policy"].items()}
    poisoned["heads.bias"][0, 0, 0] = float("nan")
    write_checkpoint(tmp_path / "nan", "iteration_0001", state.record, {**state.tensors, "policy": poisoned})
    with pytest.raises(CheckpointCorruptError, match="NaN or inf"):
        HybridAgent.from_checkpoint(tmp_path / "nan")


def test_a_newer_format_is_refused(trained, tmp_path) -> None:
    state = read_checkpoint(trained.run)
    path = write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(CheckpointIncompatibleError, match="upgrade hybrid"):
        HybridAgent.from_checkpoint(path)


def test_weights_are_never_unpickled(trained, monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", refuse)
    HybridAgent.from_checkpoint(trained.run)


def test_a_failed_write_leaves_the_previous_checkpoint_and_no_temporary(
    trained, tmp_path, monkeypatch
) -> None:
    state = read_checkpoint(trained.run)
    write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(CheckpointWriteError, match="previous checkpoints are intact"):
        write_checkpoint(tmp_path, "iteration_0002", state.record, state.tensors)
    monkeypatch.undo()
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["iteration_0001"]
    HybridAgent.from_checkpoint(tmp_path)


def test_resume_refuses_a_run_of_another_env(trained) -> None:
    other = dataclasses.replace(TINY, env="Pendulum-v1", resume=str(trained.run))
    with pytest.raises(CheckpointIncompatibleError, match=r"train\.env") as raised:
        Trainer(other).train()
    assert "spaces" in str(raised.value)


class Payload:
    """Unpickling this creates a file: proof that a pickle ran."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_pickle_payload_in_place_of_weights_never_runs(trained, tmp_path) -> None:
    state = read_checkpoint(trained.run)
    path = write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)
    marker = tmp_path / "pwned"
    (path / "policy.safetensors").write_bytes(pickle.dumps(Payload(str(marker))))
    manifest = json.loads((path / "manifest.json").read_text())  # an attacker rewrites the hashes too
    manifest["files"]["policy.safetensors"] = hashlib.sha256(
        (path / "policy.safetensors").read_bytes()
    ).hexdigest()
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointCorruptError, match="not a valid safetensors file"):
        HybridAgent.from_checkpoint(path)
    assert not marker.exists()
