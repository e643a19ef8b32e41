"""The terminal value in the planners, the proposal and the gate: known values, exact models."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.errors import ConfigError, InputError
from hybrid.gates import AlwaysPlan, NeverPlan, ValueDisagreementGate, make_gate
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import LinearModel
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig, TrajectoryScorer
from hybrid.tasks import Task, never_terminates
from tests.fake_models import KnownValue

pytestmark = pytest.mark.timeout(60)

ACTIONS = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def integrator() -> LinearDynamics:
    """``x' = x + u``, one state, one action, exact."""
    return LinearDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), device="cpu")


def zero_reward() -> Task:
    """No reward at all within the horizon: only a terminal value can tell sequences apart."""

    def reward(obs, action, next_obs):
        return torch.zeros(obs.shape[:-1], dtype=obs.dtype)

    return Task("zero", reward, never_terminates)


def peaked_at_two(obs: torch.Tensor) -> torch.Tensor:
    """``V(x) = -(x - 2)^2``: the best place to end is x = 2."""
    return -((obs[..., 0] - 2.0) ** 2)


def test_only_the_terminal_value_separates_two_sequences() -> None:
    model, task = integrator(), zero_reward()
    towards, away = torch.full((5, 1), 0.4), torch.full((5, 1), -0.4)
    candidates = torch.stack([towards, away]).double()
    obs = torch.zeros(1, dtype=torch.float64)
    blind = TrajectoryScorer(model, task).score(obs, candidates)
    seeing = TrajectoryScorer(model, task, value=KnownValue(1, peaked_at_two, 0.9)).score(obs, candidates)
    assert blind is not None and seeing is not None
    assert float(blind.returns[0]) == float(blind.returns[1]) == 0.0
    # towards ends at x = 2 (V = 0), away at x = -2 (V = -16), both weighted by 0.9^5
    np.testing.assert_allclose(seeing.returns.numpy(), [0.0, -16.0 * 0.9**5], atol=1e-9)


@pytest.mark.parametrize("planner", ["cem", "qp"])
def test_both_planners_end_where_the_value_peaks(planner: str) -> None:
    model, task, value = integrator(), zero_reward(), KnownValue(1, peaked_at_two, 0.9)
    if planner == "cem":
        chosen = CEMPlanner(model, task, ACTIONS, SamplingConfig(horizon=5, seed=0), value)
    else:
        chosen = QPPlanner(model, task, ACTIONS, QPPlannerConfig(horizon=5), value)
    plan = chosen.plan(torch.zeros(1))
    final = float(plan.actions.sum())  # x_5 = x_0 + sum u
    assert plan.ok
    assert abs(final - 2.0) < (0.05 if planner == "cem" else 1e-3)
    assert plan.expected_return == pytest.approx(-(0.9**5) * (final - 2.0) ** 2, abs=1e-6)


def test_the_qp_planner_follows_a_linear_value_to_the_bound() -> None:
    """V(x) = 3x has a zero Hessian (only the regularisation keeps the QP strictly convex): the
    best plan pushes the action to its upper bound at every step."""
    value = KnownValue(1, lambda obs: 3.0 * obs[..., 0], 0.95)
    plan = QPPlanner(integrator(), zero_reward(), ACTIONS, QPPlannerConfig(horizon=4), value).plan(
        torch.zeros(1)
    )
    assert plan.ok
    np.testing.assert_allclose(plan.actions.numpy(), np.ones((4, 1)), atol=1e-6)


@pytest.mark.parametrize("planner", ["cem", "qp"])
def test_a_value_of_zero_with_discount_one_changes_no_plan_bit_for_bit(planner: str) -> None:
    """The terminal path adds exactly its term: V = 0 with gamma = 1 gives today's plan."""
    task = Task(
        "quadratic", lambda o, a, n: -((n[..., 0] - 1.5) ** 2) - 0.1 * a[..., 0] ** 2, never_terminates
    )
    zero = KnownValue(1, lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.float64), 1.0)
    plans = []
    for value in (None, zero):
        model = integrator()
        if planner == "cem":
            chosen = CEMPlanner(model, task, ACTIONS, SamplingConfig(horizon=6, seed=3), value)
        else:
            chosen = QPPlanner(model, task, ACTIONS, QPPlannerConfig(horizon=6), value)
        plans.append([chosen.plan(torch.tensor([x])).actions for x in (0.0, 0.3, -0.7)])
    for without, with_zero in zip(*plans, strict=True):
        assert torch.equal(without, with_zero)


