"""Rows 6-11, 13 and 14: LinearMPC and the QP planner when ProxSuite or the linearisation fails."""

from __future__ import annotations

import math
import re
import time
import warnings
from collections.abc import Callable
from types import SimpleNamespace

import cvxpy as cp
import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from proxsuite import proxqp

from hybrid.errors import ConfigError, InputError
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import (
    LinearModel,
    LinearMPC,
    MPCSolution,
    QPSettings,
    SolveStatus,
)
from hybrid.planners import QPPlanner, QPPlannerConfig
from hybrid.tasks import Task
from tests.builders import STATES, cem, qp
from tests.explicit_mpc import solve_explicit
from tests.fake_models import PoisonedDynamics
from tests.test_mpc import random_model


@pytest.mark.reliability(8, 14)
def test_infeasible_y_bounds_fall_back_within_the_box() -> None:
    model = LinearModel(
        A=[[1.0, 0.05], [0.0, 1.0]], B=[[0.00125], [0.05]], C=[[1.0, 0.0]], c=[-0.0123, -0.49]
    )
    mpc = LinearMPC(model, 10, np.eye(1), np.eye(1) * 1e-3, u_min=0.0, u_max=20.0, y_max=5.0)
    u_prev = np.array([9.81])
    good = mpc.solve(np.array([2.0, 0.0]), 3.0, u_prev)
    assert good.ok
    # At 6 m and climbing no thrust in [0, 20] brings the next outputs under 5 m.
    bad = mpc.solve(np.array([6.0, 2.0]), 3.0, good.u[0])
    assert not bad.ok
    assert bad.status in (SolveStatus.PRIMAL_INFEASIBLE, SolveStatus.MAX_ITER, SolveStatus.CLOSEST_FEASIBLE)
    assert np.isfinite(bad.u).all() and (bad.u >= 0).all() and (bad.u <= 20).all()
    np.testing.assert_allclose(bad.u[:-1], good.u[1:])  # the previous solution, shifted
    # Feasible again: the next solve is SOLVED (a stale warm start must not poison it).
    again = mpc.solve(np.array([2.0, 0.0]), 3.0, u_prev)
    assert again.ok and again.status is SolveStatus.SOLVED
    np.testing.assert_allclose(again.u, good.u, atol=1e-6)
    # Without a previous solution the fallback holds u_prev, clipped to the box.
    mpc.reset()
    first = mpc.solve(np.array([6.0, 2.0]), 3.0, np.array([25.0]))
    assert not first.ok and np.all(first.u == 20.0)


