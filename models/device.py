"""``device="auto"``: the one place a torch device is chosen."""

from __future__ import annotations

import torch

from hybrid.errors import ConfigError


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; any other string as torch reads it.

    Raises :class:`ConfigError` (one line) for a string torch cannot read and for a CUDA or
    MPS device this machine does not have.
    """
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ConfigError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}") from error
    if chosen.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if (chosen.index is not None and chosen.index >= count) or count == 0:
            raise ConfigError(
                f"device {device!r} is not available: this machine has {count} CUDA device(s) "
                f"(torch {torch.__version__}); use device='auto' or 'cpu'"
            )
    if chosen.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device {device!r} is not available on this machine; use 'auto' or 'cpu'")
    return chosen


def set_threads(count: int) -> int:
    """Run torch's intra-op work on ``count`` threads in this process (the CLIs' ``--threads``,
    default 1) and return the count now in force.

    One thread per process is hybrid's default: on a shared machine torch's default of one
    thread per core made a CEM plan 40x slower whenever another process ran, and results
    differ with the thread count (floating-point sums are split differently), so a run records
    the count it used. Call this once, before the work, from Python (``hybrid.set_threads(1)``).
    """
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"threads must be an integer >= 1, got {count!r}")
    torch.set_num_threads(count)
    return torch.get_num_threads()
