"""Fitting :class:`~hybrid.models.dynamics.EnsembleDynamics` to transitions.

A held-out validation split shared by all members; each member trains on its own bootstrap
sample of the rest with the Gaussian negative log-likelihood (plus a small penalty that pulls
the log-variance bounds together, and a cross-entropy for the termination head); each member
stops on its own when its validation error has not improved for ``patience`` epochs, and ends
with the weights of its best epoch.

Refitting a trained model recomputes the normalisers from the new data *without* changing the
function the ensemble computes (see :meth:`EnsembleDynamics.renormalize`), so a warm start
starts where the last fit ended.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch
from torch import Tensor
from torch.nn import functional
from tqdm.auto import tqdm

from hybrid.errors import ConfigError, InputError
from hybrid.models.limits import check_seed

if TYPE_CHECKING:
    from hybrid.models.dynamics import EnsembleDynamics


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


def _tensors(model: EnsembleDynamics, data: TransitionData) -> tuple[Tensor, Tensor, Tensor]:
    """``inputs (N, S + A)``, ``targets (N, T)``, ``terminated (N,)`` on the model's device."""
    S, A = model.observation_size, model.action_size

    def column(name: str, shape: tuple[int, ...]) -> Tensor:
        value = torch.as_tensor(getattr(data, name), device=model.device)
        if value.shape[1:] != shape:
            expected = ", ".join(["N", *map(str, shape)])
            raise InputError(f"transitions.{name} must have shape ({expected}), got {tuple(value.shape)}")
        return value

    obs, action = column("obs", (S,)).to(model.dtype), column("action", (A,)).to(model.dtype)
    next_obs, reward = column("next_obs", (S,)).to(model.dtype), column("reward", ()).to(model.dtype)
    terminated = column("terminated", ()).to(model.dtype)
    sizes = {len(obs), len(action), len(next_obs), len(reward), len(terminated)}
    if len(sizes) != 1:
        raise InputError(f"transitions fields must share one length N, got lengths {sorted(sizes)}")
    inputs = torch.cat([obs, action], dim=1)
    targets = next_obs - obs
    if model.config.learn_reward:
        targets = torch.cat([targets, reward[:, None]], dim=1)
    finite = torch.isfinite(inputs).all(dim=1) & torch.isfinite(targets).all(dim=1)
    if not bool(finite.all()):
        row = int((~finite).nonzero()[0])
        raise InputError(
            f"transition {row} is not finite ({int((~finite).sum())} rows in all); "
            "drop non-finite transitions before fitting"
        )
    if len(inputs) < 2:
        raise InputError(f"need at least 2 transitions to fit (one held out), got {len(inputs)}")
    return inputs, targets, terminated


def _gaussian_nll(mean: Tensor, log_variance: Tensor, targets: Tensor) -> Tensor:
    """``(E,)`` Gaussian negative log-likelihood per member (constant dropped), averaged over rows
    and targets: ``mean, log_variance (E, b, T)``, ``targets (b, T)`` or ``(E, b, T)``."""
    return 0.5 * (((mean - targets) ** 2) * torch.exp(-log_variance) + log_variance).mean(dim=(1, 2))


def _loss(
    model: EnsembleDynamics, inputs: Tensor, targets: Tensor, terminated: Tensor, config: FitConfig
) -> Tensor:
    """Summed over members: Gaussian NLL (normalised units) + log-variance bound penalty + BCE.

    ``inputs (E, b, S + A)`` and ``targets (E, b, T)`` normalised, ``terminated (E, b)``.
    """
    mean, log_variance, logits = model(inputs)
    loss = _gaussian_nll(mean, log_variance, targets).sum()
    bounds = (model.max_log_variance - model.min_log_variance).sum()
    loss = loss + config.log_variance_bound_weight * bounds
    if logits is not None:
        loss = (
            loss
            + functional.binary_cross_entropy_with_logits(logits, terminated, reduction="none").mean(1).sum()
        )
    return loss


