"""A probabilistic ensemble of dynamics models in the manner of PETS (Chua et al., 2018).

Each of ``E`` members is an MLP from ``[obs, action]`` to a Gaussian over the change of
observation and the reward (mean and log-variance), plus a termination logit where the env can
terminate. All members run as one batched matmul per layer (weights ``(E, in, out)``), never a
Python loop over members. Inputs and targets are standardised by :class:`Normalizer` buffers,
saved with the weights. The log-variance is soft-bounded by learned per-member, per-output
minimum and maximum, as in PETS, so the predicted variance can neither explode nor collapse.

Shapes: ``S`` observation size, ``A`` action size, ``E`` members, ``B`` batch, ``T`` targets
(``S`` observation changes, plus one reward when it is learned).
"""

from __future__ import annotations

import itertools
import typing
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional

from hybrid.core import Prediction
from hybrid.errors import ConfigError, InputError
from hybrid.models.device import resolve_device
from hybrid.models.fitting import FitConfig, TransitionData, fit_ensemble
from hybrid.models.layers import EnsembleLinear, Normalizer, refit_input_statistics
from hybrid.models.limits import check_network


@dataclass(frozen=True)
class EnsembleConfig:
    """Architecture of :class:`EnsembleDynamics`."""

    ensemble_size: int = 5
    """Number of members ``E``."""
    hidden_size: int = 200
    """Width of every hidden layer."""
    hidden_layers: int = 3
    """Number of hidden layers (SiLU activations)."""
    learn_reward: bool = True
    """Predict the reward too (needed where the env's reward is not known to ``hybrid.tasks``)."""
    learn_termination: bool = False
    """Predict a termination probability (for envs that terminate and are not known)."""
    initial_min_log_variance: float = -10.0
    """Initial lower soft bound of the log-variance, in normalised target units."""
    initial_max_log_variance: float = 0.5
    """Initial upper soft bound of the log-variance, in normalised target units."""
    device: str = "auto"
    """``"auto"`` (CUDA when available, else CPU), or a torch device string."""

    def __post_init__(self) -> None:
        check_network(self, "ensemble_size")
        low, high = self.initial_min_log_variance, self.initial_max_log_variance
        largest = float(torch.finfo(torch.float32).max)  # the bounds are float32 parameters
        if not (abs(low) <= largest and abs(high) <= largest and low < high):
            raise ConfigError(
                "need finite (float32) initial_min_log_variance < initial_max_log_variance, "
                f"got {low}, {high}"
            )