def test_pessimism_subtracts_kappa_times_the_members_std() -> None:
    value = KnownValue(1, lambda obs: obs[..., 0], 0.9, offsets=(0.0, 2.0))  # std over members: 1
    scorer = TrajectoryScorer(integrator(), zero_reward(), value=value, value_pessimism=1.5)
    states = torch.tensor([[0.5], [-1.0]], dtype=torch.float64)
    np.testing.assert_allclose(scorer.terminal_value(states).numpy(), [0.5 + 1.0 - 1.5, -1.0 + 1.0 - 1.5])


def test_non_finite_values_are_minus_inf_returns_and_reach_the_fallback() -> None:
    """A value that is NaN to the right of 0 and +inf to the left: no candidate's return is
    finite, so CEM fails with the fallback; through the agent the action is still valid."""
    poisoned = KnownValue(1, lambda obs: torch.where(obs[..., 0] > 0, math.nan, math.inf), 0.9)
    model, task = integrator(), zero_reward()
    scorer = TrajectoryScorer(model, task, value=poisoned)
    scores = scorer.score(torch.zeros(1, dtype=torch.float64), torch.rand(8, 3, 1).double() * 2 - 1)
    assert scores is not None and bool(torch.isneginf(scores.returns).all())
    planner = CEMPlanner(model, task, ACTIONS, SamplingConfig(horizon=3, population=20, elites=4), poisoned)
    plan = planner.plan(torch.zeros(1))
    assert not plan.ok and plan.expected_return == -math.inf
    policy = KnownActor(0.25)
    agent = HybridAgent(policy, model, planner, AlwaysPlan(), ACTIONS)
    choice = agent.choose(np.zeros(1, np.float32))
    assert choice.source == "fallback" and ACTIONS.contains(choice.action)


def test_a_value_only_some_states_poison_is_never_the_plan() -> None:
    """NaN wherever x_H > 1: the best finite plan ends at 1, never beyond."""
    half = KnownValue(1, lambda obs: torch.where(obs[..., 0] > 1.0, math.nan, obs[..., 0]), 0.9)
    plan = CEMPlanner(integrator(), zero_reward(), ACTIONS, SamplingConfig(horizon=4), half).plan(
        torch.zeros(1)
    )
    assert plan.ok and math.isfinite(plan.expected_return)
    assert float(plan.actions.sum()) <= 1.0 + 1e-9


def test_values_travel_with_the_proposal_and_drive_the_value_gate() -> None:
    value = KnownValue(1, lambda obs: obs[..., 0], 0.9, offsets=(0.0, 0.4, 0.8))
    agent = HybridAgent(KnownActor(0.5), integrator(), None, NeverPlan(), ACTIONS, value=value)
    proposal = agent.propose(np.zeros(1, np.float32))
    assert proposal.values is not None and proposal.values.shape == (16, 3)
    torch.testing.assert_close(proposal.values, value.values(proposal.states).T)
    expected = float(torch.tensor([0.0, 0.4, 0.8]).std(unbiased=False))
    assert ValueDisagreementGate(0.0).decide(proposal).score == pytest.approx(expected)
    assert ValueDisagreementGate(0.5).decide(proposal).use_planner is False
    assert isinstance(make_gate("value_disagreement", threshold=0.1), ValueDisagreementGate)


def test_a_value_gate_or_a_value_that_does_not_fit_is_refused() -> None:
    model = integrator()
    with pytest.raises(ConfigError, match="value"):
        HybridAgent(KnownActor(0.0), model, None, ValueDisagreementGate(0.1), ACTIONS)
    with pytest.raises(InputError, match="value"):
        no_value = HybridAgent(KnownActor(0.0), model, None, NeverPlan(), ACTIONS)
        ValueDisagreementGate(0.1).decide(no_value.propose(np.zeros(1, np.float32)))
    with pytest.raises(ConfigError, match="size"):
        TrajectoryScorer(model, zero_reward(), value=KnownValue(2, peaked_at_two))
    with pytest.raises(ConfigError, match="gamma"):
        TrajectoryScorer(model, zero_reward(), discount=0.5, value=KnownValue(1, peaked_at_two, 0.9))
    with pytest.raises(ConfigError):
        SamplingConfig(value_pessimism=-1.0)
    with pytest.raises(ConfigError):
        QPPlannerConfig(value_pessimism=math.nan)


class KnownActor:
    """Always the same action."""

    def __init__(self, action: float) -> None:
        self.action = np.array([action], np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.action

    def reset(self) -> None:
        pass
