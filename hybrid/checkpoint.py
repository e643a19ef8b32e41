"""Checkpoints: safetensors weights, a JSON record, ``.npz`` arrays, a sha256 manifest.

Layout of a run directory::

    RUN/checkpoints/iteration_0003/
        record.json          config, spaces, versions, counters, gate threshold (JSON)
        dynamics.safetensors policy.safetensors   weights and normaliser buffers
        buffer.npz           arrays (replay data), written with allow_pickle=False
        manifest.json        {"files": {name: sha256}, "sizes": {name: bytes}, "format_version": 2},
                             written first

:meth:`HybridAgent.save <hybrid.agent.HybridAgent.save>` writes one checkpoint folder of the
same layout (no ``buffer.npz``) wherever it is told, with the same atomic write.

A checkpoint is written into a fresh temporary directory beside the others, its manifest first
(so that even a save killed mid-write is provably hybrid's: :func:`unproven_folder`), every file
flushed and fsynced, then renamed into place in one ``os.replace`` and the parent fsynced. A
checkpoint that is replaced or pruned is first renamed out of the listing (``.replaced-*``,
``.trash-*``) and only then deleted. So a full disk leaves the previous checkpoints intact and
no temporary directory, and a process killed at any point of a save (SIGKILL, power loss)
leaves every listed checkpoint complete: the old newest or the new one loads. The next save
clears what a killed one left: a replaced checkpoint whose replacement never arrived goes back
in place, temporary and half-deleted directories are removed, each only once its manifest proves
it hybrid's (a deletion removes the manifest last). The newest ``keep`` are kept.
Reading verifies every file against the manifest before anything is parsed; nothing is ever
unpickled.

A checkpoint hybrid did not write is untrusted input (docs/trust.md). The
manifest's sha256 sums prove *integrity* (every file is the one the manifest lists: no torn
write, no bit rot), not *authenticity*: whoever can write the folder can rewrite the manifest.
So reading trusts nothing it reads: manifest names must be plain file names of the layout
above; only regular files are opened (never a symlink, a FIFO or a device), each size-checked
against :class:`ReadLimits` before it is read or hashed; ``.npz`` members must be stored
(uncompressed) ``.npy`` arrays whose headers match their sizes (no decompression bomb, no huge
shape); JSON is parsed within limits (``hybrid.json_limits``); only the parts the caller asks
for are read (an agent never reads the replay buffer); weights must have the dtype hybrid wrote
(:func:`check_weights_fit`). Listing sees only directories named like a checkpoint, not
symlinked, holding a manifest, in a ``checkpoints/`` that is no symlink: nothing else under
``checkpoints/`` is loaded or pruned.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import stat
import tempfile
import warnings
import zipfile
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from hybrid.errors import (
    CheckpointCorruptError,
    CheckpointIncompatibleError,
    CheckpointWriteError,
    ConfigError,
)
from hybrid.json_limits import parse_object

FORMAT_VERSION = 2
"""Bumped when the layout or the record changes (the versions: ``hybrid.record``). Older
versions are read (``hybrid.record.migrate`` brings their records up to date); newer ones are
refused."""

CHECKPOINTS = "checkpoints"
MANIFEST = "manifest.json"
RECORD = "record.json"
_TEMPORARY, _REPLACED, _TRASH = ".tmp-", ".replaced-", ".trash-"
"""Name prefixes (never listed) of a save in progress, of the checkpoint it replaces, and of a
checkpoint being deleted."""
CHECKPOINT_NAME = re.compile(r"iteration_[0-9]{4,}(?:_[a-z]+)?")
"""The names hybrid gives checkpoints (``iteration_0003``, ``iteration_0006_calibrated``)."""
_UNLISTED_NAME = re.compile(r"\.(tmp|replaced|trash)-(" + CHECKPOINT_NAME.pattern + r")-[a-z0-9_]{8}")
"""A save in progress, a replaced or a half-deleted checkpoint (``tempfile.mkdtemp`` suffix)."""
_FILE_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}\.(?:json|safetensors|npz)")
"""A file of a checkpoint: a plain name (no separator, no ``..``) of a kind hybrid writes."""
_MAX_FILES = 64


@dataclass(frozen=True)
class ReadLimits:
    """The largest file of each kind a checkpoint may hold (bytes); larger ones are refused
    from their size before they are read or hashed. Raise them for a run that needs it."""

    manifest: int = 1 << 20
    record: int = 16 << 20
    weights: int = 2 << 30
    """One ``.safetensors`` file."""
    arrays: int = 8 << 30
    """One ``.npz`` file (stored uncompressed, so also its arrays' total size)."""

    def of(self, file: str) -> int:
        """The limit of checkpoint file ``file``."""
        if file.endswith(".safetensors"):
            return self.weights
        if file.endswith(".npz"):
            return self.arrays
        return self.manifest if file == MANIFEST else self.record


@dataclass(frozen=True)
class Checkpoint:
    """A verified checkpoint, read into memory."""

    directory: Path
    format_version: int
    """The manifest's format version (the record is as that version wrote it)."""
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
    np.savez(buffer, **{name: np.asarray(value) for name, value in arrays.items()})  # type: ignore[arg-type]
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
    if not CHECKPOINT_NAME.fullmatch(name):
        raise ConfigError(f"checkpoint name {name!r} must match {CHECKPOINT_NAME.pattern}")
    root = Path(run) / CHECKPOINTS
    if root.is_symlink():
        raise CheckpointWriteError(
            f"{root} is a symlink (to {os.readlink(root)}): hybrid never writes through one"
        )
    try:
        root.mkdir(parents=True, exist_ok=True)
        clear_leftovers(root)
    except OSError as error:
        raise CheckpointWriteError(f"could not write checkpoint {root / name}: {error}") from error
    final = _write_folder(root / name, _checkpoint_files(record, tensors, arrays))
    for old in list_checkpoints(run)[:-keep] if keep > 0 else []:
        try:
            remove_checkpoint(old)
        except OSError as error:  # the new checkpoint is in place: an old one left is no failure
            warnings.warn(f"could not delete the old checkpoint {old}: {error}", stacklevel=2)
    return final


def write_checkpoint_folder(
    directory: str | Path, record: dict[str, Any], tensors: dict[str, dict[str, torch.Tensor]]
) -> Path:
    """Write one checkpoint folder at ``directory`` atomically (an agent's: no arrays),
    replacing a checkpoint folder already there. A path that exists and is not a checkpoint
    folder is refused (:class:`ConfigError`): nothing of the user's is overwritten."""
    final = Path(directory)
    if os.path.lexists(final) and not _is_checkpoint(final):
        raise ConfigError(f"{final} exists and is not a hybrid checkpoint folder: choose another path")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CheckpointWriteError(f"could not write checkpoint {final}: {error}") from error
    return _write_folder(final, _checkpoint_files(record, tensors, None))


def _checkpoint_files(
    record: dict[str, Any],
    tensors: dict[str, dict[str, torch.Tensor]],
    arrays: dict[str, dict[str, np.ndarray]] | None,
) -> dict[str, bytes]:
    """The files of a checkpoint, the manifest first."""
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
        "sizes": {file: len(data) for file, data in files.items()},
    }
    return {MANIFEST: json.dumps(manifest, indent=1).encode(), **files}


