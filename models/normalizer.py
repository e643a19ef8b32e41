"""Per-feature standardisation whose statistics are buffers, saved with the weights."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hybrid.models.errors import InputError

_MIN_STD = 1e-6
"""Features whose standard deviation is below this (constants) are divided by 1 instead."""


class Normalizer(nn.Module):
    """``(x - mean) / std`` per feature; the identity until :meth:`fit` is called.

    ``mean (D,)``, ``std (D,)`` and ``fitted ()`` are buffers, so ``state_dict`` round-trips
    them with the weights of the module that owns the normaliser.
    """

    mean: Tensor
    std: Tensor
    fitted: Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))
        self.register_buffer("fitted", torch.tensor(False))

    def statistics(self, data: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean (D,), std (D,))`` of ``data (B, D)``, constant features given std 1."""
        if data.ndim != 2 or data.shape[1] != self.mean.shape[0] or data.shape[0] < 1:
            raise InputError(
                f"expected data of shape (B >= 1, {self.mean.shape[0]}), got {tuple(data.shape)}"
            )
        mean = data.mean(dim=0)
        std = data.std(dim=0, unbiased=False)
        return mean, torch.where(std < _MIN_STD, torch.ones_like(std), std)

    def set_statistics(self, mean: Tensor, std: Tensor) -> None:
        """Replace the statistics (the caller keeps any dependent weights consistent)."""
        self.mean.copy_(mean)
        self.std.copy_(std)
        self.fitted.fill_(True)

    def forward(self, x: Tensor) -> Tensor:
        """``(..., D)`` -> ``(..., D)`` standardised."""
        return (x - self.mean) / self.std

    def denormalize(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`forward`: ``(..., D)`` -> ``(..., D)``."""
        return x * self.std + self.mean
