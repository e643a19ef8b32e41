"""A learned state value for the planners, the agent and the gate: an ensemble of critics.

``ValueEnsemble`` holds ``E`` MLPs ``V_e(s)``, run as one batched matmul per layer like
:class:`~hybrid.models.dynamics.EnsembleDynamics`, with normalised inputs and outputs (buffers, saved
with the weights). It estimates the discounted return ``sum_k gamma^k r_{t+k}`` from a state.

**Why ``V(s)`` and not ``Q(s, a)``.** The planners need the value of the state their imagined
trajectory ends in, ``gamma^H V(s_H)``: a state-value is exactly that, needs no action at
``s_H`` (a ``Q`` would need the policy's, one more network call per candidate), and its
gradient and Hessian in ``s`` are what the QP planner's terminal cost needs.

**Which policy it is the value of.** It is fitted to lambda-returns of the replay data, so it
is the value of the agents that collected that data: the random seed steps, then the planner
and the hybrid agent of every round (a mixture, newest last). That is the policy-evaluation
half of policy iteration: a planner that maximises ``H`` steps of model reward plus this value
improves on the agents that collected the data (the usual argument of POLO and LOOP), and its
labels improve the policy in turn. A state-value cannot be corrected off-policy without
actions, so older, worse agents pull it down: it is a conservative estimate of what the
current agent earns, never an optimistic one, and the planner ranks terminal states by it.

**Targets** (:func:`lambda_returns`), per member, from that member's own frozen copy ``V'``:
``G_t = r_t + gamma (1 - terminated_t) [(1 - lambda) V'(s'_t) + lambda G_{t+1}]``, where at the
end of a stored segment (truncated by a time limit or by the end of a round, or where the next
row does not continue this one) ``G_{t+1}`` is replaced by ``V'(s'_t)``: a time limit
bootstraps, a termination does not. The copy is refreshed ``target_updates`` times per fit
(fitted evaluation), each member trains on its own bootstrap sample of the rows.

Shapes: ``S`` observation size, ``E`` members, ``B`` batch, ``N`` stored transitions.
"""

from __future__ import annotations

import copy
import itertools
import math
import typing
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional
from tqdm.auto import tqdm

from hybrid.errors import ConfigError, InputError
from hybrid.models.device import resolve_device
from hybrid.models.fitting import FitSchedule, MemberEarlyStopping, TransitionData
from hybrid.models.layers import EnsembleLinear, Normalizer, refit_input_statistics
from hybrid.models.limits import check_network


@dataclass(frozen=True)
class ValueConfig:
    """Architecture and discount of :class:`ValueEnsemble`."""

    ensemble_size: int = 5
    """Number of critics ``E``."""
    hidden_size: int = 128
    """Width of every hidden layer."""
    hidden_layers: int = 2
    """Number of hidden layers (SiLU activations)."""
    discount: float = 0.99
    """``gamma``: the value is of ``sum_k gamma^k r_{t+k}``; the planners use it for ``gamma^H``."""
    device: str = "auto"
    """``"auto"`` (CUDA when available, else CPU), or a torch device string."""

    def __post_init__(self) -> None:
        check_network(self, "ensemble_size")
        if not (math.isfinite(self.discount) and 0.0 < self.discount < 1.0):
            raise ConfigError(f"ValueConfig.discount must be in (0, 1), got {self.discount}")


