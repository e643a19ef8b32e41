"""An exact linear :class:`~hybrid.core.DynamicsModel`: a one-member "ensemble" of a
:class:`~hybrid.mpc.LinearModel` whose state is the observation.

For tests and for envs whose dynamics are known to be linear (the drone's
:meth:`~hybrid.envs.drone.DroneAltitudeEnv.observation_model`): a planner run on it must agree
with :class:`~hybrid.mpc.LinearMPC` on the same problem.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hybrid.core import Prediction
from hybrid.errors import ConfigError, InputError
from hybrid.models.device import resolve_device
from hybrid.mpc import LinearModel


class LinearDynamics:
    """``next_obs = A obs + B action + c`` with zero predicted std, one member, no learned reward.

    Args:
        model: a time-invariant :class:`LinearModel` (its ``C`` and ``D`` are not used: the
            state is the observation).
        dtype: the dtype of the matrices and of every prediction.
        device: ``"auto"`` or a torch device string.
    """

    ensemble_size = 1

    def __init__(self, model: LinearModel, dtype: torch.dtype = torch.float64, device: str = "auto") -> None:
        if model.horizon is not None:
            raise ConfigError("LinearDynamics needs a time-invariant model (A, B, c constant)")
        self.model = model
        self.observation_size, self.action_size = model.nx, model.nu
        self._device = resolve_device(device)
        self._dtype = dtype
        self.A = torch.tensor(model.A, dtype=dtype, device=self._device)
        self.B = torch.tensor(model.B, dtype=dtype, device=self._device)
        self.c = torch.tensor(model.c, dtype=dtype, device=self._device)

    @property
    def device(self) -> torch.device:
        """Where the matrices live."""
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        """The matrices' dtype."""
        return self._dtype

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """``obs (B, S)`` or ``(1, B, S)``, ``action (B, A)`` or ``(1, B, A)`` -> ``(1, B, S)``."""
        if obs.shape[-1:] != (self.observation_size,) or action.shape[-1:] != (self.action_size,):
            raise InputError(
                f"expected obs (..., {self.observation_size}) and action (..., {self.action_size}), "
                f"got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        obs, action = obs.to(self._dtype), action.to(self._dtype)
        next_obs = obs @ self.A.T + action @ self.B.T + self.c
        if next_obs.ndim == 2:
            next_obs = next_obs.unsqueeze(0)
        return Prediction(mean=next_obs, std=torch.zeros_like(next_obs), reward=None, terminated=None)