def _write_folder(final: Path, files: dict[str, bytes]) -> Path:
    """Write ``files`` (in order: the manifest first) into a fresh temporary folder beside
    ``final``, fsync, and rename it into place (replacing what was there only after the new one
    is complete)."""
    root = final.parent
    temporary: Path | None = None
    replaced: Path | None = None
    try:
        temporary = Path(tempfile.mkdtemp(prefix=f"{_TEMPORARY}{final.name}-", dir=root))
        for file, data in files.items():
            _write_file(temporary / file, data)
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
        _delete_folder(replaced)
    return final


def _unlist(checkpoint: Path, prefix: str) -> Path:
    """Rename ``checkpoint`` out of the listing (one atomic rename) before it is deleted, so
    that a save killed half-way through a deletion never leaves a half-deleted checkpoint listed."""
    unlisted = Path(tempfile.mkdtemp(prefix=f"{prefix}{checkpoint.name}-", dir=checkpoint.parent))
    os.replace(checkpoint, unlisted)
    return unlisted


def remove_checkpoint(checkpoint: Path) -> None:
    """Delete a checkpoint folder: renamed out of the listing first, then its files, the
    manifest last (so what a killed deletion leaves is still proven by its manifest)."""
    _delete_folder(_unlist(checkpoint, _TRASH))


def _delete_folder(folder: Path) -> None:
    """Unlink the files of a checkpoint-shaped ``folder``, its manifest last, then the folder;
    errors are ignored (the next save clears what is left)."""
    try:
        entries = sorted(os.listdir(folder), key=lambda name: name == MANIFEST)
        for name in entries:
            os.unlink(folder / name)
        os.rmdir(folder)
    except OSError:
        pass


