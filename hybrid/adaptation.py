"""Online adaptation: the dynamics model learns the changed world within the episode.

:class:`AdaptiveDynamics` wraps a trained :class:`~hybrid.core.DynamicsModel` and adds a
residual fitted to the last ``window`` real transitions of the episode: offset-free MPC for a
learned model. Each transition ``(s, a, s')`` gives the residual ``r = s' - mean_e f_e(s, a)``
of the *trained* model (never of the adapted one, so the fit cannot chase itself), and

- ``kind="bias"``: the residual is their mean, an additive disturbance per state dimension
  (the primer's affine term ``c`` corrected: a constant force, a bias in the drift);
- ``kind="linear"``: a ridge regression ``r ~ W [s, a] + b`` on the window (columns
  standardised, ``b`` unpenalised): a disturbance that depends on the state and the action (a
  heavier body scales the action's effect), offset-free MPC with a linear residual model.

Every member's predicted mean gets the same residual (the ensemble's spread, and with it
disagreement, is the trained model's); the std, the learned reward and termination heads are
the trained model's. The planners and the imagined proposal use the adapted model when they are
built on the wrapper (``HybridAgent.from_checkpoint(..., adaptation=...)`` does so).

Guards: a transition with a non-finite entry never enters the window; a fit whose residual is
not finite is dropped (the previous residual stays) and :attr:`AdaptiveDynamics.last_reason`
says why; the trained model's weights are never touched, so :meth:`AdaptiveDynamics.reset`
(at every episode start unless ``keep_across_episodes``) restores its predictions bit for bit.
Fitting is closed-form and deterministic: the same transitions give the same residual.

Shapes: ``S`` observation size, ``A`` action size, ``E`` members, ``B`` batch, ``M`` window.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Prediction
from hybrid.errors import ConfigError, InputError
from hybrid.models.limits import check_count

MAX_WINDOW = 100_000
"""The longest adaptation window a config takes."""


@dataclass(frozen=True)
class AdaptationConfig:
    """How :class:`AdaptiveDynamics` adapts (see the module docstring)."""

    kind: Literal["bias", "linear"] = "bias"
    """``bias``: a constant disturbance per state dimension; ``linear``: a ridge-regressed
    residual linear in the state and the action."""
    window: int = 32
    """``M``: the last real transitions the residual is fitted to (GrBAL/ReBAL: 16-32)."""
    ridge: float = 1.0
    """``linear``: the ridge penalty per window row on the standardised coefficients (large:
    towards ``bias``)."""
    trigger: float = 0.0
    """Refit only once a transition's surprise (``Proposal.surprise``, the trained-and-adapted
    model's normalised miss) exceeds this; 0 refits after every transition. Once triggered it
    refits every step until :meth:`AdaptiveDynamics.reset`."""
    budget_ms: float = 2.0
    """A refit's time budget: after a refit of ``t`` ms the next ``ceil(t / budget_ms) - 1``
    transitions only join the window (adaptation costs at most about this per step)."""
    keep_across_episodes: bool = False
    """Keep the window and the residual when an episode starts (a world that stays changed)."""

    def __post_init__(self) -> None:
        if self.kind not in ("bias", "linear"):
            raise ConfigError(f"AdaptationConfig.kind must be 'bias' or 'linear', got {self.kind!r}")
        check_count("AdaptationConfig", "window", self.window, MAX_WINDOW)
        for name in ("ridge", "trigger", "budget_ms"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"AdaptationConfig.{name} must be finite and >= 0, got {value!r}")
        if self.budget_ms == 0.0:
            raise ConfigError("AdaptationConfig.budget_ms must be > 0")


_MIN_STD = 1e-6
"""Window columns whose std is below this are not standardised (constant columns)."""


class AdaptiveDynamics:
    """A :class:`~hybrid.core.DynamicsModel` whose predicted means carry a residual fitted to
    the episode's last transitions (module docstring). Feed it the real transitions with
    :meth:`observe` (the agent does, for one env), start an episode with :meth:`reset`.

    Args:
        model: the trained model (not modified).
        config: how to adapt.
    """

    def __init__(self, model: DynamicsModel, config: AdaptationConfig | None = None) -> None:
        if not isinstance(model, DynamicsModel):
            raise ConfigError(f"AdaptiveDynamics wraps a DynamicsModel, got {type(model).__name__}")
        self.base, self.config = model, config if config is not None else AdaptationConfig()
        self.observation_size, self.action_size = model.observation_size, model.action_size
        self.ensemble_size = model.ensemble_size
        self._inputs: deque[Tensor] = deque(maxlen=self.config.window)
        self._residuals: deque[Tensor] = deque(maxlen=self.config.window)
        self._fit: tuple[Tensor, Tensor, Tensor, Tensor] | None = None
        """``(input mean (S + A,), input std (S + A,), W (S + A, S), b (S,))``; ``None``: no residual."""
        self._skip = 0
        self.triggered = self.config.trigger == 0.0
        self.last_reason = ""
        """Why the last transition or fit was dropped (``""`` when none was)."""
        self.dropped = 0
        """Transitions and fits dropped since the wrapper was made."""
        self.refit_ms = 0.0
        """Wall time of the last refit."""

    @property
    def device(self) -> torch.device:
        return self.base.device

    @property
    def dtype(self) -> torch.dtype:
        return self.base.dtype

    @property
    def adapted(self) -> bool:
        """Whether a residual is in use (predictions differ from the trained model's)."""
        return self._fit is not None

    def reset(self) -> None:
        """Start an episode: forget the window and the residual (unless
        ``keep_across_episodes``): predictions are the trained model's again, bit for bit."""
        if self.config.keep_across_episodes:
            return
        self._inputs.clear()
        self._residuals.clear()
        self._fit, self._skip = None, 0
        self.triggered = self.config.trigger == 0.0
        self.last_reason = ""

    def residual(self, obs: Tensor, action: Tensor) -> Tensor | None:
        """The residual added to the predicted means at ``obs (..., S)``, ``action (..., A)``
        -> ``(..., S)``; ``None`` before any fit."""
        if self._fit is None:
            return None
        mean, std, weights, offset = self._fit
        inputs = torch.cat([obs.to(self.dtype), action.to(self.dtype)], dim=-1)
        return ((inputs - mean) / std) @ weights + offset

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """The trained model's prediction with the residual on every member's mean."""
        prediction = self.base.predict(obs, action)
        residual = self.residual(obs, action)
        if residual is None:
            return prediction
        if residual.ndim == 2:  # (B, S): the same for every member
            residual = residual.unsqueeze(0)
        return Prediction(
            prediction.mean + residual, prediction.std, prediction.reward, prediction.terminated
        )

    @torch.no_grad()
    def observe(self, obs: Tensor, action: Tensor, next_obs: Tensor, surprise: float = math.inf) -> bool:
        """Add the real transition ``obs (S,)``, ``action (A,)`` -> ``next_obs (S,)`` and refit
        (when triggered and within the time budget). ``surprise``: that transition's
        :attr:`~hybrid.core.Proposal.surprise`, read by ``trigger``. Returns whether the
        transition entered the window (a non-finite one does not: :attr:`last_reason`)."""
        S, A = self.observation_size, self.action_size
        if obs.shape != (S,) or action.shape != (A,) or next_obs.shape != (S,):
            raise InputError(
                f"observe needs obs ({S},), action ({A},), next_obs ({S},), got {tuple(obs.shape)}, "
                f"{tuple(action.shape)}, {tuple(next_obs.shape)}"
            )
        obs, action, next_obs = (t.to(self.device, self.dtype) for t in (obs, action, next_obs))
        if not all(bool(torch.isfinite(t).all()) for t in (obs, action, next_obs)):
            self._drop("a transition with a non-finite entry was left out of the adaptation window")
            return False
        predicted = self.base.predict(obs[None], action[None]).mean.mean(dim=0)[0]
        residual = next_obs - predicted
        if not bool(torch.isfinite(residual).all()):
            self._drop("the trained model predicted a non-finite state; transition left out")
            return False
        self._inputs.append(torch.cat([obs, action]))
        self._residuals.append(residual)
        self.last_reason = ""
        self.triggered = self.triggered or surprise > self.config.trigger
        if not self.triggered:
            return True
        if self._skip > 0:
            self._skip -= 1
            return True
        start = time.perf_counter()
        self._refit()
        self.refit_ms = (time.perf_counter() - start) * 1e3
        self._skip = max(0, math.ceil(self.refit_ms / self.config.budget_ms) - 1)
        return True

    def _refit(self) -> None:
        """Fit the residual to the window; a non-finite fit is dropped (the previous one stays)."""
        inputs, residuals = torch.stack(list(self._inputs)), torch.stack(list(self._residuals))
        offset = residuals.mean(dim=0)
        D = inputs.shape[1]
        mean = inputs.mean(dim=0)
        std = inputs.std(dim=0, unbiased=False)
        std = torch.where(std < _MIN_STD, torch.ones_like(std), std)
        if self.config.kind == "bias" or len(inputs) < 2:
            weights = inputs.new_zeros(D, self.observation_size)
        else:
            x = (inputs - mean) / std
            gram = x.T @ x + self.config.ridge * len(x) * torch.eye(D, dtype=x.dtype, device=x.device)
            weights = torch.linalg.solve(gram, x.T @ (residuals - offset))
        fit = (mean, std, weights, offset)
        if not all(bool(torch.isfinite(t).all()) for t in fit):
            self._drop("the adaptation's fit was not finite and was dropped")
            return
        self._fit = fit

    def _drop(self, reason: str) -> None:
        self.last_reason = reason
        self.dropped += 1
