"""A probabilistic ensemble of dynamics models in the manner of PETS (Chua et al., 2018).

Each of ``E`` members is an MLP from ``[obs, action]`` to a Gaussian over the change of
observation and the reward (mean and log-variance), plus a termination logit where the env can
terminate. All members run as one batched matmul per layer (weights ``(E, in, out)``), never a
Python loop over members. Inputs and targets are standardised by :class:`Normalizer` buffers,
saved with the weights. The log-variance is soft-bounded by learned per-member, per-output
minimum and maximum, as in PETS, so the predicted variance can neither explode nor collapse.

:func:`fit_ensemble` fits it: a held-out validation split shared by all members; each member
trains on its own bootstrap sample of the rest with the Gaussian negative log-likelihood (plus
a small penalty that pulls the log-variance bounds together, and a cross-entropy for the
termination head); each member stops on its own when its validation error has not improved
for ``patience`` epochs, and ends with the weights of its best epoch. Refitting a trained model
recomputes the normalisers from the new data *without* changing the function the ensemble
computes (see :meth:`EnsembleDynamics.renormalize`), so a warm start starts where the last fit
ended.

Shapes: ``S`` observation size, ``A`` action size, ``E`` members, ``B`` batch, ``T`` targets
(``S`` observation changes, plus one reward when it is learned).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import typing
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional
from tqdm.auto import tqdm

from hybrid.core import Prediction
from hybrid.errors import ConfigError, InputError
from hybrid.models.device import resolve_device
from hybrid.models.fitting import FitConfig, MemberEarlyStopping, TransitionData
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

    @torch.no_grad()
    def mean_jacobian(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """The members' mean next observation of ``obs (B, S)``, ``action (B, A)`` and its
        Jacobian with respect to ``[obs, action]``: ``((B, S), (B, S, S + A))``, in forward mode:
        the ``S + A`` tangent directions ride through each layer as extra rows of the same
        batched matmul (``d silu(a) = silu'(a) da``), one pass instead of a forward and ``S``
        reverse passes of autograd. The same numbers as autograd's Jacobian of the mean of
        :meth:`predict`'s means (tested)."""
        E, S = self.ensemble_size, self.observation_size
        B, n = obs.shape[0], S + self.action_size
        inputs = self.normalized_inputs(obs, action)  # (E, B, n)
        # d normalized / d [obs, action] = diag(1 / std): the tangent rows of each input row
        tangents = torch.diag_embed(1.0 / self.input_normalizer.std).to(inputs.dtype)  # (n, n)
        tangents = tangents.expand(E, B, n, n)
        h = inputs
        for layer in self.hidden:
            linear = typing.cast(EnsembleLinear, layer)
            a = layer(h)  # (E, B, W)
            da = (tangents.reshape(E, B * n, -1) @ linear.weight).reshape(E, B, n, -1)
            sigmoid = torch.sigmoid(a)
            slope = sigmoid * (1.0 + a * (1.0 - sigmoid))  # silu'(a)
            h, tangents = a * sigmoid, da * slope[:, :, None, :]
        head = self.head
        change = self.target_normalizer.denormalize(head(h)[..., : self.target_size])[..., :S]
        d_out = (tangents.reshape(E, B * n, -1) @ head.weight[..., :S]).reshape(E, B, n, S)
        jacobian = (d_out * self.target_normalizer.std[:S]).transpose(2, 3)  # (E, B, S, n)
        jacobian = jacobian + torch.eye(S, n, dtype=jacobian.dtype, device=jacobian.device)  # obs + change
        return (obs.to(self.dtype) + change).mean(dim=0), jacobian.mean(dim=0)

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

    def members(self, indices: Sequence[int]) -> EnsembleDynamics:
        """A new ensemble of the members ``indices`` (copies of their weights, the same
        normalisers, device and dtype): ``E' = len(indices)`` members that predict exactly as
        those members of this one do. Planning on some members and scoring the plan on the
        others keeps the score from rewarding the errors the plan exploited."""
        chosen = [int(index) for index in indices]
        if (
            not chosen
            or len(set(chosen)) != len(chosen)
            or not all(0 <= i < self.ensemble_size for i in chosen)
        ):
            raise InputError(
                f"members must be distinct indices in [0, {self.ensemble_size}), got {list(indices)}"
            )
        config = dataclasses.replace(self.config, ensemble_size=len(chosen), device=str(self.device))
        with torch.random.fork_rng(devices=[]):  # its initial weights are replaced: draw none
            subset = EnsembleDynamics(self.observation_size, self.action_size, config).to(self.dtype)
        rows = torch.as_tensor(chosen, device=self.device)
        per_member = ("hidden.", "head.", "min_log_variance", "max_log_variance")
        state = {
            key: value.index_select(0, rows) if key.startswith(per_member) else value
            for key, value in self.state_dict().items()
        }
        subset.load_state_dict(state)
        return subset

    def fit(self, transitions: TransitionData, config: FitConfig | None = None) -> dict[str, float]:
        """Train on ``transitions`` and return metrics; see :func:`fit_ensemble`."""
        return fit_ensemble(self, transitions, config if config is not None else FitConfig())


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
