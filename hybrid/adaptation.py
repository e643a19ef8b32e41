"""Online adaptation: the dynamics model learns the changed world within the episode.

:class:`AdaptiveDynamics` wraps a trained :class:`~hybrid.core.DynamicsModel` and adds a
residual fitted to the last ``window`` real transitions of the episode. Each transition
``(s, a, s')`` gives the residual ``r = s' - mean_e f_e(s, a)`` of the *trained* model (never
of the adapted one, so the fit cannot chase itself), and

- ``kind="bias"``: a windowed estimate of an additive state disturbance, the residuals' mean
  per state dimension (the primer's affine term ``c`` corrected: a constant force, a bias in
  the drift). It is the disturbance model of offset-free MPC, but with no steady-state target
  recalculation: the planner's reward, not a tracked setpoint, decides where to go;
- ``kind="linear"``: a local linear residual, a ridge regression ``r ~ W [s, a] + b`` on the
  window (columns standardised, ``b`` unpenalised): a disturbance that depends on the state
  and the action (a heavier body scales the action's effect). It is evaluated at inputs clipped
  to 3 window stds around the window's mean (no extrapolation).

For these two, every member's predicted mean gets the same residual (the ensemble's spread,
and with it disagreement, is the trained model's); the std, the learned reward and termination
heads are the trained model's.

- ``kind="gradient"``: a copy of the trained network (an ``nn.Module`` model) takes
  ``gradient_steps`` Adam steps on the Gaussian negative log-likelihood of the window's next
  states at every refit, every member on every transition (GrBAL's adaptation without the
  meta-learned prior). The steps continue from the previous refit's weights within an episode
  (the copy starts from the trained weights after :meth:`AdaptiveDynamics.reset`). All of the
  copy's predictions are its own: the members can move apart, and the learned reward shifts
  with the shared layers.

A change point empties the window (``AdaptationConfig.restart``): a transition whose surprise is
far above the window's typical surprise, and above an absolute floor
(``AdaptationConfig.restart_floor``), comes from another world than the window's older
transitions, and a residual fitted over them would lag the change by up to ``window`` steps
(a window mean of a constant force knows ``k / window`` of it ``k`` steps after it starts).
The window then refills from the change point's transition on: the first refit after it
reads that one transition (exact for a constant force on the exact drone, noisy on a learned
model, where ``linear``'s ridge keeps a few rows' slopes small).

With ``AdaptationConfig.compensate`` (on by default) System 1 adapts too: the agent corrects
the policy's action so that the adapted model reaches the state the policy meant to reach in the
trained model's world (:meth:`AdaptiveDynamics.compensate`; disturbance feedforward).

The planners and the imagined proposal use the adapted model when they are built on the wrapper
(``HybridAgent.from_checkpoint(..., adaptation=...)`` does so).

Guards: a transition with a non-finite entry never enters the window; a fit whose residual (or
loss, or updated weights) is not finite is dropped (the previous fit stays) and
:attr:`AdaptiveDynamics.last_reason` says why; the trained model's weights are never touched,
so :meth:`AdaptiveDynamics.reset` (at every episode start unless ``keep_across_episodes``)
restores its predictions bit for bit. Fitting is deterministic (closed form, or full-batch
gradient steps): the same transitions give the same fit.

Shapes: ``S`` observation size, ``A`` action size, ``E`` members, ``B`` batch, ``M`` window.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
import typing
from collections import deque
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from hybrid.core import DynamicsModel, Prediction
from hybrid.errors import ConfigError, InputError
from hybrid.models.limits import check_count

MAX_WINDOW = 100_000
"""The longest adaptation window a config takes."""
MAX_GRADIENT_STEPS = 1_000
"""The most gradient steps per refit a config takes."""
MIN_RESTART_WINDOW = 8
"""Transitions with a known surprise the window holds before ``AdaptationConfig.restart`` is read."""
AdaptationKind = Literal["bias", "linear", "gradient"]
KINDS: tuple[AdaptationKind, ...] = ("bias", "linear", "gradient")
"""The adaptation kinds, in the order of ``AdaptationConfig.kind``'s docstring."""


