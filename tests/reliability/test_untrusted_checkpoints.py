"""Rows 31-35: a checkpoint hybrid did not write is untrusted input. Each reproduction of the
attack on the landed code, with the manifest re-hashed as an attacker who can write the folder
would: no import on load, no unbounded allocation or hang, no read outside the folder, a
project error naming the field for every malformed record."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybrid.agent import HybridAgent
from hybrid.checkpoint import ReadLimits, list_checkpoints, read_checkpoint, resolve
from hybrid.errors import CheckpointCorruptError, CheckpointIncompatibleError, HybridError

pytestmark = pytest.mark.timeout(60)


def copied(run: Path, target: Path, name: str = "iteration_0001") -> Path:
    """The newest checkpoint of ``run`` copied to ``target/checkpoints/name``."""
    destination = target / "checkpoints" / name
    shutil.copytree(resolve(run), destination)
    return destination


def rehash(directory: Path, files: dict[str, str] | None = None) -> None:
    """Rewrite the manifest as an attacker would: every listed regular file re-hashed
    (``files`` replaces the listing; a non-regular entry gets any digest)."""
    manifest = json.loads((directory / "manifest.json").read_text())
    listing = files if files is not None else manifest["files"]
    for name in listing:
        path = directory / name
        if path.is_file() and not path.is_symlink():
            listing[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    manifest["files"] = listing
    (directory / "manifest.json").write_text(json.dumps(manifest))


def with_record(directory: Path, change: Callable[[dict], object]) -> Path:
    record = json.loads((directory / "record.json").read_text())
    change(record)
    (directory / "record.json").write_text(json.dumps(record))
    rehash(directory)
    return directory


PAYLOAD = """
import pathlib
pathlib.Path({marker!r}).write_text("the payload ran")
import gymnasium
gymnasium.register("{env}", entry_point="hybrid.envs.drone:DroneAltitudeEnv", max_episode_steps=200)
"""


@pytest.mark.reliability(31)
def test_a_module_env_id_is_never_imported_unless_trusted(trained, tmp_path, monkeypatch) -> None:
    marker = tmp_path / "payload_ran.txt"
    (tmp_path / "trust_payload.py").write_text(PAYLOAD.format(marker=str(marker), env="PayloadDrone-v0"))
    monkeypatch.syspath_prepend(str(tmp_path))
    checkpoint = copied(trained.run, tmp_path / "run")
    with_record(checkpoint, lambda r: r.update(env_id="trust_payload:PayloadDrone-v0"))
    with pytest.raises(CheckpointIncompatibleError, match="trust_env_module=True"):
        HybridAgent.from_checkpoint(tmp_path / "run")
    assert not marker.exists(), "loading imported the record's module"
    from hybrid.eval.cli import main as hybrid_eval

    with pytest.raises(SystemExit, match="--trust-env-module"):
        hybrid_eval(["--run", str(tmp_path / "run"), "--out", str(tmp_path / "sweep"), "--no-progress"])
    assert not marker.exists(), "hybrid-eval imported the record's module"
    monkeypatch.delitem(sys.modules, "trust_payload", raising=False)
    agent = HybridAgent.from_checkpoint(tmp_path / "run", trust_env_module=True)  # the caller opted in
    assert marker.exists() and agent.model.observation_size == trained.agent.model.observation_size


@pytest.mark.reliability(31)
def test_a_module_inside_the_run_folder_is_not_imported_from_the_project_directory(
    trained, tmp_path, monkeypatch
) -> None:
    """The payload as a namespace package inside the run folder, loaded from its parent."""
    marker = tmp_path / "payload_ran.txt"
    package = tmp_path / "runs" / "attack"
    checkpoint = copied(trained.run, package)
    (package / "payload.py").write_text(PAYLOAD.format(marker=str(marker), env="FolderDrone-v0"))
    with_record(checkpoint, lambda r: r.update(env_id="runs.attack.payload:FolderDrone-v0"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(CheckpointIncompatibleError, match=r"would import the module 'runs\.attack\.payload'"):
        HybridAgent.from_checkpoint(package)
    assert not marker.exists()


@pytest.mark.reliability(32)
@pytest.mark.timeout(20, func_only=True)  # not the session fixture's training
@pytest.mark.parametrize(
    ("section", "field", "value"),
    [
        ("dynamics", "hidden_layers", 10**7),
        ("dynamics", "hidden_size", 10**9),
        ("policy", "heads", 10**6),
        ("value", "ensemble_size", 10**6),
        ("agent", "imagination_horizon", 10**8),
        ("planner.sampling", "population", 10**9),
        ("planner.sampling", "horizon", 10**7),
        ("planner.qp", "horizon", 10**6),
    ],
)
def test_huge_sizes_in_a_record_are_refused_before_anything_is_allocated(
    trained_with_value, tmp_path, section, field, value
) -> None:
    def change(record: dict) -> None:
        target = record
        for part in section.split("."):
            target = target[part]
        target[field] = value

    with_record(copied(trained_with_value.run, tmp_path), change)
    with pytest.raises(CheckpointCorruptError, match=rf"{field} must be an integer in \[1, \d+\]"):
        HybridAgent.from_checkpoint(tmp_path)


@pytest.mark.reliability(33)
@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r["dynamics"].update(hidden_size="64"), "record.dynamics.hidden_size must be an integer"),
        (lambda r: r["dynamics"].update(learn_reward=1), "learn_reward must be true or false"),
        (lambda r: r.pop("policy"), "lacks field.*policy"),
        (lambda r: r.pop("planner"), "lacks field.*planner"),
        (lambda r: r.update(planner=[1, 2]), "record.planner must be a JSON object"),
        (lambda r: r["planner"].update(name="mpc"), "unknown planner 'mpc'"),
        (lambda r: r["gate"].update(threshold="high"), "threshold"),
        (lambda r: r["gate"].update(name="oracle"), "unknown gate 'oracle'"),
        (
            lambda r: r["gate"].update(budget={"target": 0.2, "window": 10**9}),
            "window and history must be at most",
        ),
        (lambda r: r["gate"].update(budget={"target": 0.2, "cap": [5, 2]}), "cap"),
        (lambda r: r.update(calibration_scores={"a": 1}), "calibration_scores must be a list"),
        (lambda r: r.update(env_kwargs={"xml_file": ["a"]}), "env_kwargs"),
        (lambda r: r.update(env_id=7), "record.env_id must be a string"),
        (lambda r: r.update(env_id=""), "env_id must be a non-empty string"),
        (lambda r: r.update(env_id="NotAnEnv-v9"), "not a registered gymnasium id"),
        (lambda r: r["agent"].update(extra=1), r"record.agent \(AgentConfig\) has no field"),
    ],
)
def test_malformed_records_raise_project_errors_naming_the_field(trained, tmp_path, change, message) -> None:
    with_record(copied(trained.run, tmp_path), change)
    with pytest.raises((CheckpointCorruptError, CheckpointIncompatibleError), match=message):
        HybridAgent.from_checkpoint(tmp_path)


@pytest.mark.reliability(33, 24)
def test_a_changed_architecture_is_incompatible_before_any_weight_is_allocated(trained, tmp_path) -> None:
    with_record(copied(trained.run, tmp_path), lambda r: r["dynamics"].update(hidden_size=65))
    with pytest.raises(
        CheckpointIncompatibleError,
        match=r"dynamics.safetensors \(the record.s dynamics\) does not fit .*needs",
    ):
        HybridAgent.from_checkpoint(tmp_path)
    with_record(resolve(tmp_path), lambda r: r["dynamics"].update(hidden_size=64, hidden_layers=3))
    with pytest.raises(CheckpointIncompatibleError, match="missing"):
        HybridAgent.from_checkpoint(tmp_path)


@pytest.mark.reliability(33)
def test_deeply_nested_json_is_a_corrupt_checkpoint(trained, tmp_path) -> None:
    checkpoint = copied(trained.run, tmp_path)
    for depth in (40, 100_000):
        (checkpoint / "record.json").write_text('{"a":' * depth + "1" + "}" * depth)
        rehash(checkpoint)
        with pytest.raises(CheckpointCorruptError, match=r"record\.json: (nested deeper|not valid JSON)"):
            HybridAgent.from_checkpoint(tmp_path)


@pytest.mark.reliability(34)
@pytest.mark.timeout(10, func_only=True)  # not the session fixture's training
def test_manifest_paths_outside_the_folder_symlinks_fifos_and_devices_are_refused(trained, tmp_path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("the attacker must never see this")
    checkpoint = copied(trained.run, tmp_path / "run")
    listing = json.loads((checkpoint / "manifest.json").read_text())["files"]
    for name in ("../../../secret.txt", str(secret), "sub/record.json", ".hidden.json", "record.txt"):
        rehash(checkpoint, {**listing, name: "0" * 64})
        with pytest.raises(CheckpointCorruptError, match="is not a checkpoint file name") as raised:
            read_checkpoint(checkpoint)
        assert "attacker" not in str(raised.value)
    for replace_with in ("fifo", "/dev/zero", "secret", "folder"):
        target = checkpoint / "policy.safetensors"
        target.unlink() if not target.is_dir() else target.rmdir()
        if replace_with == "fifo":
            os.mkfifo(target)  # a read would block for ever
        elif replace_with == "folder":
            target.mkdir()
        else:
            target.symlink_to("/dev/zero" if replace_with == "/dev/zero" else secret)
        rehash(checkpoint, dict(listing))
        with pytest.raises(CheckpointCorruptError, match=r"not a regular file|symlink"):
            HybridAgent.from_checkpoint(checkpoint)


@pytest.mark.reliability(34, 36)
def test_a_symlinked_checkpoint_is_never_loaded(trained, tmp_path) -> None:
    run = tmp_path / "run"
    real = copied(trained.run, run, "iteration_0001")
    other = copied(trained.run, tmp_path / "other", "iteration_0001")
    (run / "checkpoints" / "iteration_0009").symlink_to(other, target_is_directory=True)
    assert list_checkpoints(run) == [real]
    assert resolve(run) == real
    with pytest.raises(CheckpointCorruptError, match="is a symlink"):
        read_checkpoint(run / "checkpoints" / "iteration_0009")


def stored_npy(shape: tuple[int, ...], payload: bytes) -> bytes:
    header = {"descr": "<f4", "fortran_order": False, "shape": shape}
    text = repr(header).encode()
    text += b" " * ((64 - (10 + len(text) + 1) % 64) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + payload


@pytest.mark.reliability(35)
@pytest.mark.timeout(120)
def test_a_decompression_bomb_is_refused_from_its_header_in_bounded_memory(trained, tmp_path) -> None:
    """A 1 GiB array of zeros deflated to about a megabyte as ``buffer.npz``: the agent never
    reads the buffer, and reading the whole checkpoint refuses the compressed member without
    inflating it (peak memory of the reading process grows by under 100 MB)."""
    checkpoint = copied(trained.run, tmp_path)
    bomb = checkpoint / "buffer.npz"
    gib = 1 << 30
    with (
        zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as archive,
        archive.open("obs.npy", "w", force_zip64=True) as member,
    ):
        member.write(stored_npy((gib // 4,), b""))
        zeros = bytes(1 << 24)
        for _ in range(gib // len(zeros)):
            member.write(zeros)
    assert bomb.stat().st_size < 8 << 20
    rehash(checkpoint)
    HybridAgent.from_checkpoint(tmp_path)  # the buffer is not part of the agent
    script = f"""