@pytest.mark.reliability(6)
@pytest.mark.timeout(5)
@pytest.mark.filterwarnings("ignore:invalid value encountered")  # numpy's, on the NaN product
@pytest.mark.parametrize("bad", ["x", "reference", "u_prev"])
def test_nonfinite_input_raises_before_the_solver(bad: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = LinearModel(A=np.eye(2), B=np.ones((2, 1)), C=np.eye(2))
    mpc = LinearMPC(model, 5, np.eye(2), np.eye(1), u_min=-1, u_max=1)

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("the solver must not be called")

    monkeypatch.setattr(mpc, "_run_proxsuite", never)
    arguments = {"x": np.zeros(2), "reference": 0.0, "u_prev": np.zeros(1)}
    for value in (np.nan, np.inf, -np.inf):
        broken = dict(arguments)
        broken[bad] = np.full(np.shape(arguments[bad]) or (), value)
        with pytest.raises(InputError, match=f"{bad} must be finite"):
            mpc.solve(**broken)
    with pytest.raises(InputError, match="shape"):
        mpc.solve(**{**arguments, bad: np.zeros(7)})


@pytest.mark.reliability(6)
@pytest.mark.timeout(5)
@pytest.mark.filterwarnings("ignore:cond\\(H\\)", "ignore:invalid value encountered")
@pytest.mark.parametrize("bad", ["x", "reference", "u_prev"])
def test_a_nonfinite_input_that_carries_no_weight_still_raises(bad: str) -> None:
    """``solve`` checks finiteness once, on ``f``: an entry whose weight is zero (a zero column of
    ``f``'s matrix: ``Q``'s second output, ``S = 0``, a state the outputs never see) must
    still make ``f`` non-finite (IEEE: ``0 * inf`` and ``0 * nan`` are NaN), and so raise."""
    model = LinearModel(A=np.diag([0.9, 0.5]), B=[[1.0], [0.0]], C=np.eye(2))
    weights = {"Q": np.diag([1.0, 0.0]), "S": np.zeros((1, 1))}
    mpc = LinearMPC(model, 4, weights["Q"], weights["S"], u_min=-1, u_max=1)
    x, reference, u_prev = np.zeros(2), np.zeros((4, 2)), np.zeros(1)
    zero_weight = {"x": (x, (1,)), "reference": (reference, (2, 1)), "u_prev": (u_prev, (0,))}
    array, index = zero_weight[bad]
    for value in (np.nan, np.inf):
        array[index] = value
        with pytest.raises(
            InputError, match=re.escape(f"{bad} must be finite, got {value} at index {index}")
        ):
            mpc.solve(x, reference, u_prev)
        array[index] = 0.0
    assert mpc.solve(x, reference, u_prev).ok


@pytest.mark.reliability(6)
def test_finite_inputs_whose_linear_term_overflows_are_not_sent_to_the_solver() -> None:
    model = LinearModel(A=np.eye(1) * 0.5, B=np.ones((1, 1)), C=np.eye(1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the weights' condition number, then the overflow
        mpc = LinearMPC(model, 3, np.eye(1) * 1e10, np.eye(1), u_min=-1, u_max=1)
        solution = mpc.solve(np.array([1e300]), 0.0, np.array([0.5]))
    assert solution.status is SolveStatus.NONFINITE and not solution.ok
    np.testing.assert_array_equal(solution.u, 0.5)


@pytest.mark.reliability(6)
def test_overflowing_model_is_not_sent_to_the_solver() -> None:
    model = LinearModel(A=np.eye(1) * 1e200, B=np.ones((1, 1)) * 1e200, C=np.eye(1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mpc = LinearMPC(model, 4, np.eye(1), np.eye(1), u_min=-1, u_max=1)
        solution = mpc.solve(np.ones(1), 0.0, np.array([0.5]))
    assert solution.status is SolveStatus.NONFINITE and not solution.ok
    np.testing.assert_array_equal(solution.u, 0.5)


@pytest.mark.reliability(5, 7)
@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"u_min": 1.0, "u_max": 0.0}, "u_min must not exceed u_max"),
        ({"du_min": [0.5], "du_max": [0.1]}, "du_min must not exceed du_max"),
        ({"y_min": np.nan}, "must not contain NaN"),
        ({"u_min": np.inf}, "u_min must be < inf"),
        ({"Q": -np.eye(2)}, "Q must be positive semi-definite"),
        ({"Q": [[1.0, 2.0], [0.0, 1.0]]}, "Q must be symmetric"),
        ({"S": np.eye(2)}, "S must have shape"),
        ({"R": -np.eye(1)}, "R must be positive semi-definite"),
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"u_max": [1.0, 2.0]}, "u_max must be a scalar or have shape"),
    ],
)
def test_bad_configuration_raises_at_construction(arguments: dict, message: str) -> None:
    model = LinearModel(A=np.eye(2), B=np.ones((2, 1)), C=np.eye(2))
    full = {"horizon": 5, "Q": np.eye(2), "S": np.eye(1), **arguments}
    horizon, Q, S = full.pop("horizon"), full.pop("Q"), full.pop("S")
    with pytest.raises(ConfigError, match=message):
        LinearMPC(model, horizon, Q, S, **full)


class ForcedResult:
    """Wraps a real ProxSuite QP; after each real solve, reports a chosen status and ``x`` (written
    into the real result's memory, which ``LinearMPC`` reads through a view)."""

    def __init__(self, qp: proxqp.dense.QP, status: object, x: np.ndarray | None) -> None:
        self._qp, self._status, self._x = qp, status, x
        self.settings, self.results = qp.settings, qp.results

    def update(self, **kwargs: object) -> None:
        self._qp.update(**kwargs)

    def solve(self, *args: object) -> None:
        self._qp.solve(*args)
        real = self._qp.results
        if self._x is not None:
            real.x[:] = self._x
        info = SimpleNamespace(status=self._status, iter=real.info.iter, name="forced")
        self.results = SimpleNamespace(x=real.x, z=real.z, info=info)


