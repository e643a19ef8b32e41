"""Fitting the combined and learned gates from what training already has.

**Labels of the learned gate** (:func:`thinking_benefit`, :func:`fit_gate`). At states ``s``
of the newest round, which no fit of the policy has seen yet (the fit stage labels them before
the policy is trained on the round), the planner makes a *fresh* plan on some of the ensemble's
members (:meth:`~hybrid.models.dynamics.EnsembleDynamics.members`), and the label is scored on
the *other* members: ``Q(s, a)`` is ``a`` then the policy in closed loop for ``horizon - 1``
model steps on every scoring member, discounted rewards plus ``gamma^H V`` of the end state
(:meth:`~hybrid.planners.rollout.TrajectoryScorer.policy_returns`), and the label is
``Q(s, a_plan) - Q(s, pi(s))``: the return thinking at ``s`` is predicted to gain, the same
quantity the oracle measures on the true env (``hybrid.eval.oracle``).

Why so: labels at the states the policy was just distilled on are in-sample residuals that
shrink toward zero, and a plan scored on the members it was optimised against is rewarded for
the errors it exploited. The features the network reads are computed by the same models and
policy the labels are (the round's refitted ensemble, the policy before its fit on the round).
Only training-time data enters: the round's states and the run's model, value, policy, planner
and known reward; no env is stepped.

**Scales of the combined gate** (:func:`combined_scales`): each signal's
:data:`~hybrid.gates.COMBINED_QUANTILE` over a training round's steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
from torch import Tensor

from hybrid.agent import ProposalPolicy, imagine_batch
from hybrid.core import DynamicsModel, Planner, Task, ValueFunction
from hybrid.fresh_plans import plan_states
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


def split_models(model: DynamicsModel, seed: int) -> tuple[DynamicsModel, DynamicsModel, int]:
    """``(planning model, scoring model, scoring members)``: an ensemble with ``E >= 2`` and
    :meth:`~hybrid.models.dynamics.EnsembleDynamics.members` split at random (seeded) into
    ``ceil(E / 2)`` planning members and the rest; any other model plans and scores on itself
    (scoring members 0: an exact model has no errors for a plan to exploit)."""
    members = getattr(model, "members", None)
    if not callable(members) or model.ensemble_size < 2:
        return model, model, 0
    order = torch.randperm(model.ensemble_size, generator=torch.Generator().manual_seed(seed)).tolist()
    half = (model.ensemble_size + 1) // 2
    return members(sorted(order[:half])), members(sorted(order[half:])), model.ensemble_size - half


def fit_gate(
    model: DynamicsModel,
    task: Task,
    value: ValueFunction | None,
    policy: ProposalPolicy,
    imagination_horizon: int,
    planner_for: Callable[[DynamicsModel], Planner],
    obs: np.ndarray,
    round_scores: Mapping[str, np.ndarray],
    signals: tuple[str, ...],
    config: BenefitConfig,
    fit: BenefitFitConfig,
    plan_batch: int = 64,
) -> tuple[GateFit, dict[str, float]]:
    """The run's :class:`~hybrid.gates.GateFit`: the combined gate's scales from
    ``round_scores``, and the learned gate's network (reading ``signals``, see
    :func:`feature_signals`) regressed on the benefit labels (module docstring) at
    ``fit.max_states`` states evenly spaced over ``obs (N, S)``, the states of the newest round
    that the policy has not been fitted on; fresh plans by ``planner_for(planning model)``
    (:func:`split_models`, seeded by ``fit.seed``), ``plan_batch`` states per batch of
    plans. No network with fewer than ``fit.least_states`` finite labels. Returns the fit and
    ``gate/...`` metrics."""
    scales = combined_scales(round_scores)
    picked = np.unique(np.linspace(0, len(obs) - 1, min(len(obs), fit.max_states)).round().astype(int))
    states = torch.as_tensor(np.asarray(obs)[picked], dtype=model.dtype, device=model.device)
    metrics: dict[str, float] = {"gate/benefit_rows": float(len(states))}
    if len(states) < fit.least_states:
        return GateFit(scales), metrics
    planning, scoring, scoring_members = split_models(model, fit.seed)
    metrics["gate/label_scoring_members"] = float(scoring_members)
    planned, ok = plan_states(
        planner_for(planning), policy, planning, states, imagination_horizon, plan_batch
    )
    benefit = thinking_benefit(
        scoring, task, value, policy, states, planned.to(model.device, model.dtype), fit.horizon
    )
    finite = torch.isfinite(benefit) & ok.to(benefit.device)
    metrics["gate/benefit_rows"] = float(finite.sum())
    if int(finite.sum()) < fit.least_states:
        return GateFit(scales), metrics
    states, benefit = states[finite], benefit[finite]
    features = gate_features(policy, model, value, states, imagination_horizon, signals)
    with torch.random.fork_rng(devices=[]):  # the initial weights from the fit's seed alone
        torch.manual_seed(fit.seed)
        network = BenefitModel(features.shape[1], config)
    metrics.update(network.fit(features, benefit, fit))
    metrics["gate/benefit_positive_share"] = float((benefit > 0).double().mean())
    return GateFit(scales, network, signals), metrics
