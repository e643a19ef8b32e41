"""System 1 that learns from System 2 while it acts: a linear correction of the policy's action,
fitted by ridge regression on the planner's own plans at run time.

When the planner plans for something the policy never trained on (a task given at run time,
:meth:`~hybrid.agent.HybridAgent.set_task`), the policy undoes, on every step it acts, what the
planner did: it steers back to the rest it learnt. :class:`PlanResidual` amortises the plans as
they come. Each successful plan at state ``s`` is a label ``y = a_plan - pi(s)`` of the policy's
error; per env row, the correction

    delta(s) = W^T phi(s),    phi(s) = [(s - mean) / std, 1]    (features ``F = S + 1``)

minimises ``sum_i g^(n - i) |W^T phi(s_i) - y_i|^2 + ridge |W|^2`` over the row's labels ``i =
1..n`` (``g`` the forgetting factor), in closed form from its sufficient statistics. Linear is
what a plan about a new rest state needs near it (the planner's and the policy's feedback laws
differ there by a gain and an offset); ``forgetting`` lets the fit follow the row as it moves.
System 1 is then ``pi(s) + delta(s)``, in the box: the action taken when the gate keeps the
policy, and the policy of the imagined trajectory (the proposal) the gate decides on, so a gate
that plans where the imagined task reward is low stops planning once the corrected policy holds
the task. The planner is seeded by that proposal, as by any; its own policy sequences roll
out the uncorrected policy.

Rows are independent (as the planner's warm starts are): a row learns only from its own plans
and :meth:`reset` forgets the rows it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from hybrid.errors import ConfigError, InputError


@dataclass(frozen=True)
class ResidualConfig:
    """How :class:`PlanResidual` fits (:meth:`~hybrid.agent.HybridAgent.learn_from_plans`)."""

    ridge: float = 1.0
    """``lambda`` of the ridge penalty on ``W``, in labels' worth of evidence (features are in
    the scale of the states' standardisation): more keeps the correction nearer zero."""
    forgetting: float = 0.99
    """Weight ``g`` per later label of every earlier one (1: none forgotten; 0.99: a memory of
    about 100 labels)."""
    min_labels: int = 10
    """Labels a row needs before its correction is applied (zero before)."""

    def __post_init__(self) -> None:
        for name in ("ridge", "forgetting"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"ResidualConfig.{name} must be a number, got {value!r:.40}")
        if not (math.isfinite(self.ridge) and self.ridge > 0.0):
            raise ConfigError(f"ResidualConfig.ridge must be finite and > 0, got {self.ridge!r}")
        if not (math.isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ConfigError(f"ResidualConfig.forgetting must be in (0, 1], got {self.forgetting!r}")
        if isinstance(self.min_labels, bool) or not isinstance(self.min_labels, int) or self.min_labels < 1:
            raise ConfigError(f"ResidualConfig.min_labels must be an integer >= 1, got {self.min_labels!r}")


@dataclass
class _RowFit:
    gram: Tensor
    """``sum g^(n-i) phi_i phi_i^T``: ``(F, F)``."""
    moment: Tensor
    """``sum g^(n-i) phi_i y_i^T``: ``(F, A)``."""
    labels: int
    """Labels taken since the row's last reset."""
    weights: Tensor | None
    """``W (F, A)`` once the row has ``min_labels`` labels (refitted at each label after)."""


class PlanResidual:
    """Per env row, the ridge fit of the module docstring.

    Args:
        config: the fit's settings.
        state_mean, state_std: ``(S,)``, the standardisation of the features (the policy's
            input normaliser where it has one).
        action_size: ``A``.
    """

    def __init__(
        self, config: ResidualConfig, state_mean: Tensor, state_std: Tensor, action_size: int
    ) -> None:
        if state_mean.shape != state_std.shape or state_mean.ndim != 1:
            raise ConfigError(
                f"state_mean and state_std must both be (S,), got {tuple(state_mean.shape)} and "
                f"{tuple(state_std.shape)}"
            )
        if not (
            torch.isfinite(state_mean).all() and torch.isfinite(state_std).all() and (state_std > 0).all()
        ):
            raise ConfigError("state_mean must be finite and state_std finite and > 0")
        self.config = config
        self.mean = state_mean.detach().to(torch.float64).cpu()
        self.std = state_std.detach().to(torch.float64).cpu()
        self.action_size = action_size
        self._rows: dict[int, _RowFit] = {}

    @property
    def features(self) -> int:
        """``F = S + 1``."""
        return int(self.mean.shape[0]) + 1

    def _phi(self, states: Tensor) -> Tensor:
        """``states (N, S)`` -> ``phi (N, F)`` in float64."""
        scaled = (_float64(states) - self.mean) / self.std
        return torch.cat([scaled, torch.ones(len(scaled), 1, dtype=torch.float64)], dim=1)

    def observe(self, row: int, state: Tensor, policy_action: Tensor, planned_action: Tensor) -> None:
        """Add the label ``planned_action - policy_action`` (both ``(A,)``) at ``state (S,)`` to
        ``row``'s fit. A label with a non-finite entry is refused (:class:`InputError`)."""
        label = _float64(planned_action) - _float64(policy_action)
        if label.shape != (self.action_size,) or state.shape != self.mean.shape:
            raise InputError(
                f"a residual label needs state ({self.mean.shape[0]},) and actions "
                f"({self.action_size},), got "
                f"{tuple(state.shape)}, {tuple(policy_action.shape)}, {tuple(planned_action.shape)}"
            )
        phi = self._phi(state[None])[0]
        if not (torch.isfinite(label).all() and torch.isfinite(phi).all()):
            raise InputError("a residual label must be finite")
        F, g = self.features, self.config.forgetting
        fit = self._rows.get(row)
        if fit is None:
            fit = _RowFit(
                torch.zeros(F, F, dtype=torch.float64),
                torch.zeros(F, self.action_size, dtype=torch.float64),
                0,
                None,
            )
            self._rows[row] = fit
        fit.gram = g * fit.gram + torch.outer(phi, phi)
        fit.moment = g * fit.moment + torch.outer(phi, label)
        fit.labels += 1
        if fit.labels >= self.config.min_labels:
            system = fit.gram + self.config.ridge * torch.eye(F, dtype=torch.float64)
            fit.weights = torch.linalg.solve(system, fit.moment)

    def correction(self, states: Tensor, rows: list[int]) -> Tensor:
        """``delta`` of row ``rows[n]`` at ``states[n]``: ``(N, S)`` -> ``(N, A)``, in ``states``'
        dtype and device (zero for a row without ``min_labels`` labels)."""
        if len(rows) != len(states):
            raise InputError(f"{len(states)} states for {len(rows)} rows")
        out = torch.zeros(len(states), self.action_size, dtype=torch.float64)
        fitted, weights = [], []
        for n, row in enumerate(rows):
            fit = self._rows.get(row)
            if fit is not None and fit.weights is not None:
                fitted.append(n)
                weights.append(fit.weights)
        if fitted:
            stacked = torch.stack(weights)  # (N', F, A)
            out[fitted] = torch.einsum("nf,nfa->na", self._phi(states[fitted]), stacked)
        return out.to(states.dtype).to(states.device)

    def labels(self, row: int) -> int:
        """How many labels ``row``'s fit has taken since its last reset."""
        fit = self._rows.get(row)
        return 0 if fit is None else fit.labels

    def reset(self, rows: list[int] | None = None) -> None:
        """Forget the fits of ``rows`` (every row when ``None``)."""
        if rows is None:
            self._rows.clear()
        for row in rows or ():
            self._rows.pop(row, None)


def _float64(values: Tensor) -> Tensor:
    """``values`` detached, as float64 on the CPU (where the fits live)."""
    return values.detach().to(device="cpu", dtype=torch.float64)
