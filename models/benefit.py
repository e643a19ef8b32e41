"""The learned gate's network: a small MLP that predicts the benefit of thinking at a state.

``BenefitModel`` maps a gate's feature vector (the signals' log-scores and the state and action
the policy proposes, see :func:`hybrid.gates.signal_features`) to the return the planner's first
action is predicted to gain over the policy's. It is fitted by regression (a Huber loss on
standardised targets, early stopping on a held-out split, the best epoch's weights kept) to
labels that training computes from its own model and value (:mod:`hybrid.gate_learning`);
inputs and outputs are standardised with statistics saved as buffers with the weights.

Shapes: ``D`` features, ``N`` labelled states.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional

from hybrid.errors import InputError
from hybrid.models.device import resolve_device
from hybrid.models.fitting import EarlyStopping, FitSchedule
from hybrid.models.layers import Normalizer
from hybrid.models.limits import MAX_HIDDEN_LAYERS, MAX_HIDDEN_SIZE, MAX_HORIZON, check_count

MAX_FEATURES = 100_000
"""Most inputs a benefit model may read (a record is untrusted input)."""


@dataclass(frozen=True)
class BenefitConfig:
    """Architecture of :class:`BenefitModel`."""

    hidden_size: int = 64
    """Width of every hidden layer."""
    hidden_layers: int = 2
    """Number of hidden layers (SiLU activations)."""
    device: str = "auto"
    """``"auto"`` (CUDA when available, else CPU), or a torch device string."""

    def __post_init__(self) -> None:
        check_count("BenefitConfig", "hidden_size", self.hidden_size, MAX_HIDDEN_SIZE)
        check_count("BenefitConfig", "hidden_layers", self.hidden_layers, MAX_HIDDEN_LAYERS)


@dataclass(frozen=True)
class BenefitFitConfig(FitSchedule):
    """How the learned gate is fitted: the schedule, plus how its labels are computed."""

    batch_size: int = 128
    """Rows per gradient step."""
    horizon: int = 20
    """Model steps of the two returns a label compares (the planner's first action or the
    policy's, then the policy), before the value's tail."""
    max_states: int = 256
    """States of the newest round a fit labels at most (evenly spaced over the round): each
    label costs a fresh plan (:mod:`hybrid.gate_learning`)."""
    least_states: int = 32
    """Fewer finite labels than this fit no model (the learned gate is then unavailable)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count("BenefitFitConfig", "horizon", self.horizon, MAX_HORIZON)
        check_count("BenefitFitConfig", "max_states", self.max_states, 10_000_000)
        check_count("BenefitFitConfig", "least_states", self.least_states, self.max_states, minimum=2)


class BenefitModel(nn.Module):
    """``features (..., D) -> (...)`` the predicted benefit of thinking, in return units.

    Args:
        feature_size: ``D``.
        config: the architecture.
    """

    output_mean: Tensor
    output_std: Tensor

    def __init__(self, feature_size: int, config: BenefitConfig | None = None) -> None:
        super().__init__()
        check_count("BenefitModel", "feature_size", feature_size, MAX_FEATURES)
        self.config = config if config is not None else BenefitConfig()
        self.feature_size = feature_size
        sizes = [feature_size] + [self.config.hidden_size] * self.config.hidden_layers
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(sizes))
        self.head = nn.Linear(self.config.hidden_size, 1)
        self.input_normalizer = Normalizer(feature_size)
        self.register_buffer("output_mean", torch.zeros(()))
        self.register_buffer("output_std", torch.ones(()))
        self.to(resolve_device(self.config.device))

    @property
    def device(self) -> torch.device:
        """Where the weights live."""
        return self.head.weight.device

    def standardized(self, features: Tensor) -> Tensor:
        """``features (..., D) -> (...)`` the prediction in standard units of the fitted labels
        (what the gate's score is a monotone function of)."""
        if features.shape[-1:] != (self.feature_size,):
            raise InputError(f"expected features (..., {self.feature_size}), got {tuple(features.shape)}")
        h = self.input_normalizer(features.to(self.device, self.head.weight.dtype))
        for layer in self.hidden:
            h = functional.silu(layer(h))
        return self.head(h)[..., 0]

    def gate_score(self, features: Tensor) -> Tensor:
        """``features (..., D) -> (...)`` the learned gate's score: ``softplus`` of
        :meth:`standardized` (monotone in the predicted benefit, and >= 0 as a threshold is)."""
        return functional.softplus(self.standardized(features))

    def forward(self, features: Tensor) -> Tensor:
        """``features (..., D) -> (...)`` the predicted benefit in return units."""
        return self.standardized(features) * self.output_std + self.output_mean

    def fit(
        self, features: Tensor, benefit: Tensor, config: BenefitFitConfig | None = None
    ) -> dict[str, float]:
        """Regress onto ``benefit (N,)`` from ``features (N, D)`` (finite rows only); returns
        ``gate/...`` metrics: the held-out Spearman correlation of prediction and label
        (``gate/benefit_rank_correlation``), the labels' mean and std, the rows and epochs."""
        config = config if config is not None else BenefitFitConfig()
        if (
            features.ndim != 2
            or features.shape[1] != self.feature_size
            or benefit.shape != features.shape[:1]
        ):
            raise InputError(
                f"expected features (N, {self.feature_size}) and benefit (N,), got "
                f"{tuple(features.shape)} and {tuple(benefit.shape)}"
            )
        dtype = self.head.weight.dtype
        x, y = features.to(self.device, dtype), benefit.to(self.device, dtype)
        finite = torch.isfinite(x).all(dim=1) & torch.isfinite(y)
        x, y = x[finite], y[finite]
        if len(y) < 2:
            raise InputError(f"a benefit model needs at least 2 finite labelled rows, got {len(y)}")
        self.input_normalizer.set_statistics(*self.input_normalizer.statistics(x))
        with torch.no_grad():
            self.output_mean.copy_(y.mean())
            self.output_std.copy_(y.std(unbiased=False).clamp_min(1e-8))
        scaled = (y - self.output_mean) / self.output_std
        generator = torch.Generator().manual_seed(config.seed)
        order = torch.randperm(len(y), generator=generator).to(self.device)
        held = max(1, round(config.validation_fraction * len(y)))
        validation, train = order[:held], order[held:] if len(y) > held else order[:held]
        optimizer = torch.optim.Adam(
            self.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )

        def validation_loss() -> float:
            with torch.no_grad():
                return float(functional.smooth_l1_loss(self.standardized(x[validation]), scaled[validation]))

        stopping, epochs = EarlyStopping(self, validation_loss(), config.patience), 0
        for epoch in range(config.max_epochs):
            self.train()
            shuffled = train[torch.randperm(len(train), generator=generator).to(self.device)]
            for start in range(0, len(shuffled), config.batch_size):
                rows = shuffled[start : start + config.batch_size]
                loss = functional.smooth_l1_loss(self.standardized(x[rows]), scaled[rows])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            epochs += 1
            stopping.update(validation_loss(), epoch)
            if stopping.done:
                break
        stopping.restore()
        self.eval()
        with torch.no_grad():
            predicted = self.standardized(x[validation])
        return {
            "gate/benefit_rank_correlation": rank_correlation(predicted, scaled[validation]),
            "gate/benefit_mean": float(self.output_mean),
            "gate/benefit_std": float(self.output_std),
            "gate/benefit_rows": float(len(y)),
            "gate/benefit_epochs": float(epochs),
        }


def rank_correlation(first: Tensor, second: Tensor) -> float:
    """Spearman's correlation of two ``(N,)`` tensors (ties ranked by order; NaN for ``N < 2``
    or a constant input)."""
    if len(first) < 2:
        return math.nan
    ranks = [torch.argsort(torch.argsort(t)).double() for t in (first, second)]
    centred = [r - r.mean() for r in ranks]
    norm = float(centred[0].norm() * centred[1].norm())
    if norm == 0.0:
        return math.nan
    return float((centred[0] * centred[1]).sum()) / norm