def fit_ensemble(model: EnsembleDynamics, data: TransitionData, config: FitConfig) -> dict[str, float]:
    """Fit every member; returns ``dynamics/...`` metrics (means over members and per member).

    ``dynamics/val_mse`` is the one-step next-observation error on the held-out split in the
    observation's own units, ``dynamics/val_mse_no_change`` the same for predicting "no change".
    """
    inputs, targets, terminated = _tensors(model, data)
    generator = torch.Generator(device="cpu").manual_seed(config.seed)
    input_statistics = model.input_normalizer.statistics(inputs)
    target_statistics = model.target_normalizer.statistics(targets)
    model.renormalize(*input_statistics, *target_statistics)
    inputs_n, targets_n = model.input_normalizer(inputs), model.target_normalizer(targets)

    n = len(inputs)
    n_validation = max(1, round(config.validation_fraction * n))
    order = torch.randperm(n, generator=generator).to(model.device)
    validation, train = order[:n_validation], order[n_validation:]
    if len(train) == 0:
        raise InputError(f"{n} transitions leave none to train on after holding out {n_validation}")
    E, n_train = model.ensemble_size, len(train)
    if config.bootstrap:
        member_rows = train[torch.randint(n_train, (E, n_train), generator=generator).to(model.device)]
    else:
        member_rows = train.expand(E, n_train)

    optimizer = torch.optim.Adam(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    stopping = MemberEarlyStopping(model, torch.full((E,), math.inf, device=model.device), config.patience)
    best_epoch = torch.zeros(E, dtype=torch.long)
    epochs = 0
    for epoch in tqdm(range(config.max_epochs), desc="dynamics", disable=not config.progress, leave=False):
        model.train()
        shuffle = torch.argsort(torch.rand(E, n_train, generator=generator), dim=1).to(model.device)
        epoch_rows = torch.gather(member_rows, 1, shuffle)
        for start in range(0, n_train, config.batch_size):
            rows = epoch_rows[:, start : start + config.batch_size]
            loss = _loss(model, inputs_n[rows], targets_n[rows], terminated[rows], config)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        epochs = epoch + 1
        score = _validation_score(model, inputs_n[validation], targets_n[validation], terminated[validation])
        best_epoch[stopping.update(score).cpu()] = epoch
        if stopping.done:
            break
    stopping.restore()
    model.eval()
    return _metrics(model, inputs_n, targets, train, validation, best_epoch, epochs)


_EVALUATION_ROWS = 8192
"""Rows per forward pass when evaluating a whole split (bounds the activations' memory)."""


def _evaluate(model: EnsembleDynamics, inputs_n: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """Every member on every row of ``inputs_n (N, S + A)``: ``mean, log_variance (E, N, T)``,
    ``logits (E, N)`` or ``None``, in chunks of :data:`_EVALUATION_ROWS` rows."""
    model.eval()
    E = model.ensemble_size
    with torch.no_grad():
        chunks = [model(chunk.expand(E, *chunk.shape)) for chunk in inputs_n.split(_EVALUATION_ROWS)]
    mean = torch.cat([c[0] for c in chunks], dim=1)
    log_variance = torch.cat([c[1] for c in chunks], dim=1)
    logits = torch.cat([c[2] for c in chunks], dim=1) if chunks[0][2] is not None else None
    return mean, log_variance, logits


def _validation_score(
    model: EnsembleDynamics, inputs_n: Tensor, targets_n: Tensor, terminated: Tensor
) -> Tensor:
    """``(E,)`` each member's mean squared error over all normalised targets, plus the
    termination cross-entropy where the model predicts termination."""
    mean, _, logits = _evaluate(model, inputs_n)
    score = ((mean - targets_n) ** 2).mean(dim=(1, 2))
    if logits is not None:
        score = score + functional.binary_cross_entropy_with_logits(
            logits, terminated.expand_as(logits), reduction="none"
        ).mean(dim=1)
    return score


def _metrics(
    model: EnsembleDynamics,
    inputs_n: Tensor,
    targets: Tensor,
    train: Tensor,
    validation: Tensor,
    best_epoch: Tensor,
    epochs: int,
) -> dict[str, float]:
    """Train NLL (normalised units) and validation errors (the data's units) at the kept weights."""
    E, S = model.ensemble_size, model.observation_size
    targets_n = model.target_normalizer(targets)
    mean, log_variance, _ = _evaluate(model, inputs_n[train])
    nll = _gaussian_nll(mean, log_variance, targets_n[train])
    mean_v, _, _ = _evaluate(model, inputs_n[validation])
    with torch.no_grad():
        predicted = model.target_normalizer.denormalize(mean_v)
    error = ((predicted[..., :S] - targets[validation, :S]) ** 2).mean(dim=(1, 2))
    no_change = float((targets[validation, :S] ** 2).mean())
    metrics = {
        "dynamics/train_nll": float(nll.mean()),
        "dynamics/val_mse": float(error.mean()),
        "dynamics/val_mse_no_change": no_change,
        "dynamics/epochs": float(epochs),
        "dynamics/train_size": float(len(train)),
        "dynamics/val_size": float(len(validation)),
    }
    if model.config.learn_reward:
        reward_error = ((predicted[..., S] - targets[validation, S]) ** 2).mean(dim=1)
        metrics["dynamics/val_reward_mse"] = float(reward_error.mean())
    for e in range(E):
        metrics[f"dynamics/member_{e}/train_nll"] = float(nll[e])
        metrics[f"dynamics/member_{e}/val_mse"] = float(error[e])
        metrics[f"dynamics/member_{e}/best_epoch"] = float(best_epoch[e])
    return metrics
