"""Layers shared by the ensemble and the policy."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from hybrid.models.normalizer import Normalizer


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
