"""Layers shared by the ensemble, the policy and the value: the batched affine map of ``E``
members and the per-feature standardisation whose statistics are saved with the weights."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from hybrid.errors import InputError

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


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps applied as one batched matmul: ``(E, B, in) -> (E, B, out)``."""

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        weight = torch.empty(ensemble_size, in_features, out_features).uniform_(-bound, bound)
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        """``x (E, B, in)`` -> ``(E, B, out)``."""
        return torch.baddbmm(self.bias, x, self.weight)


def refit_input_statistics(
    normalizer: Normalizer, first_layer: EnsembleLinear, mean: Tensor, std: Tensor
) -> None:
    """Install new statistics ``mean, std (in,)`` in ``normalizer`` and adjust ``first_layer``
    (which reads its output) so that the layer's output is unchanged for every input.

    Recomputing the statistics of a trained network without this silently breaks its weights.
    """
    with torch.no_grad():
        old_mean, old_std = normalizer.mean, normalizer.std
        first_layer.bias.add_((((mean - old_mean) / old_std) @ first_layer.weight).unsqueeze(1))
        first_layer.weight.mul_((std / old_std)[None, :, None])
    normalizer.set_statistics(mean, std)
