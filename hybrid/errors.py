"""The project's error types (defined in :mod:`hybrid.models.errors`, the lowest layer).

Every error ``hybrid`` raises on purpose subclasses :class:`HybridError` and the builtin a
caller would reach for first (``ValueError`` for bad values, ``TypeError`` for bad types,
``OSError`` for files), so ``except ValueError`` keeps working and ``except HybridError`` catches
only ours.
"""

from __future__ import annotations

from hybrid.models.errors import (
    CheckpointCorruptError,
    CheckpointError,
    CheckpointIncompatibleError,
    CheckpointWriteError,
    ConcurrentUseError,
    ConfigError,
    EnvFailureError,
    HybridError,
    InputError,
    NoValidActionError,
    ObservationError,
    ObservationTypeError,
    OutputError,
    RunFolderError,
)

__all__ = [
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointIncompatibleError",
    "CheckpointWriteError",
    "ConcurrentUseError",
    "ConfigError",
    "EnvFailureError",
    "HybridError",
    "InputError",
    "NoValidActionError",
    "ObservationError",
    "ObservationTypeError",
    "OutputError",
    "RunFolderError",
]