@dataclass(frozen=True)
class AdaptationConfig:
    """How :class:`AdaptiveDynamics` adapts (see the module docstring)."""

    kind: AdaptationKind = "bias"
    """``bias``: a constant disturbance per state dimension; ``linear``: a ridge-regressed
    residual linear in the state and the action; ``gradient``: Adam steps on a copy of the
    network."""
    window: int = 32
    """``M``: the last real transitions the residual is fitted to (GrBAL/ReBAL: 16-32)."""
    ridge: float = 2.0
    """``linear``: the ridge penalty on the standardised coefficients, in rows of evidence: a
    full window of ``M`` rows keeps about ``M / (M + ridge)`` of a slope (94% at 32 rows), a
    window of a few rows just after a change point much less (large: towards ``bias``). A
    penalty that grew with the window (``ridge * M``, until commit cd275fe) halved every slope
    however many rows there were: on the heavier pendulum the residual knew half the torque's
    loss."""
    trigger: float = 0.0
    """Refit only once a transition's surprise (``Proposal.surprise``, the trained-and-adapted
    model's normalised miss) exceeds this; 0 refits after every transition. Once triggered it
    refits every step until :meth:`AdaptiveDynamics.reset`."""
    refit_every: int = 1
    """Refit after every ``refit_every``-th transition (the others only join the window): a
    cost ceiling that keeps the adaptation deterministic."""
    budget_ms: float | None = None
    """A refit's time budget: after a refit of ``t`` ms the next ``ceil(t / budget_ms) - 1``
    refits are skipped (adaptation then costs at most about this per step). The refits then
    depend on the machine's speed, so runs are no longer bit-reproducible; ``None``: no budget."""
    restart: float | None = 10.0
    """A change point: a transition whose surprise exceeds ``restart`` times the median
    surprise of the window's transitions empties the window before it joins (the older
    transitions are of another world, and a window mean over them lags the change by up to
    ``window`` steps). Read once the window holds :data:`MIN_RESTART_WINDOW` transitions with
    a known surprise; ``None``: never."""
    restart_floor: float | None = None
    """The change point's absolute floor: its surprise must also exceed this. The window's
    surprises come from the adapted model, so once it explains the window their median is near 0
    and ``restart`` times it alone is hair-trigger. ``None``: ``restart`` times the trained
    model's surprise on its own training data where the wrapper is told it
    (``AdaptiveDynamics(..., nominal_surprise=...)``; ``HybridAgent.from_checkpoint`` passes the
    run's 0.9 quantile of surprise over its last training round), else no floor."""
    keep_across_episodes: bool = False
    """Keep the window and the residual when an episode starts (a world that stays changed)."""
    compensate: bool = True
    """System 1 adapts too: the agent corrects the policy's action by one Gauss-Newton step
    towards the next state the trained model predicts for it (:meth:`AdaptiveDynamics.compensate`):
    disturbance feedforward, e.g. 4 N more thrust against a 4 N downdraft. The planners and the
    imagined proposal are unchanged (the proposal is the uncorrected policy's), and so is the
    fallback after a failed plan (the chain's last link relies on nothing the model says). On by
    default: in 0.9's measurements (retired for want of a results file, docs/adaptation_policy.md)
    the corrected policy did at least as well as the uncorrected one on every changed world and
    about as well in unchanged worlds; ``False``: only the planners and the proposal see the
    adapted model."""
    gradient_steps: int = 1
    """``gradient``: Adam steps per refit."""
    learning_rate: float = 3e-4
    """``gradient``: Adam's step size."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"AdaptationConfig.kind must be one of {KINDS}, got {self.kind!r}")
        check_count("AdaptationConfig", "window", self.window, MAX_WINDOW)
        check_count("AdaptationConfig", "gradient_steps", self.gradient_steps, MAX_GRADIENT_STEPS)
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0.0):
            raise ConfigError(
                f"AdaptationConfig.learning_rate must be finite and > 0, got {self.learning_rate!r}"
            )
        check_count("AdaptationConfig", "refit_every", self.refit_every, MAX_WINDOW)
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0.0):
            raise ConfigError(
                f"AdaptationConfig.budget_ms must be None or finite and > 0, got {self.budget_ms!r}"
            )
        if self.restart_floor is not None and not (
            math.isfinite(self.restart_floor) and self.restart_floor >= 0.0
        ):
            raise ConfigError(
                f"AdaptationConfig.restart_floor must be None or finite and >= 0, got {self.restart_floor!r}"
            )
        if self.restart is not None and not (math.isfinite(self.restart) and self.restart > 1.0):
            raise ConfigError(
                f"AdaptationConfig.restart must be None or finite and > 1, got {self.restart!r}"
            )
        for name in ("ridge", "trigger"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"AdaptationConfig.{name} must be finite and >= 0, got {value!r}")


_MIN_STD = 1e-6
"""Window columns whose std is below this are not standardised (constant columns)."""
_REACH = 3.0
"""``linear``: inputs are clipped to this many window stds around the window's mean before the
residual is evaluated: a residual fitted on a narrow window is not extrapolated past it (on the
heavier pendulum, unclipped, it multiplied the one-step error by 150 on states the window
had not seen)."""


class AdaptiveDynamics:
    """A :class:`~hybrid.core.DynamicsModel` whose predicted means carry a residual fitted to
    the episode's last transitions (module docstring). Feed it the real transitions with
    :meth:`observe` (the agent does, for one env), start an episode with :meth:`reset`.

    Args:
        model: the trained model (not modified).
        config: how to adapt.
        nominal_surprise: the trained model's typical surprise on its training data (the floor
            of a change point is ``restart`` times it unless ``config.restart_floor`` is set).
    """

    def __init__(
        self,
        model: DynamicsModel,
        config: AdaptationConfig | None = None,
        nominal_surprise: float | None = None,
    ) -> None:
        if not isinstance(model, DynamicsModel):
            raise ConfigError(f"AdaptiveDynamics wraps a DynamicsModel, got {type(model).__name__}")
        if nominal_surprise is not None and not (math.isfinite(nominal_surprise) and nominal_surprise >= 0):
            raise ConfigError(f"nominal_surprise must be None or finite and >= 0, got {nominal_surprise!r}")
        self.base, self.config = model, config if config is not None else AdaptationConfig()
        floor, restart = self.config.restart_floor, self.config.restart
        if floor is None:
            floor = restart * nominal_surprise if restart is not None and nominal_surprise else 0.0
        self.restart_floor = floor
        """The surprise a change point must exceed whatever the window's median (0: none)."""
        if self.config.kind == "gradient" and not isinstance(model, nn.Module):
            raise ConfigError(
                f"AdaptationConfig(kind='gradient') needs a torch network, got {type(model).__name__}; "
                "use 'bias' or 'linear'"
            )
        self.observation_size, self.action_size = model.observation_size, model.action_size
        self.ensemble_size = model.ensemble_size
        window = self.config.window
        self._inputs: deque[Tensor] = deque(maxlen=window)
        self._targets: deque[Tensor] = deque(maxlen=window)
        """Per transition: the trained model's residual (``bias``, ``linear``) or the next state
        (``gradient``)."""
        self._surprises: deque[float] = deque(maxlen=window)
        """Per transition: its surprise when it was observed (``nan`` when unknown)."""
        self._fit: tuple[Tensor, Tensor, Tensor, Tensor] | None = None
        """``(input mean (S + A,), input std (S + A,), W (S + A, S), b (S,))``; ``None``: no residual."""
        self._tuned: DynamicsModel | None = None
        """``gradient``: the adapted copy of the network once a refit has succeeded."""
        self._copy: nn.Module | None = None
        self._optimizer: torch.optim.Adam | None = None
        if self.config.kind == "gradient":  # made here: torch's first optimizer takes seconds to build
            self._copy = copy.deepcopy(typing.cast(nn.Module, model))
            self._new_optimizer()
        self._skip = 0
        self.triggered = self.config.trigger == 0.0
        self.last_reason = ""
        """Why the last transition or fit was dropped (``""`` when none was)."""
        self.dropped = 0
        """Transitions, fits and compensations dropped since the wrapper was made."""
        self.refit_ms = 0.0
        """Wall time of the last refit."""
        self.restarts = 0
        """Windows emptied at a change point (``AdaptationConfig.restart``) since :meth:`reset`."""

    @property
    def device(self) -> torch.device:
        return self.base.device

    @property
    def dtype(self) -> torch.dtype:
        return self.base.dtype

    @property
    def adapted(self) -> bool:
        """Whether a fit is in use (predictions differ from the trained model's)."""
        return self._fit is not None or self._tuned is not None

    def reset(self) -> None:
        """Start an episode: forget the window and the residual (unless
        ``keep_across_episodes``): predictions are the trained model's again, bit for bit."""
        if self.config.keep_across_episodes:
            return
        self._clear_window()
        self._fit, self._tuned, self._skip, self.restarts = None, None, 0, 0
        self.triggered = self.config.trigger == 0.0
        self.last_reason = ""

    def adapted_state(self) -> dict[str, Tensor]:
        """The fit in use, by name (copies): ``input_mean``, ``input_std``, ``weights``,
        ``offset`` of the residual, or the tuned network's ``state_dict``; empty before any fit."""
        if self._tuned is not None:
            return {
                k: v.detach().clone() for k, v in typing.cast(nn.Module, self._tuned).state_dict().items()
            }
        if self._fit is None:
            return {}
        return dict(
            zip(("input_mean", "input_std", "weights", "offset"), (t.clone() for t in self._fit), strict=True)
        )

    def residual(self, obs: Tensor, action: Tensor) -> Tensor | None:
        """The residual added to the predicted means at ``obs (..., S)``, ``action (..., A)``
        -> ``(..., S)``; ``None`` before any fit and for ``kind="gradient"`` (its fit is
        in the weights)."""
        if self._fit is None:
            return None
        mean, std, weights, offset = self._fit
        inputs = torch.cat([obs.to(self.dtype), action.to(self.dtype)], dim=-1)
        return ((inputs - mean) / std).clamp(-_REACH, _REACH) @ weights + offset

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        """The trained model's prediction with the residual on every member's mean (the
        tuned copy's prediction for ``kind="gradient"``)."""
        if self._tuned is not None:
            return self._tuned.predict(obs, action)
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
        (when triggered, on every ``refit_every``-th transition, within the time budget).
        ``surprise``: that transition's :attr:`~hybrid.core.Proposal.surprise`, read by
        ``trigger`` and ``restart`` (``inf``: unknown; it never restarts the window). Returns
        whether the transition entered the window (a non-finite one does not:
        :attr:`last_reason`)."""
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
        target = next_obs
        if self.config.kind != "gradient":  # the residual kinds fit the trained model's miss
            target = next_obs - self.base.predict(obs[None], action[None]).mean.mean(dim=0)[0]
            if not bool(torch.isfinite(target).all()):
                self._drop("the trained model predicted a non-finite state; transition left out")
                return False
        if self._is_change_point(surprise):
            self._clear_window()
            self._skip, self.restarts = 0, self.restarts + 1  # refit now, on the new world alone
        self._inputs.append(torch.cat([obs, action]))
        self._targets.append(target)
        self._surprises.append(surprise if math.isfinite(surprise) else math.nan)
        self.last_reason = ""
        self.triggered = self.triggered or surprise > self.config.trigger
        if not self.triggered:
            return True
        if self._skip > 0:
            self._skip -= 1
            return True
        start = time.perf_counter()
        if self.config.kind == "gradient":
            self._gradient_steps()
        else:
            self._refit()
        self.refit_ms = (time.perf_counter() - start) * 1e3
        self._skip = self.config.refit_every - 1
        if self.config.budget_ms is not None:
            self._skip = max(self._skip, math.ceil(self.refit_ms / self.config.budget_ms) - 1)
        return True

    @torch.no_grad()
    def compensate(self, obs: Tensor, action: Tensor, step: Tensor) -> Tensor:
        """``action (A,)`` corrected so that the adapted model's next state from ``obs (S,)``
        comes as close as it can (least squares, in the state's units) to the trained model's
        prediction for ``action``: the policy was trained in the trained model's world, so that
        is the state it meant to reach. One Gauss-Newton step, ``J`` the adapted model's
        members' mean by forward differences of ``step (A,)`` per action entry:
        ``delta = -(J^T J + eps I)^-1 J^T (g(action) - f(action))``. Returns ``action`` itself
        before any fit, or when the correction is not finite (:attr:`last_reason`); the caller
        clips the result to the action bounds."""
        S, A = self.observation_size, self.action_size
        if obs.shape != (S,) or action.shape != (A,) or step.shape != (A,):
            raise InputError(
                f"compensate needs obs ({S},), action ({A},), step ({A},), got {tuple(obs.shape)}, "
                f"{tuple(action.shape)}, {tuple(step.shape)}"
            )
        if not self.adapted:
            return action
        obs, action, step = (t.to(self.device, self.dtype) for t in (obs, action, step))
        actions = action.expand(A + 1, A) + torch.cat([action.new_zeros(1, A), torch.diag(step)])
        intended = self.base.predict(obs[None], action[None]).mean.mean(dim=0)[0]  # (S,)
        reached = self.predict(obs.expand(A + 1, -1), actions).mean.mean(dim=0)  # (A + 1, S)
        jacobian = ((reached[1:] - reached[0]) / step[:, None]).T  # (S, A)
        gram = jacobian.T @ jacobian
        eps = 1e-6 * float(gram.diagonal().sum()) + 1e-12
        delta = -torch.linalg.solve(
            gram + eps * torch.eye(A, dtype=gram.dtype, device=gram.device),
            jacobian.T @ (reached[0] - intended),
        )
        if not bool(torch.isfinite(delta).all()):
            self._drop("the policy's compensation was not finite; the policy's action is used")
            return action
        return action + delta

    def _clear_window(self) -> None:
        for window in (self._inputs, self._targets, self._surprises):
            window.clear()

    def _is_change_point(self, surprise: float) -> bool:
        """Whether ``surprise`` exceeds ``restart`` times the window's median surprise and
        :attr:`restart_floor`."""
        if self.config.restart is None or not math.isfinite(surprise) or surprise <= self.restart_floor:
            return False
        known = [value for value in self._surprises if not math.isnan(value)]
        if len(known) < MIN_RESTART_WINDOW:
            return False
        return surprise > self.config.restart * statistics.median(known)

    def _refit(self) -> None:
        """Fit the residual to the window; a non-finite fit is dropped (the previous one stays)."""
        inputs, residuals = torch.stack(list(self._inputs)), torch.stack(list(self._targets))
        offset = residuals.mean(dim=0)
        D = inputs.shape[1]
        mean = inputs.mean(dim=0)
        std = inputs.std(dim=0, unbiased=False)
        std = torch.where(std < _MIN_STD, torch.ones_like(std), std)
        if self.config.kind == "bias" or len(inputs) < 2:
            weights = inputs.new_zeros(D, self.observation_size)
        else:
            x = (inputs - mean) / std
            gram = x.T @ x + self.config.ridge * torch.eye(D, dtype=x.dtype, device=x.device)
            weights = torch.linalg.solve(gram, x.T @ (residuals - offset))
        fit = (mean, std, weights, offset)
        if not all(bool(torch.isfinite(t).all()) for t in fit):
            self._drop("the adaptation's fit was not finite and was dropped")
            return
        self._fit = fit

    def _gradient_steps(self) -> None:
        """``gradient_steps`` Adam steps of the copy on the window; a step whose loss or
        weights are not finite is undone with the rest of this refit (the previous fit stays)."""
        assert self._copy is not None
        if self._tuned is None:  # the episode's first refit (or a retry of it): from the trained weights
            with torch.no_grad():
                for tuned, trained in zip(
                    self._copy.parameters(), typing.cast(nn.Module, self.base).parameters(), strict=True
                ):
                    tuned.copy_(trained)
            self._new_optimizer()
        network, optimizer = self._copy, self._optimizer
        assert optimizer is not None
        inputs, targets = torch.stack(list(self._inputs)), torch.stack(list(self._targets))
        obs, action = inputs[:, : self.observation_size], inputs[:, self.observation_size :]
        saved = [p.detach().clone() for p in network.parameters()]
        model = typing.cast(DynamicsModel, network)
        with torch.enable_grad():
            for _ in range(self.config.gradient_steps):
                optimizer.zero_grad(set_to_none=True)
                prediction = model.predict(obs, action)
                z = (prediction.mean - targets) / prediction.std
                loss = (z.square() + 2.0 * prediction.std.log()).mean()
                if not bool(torch.isfinite(loss)):
                    return self._undo(saved, "the adaptation's loss was not finite; its steps were dropped")
                loss.backward()
                optimizer.step()
        if not all(bool(torch.isfinite(p).all()) for p in network.parameters()):
            return self._undo(saved, "an adaptation step made a weight non-finite; its steps were dropped")
        self._tuned = model

    def _new_optimizer(self) -> None:
        """A fresh Adam (no moments) on the copy's weights."""
        assert self._copy is not None
        self._optimizer = torch.optim.Adam(
            self._copy.parameters(), lr=self.config.learning_rate, foreach=True
        )

    def _undo(self, saved: list[Tensor], reason: str) -> None:
        """Put the copy's weights back as they were before this refit; Adam starts afresh
        from them (its moments may hold the non-finite step)."""
        assert self._copy is not None
        with torch.no_grad():
            for parameter, value in zip(self._copy.parameters(), saved, strict=True):
                parameter.copy_(value)
        self._new_optimizer()
        self._drop(reason)

    def _drop(self, reason: str) -> None:
        self.last_reason = reason
        self.dropped += 1