def clear_leftovers(root: Path) -> None:
    """Clear what a killed save left behind: a checkpoint it was replacing goes back in place
    if its replacement never arrived (it was complete: nothing is deleted before the rename);
    temporary and half-deleted directories are removed. Only directories named as hybrid names
    them and proven by their manifest (:func:`unproven_folder`) are touched."""
    for path in root.iterdir():
        match = _UNLISTED_NAME.fullmatch(path.name)
        if match is None or unproven_folder(path) is not None:
            continue
        original = match.group(2)
        if match.group(1) == "replaced" and not os.path.lexists(root / original):
            os.replace(path, root / original)
        else:
            _delete_folder(path)


def unproven_folder(path: Path, limits: ReadLimits | None = None) -> str | None:
    """Why the folder ``path`` under ``checkpoints/`` is not provably a checkpoint hybrid wrote
    (or what a save or deletion of one left), or ``None`` when it is: a real folder (not a
    symlink) of regular files only, every one listed in its own manifest with its sha256
    matching. A save killed mid-write (``.tmp-*``) may hold one file shorter than the manifest's
    size for it (the one being written); a deletion killed half-way (``.trash-*``) a subset of
    the files (the manifest goes last); an emptied one nothing at all."""
    limits = limits or ReadLimits()
    try:
        if not stat.S_ISDIR(os.lstat(path).st_mode):
            return "not a folder (a symlink or a file)"
        names = os.listdir(path)
        if len(names) > _MAX_FILES + 1:
            return f"{len(names)} entries, more than a checkpoint has"
        match = _UNLISTED_NAME.fullmatch(path.name)
        kind = match.group(1) if match else None
        if not names:
            return None if kind in ("tmp", "trash") else "an empty folder"
        if any(not stat.S_ISREG(os.lstat(path / name).st_mode) for name in names):
            return "holds something other than regular files"
        if MANIFEST not in names:
            return f"no {MANIFEST}"
        manifest = _json_bytes(path / MANIFEST, _read_regular(path / MANIFEST, limits.manifest))
        listed = _manifest_files(path, manifest)
        stated = manifest.get("sizes")
        sizes: dict[str, Any] = stated if isinstance(stated, dict) else {}
        torn = 0
        for name in names:
            if name == MANIFEST:
                continue
            if name not in listed:
                return f"{name} is not in its manifest"
            data = _read_regular(path / name, limits.of(name))
            if _sha256(data) != listed[name]:
                size = sizes.get(name)
                if kind == "tmp" and torn == 0 and isinstance(size, int) and len(data) < size:
                    torn += 1  # the file a killed save was writing
                    continue
                return f"{name} does not match its manifest's sha256"
        if kind not in ("tmp", "trash") and set(names) != {*listed, MANIFEST}:
            return "files of its manifest are missing"
    except (OSError, CheckpointCorruptError) as error:
        return str(error)
    return None


def _is_checkpoint(path: Path) -> bool:
    """A real directory (not a symlink) holding a regular ``manifest.json``."""
    try:
        return stat.S_ISDIR(os.lstat(path).st_mode) and stat.S_ISREG(os.lstat(path / MANIFEST).st_mode)
    except OSError:
        return False


def list_checkpoints(run: str | Path) -> list[Path]:
    """The checkpoints of ``run``, oldest first (by name).

    Only directories named like a checkpoint (:data:`CHECKPOINT_NAME`), not symlinks, holding a
    manifest, in a ``checkpoints/`` that is not a symlink either, are listed: other folders a
    user keeps under ``checkpoints/`` are never loaded as the newest and never pruned. A
    checkpoint that a killed save was replacing is listed from where it waits
    (``.replaced-NAME-*``) until the next save puts it back.
    """
    root = Path(run) / CHECKPOINTS
    if root.is_symlink() or not root.is_dir():
        return []
    listed: dict[str, Path] = {}
    waiting: dict[str, Path] = {}
    for path in root.iterdir():
        if not _is_checkpoint(path):
            continue
        if CHECKPOINT_NAME.fullmatch(path.name):
            listed[path.name] = path
        else:
            match = _UNLISTED_NAME.fullmatch(path.name)
            if match is not None and match.group(1) == "replaced":
                waiting[match.group(2)] = path
    for name, path in waiting.items():
        listed.setdefault(name, path)
    return [listed[name] for name in sorted(listed)]


