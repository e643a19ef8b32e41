"""Rows 12, 13, 15 and 16: sampling planners on models that fail, stall or mislead."""

from __future__ import annotations

import math
import time

import gymnasium as gym
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybrid.core import Prediction, Proposal
from hybrid.errors import ConfigError, InputError
from hybrid.linear_dynamics import LinearDynamics
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig, TrajectoryScorer
from hybrid.tasks import Task, drone_task
from tests.builders import HORIZON, STATES, cem, qp
from tests.fake_models import PoisonedDynamics, ScaledEnsemble, SleepingDynamics


class MisshapenEnsemble(ScaledEnsemble):
    """Claims 3 members but predicts for 2."""

    def __init__(self) -> None:
        super().__init__(size=2, ensemble_size=3)

    def predict(self, obs: torch.Tensor, action: torch.Tensor) -> Prediction:
        prediction = super().predict(obs, action)
        return Prediction(prediction.mean[:2], prediction.std[:2], prediction.reward[:2])


@pytest.mark.reliability(15)
def test_nan_returns_never_become_the_plan(drone) -> None:
    model = PoisonedDynamics(drone.unwrapped.observation_model(), threshold=10.0)
    task = drone_task(drone)
    for update in ("cem", "mppi", "random_shooting"):
        planner = CEMPlanner(model, task, drone.action_space, SamplingConfig(horizon=HORIZON, update=update))
        plan = planner.plan(torch.as_tensor(STATES[0]))
        assert plan.ok and math.isfinite(plan.expected_return)
        assert float(plan.actions.max()) <= 10.0 and bool(torch.isfinite(plan.actions).all())


@pytest.mark.reliability(12)
@pytest.mark.parametrize("make", ["cem", "qp"])
def test_a_slow_model_respects_the_time_budget(drone, make) -> None:
    """Each budget: the fastest of three fresh planners' first plans is under twice the budget,
    and every plan is valid and says the budget stopped it. The fastest, as in
    :func:`tests.reliability.test_qp_solver.fastest_first_solve`: one CI run saw a single plan
    take 290 ms of a 60 ms budget, where 200 plans here (three busy loops on the 2 cores) took
    at most 75 ms; a stall of the whole process is not the planner's overrun."""
    model = SleepingDynamics(drone.unwrapped.observation_model(), seconds=0.002)
    for budget in (15.0, 60.0):
        timings = []
        for _ in range(3):
            if make == "cem":
                planner = cem(model, drone, population=20, elites=4, time_budget_ms=budget)
            else:
                planner = qp(model, drone, time_budget_ms=budget)
            start = time.perf_counter()
            plan = planner.plan(torch.as_tensor(STATES[0]))
            timings.append((time.perf_counter() - start) * 1e3)
            assert "time budget" in plan.reason
            assert bool(torch.isfinite(plan.actions).all()) and float(plan.actions.min()) >= 0.0
            if make == "cem" and budget == 60.0:
                assert plan.ok and plan.stats["planner/iterations"] >= 1
        assert min(timings) < 2 * budget, timings


@pytest.mark.reliability(16)
def test_tiny_mppi_temperature_gives_a_finite_plan(drone, exact) -> None:
    plan = cem(exact, drone, update="mppi", temperature=1e-12).plan(torch.as_tensor(STATES[2]))
    assert plan.ok and bool(torch.isfinite(plan.actions).all())


@pytest.mark.reliability(13)
def test_the_previous_plan_shifted_is_the_next_mean_and_reset_clears_it(drone, exact) -> None:
    planner = cem(exact, drone, population=1, elites=1, iterations=1)  # returns its mean
    proposal = Proposal(
        torch.linspace(4.0, 18.0, HORIZON)[:, None], torch.zeros(HORIZON + 1, 3), torch.zeros(HORIZON)
    )
    obs = torch.as_tensor(STATES[0])
    first = planner.plan(obs, proposal).actions
    torch.testing.assert_close(first, proposal.actions.double())
    second = planner.plan(obs, proposal).actions
    torch.testing.assert_close(second, torch.cat([first[1:], first[-1:]]))
    planner.reset()
    torch.testing.assert_close(planner.plan(obs).actions, torch.full((HORIZON, 1), 10.0, dtype=torch.float64))


@pytest.mark.reliability(15, 16)
def test_bad_configs_and_inputs_are_refused(drone, exact) -> None:
    task = drone_task(drone)
    for bad in (
        {"temperature": 0.0},
        {"temperature": math.nan},
        {"elites": 500},
        {"min_std": 0.0},
        {"momentum": 1.0},
        {"update": "gradient"},
        {"time_budget_ms": -1.0},
        {"initial_std": 2.0},
    ):
        with pytest.raises(ConfigError):
            SamplingConfig(**bad)
    with pytest.raises(ConfigError, match="propagation='all'"):
        CEMPlanner(exact, task, drone.action_space, SamplingConfig(disagreement_penalty=1.0))
    with pytest.raises(ConfigError, match="reward"):
        QPPlanner(exact, Task("unknown", None, None), drone.action_space)
    with pytest.raises(ConfigError, match=r"mean of shape \(3, 1, 2\)"):
        CEMPlanner(MisshapenEnsemble(), Task("scaled", None, None), gym.spaces.Box(-1, 1, (2,)))
    for bad in ({"step_sizes": ()}, {"step_sizes": (1.5,)}, {"regularization": 0.0}, {"sqp_iterations": 0}):
        with pytest.raises(ConfigError):
            QPPlannerConfig(**bad)
    for planner in (cem(exact, drone), qp(exact, drone)):
        with pytest.raises(InputError, match="not finite"):
            planner.plan(torch.tensor([1.0, math.nan, 2.0]))
        with pytest.raises(InputError, match="shape"):
            planner.plan(torch.zeros(4))


