"""The base of the exact one-step models of :mod:`hybrid.envs` (an env's own equations as a
:class:`~hybrid.core.DynamicsModel`, what a learned or adapted model is compared with)."""

from __future__ import annotations

import torch


class ExactModel:
    """One member, on the CPU, in float32; subclasses set ``observation_size`` and
    ``action_size`` and predict the next observation with zero std."""

    ensemble_size = 1

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    @property
    def dtype(self) -> torch.dtype:
        return torch.float32