import resource, sys
from hybrid.checkpoint import read_checkpoint
from hybrid.errors import CheckpointCorruptError
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    read_checkpoint({str(checkpoint)!r})
except CheckpointCorruptError as error:
    print("refused:", error)
print("grew_kb", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=100)
    assert "refused:" in result.stdout, result.stdout + result.stderr
    assert "decompression bomb" in result.stdout
    grew_kb = int(result.stdout.split("grew_kb")[1])
    assert grew_kb < 100_000, f"reading the bomb grew memory by {grew_kb} kB"


@pytest.mark.reliability(35)
def test_a_huge_npy_shape_and_an_oversized_file_are_refused_before_reading(trained, tmp_path) -> None:
    checkpoint = copied(trained.run, tmp_path)
    with zipfile.ZipFile(checkpoint / "buffer.npz", "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("obs.npy", stored_npy((10**12,), np.zeros(4, np.float32).tobytes()))
    rehash(checkpoint)
    with pytest.raises(CheckpointCorruptError, match=r"declares shape \(1000000000000,\)"):
        read_checkpoint(checkpoint)
    size = (checkpoint / "policy.safetensors").stat().st_size
    with pytest.raises(CheckpointCorruptError, match=f"{size} bytes, over the 1000-byte limit"):
        read_checkpoint(checkpoint, parts=("policy",), limits=ReadLimits(weights=1000))


def record_paths(record: dict, prefix: tuple = ()) -> list[tuple]:
    """Every key path into ``record`` (lists of numbers count as one leaf)."""
    paths = []
    for key, value in record.items():
        paths.append((*prefix, key))
        if isinstance(value, dict):
            paths += record_paths(value, (*prefix, key))
    return paths


odd_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.lists(st.integers(-5, 5), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@pytest.mark.reliability(32, 33)
@pytest.mark.timeout(300)
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_any_tampered_record_loads_a_valid_agent_or_raises_a_project_error(
    trained_with_value, tmp_path_factory, data
) -> None:
    """Random deletions, type swaps and out-of-range values anywhere in the record (manifest
    re-hashed): every load gives an agent that acts inside its space, or a project error."""
    directory = tmp_path_factory.mktemp("tampered")
    checkpoint = copied(trained_with_value.run, directory)
    record = json.loads((checkpoint / "record.json").read_text())
    paths = record_paths(record)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        parent = record
        for key in path[:-1]:
            parent = parent.get(key) if isinstance(parent, dict) else None
        if not isinstance(parent, dict):
            continue
        if data.draw(st.booleans()):
            parent.pop(path[-1], None)
        else:
            parent[path[-1]] = data.draw(odd_values)
    (checkpoint / "record.json").write_text(json.dumps(record))
    rehash(checkpoint)
    try:
        agent = HybridAgent.from_checkpoint(directory)
    except HybridError:
        return
    obs = np.zeros(agent.model.observation_size)
    try:
        action = agent.act(obs)
    except HybridError:
        return
    assert agent.action_space.contains(action)
