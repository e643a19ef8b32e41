"""Fitting the combined and learned gates from what training already has.

**Labels of the learned gate** (:func:`thinking_benefit`). Every DAgger-labelled state ``s`` of
a run holds the planner's action ``a_plan``; the policy proposes ``a_pi = pi(s)``. The model and
the value estimate what each is worth: ``Q(s, a)`` is ``a`` then the policy in closed loop for
``horizon - 1`` model steps on every ensemble member, discounted rewards plus ``gamma^H V`` of the
end state (:meth:`~hybrid.planners.rollout.TrajectoryScorer.policy_returns`), and the label is
``Q(s, a_plan) - Q(s, a_pi)``: the return thinking at ``s`` is predicted to gain, the same
quantity the oracle measures on the true env (``hybrid.eval.oracle``). Only training-time data
enters: the stored label states and actions, the run's model, value, policy and known reward;
no env is stepped.

**Scales of the combined gate** (:func:`combined_scales`): each signal's
:data:`~hybrid.gates.COMBINED_QUANTILE` over a training round's steps.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from hybrid.agent import ProposalPolicy, imagine_batch
from hybrid.core import DynamicsModel, Task, ValueFunction
from hybrid.gates import (
    COMBINED_QUANTILE,
    FEATURE_SIGNALS,
    SIGNALS,
    GateFit,
    scorable_signals,
    signal_features,
)
from hybrid.models.benefit import BenefitConfig, BenefitFitConfig, BenefitModel
from hybrid.planners.rollout import CHUNK_ROWS, TrajectoryScorer

ROWS_PER_CALL = CHUNK_ROWS
"""Labelled states rolled out (or imagined) together in one model call per step."""


@torch.no_grad()
def thinking_benefit(
    model: DynamicsModel,
    task: Task,
    value: ValueFunction | None,
    policy: ProposalPolicy,
    obs: Tensor,
    planned: Tensor,
    horizon: int,
) -> Tensor:
    """``Q(s, a_plan) - Q(s, pi(s))`` of each row of ``obs (N, S)`` with the planner's actions
    ``planned (N, A)`` -> ``(N,)`` (module docstring); NaN where a rollout broke."""
    scorer = TrajectoryScorer(model, task, propagation="all", value=value)

    def act(states: Tensor) -> Tensor:
        return policy(states)[0]

    gains = []
    for first in range(0, len(obs), ROWS_PER_CALL):
        rows = obs[first : first + ROWS_PER_CALL].to(model.dtype)
        with_plan = scorer.policy_returns(rows, planned[first : first + ROWS_PER_CALL], act, horizon)
        without = scorer.policy_returns(rows, act(rows), act, horizon)
        gain = with_plan - without
        gains.append(torch.where(torch.isfinite(gain), gain, torch.full_like(gain, torch.nan)))
    return torch.cat(gains) if gains else obs.new_zeros(0)


def combined_scales(scores: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Signal name -> its :data:`~hybrid.gates.COMBINED_QUANTILE` over ``scores`` (a round's
    scores per signal); a signal whose quantile is not finite and > 0 is left out."""
    scales = {}
    for name, values in scores.items():
        finite = np.asarray(values, dtype=np.float64)
        finite = finite[np.isfinite(finite)]
        if len(finite) and name in SIGNALS:
            scale = float(np.quantile(finite, COMBINED_QUANTILE))
            if np.isfinite(scale) and scale > 0.0:
                scales[name] = scale
    return scales


def feature_signals(policy_heads: bool, has_value: bool) -> tuple[str, ...]:
    """The :data:`~hybrid.gates.FEATURE_SIGNALS` an agent can give (of
    :func:`~hybrid.gates.scorable_signals`), in their feature order."""
    scorable = scorable_signals(policy_heads, has_value)
    return tuple(name for name in FEATURE_SIGNALS if name in scorable)


@torch.no_grad()
def gate_features(
    policy: ProposalPolicy,
    model: DynamicsModel,
    value: ValueFunction | None,
    obs: Tensor,
    imagination_horizon: int,
    signals: tuple[str, ...],
) -> Tensor:
    """:func:`~hybrid.gates.signal_features` of the proposal at each row of ``obs (N, S)``
    -> ``(N, D)``, the proposals imagined in batches."""
    rows: list[Tensor] = []
    for first in range(0, len(obs), ROWS_PER_CALL):
        proposals = imagine_batch(
            policy, model, obs[first : first + ROWS_PER_CALL], imagination_horizon, value
        )
        rows.extend(signal_features(proposal, signals) for proposal in proposals)
    return torch.stack(rows)


def fit_gate(
    model: DynamicsModel,
    task: Task,
    value: ValueFunction | None,
    policy: ProposalPolicy,
    imagination_horizon: int,
    label_obs: np.ndarray,
    label_actions: np.ndarray,
    round_scores: Mapping[str, np.ndarray],
    signals: tuple[str, ...],
    config: BenefitConfig,
    fit: BenefitFitConfig,
) -> tuple[GateFit, dict[str, float]]:
    """The run's :class:`~hybrid.gates.GateFit`: the combined gate's scales from
    ``round_scores``, the learned gate's network (reading ``signals``, see
    :func:`feature_signals`) regressed on the benefit labels of the newest ``fit.max_states``
    of ``label_obs (N, S)`` / ``label_actions (N, A)`` (none with fewer than
    ``fit.least_states`` finite labels); and ``gate/...`` metrics."""
    scales = combined_scales(round_scores)
    obs = torch.as_tensor(label_obs[-fit.max_states :], dtype=model.dtype, device=model.device)
    planned = torch.as_tensor(label_actions[-fit.max_states :], dtype=model.dtype, device=model.device)
    metrics: dict[str, float] = {"gate/benefit_rows": float(len(obs))}
    if len(obs) < fit.least_states:
        return GateFit(scales), metrics
    benefit = thinking_benefit(model, task, value, policy, obs, planned, fit.horizon)
    finite = torch.isfinite(benefit)
    if int(finite.sum()) < fit.least_states:
        return GateFit(scales), {**metrics, "gate/benefit_rows": float(finite.sum())}
    obs, benefit = obs[finite], benefit[finite]
    features = gate_features(policy, model, value, obs, imagination_horizon, signals)
    network = BenefitModel(features.shape[1], config)
    metrics.update(network.fit(features, benefit, fit))
    metrics["gate/benefit_positive_share"] = float((benefit > 0).double().mean())
    return GateFit(scales, network, signals), metrics