class EnsembleDynamics(nn.Module):
    """``E`` probabilistic MLPs predicting the next observation, the reward and termination.

    Args:
        observation_size: ``S``.
        action_size: ``A``.
        config: the architecture.

    Use :meth:`predict` to step and :meth:`fit` to train.
    """

    def __init__(self, observation_size: int, action_size: int, config: EnsembleConfig | None = None) -> None:
        super().__init__()
        for name, size in (("observation_size", observation_size), ("action_size", action_size)):
            if not (isinstance(size, int) and size >= 1):
                raise ConfigError(f"{name} must be an integer >= 1, got {size!r}")
        self.config = config if config is not None else EnsembleConfig()
        self.observation_size, self.action_size = observation_size, action_size
        self.ensemble_size = self.config.ensemble_size
        self.target_size = observation_size + int(self.config.learn_reward)
        E, width = self.config.ensemble_size, self.config.hidden_size
        sizes = [observation_size + action_size] + [width] * self.config.hidden_layers
        self.hidden = nn.ModuleList(EnsembleLinear(E, a, b) for a, b in itertools.pairwise(sizes))
        outputs = 2 * self.target_size + int(self.config.learn_termination)
        self.head = EnsembleLinear(E, width, outputs)
        self.min_log_variance = nn.Parameter(
            torch.full((E, 1, self.target_size), self.config.initial_min_log_variance)
        )
        self.max_log_variance = nn.Parameter(
            torch.full((E, 1, self.target_size), self.config.initial_max_log_variance)
        )
        self.input_normalizer = Normalizer(observation_size + action_size)
        self.target_normalizer = Normalizer(self.target_size)
        self.to(resolve_device(self.config.device))

    @property
    def device(self) -> torch.device:
        """Where the weights live."""
        return self.head.weight.device

    @property
    def dtype(self) -> torch.dtype:
        """The weights' dtype (inputs are cast to it)."""
        return self.head.weight.dtype

    def forward(self, normalized_inputs: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Normalised ``(E, B, S + A)`` -> ``mean (E, B, T)``, ``log_variance (E, B, T)``
        (both in normalised target units) and termination logits ``(E, B)`` or ``None``."""
        h = normalized_inputs
        in_place = not torch.is_grad_enabled()  # planning: no new activation buffer per layer
        for layer in self.hidden:
            h = functional.silu(layer(h), inplace=in_place)
        out = self.head(h)
        T = self.target_size
        mean, raw_log_variance = out[..., :T], out[..., T : 2 * T]
        log_variance = self.max_log_variance - functional.softplus(self.max_log_variance - raw_log_variance)
        log_variance = self.min_log_variance + functional.softplus(log_variance - self.min_log_variance)
        logits = out[..., 2 * T] if self.config.learn_termination else None
        return mean, log_variance, logits

    def normalized_inputs(self, obs: Tensor, action: Tensor) -> Tensor:
        """``obs (B, S)`` or ``(E, B, S)``, ``action`` likewise -> ``(E, B, S + A)`` normalised."""
        E, S, A = self.ensemble_size, self.observation_size, self.action_size
        if obs.shape[-1:] != (S,) or action.shape[-1:] != (A,) or obs.ndim not in (2, 3):
            raise InputError(
                f"expected obs (B, {S}) or ({E}, B, {S}) and action (B, {A}) or ({E}, B, {A}), "
                f"got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        obs, action = obs.to(self.dtype), action.to(self.dtype)
        if obs.ndim == 2:
            obs = obs.expand(E, *obs.shape)
        if action.ndim == 2:
            action = action.expand(E, *action.shape)
        if obs.shape[:2] != action.shape[:2] or obs.shape[0] != E:
            raise InputError(f"obs {tuple(obs.shape)} and action {tuple(action.shape)} must share (E={E}, B)")
        return self.input_normalizer(torch.cat([obs, action], dim=-1))

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """One step for every member.

        ``obs (B, S)`` and ``action (B, A)`` give every member the same inputs; ``(E, B, S)`` and
        ``(E, B, A)`` give member ``e`` its own row ``e`` (each member propagates its own
        particles). Returns means and stds of shape ``(E, B, S)``, reward and termination
        probability of shape ``(E, B)``.
        """
        mean, log_variance, logits = self(self.normalized_inputs(obs, action))
        scale = self.target_normalizer.std
        target_mean = self.target_normalizer.denormalize(mean)
        target_std = torch.exp(0.5 * log_variance) * scale
        S = self.observation_size
        obs = obs.to(self.dtype)
        next_obs = (obs if obs.ndim == 3 else obs.unsqueeze(0)) + target_mean[..., :S]
        reward = target_mean[..., S] if self.config.learn_reward else None
        terminated = torch.sigmoid(logits) if logits is not None else None
        return Prediction(next_obs, target_std[..., :S], reward, terminated)

    def renormalize(
        self, input_mean: Tensor, input_std: Tensor, target_mean: Tensor, target_std: Tensor
    ) -> None:
        """Install new normaliser statistics and adjust the first and last layers so that the
        ensemble computes exactly the same function as before (up to rounding).

        Recomputing the statistics of a trained model without this silently breaks its weights
        (and early stopping then keeps the broken ones).
        """
        first = typing.cast(EnsembleLinear, self.hidden[0])
        refit_input_statistics(self.input_normalizer, first, input_mean, input_std)
        with torch.no_grad():
            T = self.target_size
            old_target_mean, old_target_std = self.target_normalizer.mean, self.target_normalizer.std
            ratio = old_target_std / target_std
            self.head.weight[..., :T] *= ratio
            self.head.bias[..., :T] = (
                self.head.bias[..., :T] * old_target_std + old_target_mean - target_mean
            ) / target_std
            shift = 2.0 * torch.log(ratio)
            self.head.bias[..., T : 2 * T] += shift
            self.min_log_variance.add_(shift)
            self.max_log_variance.add_(shift)
        self.target_normalizer.set_statistics(target_mean, target_std)

    def fit(self, transitions: TransitionData, config: FitConfig | None = None) -> dict[str, float]:
        """Train on ``transitions`` and return metrics; see :func:`hybrid.models.fitting.fit_ensemble`."""
        return fit_ensemble(self, transitions, config if config is not None else FitConfig())