def resolve(path: str | Path) -> Path:
    """A checkpoint directory: ``path`` itself if it holds a manifest, else the newest in the run.

    A symlinked checkpoint directory is refused (:class:`CheckpointCorruptError`)."""
    path = Path(path)
    if (path / CHECKPOINTS).is_symlink():
        raise CheckpointCorruptError(
            f"{path / CHECKPOINTS} is a symlink (to {os.readlink(path / CHECKPOINTS)}): hybrid "
            "never loads through one; pass the checkpoint folder it points to"
        )
    if os.path.lexists(path / MANIFEST):
        if path.is_symlink():
            raise CheckpointCorruptError(
                f"{path} is a symlink to {os.readlink(path)}: pass the checkpoint folder itself"
            )
        return path
    found = list_checkpoints(path)
    if not found:
        raise CheckpointCorruptError(
            f"no checkpoint in {path} (expected {path / CHECKPOINTS}/<name>/{MANIFEST})"
        )
    return found[-1]


def read_checkpoint(
    path: str | Path, parts: Collection[str] | None = None, limits: ReadLimits | None = None
) -> Checkpoint:
    """Read and verify a checkpoint (or the newest of a run directory).

    Args:
        path: a checkpoint folder, or a run folder (its newest checkpoint).
        parts: the file stems to read besides the record where the manifest lists them
            (``("dynamics", "policy")``); ``None`` reads every file. The caller checks that
            the parts it needs are in :attr:`Checkpoint.tensors` / :attr:`Checkpoint.arrays`.
        limits: the largest file of each kind (:class:`ReadLimits`).

    Raises :class:`CheckpointCorruptError` naming the file for a manifest entry that is not a
    plain file name of the layout, a file that is missing, not a regular file, over its limit,
    unreadable or not matching its sha256, unparsable JSON or JSON over its limits, a malformed
    or compressed ``.npz`` and non-finite weights; :class:`CheckpointIncompatibleError` for a
    checkpoint written by a newer format.
    """
    limits = limits or ReadLimits()
    directory = resolve(path)
    manifest = _json_bytes(directory / MANIFEST, _read_regular(directory / MANIFEST, limits.manifest))
    found = manifest.get("format_version")
    version = found if isinstance(found, int) and not isinstance(found, bool) else -1
    if version > FORMAT_VERSION:
        raise CheckpointIncompatibleError(
            f"{directory} has format version {version}; this hybrid reads up to "
            f"{FORMAT_VERSION}: upgrade hybrid"
        )
    if version < 1:
        raise CheckpointIncompatibleError(
            f"{directory} has format version {found!r}, which no hybrid ever wrote "
            f"(versions 1 to {FORMAT_VERSION} are read)"
        )
    listed = _manifest_files(directory, manifest)
    if RECORD not in listed:
        raise CheckpointCorruptError(f"{directory}: the manifest lists no {RECORD}")
    wanted = [RECORD] + [
        file for file in listed if file != RECORD and (parts is None or _stem(file) in parts)
    ]
    contents: dict[str, bytes] = {}
    for file in wanted:
        data = _read_regular(directory / file, limits.of(file))
        actual, expected = _sha256(data), listed[file]
        if actual != expected:
            raise CheckpointCorruptError(
                f"{directory / file}: sha256 {actual} does not match the manifest's {expected}"
            )
        contents[file] = data
    record = _json_bytes(directory / RECORD, contents[RECORD])
    tensors, arrays = {}, {}
    for file, data in contents.items():
        if file.endswith(".safetensors"):
            tensors[_stem(file)] = _tensors(directory / file, data)
        elif file.endswith(".npz"):
            arrays[_stem(file)] = _arrays(directory / file, data)
    return Checkpoint(directory, version, record, tensors, arrays)


def _stem(file: str) -> str:
    return file.rsplit(".", 1)[0]


def _manifest_files(directory: Path, manifest: dict[str, Any]) -> dict[str, str]:
    """The manifest's ``{file name: sha256}``, every name a plain file name of the layout."""
    files = manifest.get("files")
    if not isinstance(files, dict) or len(files) > _MAX_FILES:
        raise CheckpointCorruptError(
            f"{directory / MANIFEST}: 'files' must map at most {_MAX_FILES} file names to sha256 sums"
        )
    for name, digest in files.items():
        if not (isinstance(name, str) and _FILE_NAME.fullmatch(name)) or name == MANIFEST:
            raise CheckpointCorruptError(
                f"{directory / MANIFEST}: {name!r} is not a checkpoint file name (a plain name "
                "ending .json, .safetensors or .npz; no path separators, no '..')"
            )
        if not (isinstance(digest, str) and re.fullmatch(r"[0-9a-f]{64}", digest)):
            raise CheckpointCorruptError(f"{directory / MANIFEST}: the sha256 of {name} is {digest!r}")
    return files