@dataclass(frozen=True)
class ValueFitConfig(FitSchedule):
    """How :meth:`ValueEnsemble.fit` trains: the schedule (per target update), plus the targets."""

    max_epochs: int = 5
    """Upper limit on passes over the training split per target update."""
    batch_size: int = 256
    """Rows per member per gradient step."""
    patience: int = 5
    """Epochs without a validation improvement (against the current targets) that end an update."""
    td_lambda: float = 0.95
    """``lambda`` of the lambda-returns: 0 is one-step TD, 1 the Monte-Carlo return."""
    target_updates: int = 20
    """How many times the frozen copy that the targets bootstrap from is refreshed per fit."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.td_lambda) and 0.0 <= self.td_lambda <= 1.0):
            raise ConfigError(f"ValueFitConfig.td_lambda must be in [0, 1], got {self.td_lambda}")
        if not (isinstance(self.target_updates, int) and self.target_updates >= 1):
            raise ConfigError(
                f"ValueFitConfig.target_updates must be an integer >= 1, got {self.target_updates!r}"
            )


def segment_ends(
    obs: np.ndarray, next_obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
) -> np.ndarray:
    """``(N,)`` bool: row ``t`` ends a stored segment (terminated, truncated, the last row, or
    row ``t + 1`` does not start where row ``t`` ended)."""
    ends = np.asarray(terminated, bool) | np.asarray(truncated, bool)
    ends = ends.copy()
    if len(ends):
        ends[-1] = True
        ends[:-1] |= ~(np.asarray(next_obs)[:-1] == np.asarray(obs)[1:]).all(axis=1)
    return ends


def lambda_returns(
    reward: np.ndarray,
    terminated: np.ndarray,
    ends: np.ndarray,
    next_values: np.ndarray,
    discount: float,
    td_lambda: float,
) -> np.ndarray:
    """Per-member lambda-returns ``(E, N)`` of rows stored in time order (module docstring).

    ``reward (N,)``, ``terminated (N,)`` bool, ``ends (N,)`` bool (:func:`segment_ends`),
    ``next_values (E, N)`` the frozen values of each row's next observation.
    """
    returns = np.empty_like(next_values, dtype=np.float64)
    following = np.zeros(next_values.shape[0])
    alive = discount * (1.0 - np.asarray(terminated, np.float64))
    for t in range(len(reward) - 1, -1, -1):
        bootstrap = (
            next_values[:, t] if ends[t] else (1 - td_lambda) * next_values[:, t] + td_lambda * following
        )
        following = reward[t] + alive[t] * bootstrap
        returns[:, t] = following
    return returns


class ValueEnsemble(nn.Module):
    """``E`` critics ``V_e(s)`` on normalised observations (see the module docstring).

    Args:
        observation_size: ``S``.
        config: the architecture and discount.
    """

    output_mean: Tensor
    output_std: Tensor

    def __init__(self, observation_size: int, config: ValueConfig | None = None) -> None:
        super().__init__()
        if not (isinstance(observation_size, int) and observation_size >= 1):
            raise ConfigError(f"observation_size must be an integer >= 1, got {observation_size!r}")
        self.config = config if config is not None else ValueConfig()
        self.observation_size = observation_size
        self.ensemble_size = self.config.ensemble_size
        self.discount = self.config.discount
        E, width = self.config.ensemble_size, self.config.hidden_size
        sizes = [observation_size] + [width] * self.config.hidden_layers
        self.hidden = nn.ModuleList(EnsembleLinear(E, a, b) for a, b in itertools.pairwise(sizes))
        self.head = EnsembleLinear(E, width, 1)
        self.input_normalizer = Normalizer(observation_size)
        self.register_buffer("output_mean", torch.zeros(()))
        self.register_buffer("output_std", torch.ones(()))
        self.to(resolve_device(self.config.device))

    @property
    def device(self) -> torch.device:
        """Where the weights live."""
        return self.head.weight.device

    @property
    def dtype(self) -> torch.dtype:
        """The weights' dtype (inputs are cast to it)."""
        return self.head.weight.dtype

    def _normalized(self, obs: Tensor) -> Tensor:
        """``obs (B, S)`` -> ``(E, B)`` in normalised value units."""
        h = self.input_normalizer(obs.to(self.dtype)).expand(self.ensemble_size, *obs.shape)
        for layer in self.hidden:
            h = functional.silu(layer(h))
        return self.head(h)[..., 0]

    def values(self, obs: Tensor) -> Tensor:
        """Every member's value: ``obs (..., S)`` -> ``(E, ...)``."""
        if obs.shape[-1:] != (self.observation_size,):
            raise InputError(f"expected obs (..., {self.observation_size}), got {tuple(obs.shape)}")
        batch = obs.shape[:-1]
        flat = obs.reshape(-1, self.observation_size)
        return (self._normalized(flat) * self.output_std + self.output_mean).reshape(
            self.ensemble_size, *batch
        )

    def forward(self, obs: Tensor) -> Tensor:
        """:meth:`values`."""
        return self.values(obs)

    def _renormalize(self, obs: Tensor, targets: Tensor) -> None:
        """New input and output statistics from ``obs (N, S)`` and ``targets (E, N)``, with the
        first and last layers adjusted so that the function is unchanged (a warm start stays one)."""
        first = typing.cast(EnsembleLinear, self.hidden[0])
        refit_input_statistics(self.input_normalizer, first, *self.input_normalizer.statistics(obs))
        mean = targets.mean()
        std = targets.std(unbiased=False).clamp_min(1e-3)
        with torch.no_grad():
            ratio = self.output_std / std
            self.head.weight.mul_(ratio)
            self.head.bias.copy_((self.head.bias * self.output_std + self.output_mean - mean) / std)
            self.output_mean.copy_(mean)
            self.output_std.copy_(std)

    def fit(self, transitions: TransitionData, config: ValueFitConfig | None = None) -> dict[str, float]:
        """Fit every member to lambda-returns of ``transitions`` (rows in time order, with a
        ``truncated`` field where it exists); returns ``value/...`` metrics.

        ``value/td_error`` is the mean absolute one-step TD error ``|r + gamma (1 - d) V(s') - V(s)|``
        of the members' mean on the held-out rows, ``value/mean`` the mean value of all stored
        states, ``value/spread`` the mean std over members there.
        """
        config = config if config is not None else ValueFitConfig()
        obs, next_obs, reward, terminated, truncated = _columns(transitions, self.observation_size)
        ends = segment_ends(obs, next_obs, terminated, truncated)
        obs_t = torch.as_tensor(obs, dtype=self.dtype, device=self.device)
        next_t = torch.as_tensor(next_obs, dtype=self.dtype, device=self.device)
        generator = torch.Generator().manual_seed(config.seed)
        n = len(obs)
        n_validation = max(1, round(config.validation_fraction * n))
        order = torch.randperm(n, generator=generator)
        validation, train = order[:n_validation], order[n_validation:]
        E, n_train = self.ensemble_size, len(train)
        member_rows = (
            train[torch.randint(n_train, (E, n_train), generator=generator)]
            if config.bootstrap
            else train.expand(E, n_train)
        ).to(self.device)
        epochs = 0
        for update in tqdm(
            range(config.target_updates), desc="value", disable=not config.progress, leave=False
        ):
            frozen = copy.deepcopy(self).eval()
            with torch.no_grad():
                next_values = _in_chunks(frozen, next_t).double().cpu().numpy()
            targets_numpy = lambda_returns(
                reward, terminated, ends, next_values, self.discount, config.td_lambda
            )
            targets = torch.as_tensor(targets_numpy, dtype=self.dtype, device=self.device)
            if update == 0:
                self._renormalize(obs_t, targets)
            epochs += self._regress(
                obs_t, targets, member_rows, validation.to(self.device), config, generator
            )
        self.eval()
        return self._metrics(obs_t, next_t, reward, terminated, validation, epochs)

    def _regress(
        self,
        obs: Tensor,
        targets: Tensor,
        member_rows: Tensor,
        validation: Tensor,
        config: ValueFitConfig,
        generator: torch.Generator,
    ) -> int:
        """Regress member ``e`` onto ``targets[e]`` on its rows; early stopping on the held-out
        rows, the best epoch's weights kept. Returns the epochs run."""
        E, n_train = member_rows.shape
        scaled = (targets - self.output_mean) / self.output_std
        optimizer = torch.optim.Adam(
            self.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        members = torch.arange(E, device=self.device)[:, None]

        def validation_error() -> Tensor:
            with torch.no_grad():
                return ((self._normalized(obs[validation]) - scaled[:, validation]) ** 2).mean(dim=1)

        stopping = MemberEarlyStopping(self, validation_error(), config.patience)
        epochs = 0
        for _ in range(config.max_epochs):
            self.train()
            shuffle = torch.argsort(torch.rand(E, n_train, generator=generator), dim=1).to(self.device)
            epoch_rows = torch.gather(member_rows, 1, shuffle)
            for start in range(0, n_train, config.batch_size):
                rows = epoch_rows[:, start : start + config.batch_size]  # (E, b)
                h = self.input_normalizer(obs[rows])  # (E, b, S): member e on its own rows
                for layer in self.hidden:
                    h = functional.silu(layer(h))
                loss = ((self.head(h)[..., 0] - scaled[members, rows]) ** 2).mean(dim=1).sum()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            epochs += 1
            stopping.update(validation_error())
            if stopping.done:
                break
        stopping.restore()
        return epochs

    def _metrics(
        self,
        obs: Tensor,
        next_obs: Tensor,
        reward: np.ndarray,
        terminated: np.ndarray,
        validation: Tensor,
        epochs: int,
    ) -> dict[str, float]:
        with torch.no_grad():
            values = _in_chunks(self, obs)
            next_values = _in_chunks(self, next_obs[validation.to(self.device)]).mean(dim=0)
        rows = validation.numpy()
        alive = torch.as_tensor(
            1.0 - terminated[rows].astype(np.float64), dtype=self.dtype, device=self.device
        )
        td = (
            torch.as_tensor(reward[rows], dtype=self.dtype, device=self.device)
            + self.discount * alive * next_values
            - values.mean(dim=0)[validation.to(self.device)]
        )
        return {
            "value/td_error": float(td.abs().mean()),
            "value/mean": float(values.mean()),
            "value/spread": float(values.std(dim=0, unbiased=False).mean())
            if self.ensemble_size > 1
            else 0.0,
            "value/epochs": float(epochs),
        }


_EVALUATION_ROWS = 8192
"""Rows per forward pass when evaluating a whole buffer (bounds the activations' memory)."""


def _in_chunks(value: ValueEnsemble, obs: Tensor) -> Tensor:
    """``value.values(obs (N, S))`` -> ``(E, N)``, :data:`_EVALUATION_ROWS` rows at a time."""
    return torch.cat([value.values(chunk) for chunk in obs.split(_EVALUATION_ROWS)], dim=1)


def _columns(
    data: TransitionData, observation_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``obs, next_obs (N, S)`` float64, ``reward (N,)`` float64, ``terminated, truncated (N,)`` bool,
    checked for shape, length and finiteness."""

    def column(name: str, shape: tuple[int, ...]) -> np.ndarray:
        value = np.asarray(torch.as_tensor(getattr(data, name)).cpu().numpy())
        if value.shape[1:] != shape:
            expected = ", ".join(["N", *map(str, shape)])
            raise InputError(f"transitions.{name} must have shape ({expected}), got {tuple(value.shape)}")
        return value

    obs = column("obs", (observation_size,)).astype(np.float64)
    next_obs = column("next_obs", (observation_size,)).astype(np.float64)
    reward = column("reward", ()).astype(np.float64)
    terminated = column("terminated", ()).astype(bool)
    truncated = (
        column("truncated", ()).astype(bool) if hasattr(data, "truncated") else np.zeros(len(obs), bool)
    )
    if len({len(obs), len(next_obs), len(reward), len(terminated), len(truncated)}) != 1:
        raise InputError("transitions fields must share one length N")
    if len(obs) < 2:
        raise InputError(f"need at least 2 transitions to fit a value (one held out), got {len(obs)}")
    finite = np.isfinite(obs).all(axis=1) & np.isfinite(next_obs).all(axis=1) & np.isfinite(reward)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise InputError(f"transition {row} is not finite; drop non-finite transitions before fitting")
    return obs, next_obs, reward, terminated, truncated