@pytest.mark.reliability(7, 8, 9, 10, 11)
@pytest.mark.parametrize(
    ("forced", "x_kind", "expected", "ok"),
    [
        (proxqp.PROXQP_PRIMAL_INFEASIBLE, None, SolveStatus.PRIMAL_INFEASIBLE, False),
        (proxqp.PROXQP_DUAL_INFEASIBLE, None, SolveStatus.DUAL_INFEASIBLE, False),
        (proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE, None, SolveStatus.CLOSEST_FEASIBLE, False),
        (proxqp.PROXQP_NOT_RUN, None, SolveStatus.NOT_RUN, False),
        (proxqp.PROXQP_SOLVED, "outside", SolveStatus.INACCURATE, False),
        (proxqp.PROXQP_SOLVED, "nan", SolveStatus.INACCURATE, False),
        (proxqp.PROXQP_MAX_ITER_REACHED, None, SolveStatus.MAX_ITER, True),
        (proxqp.PROXQP_MAX_ITER_REACHED, "off_optimum", SolveStatus.MAX_ITER, False),
        (proxqp.PROXQP_SOLVED, "slightly_outside", SolveStatus.SOLVED, True),
    ],
)
def test_each_proxsuite_status_maps_and_falls_back(
    forced: object, x_kind: str | None, expected: SolveStatus, ok: bool
) -> None:
    model = LinearModel(A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.005], [0.1]], C=[[1.0, 0.0]])
    mpc = LinearMPC(model, 10, np.eye(1), np.eye(1) * 1e-3, u_min=-1.0, u_max=1.0)
    x, u_prev = np.array([0.0, 0.0]), np.array([0.2])
    reference = mpc.solve(x, 1.0, u_prev)  # builds the QP; its solution is the baseline
    forced_x = {
        None: None,
        "outside": reference.u.ravel() + 0.5,
        "nan": np.full(10, np.nan),
        "off_optimum": np.clip(reference.u.ravel() * 0.5, -1, 1),
        "slightly_outside": np.clip(reference.u.ravel(), -1, 1) * (1 + 1e-7),
    }[x_kind]
    mpc._qp = ForcedResult(mpc._qp, forced, forced_x)
    solution = mpc.solve(x, 1.0, u_prev)
    assert solution.status is expected and solution.ok is ok, solution.reason
    assert np.isfinite(solution.u).all() and (np.abs(solution.u) <= 1.0).all()
    if not ok:
        np.testing.assert_allclose(solution.u[:-1], reference.u[1:])


def fastest_first_solve(
    make: Callable[[], LinearMPC], x: np.ndarray, u: np.ndarray
) -> tuple[MPCSolution, float]:
    """The first solve of each of three fresh problems ``make()`` from ``x`` (reference 0,
    previous control ``u``): the last solution and the fastest time in ms. A budget measured from
    one timing is too large when the OS slowed that solve (a shared machine)."""
    timings = []
    for _ in range(3):
        mpc = make()
        start = time.perf_counter()
        solution = mpc.solve(x, 0.0, u)
        timings.append((time.perf_counter() - start) * 1e3)
    return solution, min(timings)


@pytest.mark.reliability(9, 12)
@pytest.mark.timeout(30)
def test_time_budget_cuts_iterations_on_a_pathological_problem() -> None:
    """An infeasible problem runs to the iteration caps; a budget of a tenth of that time (see
    :func:`fastest_first_solve`) makes the solve stop early, report TIME_LIMIT and fall back."""
    rng = np.random.default_rng(9)
    model = random_model(rng, 4, 2, 2)
    bounds = {"u_min": -0.1, "u_max": 0.1, "y_min": 50.0, "y_max": 60.0}
    x, u = np.ones(4), np.zeros(2)
    result, full_ms = fastest_first_solve(lambda: LinearMPC(model, 20, np.eye(2), np.eye(2), **bounds), x, u)
    assert not result.ok
    settings = QPSettings(time_budget_ms=full_ms / 10)
    budgeted = LinearMPC(model, 20, np.eye(2), np.eye(2), **bounds, settings=settings)
    results = [budgeted.solve(x, 0.0, u) for _ in range(6)]
    assert all(not r.ok for r in results)
    assert results[-1].status is SolveStatus.TIME_LIMIT
    assert results[-1].iterations < result.iterations / 4


bound_values = st.one_of(st.floats(-2.0, 2.0), st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.none())


