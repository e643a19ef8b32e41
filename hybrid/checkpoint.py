"""Checkpoints: safetensors weights, a JSON record, ``.npz`` arrays, a sha256 manifest.

Layout of a run directory::

    RUN/checkpoints/iteration_0003/
        record.json          config, spaces, versions, counters, gate threshold (JSON)
        dynamics.safetensors policy.safetensors   weights and normaliser buffers
        buffer.npz           arrays (replay data), written with allow_pickle=False
        manifest.json        {"files": {name: sha256}, "format_version": 1}, written last

A checkpoint is written into a fresh temporary directory beside the others, every file
flushed and fsynced, then renamed into place in one ``os.replace`` and the parent fsynced. A
checkpoint that is replaced or pruned is first renamed out of the listing (``.replaced-*``,
``.trash-*``) and only then deleted. So a full disk leaves the previous checkpoints intact and
no temporary directory, and a process killed at any point of a save (SIGKILL, power loss)
leaves every listed checkpoint complete: the old newest or the new one loads. The next save
clears what a killed one left: a replaced checkpoint whose replacement never arrived goes back
in place, temporary and half-deleted directories are removed. The newest ``keep`` are kept.
Reading verifies every file against the manifest before anything is parsed; nothing is ever
unpickled.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
import warnings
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
"""Bumped when the layout or the record changes. Version 1 is the first: when there is a
version 2, :func:`read_checkpoint` migrates version 1 records on read; newer ones are refused."""

CHECKPOINTS = "checkpoints"
MANIFEST = "manifest.json"
RECORD = "record.json"
_TEMPORARY, _REPLACED, _TRASH = ".tmp-", ".replaced-", ".trash-"
"""Name prefixes (never listed) of a save in progress, of the checkpoint it replaces, and of a
checkpoint being deleted."""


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
    replaced: Path | None = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        _remove_leftovers(root)
        temporary = Path(tempfile.mkdtemp(prefix=f"{_TEMPORARY}{name}-", dir=root))
        for file, data in files.items():
            _write_file(temporary / file, data)
        _write_file(temporary / MANIFEST, json.dumps(manifest, indent=1).encode())
        _fsync_directory(temporary)
        replaced = _unlist(final, _REPLACED) if final.exists() else None
        os.replace(temporary, final)
        temporary = None
        _fsync_directory(root)
    except BaseException as error:  # also KeyboardInterrupt: the same name goes back in place
        if replaced is not None and not final.exists():
            os.replace(replaced, final)
        if not isinstance(error, OSError):
            raise
        raise CheckpointWriteError(
            f"could not write checkpoint {final}: {error}; the previous checkpoints are intact"
        ) from error
    finally:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)
    if replaced is not None:
        shutil.rmtree(replaced, ignore_errors=True)
    for old in list_checkpoints(run)[:-keep] if keep > 0 else []:
        try:
            shutil.rmtree(_unlist(old, _TRASH), ignore_errors=True)
        except OSError as error:  # the new checkpoint is in place: an old one left is no failure
            warnings.warn(f"could not delete the old checkpoint {old}: {error}", stacklevel=2)
    return final


def _unlist(checkpoint: Path, prefix: str) -> Path:
    """Rename ``checkpoint`` out of the listing (one atomic rename) before it is deleted, so
    that a save killed half-way through a deletion never leaves a half-deleted checkpoint listed."""
    unlisted = Path(tempfile.mkdtemp(prefix=f"{prefix}{checkpoint.name}-", dir=checkpoint.parent))
    os.replace(checkpoint, unlisted)
    return unlisted


def _remove_leftovers(root: Path) -> None:
    """Clear what a killed save left behind: a checkpoint it was replacing goes back in place
    if its replacement never arrived (it was complete: nothing is deleted before the rename);
    temporary and half-deleted directories are removed."""
    for path in root.iterdir():
        if not path.is_dir():
            continue
        original = _replaced_name(path)
        if original is not None and not (root / original).exists():
            os.replace(path, root / original)
        elif path.name.startswith((_TEMPORARY, _REPLACED, _TRASH)):
            shutil.rmtree(path, ignore_errors=True)


def _replaced_name(path: Path) -> str | None:
    """The checkpoint name of a ``.replaced-NAME-XXXXXXXX`` directory (else ``None``)."""
    if not path.name.startswith(_REPLACED):
        return None
    return path.name[len(_REPLACED) :].rsplit("-", 1)[0]


def list_checkpoints(run: str | Path) -> list[Path]:
    """The checkpoints of ``run``, oldest first (by name; temporary directories excluded).

    A checkpoint that a killed save was replacing is listed from where it waits
    (``.replaced-NAME-*``) until the next save puts it back.
    """
    root = Path(run) / CHECKPOINTS
    if not root.is_dir():
        return []
    directories = [p for p in root.iterdir() if p.is_dir()]
    listed = {p.name: p for p in directories if not p.name.startswith(".")}
    for path in directories:
        original = _replaced_name(path)
        if original is not None:
            listed.setdefault(original, path)
    return [listed[name] for name in sorted(listed)]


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
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise CheckpointIncompatibleError(
            f"{directory} has format version {version}; this hybrid reads up to "
            f"{FORMAT_VERSION}: upgrade hybrid"
        )
    if not isinstance(version, int) or version < 1:
        raise CheckpointIncompatibleError(
            f"{directory} has format version {version!r}, which no hybrid ever wrote "
            f"(versions 1 to {FORMAT_VERSION} are read)"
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
