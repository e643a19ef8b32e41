"""What every fit of hybrid's networks shares: the transitions they read
(:class:`TransitionData`), the schedule (:class:`FitSchedule`, and the dynamics ensemble's
:class:`FitConfig`), and early stopping on a held-out split, for one module
(:class:`EarlyStopping`) or for each member of an ensemble (:class:`MemberEarlyStopping`). The
ensemble's own fit is :func:`hybrid.models.dynamics.fit_ensemble`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from hybrid.errors import ConfigError
from hybrid.models.limits import check_seed


class TransitionData(Protocol):
    """Anything with these array-likes (numpy arrays or tensors) of ``N`` transitions (read-only
    attributes do: a frozen dataclass such as ``hybrid.training.Transitions``)."""

    @property
    def obs(self) -> object:
        """``(N, S)``"""

    @property
    def action(self) -> object:
        """``(N, A)``"""

    @property
    def next_obs(self) -> object:
        """``(N, S)``"""

    @property
    def reward(self) -> object:
        """``(N,)``"""

    @property
    def terminated(self) -> object:
        """``(N,)`` bool"""


@dataclass(frozen=True)
class FitSchedule:
    """How a network is fitted: epochs, batches, Adam, the held-out split and early stopping.
    Used as is by the policy, extended by :class:`FitConfig` for the ensemble."""

    max_epochs: int = 200
    """Upper limit on passes over the training split."""
    batch_size: int = 64
    """Rows per member (or head) per gradient step."""
    learning_rate: float = 1e-3
    """Adam step size."""
    weight_decay: float = 1e-5
    """Adam L2 penalty."""
    validation_fraction: float = 0.1
    """Share of rows held out for early stopping (at least one)."""
    patience: int = 10
    """Stop after this many epochs without a validation improvement; the best weights are kept."""
    bootstrap: bool = True
    """Each member (or head) trains on its own sample (with replacement) of the training split."""
    seed: int = 0
    """Seeds the split, the bootstrap and the batch order."""
    progress: bool = False
    """Show a tqdm bar over epochs."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        check_seed(name, "seed", self.seed)
        for field_name in ("max_epochs", "batch_size", "patience"):
            value = getattr(self, field_name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"{name}.{field_name} must be an integer >= 1, got {value!r}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ConfigError(f"{name}.validation_fraction must be in (0, 1), got {self.validation_fraction}")
        for field_name in ("learning_rate", "weight_decay"):
            value = getattr(self, field_name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name}.{field_name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class FitConfig(FitSchedule):
    """How :func:`fit_ensemble` trains: the schedule, plus the PETS log-variance penalty.
    Early stopping is per member."""

    log_variance_bound_weight: float = 0.01
    """Weight of ``sum(max_log_variance - min_log_variance)`` in the loss (PETS)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        weight = self.log_variance_bound_weight
        if not (math.isfinite(weight) and weight >= 0.0):
            raise ConfigError(f"FitConfig.log_variance_bound_weight must be finite and >= 0, got {weight}")


class EarlyStopping:
    """Early stopping for one module: its best parameters are kept, and training is over once it
    has gone ``patience`` epochs without improving (:class:`MemberEarlyStopping` does this per
    member of an ensemble).

    Args:
        module: the module trained.
        best_score: the score to beat (the score before the first epoch).
        patience: epochs without an improvement after which training is done.
    """

    def __init__(self, module: torch.nn.Module, best_score: float, patience: int) -> None:
        self.module, self.best_score, self.patience = module, best_score, patience
        self.best_epoch = -1
        """The epoch of the best parameters (-1: none beat ``best_score``)."""
        self.stale = 0
        self.best_state = {name: value.detach().clone() for name, value in module.named_parameters()}

    def update(self, score: float, epoch: int) -> bool:
        """Record epoch ``epoch``'s ``score``; whether it improved."""
        if score < self.best_score:
            self.best_score, self.best_epoch, self.stale = score, epoch, 0
            self.best_state = {name: value.detach().clone() for name, value in self.module.named_parameters()}
            return True
        self.stale += 1
        return False

    @property
    def done(self) -> bool:
        """It has run out of patience."""
        return self.stale >= self.patience

    def restore(self) -> None:
        """Put the best parameters back."""
        with torch.no_grad():
            for name, value in self.module.named_parameters():
                value.copy_(self.best_state[name])


class MemberEarlyStopping:
    """Early stopping for each of ``E`` members trained together: each member's best parameters
    (its entries along the first dimension of every parameter) are kept, and training is over
    once every member has gone ``patience`` epochs without improving.

    Args:
        module: the ensemble; every parameter's first dimension is the member.
        best_score: ``(E,)`` the score to beat (``inf``: the first epoch always improves).
        patience: epochs without an improvement after which a member is done.
    """

    def __init__(self, module: torch.nn.Module, best_score: Tensor, patience: int) -> None:
        self.module, self.best_score, self.patience = module, best_score, patience
        self.best_state = {name: value.detach().clone() for name, value in module.named_parameters()}
        self.stale = torch.zeros(len(best_score), dtype=torch.long)

    def update(self, score: Tensor) -> Tensor:
        """Record one epoch's ``score (E,)``; returns the ``(E,)`` mask of members that improved."""
        improved = score < self.best_score
        self.best_score = torch.where(improved, score, self.best_score)
        self.stale = torch.where(improved.cpu(), torch.zeros_like(self.stale), self.stale + 1)
        with torch.no_grad():
            for name, value in self.module.named_parameters():
                self.best_state[name][improved] = value[improved]
        return improved

    @property
    def done(self) -> bool:
        """Every member has run out of patience."""
        return bool((self.stale >= self.patience).all())

    def restore(self) -> None:
        """Put every member's best parameters back."""
        with torch.no_grad():
            for name, value in self.module.named_parameters():
                value.copy_(self.best_state[name])