@pytest.mark.reliability(5, 11)
@pytest.mark.timeout(120)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    nx=st.integers(1, 4),
    nu=st.integers(1, 2),
    horizon=st.integers(1, 8),
    lower=bound_values,
    upper=bound_values,
)
@example(seed=6, nx=4, nu=1, horizon=6, lower=1.0, upper=np.inf)  # the reference 1.1e-4 off a bound
@example(seed=6, nx=2, nu=1, horizon=6, lower=1.0, upper=np.inf)  # the reference stalls at 1e-12
def test_random_box_mpc_is_valid_or_a_config_error(
    seed: int, nx: int, nu: int, horizon: int, lower: float | None, upper: float | None
) -> None:
    """Inverted, NaN or impossible bounds are refused at construction; every other problem
    gives a finite ``u`` inside the box, at a cost no higher than the independent solver's."""
    rng = np.random.default_rng(seed)
    model = random_model(rng, nx, nu, 1)
    broken = (
        any(v is not None and np.isnan(v) for v in (lower, upper))
        or lower == np.inf
        or upper == -np.inf
        or (lower is not None and upper is not None and lower > upper)
    )
    if broken:
        with pytest.raises(ConfigError):
            LinearMPC(model, horizon, np.eye(1), np.eye(nu) * 0.1, u_min=lower, u_max=upper)
        return
    mpc = LinearMPC(model, horizon, np.eye(1), np.eye(nu) * 0.1, u_min=lower, u_max=upper)
    x, u_prev, reference = (
        rng.standard_normal(nx),
        rng.standard_normal(nu) * 0.1,
        rng.standard_normal((horizon, 1)),
    )
    solution = mpc.solve(x, reference, u_prev)
    assert np.isfinite(solution.u).all()
    assert (solution.u >= mpc.u_min).all() and (solution.u <= mpc.u_max).all()
    assert solution.ok, solution.reason  # a box-only QP with S > 0 is always feasible and convex
    # Compared by cost: random problems can be degenerate (a control exactly at its bound with a
    # zero gradient), where the interior-point reference stops ~1e-5 inside the bound.
    expected = solve_explicit(mpc, x, reference, u_prev).ravel()
    condensed = mpc.condense(x, reference, u_prev)
    assert solution.cost <= condensed.cost(expected) + 1e-9 * (1 + abs(solution.cost))
    np.testing.assert_allclose(solution.u.ravel(), expected, atol=1e-3)


@pytest.mark.reliability("invariant", 9)
def test_qp_failure_falls_back_to_the_previous_plan_shifted(drone, exact, monkeypatch) -> None:
    planner = qp(exact, drone)
    obs = torch.as_tensor(STATES[0])
    first = planner.plan(obs)
    assert first.ok

    def failing(self, *args, **kwargs) -> MPCSolution:
        U = np.zeros((self.horizon, 1))
        return MPCSolution(
            U, False, SolveStatus.MAX_ITER, "iteration cap, residual too large", 200, 0.1, lambda: (U, 0.0)
        )

    monkeypatch.setattr(LinearMPC, "solve", failing)
    second = planner.plan(obs)
    assert not second.ok and "max_iter" in second.reason
    torch.testing.assert_close(second.actions, torch.cat([first.actions[1:], first.actions[-1:]]))


@pytest.mark.reliability(6, 15)
def test_all_nan_model_falls_back_to_valid_actions(drone) -> None:
    model = PoisonedDynamics(drone.unwrapped.observation_model())
    for planner in (cem(model, drone), qp(model, drone)):
        plan = planner.plan(torch.as_tensor(STATES[0]))
        assert not plan.ok and plan.expected_return == -math.inf
        assert bool(torch.isfinite(plan.actions).all())
        assert float(plan.actions.min()) >= 0.0 and float(plan.actions.max()) <= 20.0
    assert plan.reason.startswith("nonfinite_qp")


@pytest.mark.reliability(9)
def test_both_iteration_caps_reach_proxsuite() -> None:
    model = LinearModel(A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.005], [0.1]], C=[[1.0, 0.0]])
    settings_ = QPSettings(max_iter=37, max_iter_in=11)
    mpc = LinearMPC(model, 10, np.eye(1), np.eye(1), u_min=-1.0, u_max=1.0, settings=settings_)
    assert mpc.solve(np.zeros(2), 1.0, np.zeros(1)).ok
    assert (mpc._qp.settings.max_iter, mpc._qp.settings.max_iter_in) == (37, 11)