@pytest.mark.reliability(13)
@pytest.mark.parametrize("make", [cem, qp])
def test_a_poisoned_or_misshapen_warm_start_is_a_cold_start(drone, exact, make) -> None:
    obs = torch.as_tensor(STATES[1])
    cold = make(exact, drone).plan(obs)
    for stale in (torch.full((HORIZON, 1), math.nan), torch.zeros(HORIZON + 3, 1), torch.zeros(HORIZON, 2)):
        planner = make(exact, drone)
        planner.memory.remember(stale, 0)
        assert planner.memory.shifted(0) is None
        plan = planner.plan(obs)
        assert plan.ok  # the same plan as a fresh planner with the same seed: a cold start
        # ProxSuite itself differs run to run by up to 1.1e-9 (measured over 200 drone plans)
        torch.testing.assert_close(plan.actions, cold.actions, rtol=0, atol=1e-8)
    planner = make(exact, drone)
    planner.plan(obs)
    assert planner.memory.shifted(0) is not None
    planner.reset()  # a new episode
    assert planner.memory.shifted(0) is None


class RandomlyBrokenDynamics(PoisonedDynamics):
    """The exact drone model, but each predicted row is NaN, +inf or -inf with probability ``p``."""

    def __init__(self, model, p: float, seed: int) -> None:
        super().__init__(model)
        self.p, self.generator = p, torch.Generator().manual_seed(seed)

    def predict(self, obs: torch.Tensor, action: torch.Tensor) -> Prediction:
        prediction = super(PoisonedDynamics, self).predict(obs, action)
        rows = prediction.mean.shape[:-1]
        broken = torch.rand(rows, generator=self.generator, dtype=torch.float64) < self.p
        kinds = torch.tensor([math.nan, math.inf, -math.inf], dtype=torch.float64)
        values = kinds[torch.randint(3, rows, generator=self.generator)]
        mean = torch.where(broken[..., None], values[..., None], prediction.mean)
        return Prediction(mean, prediction.std, None)


@pytest.mark.reliability(15)
@pytest.mark.timeout(120)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    p=st.sampled_from([0.0, 0.001, 0.01, 0.1, 0.5, 1.0]),
    seed=st.integers(0, 2**16),
    update=st.sampled_from(["cem", "mppi", "random_shooting"]),
    state=st.sampled_from(range(len(STATES))),
)
def test_random_nan_and_inf_predictions_never_become_the_plan(drone, p, seed, update, state) -> None:
    model = RandomlyBrokenDynamics(drone.unwrapped.observation_model(), p, seed)
    planner = cem(model, drone, update=update, population=64, elites=8, iterations=3, seed=seed)
    plan = planner.plan(torch.as_tensor(STATES[state]))
    assert bool(torch.isfinite(plan.actions).all())
    assert float(plan.actions.min()) >= 0.0 and float(plan.actions.max()) <= 20.0
    assert plan.ok == math.isfinite(plan.expected_return)
    if p == 1.0:
        assert not plan.ok and "finite" in plan.reason
    if plan.ok:  # the winner's return is what the exact model gives it: no broken rollout won
        exact = TrajectoryScorer(LinearDynamics(drone.unwrapped.observation_model()), drone_task(drone))
        clean = exact.score(torch.as_tensor(STATES[state]), plan.actions[None]).returns.item()
        assert plan.expected_return == pytest.approx(clean, rel=1e-9, abs=1e-9)


@pytest.mark.reliability(15)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_terminal_values_are_minus_inf_and_never_the_plan(drone, exact, bad) -> None:
    """A value that is NaN/inf wherever the drone ends above 1.5 m: those candidates score
    -inf in CEM and in the QP planner's line search, the plan is one that ends below; a value
    that is non-finite everywhere leaves every planner on its fallback (ok=False)."""
    from tests.fake_models import KnownValue

    def partly(obs):
        return torch.where(obs[..., 0] > 1.5, bad, -(obs[..., 0] ** 2))

    obs = torch.tensor([1.0, 0.0, 2.0], dtype=torch.float64)  # 1 m up, reference 2 m
    for planner in (
        CEMPlanner(
            exact,
            drone_task(drone),
            drone.action_space,
            SamplingConfig(horizon=HORIZON),
            KnownValue(3, partly),
        ),
        QPPlanner(
            exact,
            drone_task(drone),
            drone.action_space,
            QPPlannerConfig(horizon=HORIZON),
            KnownValue(3, partly),
        ),
    ):
        plan = planner.plan(obs)
        assert plan.ok and math.isfinite(plan.expected_return)
        final = planner.scorer.model.predict(obs[None], plan.actions[:1]).mean  # first step only
        assert bool(torch.isfinite(final).all())
    everywhere = KnownValue(3, lambda o: torch.full(o.shape[:-1], bad, dtype=torch.float64))
    for planner in (
        CEMPlanner(exact, drone_task(drone), drone.action_space, SamplingConfig(horizon=HORIZON), everywhere),
        QPPlanner(exact, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=HORIZON), everywhere),
    ):
        plan = planner.plan(obs)
        assert not plan.ok and plan.expected_return == -math.inf
        assert drone.action_space.contains(plan.actions[0].float().numpy())
