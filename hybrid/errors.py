"""The project's error types, imported by every layer (the models too; this module imports nothing).

Every error ``hybrid`` raises on purpose subclasses :class:`HybridError` and the builtin a
caller would reach for first (``ValueError`` for bad values, ``TypeError`` for bad types,
``OSError`` for files), so ``except ValueError`` keeps working and ``except HybridError`` catches
only ours. Messages say what was expected, what came, and what to do.
"""

from __future__ import annotations


class HybridError(Exception):
    """Base class of every error raised on purpose by ``hybrid``."""


class ConfigError(HybridError, ValueError):
    """A configuration or constructor argument is invalid (shape, bound, definiteness)."""


class InputError(HybridError, ValueError):
    """An argument of a call at run time is invalid: wrong shape, NaN or inf."""


class ObservationError(InputError):
    """An observation is not finite or has the wrong shape."""


class ObservationTypeError(HybridError, TypeError):
    """An observation cannot be read as real numbers (object, string, complex)."""


class NoValidActionError(HybridError, RuntimeError):
    """Neither the planner, the previous plan nor the policy produced a finite action."""


class CheckpointError(HybridError, OSError):
    """Base of the checkpoint errors."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint file is missing, truncated, altered (sha256 mismatch) or holds non-finite weights."""


class CheckpointIncompatibleError(HybridError, ValueError):
    """A checkpoint belongs to another env or configuration; the message lists the differing fields."""


class CheckpointWriteError(CheckpointError):
    """A checkpoint could not be written; the previous checkpoint is intact."""


class EnvFailureError(HybridError, RuntimeError):
    """The env raised on too many consecutive steps; training stopped (its last round is saved)."""


class OutputError(HybridError, OSError):
    """An output folder or file cannot be written (checked before the work starts)."""


class RunFolderError(HybridError, OSError):
    """A run folder is locked by another process, holds another run or other files, or is not
    a run where one is expected (``--resume``)."""


class ConcurrentUseError(HybridError, RuntimeError):
    """One ``HybridAgent`` was called from a second thread during an episode (it holds one
    episode's state: make one agent per thread)."""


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
