"""Checkpoints: safetensors weights, a JSON record, ``.npz`` arrays, a sha256 manifest.

Layout of a run directory::

    RUN/checkpoints/iteration_0003/
        record.json          config, spaces, versions, counters, gate threshold (JSON)
        dynamics.safetensors policy.safetensors   weights and normaliser buffers
        buffer.npz           arrays (replay data), written with allow_pickle=False
        manifest.json        {"files": {name: sha256}, "format_version": 1}, written last

A checkpoint is written into a fresh temporary directory beside the others, every file
flushed and fsynced, then renamed into place in one ``os.replace`` and the parent fsynced: a
crash or a full disk leaves the previous checkpoints intact (the temporary directory is
removed). The newest ``keep`` are kept. Reading verifies every file against the manifest
before anything is parsed; nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from hybrid.errors import CheckpointCorruptError, CheckpointIncompatibleError, CheckpointWriteError

FORMAT_VERSION = 1
"""Bumped when the layout or the record changes; older versions are migrated on read."""

CHECKPOINTS = "checkpoints"
MANIFEST = "manifest.json"
RECORD = "record.json"


@dataclass(frozen=True)
class Checkpoint:
    """A verified checkpoint, read into memory."""

    directory: Path
    record: dict[str, Any]
    tensors: dict[str, dict[str, torch.Tensor]]
    """``{"dynamics": state_dict, "policy": state_dict, ...}`` from the ``.safetensors`` files."""
    arrays: dict[str, dict[str, np.ndarray]]
    """``{"buffer": {name: array}, ...}`` from the ``.npz`` files."""


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_directory(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **{name: np.asarray(value) for name, value in arrays.items()})
    return buffer.getvalue()


def write_checkpoint(
    run: str | Path,
    name: str,
    record: dict[str, Any],
    tensors: dict[str, dict[str, torch.Tensor]],
    arrays: dict[str, dict[str, np.ndarray]] | None = None,
    keep: int = 3,
) -> Path:
    """Write checkpoint ``name`` under ``run/checkpoints`` atomically; keep the newest ``keep``.

    Raises :class:`CheckpointWriteError` (an ``OSError``) when anything fails; the previous
    checkpoints are then untouched and no temporary directory is left.
    """
    root = Path(run) / CHECKPOINTS
    final = root / name
    files: dict[str, bytes] = {
        RECORD: json.dumps({**record, "format_version": FORMAT_VERSION}, indent=1).encode()
    }
    for key, state in tensors.items():
        files[f"{key}.safetensors"] = save_tensors(
            {k: v.detach().cpu().contiguous() for k, v in state.items()}
        )
    for key, group in (arrays or {}).items():
        files[f"{key}.npz"] = _npz_bytes(group)
    manifest = {
        "format_version": FORMAT_VERSION,
        "files": {file: _sha256(data) for file, data in files.items()},
    }
    temporary: Path | None = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        temporary = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=root))
        for file, data in files.items():
            _write_file(temporary / file, data)
        _write_file(temporary / MANIFEST, json.dumps(manifest, indent=1).encode())
        _fsync_directory(temporary)
        if final.exists():
            shutil.rmtree(final)
        os.replace(temporary, final)
        temporary = None
        _fsync_directory(root)
    except OSError as error:
        raise CheckpointWriteError(
            f"could not write checkpoint {final}: {error}; the previous checkpoints are intact"
        ) from error
    finally:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)
    for old in list_checkpoints(run)[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(run: str | Path) -> list[Path]:
    """The checkpoints of ``run``, oldest first (by name; temporary directories excluded)."""
    root = Path(run) / CHECKPOINTS
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


def resolve(path: str | Path) -> Path:
    """A checkpoint directory: ``path`` itself if it holds a manifest, else the newest in the run."""
    path = Path(path)
    if (path / MANIFEST).exists():
        return path
    found = list_checkpoints(path)
    if not found:
        raise CheckpointCorruptError(
            f"no checkpoint in {path} (expected {path / CHECKPOINTS}/<name>/{MANIFEST})"
        )
    return found[-1]


def read_checkpoint(path: str | Path) -> Checkpoint:
    """Read and verify a checkpoint (or the newest of a run directory).

    Raises :class:`CheckpointCorruptError` naming the file for a missing or unreadable file, a
    sha256 mismatch, unparsable JSON or non-finite weights, and
    :class:`CheckpointIncompatibleError` for a checkpoint written by a newer format.
    """
    directory = resolve(path)
    manifest = _json(directory / MANIFEST)
    version = manifest.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointIncompatibleError(
            f"{directory} has format version {version!r}; this hybrid reads up to "
            f"{FORMAT_VERSION}: upgrade hybrid"
        )
    contents: dict[str, bytes] = {}
    for file, expected in manifest.get("files", {}).items():
        try:
            data = (directory / file).read_bytes()
        except OSError as error:
            raise CheckpointCorruptError(f"{directory / file}: cannot be read ({error})") from error
        actual = _sha256(data)
        if actual != expected:
            raise CheckpointCorruptError(
                f"{directory / file}: sha256 {actual} does not match the manifest's {expected}"
            )
        contents[file] = data
    if RECORD not in contents:
        raise CheckpointCorruptError(f"{directory}: the manifest lists no {RECORD}")
    record = _json_bytes(directory / RECORD, contents[RECORD])
    tensors, arrays = {}, {}
    for file, data in contents.items():
        stem = file.rsplit(".", 1)[0]
        if file.endswith(".safetensors"):
            tensors[stem] = _tensors(directory / file, data)
        elif file.endswith(".npz"):
            arrays[stem] = _arrays(directory / file, data)
    return Checkpoint(directory, record, tensors, arrays)


def _json(path: Path) -> dict[str, Any]:
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CheckpointCorruptError(f"{path}: cannot be read ({error})") from error
    return _json_bytes(path, data)


def _json_bytes(path: Path, data: bytes) -> dict[str, Any]:
    try:
        value = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointCorruptError(f"{path}: not valid JSON ({error})") from error
    if not isinstance(value, dict):
        raise CheckpointCorruptError(f"{path}: expected a JSON object")
    return value


def _tensors(path: Path, data: bytes) -> dict[str, torch.Tensor]:
    try:
        state = load_tensors(data)
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise CheckpointCorruptError(f"{path}: not a valid safetensors file ({error})") from error
    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointCorruptError(f"{path}: weight {name!r} holds NaN or inf")
    return state


def _arrays(path: Path, data: bytes) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except (ValueError, OSError) as error:
        raise CheckpointCorruptError(f"{path}: not a valid pickle-free .npz ({error})") from error


def check_compatible(record: dict[str, Any], expected: dict[str, Any], where: str) -> None:
    """Raise :class:`CheckpointIncompatibleError` listing every ``expected`` field (dotted paths
    into the record) whose value differs in ``record``."""
    differences = []
    for key, value in expected.items():
        found: Any = record
        for part in key.split("."):
            found = found.get(part) if isinstance(found, dict) else None
        if found != value:
            differences.append(f"{key}: checkpoint has {found!r}, expected {value!r}")
    if differences:
        raise CheckpointIncompatibleError(f"{where} is incompatible: " + "; ".join(differences))