@pytest.mark.reliability(7)
def test_a_non_convex_cost_is_convexified_before_it_reaches_proxsuite(drone, exact, monkeypatch) -> None:
    """Reward +height^2 (the planner would climb forever): the stage Hessians are indefinite,
    the QP ProxSuite gets is convex, and the plan is valid."""
    task = Task("climb", lambda obs, action, next_obs: next_obs[..., 0] ** 2 - action[..., 0] ** 2, None)
    planner = QPPlanner(exact, task, drone.action_space, QPPlannerConfig(horizon=10))
    weights: list[np.ndarray] = []
    original = LinearMPC.__init__

    def recording(self, *args, **kwargs) -> None:
        original(self, *args, **kwargs)
        weights.append(self.Q)

    monkeypatch.setattr(LinearMPC, "__init__", recording)
    obs = torch.tensor([2.0, 0.0, 2.0], dtype=torch.float64)
    local = planner.local_model(obs, torch.full((10, 1), 10.0, dtype=torch.float64))
    assert np.linalg.eigvalsh(local.hessian).min() < -0.5  # the raw cost is not convex
    plan = planner.plan(obs)
    assert weights and all(np.linalg.eigvalsh(Q).min() >= 0.0 for Q in weights)
    assert plan.ok and bool(torch.isfinite(plan.actions).all())
    assert float(plan.actions.min()) >= 0.0 and float(plan.actions.max()) <= 20.0


def explicit_plan(model: LinearModel, Q: np.ndarray, R: np.ndarray, x0, low, high, horizon: int):
    """``max sum_t -(x_{t+1}^T Q x_{t+1} + u_t^T R u_t)`` over the box, states as variables
    (cvxpy and Clarabel, no code shared with the planner): ``(U (H, A), optimal return)``."""
    X = cp.Variable((horizon + 1, model.nx))
    U = cp.Variable((horizon, model.nu))
    constraints = [X[0] == x0, low <= U, high >= U]
    cost = 0
    for t in range(horizon):
        constraints.append(X[t + 1] == model.A @ X[t] + model.B @ U[t] + model.c)
        cost += cp.quad_form(X[t + 1], Q) + cp.quad_form(U[t], R)
    problem = cp.Problem(cp.Minimize(cost), constraints)
    problem.solve(solver=cp.CLARABEL)
    return U.value, -problem.value


@pytest.mark.reliability(5, 11)
@pytest.mark.timeout(120)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    nx=st.integers(1, 3),
    nu=st.integers(1, 2),
    horizon=st.integers(1, 6),
    lower=st.floats(-2.0, 0.5),
    width=st.floats(0.0, 3.0),
    fault=st.sampled_from([None, None, None, None, "nan", "inf", "inverted"]),
)
def test_qp_planner_on_random_linear_quadratic_problems_matches_an_independent_solver(
    seed: int, nx: int, nu: int, horizon: int, lower: float, width: float, fault: str | None
) -> None:
    """A box with NaN, infinite or inverted bounds is refused at construction; on every other
    problem the planner's first plan is the explicit problem's optimum (one Gauss-Newton step is
    exact on a linear model with a quadratic reward)."""
    rng = np.random.default_rng(seed)
    linear = random_model(rng, nx, nu, nx)
    model = LinearModel(linear.A, linear.B, np.eye(nx), c=rng.standard_normal(nx) * 0.1)
    M = rng.standard_normal((nx, nx))
    Q, R = M @ M.T + 0.1 * np.eye(nx), np.diag(rng.uniform(0.05, 1.0, nu))
    Qt, Rt = torch.as_tensor(Q), torch.as_tensor(R)

    def reward(obs, action, next_obs):
        return -(
            torch.einsum("...i,ij,...j->...", next_obs, Qt, next_obs)
            + torch.einsum("...i,ij,...j->...", action, Rt, action)
        )

    space = gym.spaces.Box(-1.0, 1.0, (nu,), np.float64)
    low, high = np.full(nu, lower), np.full(nu, lower + width)
    if fault == "nan":
        low[-1] = np.nan
    elif fault == "inf":
        high[0] = np.inf
    elif fault == "inverted":
        low, high = high + 0.1, low
    space.low, space.high = low, high
    task = Task("lq", reward, None)
    config = QPPlannerConfig(horizon=horizon)
    if fault is not None:
        with pytest.raises(ConfigError):
            QPPlanner(LinearDynamics(model), task, space, config)
        return
    planner = QPPlanner(LinearDynamics(model), task, space, config)
    x0 = rng.standard_normal(nx)
    plan = planner.plan(torch.as_tensor(x0))
    assert plan.ok, plan.reason
    assert bool((plan.actions >= lower).all()) and bool((plan.actions <= lower + width).all())
    expected, optimum = explicit_plan(model, Q, R, x0, lower, lower + width, horizon)
    assert plan.expected_return >= optimum - 1e-6 * (1 + abs(optimum))
    np.testing.assert_allclose(plan.actions.numpy(), expected, atol=1e-3)


