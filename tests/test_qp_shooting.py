"""The QP planner's multiple-shooting SQP on a nonlinear model with a known optimum: it converges
to the plan an independent bounded optimiser finds, never returns a plan predicted worse than
the sequences it was given, and warm-starts from its previous plan without a rollout."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import scipy.optimize
import torch
from torch import Tensor

from hybrid.core import Prediction, Proposal, Task
from hybrid.planners import QPPlanner, QPPlannerConfig

pytestmark = pytest.mark.timeout(60)

DT, HORIZON, U_MAX = 0.1, 8, 2.0
ACTIONS = gym.spaces.Box(-U_MAX, U_MAX, (1,), dtype=np.float64)
START = np.array([1.0, 0.0])


class Pendulum:
    """One member: ``theta' = theta + DT omega``, ``omega' = omega + DT (-sin(theta) + u)``."""

    observation_size, action_size, ensemble_size = 2, 1, 1
    device, dtype = torch.device("cpu"), torch.float64

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, obs: Tensor, action: Tensor) -> Prediction:
        self.calls += 1
        obs = obs.to(self.dtype).expand(1, *obs.shape[-2:])
        action = action.to(self.dtype).expand(1, *action.shape[-2:])
        theta, omega = obs[..., 0], obs[..., 1]
        omega_next = omega + DT * (-torch.sin(theta) + action[..., 0])
        next_obs = torch.stack([theta + DT * omega, omega_next], dim=-1)
        return Prediction(next_obs, torch.zeros_like(next_obs), None)


def reward(obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
    return -(next_obs[..., 0] ** 2 + 0.1 * next_obs[..., 1] ** 2 + 0.01 * action[..., 0] ** 2)


TASK = Task("pendulum", reward, None)


def rollout_cost(actions: np.ndarray) -> float:
    """The negated return of ``actions (H,)`` from :data:`START`, simulated step by step in numpy."""
    theta, omega, cost = START[0], START[1], 0.0
    for u in actions:
        theta, omega = theta + DT * omega, omega + DT * (-np.sin(theta) + u)
        cost += theta**2 + 0.1 * omega**2 + 0.01 * u**2
    return cost


def planner(model: Pendulum, **settings: object) -> QPPlanner:
    config = QPPlannerConfig(horizon=HORIZON, **settings)  # type: ignore[arg-type]
    return QPPlanner(model, TASK, ACTIONS, config)


def test_iterated_to_convergence_it_finds_the_optimum_of_an_independent_bounded_solver() -> None:
    best = scipy.optimize.minimize(
        rollout_cost, np.zeros(HORIZON), method="L-BFGS-B", bounds=[(-U_MAX, U_MAX)] * HORIZON, tol=1e-14
    )
    assert best.success and np.abs(best.x).max() >= U_MAX - 1e-9  # the bound is active: a constrained optimum
    plan = planner(Pendulum(), sqp_iterations=30, relative_tolerance=1e-10).plan(torch.tensor(START))
    assert plan.ok
    np.testing.assert_allclose(plan.actions[:, 0].numpy(), best.x, atol=1e-4)
    assert -plan.expected_return == pytest.approx(rollout_cost(plan.actions[:, 0].numpy()), rel=1e-12)
    assert -plan.expected_return == pytest.approx(best.fun, rel=1e-7)


def test_the_default_iterations_get_within_a_percent_of_the_optimum_cost() -> None:
    best = scipy.optimize.minimize(
        rollout_cost, np.zeros(HORIZON), method="L-BFGS-B", bounds=[(-U_MAX, U_MAX)] * HORIZON, tol=1e-14
    )
    plan = planner(Pendulum()).plan(torch.tensor(START))
    assert plan.ok and plan.stats["planner/sqp_iterations"] == QPPlannerConfig().sqp_iterations
    assert best.fun * (1 - 1e-9) <= -plan.expected_return <= 1.01 * best.fun


def test_the_plan_is_never_predicted_worse_than_the_proposal_it_was_given() -> None:
    """The SQP starts from a poor warm start (the previous plan: full thrust the wrong way) and
    takes one iteration under a proximal weight so heavy that it barely moves; the proposal it
    was given is the optimum, and is the plan, since it is scored with the iterates."""
    best = scipy.optimize.minimize(
        rollout_cost, np.zeros(HORIZON), method="L-BFGS-B", bounds=[(-U_MAX, U_MAX)] * HORIZON, tol=1e-14
    )
    qp = planner(Pendulum(), sqp_iterations=1, regularization=1e4)
    wrong_way = torch.full((HORIZON, 1), U_MAX, dtype=torch.float64)
    qp.memory.remember(wrong_way, 0)
    states = torch.zeros(HORIZON + 1, 2, dtype=torch.float64)
    optimum = Proposal(torch.tensor(best.x)[:, None], states, torch.zeros(HORIZON))
    without = qp.plan(torch.tensor(START))
    qp.memory.remember(wrong_way, 0)
    given = qp.plan(torch.tensor(START), optimum)
    assert without.ok and given.ok
    assert -without.expected_return > 1.5 * best.fun  # the iterate alone stays far from the optimum
    assert -given.expected_return == pytest.approx(best.fun, rel=1e-9)
    torch.testing.assert_close(given.actions, optimum.actions)


def test_the_second_plan_warm_starts_along_the_first_without_a_rollout() -> None:
    """The first plan (no proposal, no previous plan) rolls the box middle out on the model
    before it linearises; the next plan from the state it reached linearises along the kept
    prediction instead: ``H - 1`` fewer sequential model calls, the same number of iterations."""
    model = Pendulum()
    qp = planner(model)
    model.calls = 0  # (the planner's construction checked the model with a call)
    first = qp.plan(torch.tensor(START))
    calls_first = model.calls
    iterations = QPPlannerConfig().sqp_iterations
    assert calls_first == (HORIZON - 1) + iterations + HORIZON  # rollout, linearisations, one scoring
    reached = model.predict(torch.tensor(START)[None], first.actions[:1]).mean[0, 0]
    model.calls = 0
    second = qp.plan(reached)
    assert first.ok and second.ok
    assert first.stats["planner/sqp_iterations"] == second.stats["planner/sqp_iterations"] == iterations
    assert model.calls == calls_first - (HORIZON - 1)
    qp.reset()
    model.calls = 0
    qp.plan(reached)
    assert model.calls == calls_first  # forgotten: rolled out again
