"""Dynamics models with known behaviour, for testing planners."""

from __future__ import annotations

import math
import time

import torch
from torch import Tensor

from hybrid.core import Prediction
from hybrid.linear_dynamics import LinearDynamics


class ScaledEnsemble:
    """``E`` members: member ``e`` steps ``next = obs + (1 + 0.5 e) * action`` (``S = A``); its
    learned reward is ``-|next|^2``. Members disagree wherever the action is not zero."""

    def __init__(self, size: int, ensemble_size: int) -> None:
        self.observation_size = self.action_size = size
        self.ensemble_size = ensemble_size
        self.device, self.dtype = torch.device("cpu"), torch.float64
        self.gains = 1.0 + 0.5 * torch.arange(ensemble_size, dtype=torch.float64)

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        E = self.ensemble_size
        obs = obs.to(self.dtype).expand(E, *obs.shape[-2:])
        action = action.to(self.dtype).expand(E, *action.shape[-2:])
        mean = obs + self.gains[:, None, None] * action
        return Prediction(mean, torch.zeros_like(mean), -(mean**2).sum(-1))


class RewardingLinearDynamics(LinearDynamics):
    """An exact linear model that also "learns" a reward: ``reward(obs, action, next_obs)``."""

    def __init__(self, model, reward) -> None:
        super().__init__(model)
        self.reward = reward

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        prediction = super().predict(obs, action)
        E = prediction.mean.shape[0]
        obs, action = obs.to(self.dtype), action.to(self.dtype)
        reward = self.reward(
            obs.expand(E, *obs.shape[-2:]), action.expand(E, *action.shape[-2:]), prediction.mean
        )
        return Prediction(prediction.mean, prediction.std, reward)


class PoisonedDynamics(LinearDynamics):
    """Predicts NaN next states for any action above ``threshold`` (``-inf`` for all actions)."""

    def __init__(self, model, threshold: float = -math.inf) -> None:
        super().__init__(model)
        self.threshold = threshold

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        prediction = super().predict(obs, action)
        poisoned = (action.to(self.dtype) > self.threshold).any(dim=-1)
        mean = torch.where(poisoned[..., None], torch.full_like(prediction.mean, math.nan), prediction.mean)
        return Prediction(mean, prediction.std, None)


class SleepingDynamics(LinearDynamics):
    """An exact linear model that sleeps ``seconds`` in every call (a slow model)."""

    def __init__(self, model, seconds: float) -> None:
        super().__init__(model)
        self.seconds = seconds

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        time.sleep(self.seconds)
        return super().predict(obs, action)


class KnownValue:
    """A value with known members: member ``e`` is ``function(obs) + offsets[e]``; ``discount``
    may be 1 (nothing the learned ``ValueEnsemble`` allows, but a test of "adds nothing")."""

    def __init__(self, observation_size: int, function, discount: float = 0.9, offsets=(0.0,)) -> None:
        self.observation_size, self.discount = observation_size, discount
        self.function = function
        self.offsets = torch.as_tensor(offsets, dtype=torch.float64)
        self.ensemble_size = len(self.offsets)

    def values(self, obs: Tensor) -> Tensor:
        base = self.function(obs.to(torch.float64))
        return base.unsqueeze(0) + self.offsets.reshape(-1, *([1] * base.ndim))