@pytest.mark.reliability(44)
@pytest.mark.timeout(60)
def test_a_time_budget_bounds_the_first_solve_of_a_fresh_qp() -> None:
    """A long horizon (N = 600): unbudgeted, the first solve builds the QP and iterates to
    convergence; under a budget of a tenth of that it never runs ProxSuite's full solve: it
    reports TIME_LIMIT with the reason, falls back inside the box, and so do later solves
    (the unbudgeted time: :func:`fastest_first_solve`)."""
    model = LinearModel(A=np.array([[1.0, 0.1], [0.0, 1.0]]), B=np.array([[0.005], [0.1]]), C=np.eye(2))
    x, u = np.array([1.0, 0.0]), np.zeros(1)
    bounds = {"u_min": -1.0, "u_max": 1.0}
    full, full_ms = fastest_first_solve(
        lambda: LinearMPC(model, 600, np.eye(2), 0.1 * np.eye(1), **bounds), x, u
    )
    assert full.ok and full.iterations >= 1
    budgeted = LinearMPC(
        model, 600, np.eye(2), 0.1 * np.eye(1), **bounds, settings=QPSettings(time_budget_ms=full_ms / 10)
    )
    for _ in range(3):
        result = budgeted.solve(x, 0.0, u)
        assert not result.ok and result.status is SolveStatus.TIME_LIMIT
        assert result.iterations < full.iterations
        assert np.all(np.abs(result.u) <= 1.0)
    assert "time budget" in result.reason


@pytest.mark.reliability(44)
@pytest.mark.timeout(60)
def test_one_preempted_timing_does_not_refuse_every_later_solve(monkeypatch) -> None:
    """Under a budget the cost of building the QP is estimated once per problem size from timed
    factorisations of its Hessian. One of them stalled by the OS (here: the first sleeps 50 ms,
    against a 20 ms budget) must not make the solver refuse every later solve; factorisations
    that are all that slow still refuse, with the reason."""
    model = LinearModel(A=np.array([[1.0, 0.05], [0.0, 1.0]]), B=np.array([[0.001], [0.05]]), C=np.eye(2))
    x, u = np.array([1.0, 0.0]), np.zeros(1)
    factorise, calls = np.linalg.cholesky, []

    def stalled(matrix: np.ndarray, stall: bool) -> np.ndarray:
        calls.append(len(matrix))
        if stall:
            time.sleep(0.05)
        return factorise(matrix)

    def mpc() -> LinearMPC:
        return LinearMPC(
            model, 30, np.eye(2), np.eye(1), u_min=-1.0, u_max=1.0, settings=QPSettings(time_budget_ms=20.0)
        )

    monkeypatch.setattr(np.linalg, "cholesky", lambda matrix: stalled(matrix, stall=len(calls) == 0))
    once = mpc()
    results = [once.solve(x, 0.0, u) for _ in range(3)]
    assert calls, "the budget's estimate no longer times a factorisation: this test tests nothing"
    assert all("building" not in r.reason and r.iterations >= 1 for r in results), [r.reason for r in results]
    monkeypatch.setattr(np.linalg, "cholesky", lambda matrix: stalled(matrix, stall=True))
    always = mpc().solve(x, 0.0, u)
    assert not always.ok and always.status is SolveStatus.TIME_LIMIT and "building" in always.reason


@pytest.mark.reliability(32)
@pytest.mark.timeout(10)
def test_a_huge_mpc_horizon_is_a_config_error_not_a_memory_error() -> None:
    model = LinearModel(A=np.eye(2), B=np.ones((2, 1)), C=np.eye(2))
    with pytest.raises(ConfigError, match="horizon"):
        LinearMPC(model, 10**6, np.eye(2), np.eye(1))
    wide = LinearModel(A=np.eye(40), B=np.ones((40, 40)), C=np.eye(40))
    with pytest.raises(ConfigError, match="would not fit in memory"):
        LinearMPC(wide, 1000, np.eye(40), np.eye(40))
