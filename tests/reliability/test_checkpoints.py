"""Rows 22-28: corrupt, incompatible, newer, poisoned and half-written checkpoints."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import itertools
import json
import os
import pickle
import resource
import signal
from pathlib import Path

import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint, write_checkpoint
from hybrid.errors import (
    CheckpointCorruptError,
    CheckpointIncompatibleError,
    CheckpointWriteError,
)
from hybrid.training import Trainer
from tests.runs import TINY


@pytest.mark.reliability(22, 23)
def test_truncated_flipped_or_non_finite_checkpoints_are_refused(trained_with_value, tmp_path) -> None:
    source = list_checkpoints(trained_with_value.run)[-1]
    for damage, name in itertools.product(("truncate", "flip", "empty", "missing"), ("policy", "value")):
        copy = tmp_path / f"{damage}_{name}"
        copy.mkdir()
        for file in source.iterdir():
            (copy / file.name).write_bytes(file.read_bytes())
        target = copy / f"{name}.safetensors"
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
        with pytest.raises(CheckpointCorruptError, match=rf"{name}\.safetensors"):
            HybridAgent.from_checkpoint(copy)
    state = read_checkpoint(source)
    poisoned = {k: v.clone() for k, v in state.tensors["policy"].items()}
    poisoned["heads.bias"][0, 0, 0] = float("nan")
    write_checkpoint(tmp_path / "nan", "iteration_0001", state.record, {**state.tensors, "policy": poisoned})
    with pytest.raises(CheckpointCorruptError, match="NaN or inf"):
        HybridAgent.from_checkpoint(tmp_path / "nan")


@pytest.mark.reliability(25)
@pytest.mark.parametrize(
    ("version", "message"),
    [(99, "reads up to 2: upgrade hybrid"), (0, "no hybrid ever wrote"), ("1", "ever wrote")],
)
def test_a_newer_or_unknown_format_is_refused(trained, tmp_path, version, message) -> None:
    """A version from the future, or one no hybrid wrote, is refused before anything is parsed
    (version 1 is migrated: tests/test_record.py)."""
    state = read_checkpoint(trained.run)
    path = write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "format_version": version}))
    with pytest.raises(CheckpointIncompatibleError, match=message):
        HybridAgent.from_checkpoint(path)


@pytest.mark.reliability(26)
def test_weights_are_never_unpickled(trained, monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", refuse)
    HybridAgent.from_checkpoint(trained.run)


@contextlib.contextmanager
def file_size_limit(limit: int):
    """Files may grow to ``limit`` bytes (``RLIMIT_FSIZE``): a write past it fails with EFBIG,
    as on a full disk (SIGXFSZ ignored, as a process that handles the error would)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


@pytest.mark.reliability(27)
@pytest.mark.parametrize("fault", ["file size limit", "rename fails"])
def test_a_full_disk_leaves_the_previous_checkpoint_and_no_temporary(
    trained, tmp_path, monkeypatch, fault
) -> None:
    state = read_checkpoint(trained.run)
    write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)
    for name in ("iteration_0002", "iteration_0001"):  # a new name, and overwriting the old one
        with pytest.raises(CheckpointWriteError, match="previous checkpoints are intact"):
            if fault == "file size limit":
                with file_size_limit(4096):  # the policy weights are larger
                    write_checkpoint(tmp_path, name, state.record, state.tensors)
            else:
                with monkeypatch.context() as patch:
                    patch.setattr(os, "replace", full_disk_replace(os.replace))
                    write_checkpoint(tmp_path, name, state.record, state.tensors)
        assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["iteration_0001"]
        loaded = read_checkpoint(tmp_path)
        assert loaded.record == state.record
        HybridAgent.from_checkpoint(tmp_path)


def full_disk_replace(replace):
    """``os.replace`` that fails with ENOSPC when it would move a new checkpoint into place."""

    def replacing(source, target) -> None:
        if Path(source).name.startswith(".tmp-"):
            raise OSError(errno.ENOSPC, "No space left on device")
        replace(source, target)

    return replacing


@pytest.mark.reliability(24)
def test_another_env_or_config_is_refused_before_any_weights_load(trained, tmp_path, monkeypatch) -> None:
    def never(*args, **kwargs):
        raise AssertionError("load_state_dict ran before the compatibility check")

    monkeypatch.setattr(torch.nn.Module, "load_state_dict", never)
    other = dataclasses.replace(TINY, env="Pendulum-v1", resume=str(trained.run))
    with pytest.raises(CheckpointIncompatibleError, match=r"train\.env") as raised:
        Trainer(other).train()
    assert "spaces" in str(raised.value)
    reseeded = dataclasses.replace(TINY, seed=7, steps_per_iteration=50, resume=str(trained.run))
    with pytest.raises(CheckpointIncompatibleError, match=r"train\.seed: .*train\.steps_per_iteration"):
        Trainer(reseeded).train()
    state = read_checkpoint(trained.run)
    wider = {"shape": [2], "low": [0.0, 0.0], "high": [1.0, 1.0], "dtype": "float32"}
    record = {**state.record, "spaces": {**state.record["spaces"], "action": wider}}
    write_checkpoint(tmp_path, "iteration_0001", record, state.tensors)
    with pytest.raises(CheckpointIncompatibleError, match=r"the action space of .* here is"):
        HybridAgent.from_checkpoint(tmp_path)


class Payload:
    """Unpickling this creates a file: proof that a pickle ran."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.reliability(26)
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