def _read_regular(path: Path, limit: int) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes; never follows
    a symlink, never blocks on a FIFO, never reads a device."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        descriptor = os.open(path, flags | getattr(os, "O_CLOEXEC", 0))
    except OSError as error:
        kind = "a symlink" if os.path.islink(path) else "unreadable"
        raise CheckpointCorruptError(f"{path}: cannot be read ({kind}: {error})") from error
    info = os.fstat(descriptor)
    if not stat.S_ISREG(info.st_mode) or info.st_size > limit:
        os.close(descriptor)
        if not stat.S_ISREG(info.st_mode):
            raise CheckpointCorruptError(f"{path}: not a regular file (a FIFO, a device or a folder)")
        raise CheckpointCorruptError(
            f"{path}: {info.st_size} bytes, over the {limit}-byte limit for this file "
            "(hybrid.checkpoint.ReadLimits)"
        )
    with os.fdopen(descriptor, "rb") as handle:
        try:
            data = handle.read(min(limit, info.st_size) + 1)  # never a buffer of the limit's size
        except OSError as error:
            raise CheckpointCorruptError(f"{path}: cannot be read ({error})") from error
    if len(data) > limit:
        raise CheckpointCorruptError(f"{path}: grew past its {limit}-byte limit while read")
    return data


def _json_bytes(path: Path, data: bytes) -> dict[str, Any]:
    """The JSON object in ``data``, parsed within :class:`~hybrid.json_limits.JsonLimits`."""
    try:
        return parse_object(data, str(path))
    except ConfigError as error:
        raise CheckpointCorruptError(str(error)) from error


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
    """The arrays of an ``.npz`` as ``np.savez`` writes it: stored (uncompressed) ``.npy``
    members, each header checked against the member's size before an array is allocated."""
    arrays = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = archive.infolist()
            if len(members) > _MAX_FILES:
                raise CheckpointCorruptError(f"{path}: {len(members)} arrays, at most {_MAX_FILES}")
            for member in members:
                name = member.filename.removesuffix(".npy")
                if member.compress_type != zipfile.ZIP_STORED or not member.filename.endswith(".npy"):
                    raise CheckpointCorruptError(
                        f"{path}: member {member.filename!r} is not a stored .npy array (hybrid "
                        "never compresses; a compressed member could be a decompression bomb)"
                    )
                with archive.open(member) as handle:
                    version = np.lib.format.read_magic(handle)
                    read_header = (
                        np.lib.format.read_array_header_1_0
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read_header(handle)
                    if dtype.hasobject:
                        raise CheckpointCorruptError(f"{path}: array {name!r} holds Python objects")
                    size = math.prod(shape) * dtype.itemsize
                    stored = member.file_size - handle.tell()
                    if size != stored:
                        raise CheckpointCorruptError(
                            f"{path}: array {name!r} declares shape {shape} ({size} bytes) but "
                            f"holds {stored} bytes"
                        )
                    handle.seek(0)
                    arrays[name] = np.lib.format.read_array(handle, allow_pickle=False)
    except CheckpointCorruptError:
        raise
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as error:
        raise CheckpointCorruptError(f"{path}: not a valid pickle-free .npz ({error})") from error
    return arrays


def check_weights_fit(expected: dict[str, torch.Tensor], stored: dict[str, torch.Tensor], where: str) -> None:
    """Raise :class:`CheckpointIncompatibleError` unless ``stored`` has exactly the tensor names
    and shapes of ``expected`` (a module's ``state_dict()``, e.g. built on the ``meta`` device),
    listing the first differences, and :class:`CheckpointCorruptError` naming the tensor unless
    each has the dtype ``expected`` has (the one hybrid wrote)."""
    shapes = {name: tuple(tensor.shape) for name, tensor in expected.items()}
    found = {name: tuple(tensor.shape) for name, tensor in stored.items()}
    problems = [f"{name} missing" for name in sorted(set(shapes) - set(found))]
    problems += [f"unexpected {name}" for name in sorted(set(found) - set(shapes))]
    problems += [
        f"{name} has shape {found[name]}, the architecture needs {shape}"
        for name, shape in shapes.items()
        if name in found and found[name] != shape
    ]
    if problems:
        raise CheckpointIncompatibleError(
            f"{where} does not fit the architecture: " + "; ".join(problems[:4])
        )
    for name, tensor in expected.items():
        if stored[name].dtype != tensor.dtype:
            raise CheckpointCorruptError(
                f"{where}: tensor {name!r} is stored as {stored[name].dtype}, but hybrid writes it as "
                f"{tensor.dtype} (a weight of another dtype is refused, never cast)"
            )
