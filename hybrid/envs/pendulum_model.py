"""Gymnasium's Pendulum-v1 equations in torch: the exact model of the pendulum and of its
heavier variant (``hybrid/PendulumHeavy-v1``), a :class:`~hybrid.core.DynamicsModel` a learned
or adapted one is compared with.

On the observation ``(cos theta, sin theta, theta_dot)``, with the env's constants::

    theta_dot' = clip(theta_dot + (3 g / (2 l) sin theta + 3 / (m l^2) u) dt, -8, 8)
    theta'     = theta + theta_dot' dt,        u = clip(u, -2, 2)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from hybrid.core import Prediction
from hybrid.envs.exact_model import ExactModel
from hybrid.errors import ConfigError

MAX_SPEED, MAX_TORQUE = 8.0, 2.0
"""Pendulum-v1's velocity and torque bounds."""


class PendulumEquations(ExactModel):
    """The exact one-step model of Pendulum-v1 with bob mass ``mass`` (set :attr:`mass` to
    switch worlds mid-episode); one member, zero predicted std, no learned reward.

    Args:
        mass: the bob's mass ``m`` (Pendulum-v1: 1; ``hybrid/PendulumHeavy-v1`` after its change: 1.5).
        length: ``l``.
        gravity: ``g``.
        dt: the step.
    """

    observation_size, action_size = 3, 1

    def __init__(
        self, mass: float = 1.0, length: float = 1.0, gravity: float = 10.0, dt: float = 0.05
    ) -> None:
        for name, value in (("mass", mass), ("length", length), ("dt", dt)):
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"PendulumEquations.{name} must be finite and > 0, got {value!r}")
        self.mass, self.length, self.gravity, self.dt = mass, length, gravity, dt

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """``obs (B, S)`` or ``(1, B, S)``, ``action`` alike -> the next observation as the mean
        ``(1, B, S)``, zero std."""
        obs, action = obs.to(self.dtype), action.to(self.dtype)
        angle = torch.atan2(obs[..., 1], obs[..., 0])
        torque = action[..., 0].clamp(-MAX_TORQUE, MAX_TORQUE)
        acceleration = 3 * self.gravity / (2 * self.length) * torch.sin(angle)
        acceleration = acceleration + 3.0 / (self.mass * self.length**2) * torque
        velocity = (obs[..., 2] + acceleration * self.dt).clamp(-MAX_SPEED, MAX_SPEED)
        angle = angle + velocity * self.dt
        mean = torch.stack([torch.cos(angle), torch.sin(angle), velocity], dim=-1)
        if mean.ndim == 2:
            mean = mean.unsqueeze(0)
        return Prediction(mean, torch.zeros_like(mean), None)
