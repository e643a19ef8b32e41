"""The QP planner under constraints: the rows of the linearisation against a step-by-step
simulation, the soft QP against an independent solver (cvxpy with Clarabel), and the planner
keeping the real drone within a speed limit (hybrid.planners.qp_constraints, issue 37)."""

from __future__ import annotations

import cvxpy as cp
import gymnasium as gym
import numpy as np
import pytest
import torch

import hybrid  # noqa: F401  (registers hybrid/DroneAltitude-v0)
from hybrid.agent import AgentConfig, HybridAgent
from hybrid.constraint_sets import constraints_for
from hybrid.constraints import Constraints
from hybrid.core import Prediction, Task
from hybrid.episodes import evaluate
from hybrid.errors import ConfigError
from hybrid.gates import AlwaysPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import LinearModel, LinearMPC, QPSettings
from hybrid.planners.qp import QPPlanner, QPPlannerConfig
from hybrid.planners.qp_constraints import constraint_rows, solve_soft
from hybrid.tasks import drone_task
from tests.test_constraints import Constant

N, S, A = 4, 2, 1


def linearisation(seed: int):
    """A time-varying ``(A_t, B_t, c_t)``, the QP planner's stage outputs ``z_t = (x_t, u_t)``, and
    a PSD stage weight: the condensed QP of one SQP iteration."""
    rng = np.random.default_rng(seed)
    As = np.eye(S) + 0.1 * rng.standard_normal((N, S, S))
    Bs = rng.standard_normal((N, S, A))
    cs = 0.1 * rng.standard_normal((N, S))
    C = np.vstack([np.eye(S), np.zeros((A, S))])
    D = np.vstack([np.zeros((S, A)), np.eye(A)])
    model = LinearModel(As, Bs, C, D, cs)
    root = rng.standard_normal((N, S + A, S + A))
    weight = root @ np.swapaxes(root, 1, 2) + 0.1 * np.eye(S + A)
    program = LinearMPC(model, N, Q=weight, S=np.zeros((A, A)), u_min=-1.0, u_max=1.0)
    x = rng.standard_normal(S)
    reference = rng.standard_normal((N, S + A))
    condensed = program.condense(x, reference, np.zeros(A))
    return As, Bs, cs, x, condensed


SPEED = Constraints(np.array([[0.0, 1.0]]), np.array([-0.3]), np.array([0.3]), name="speed")
MIXED = Constraints(
    np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([-2.0, -0.3]), np.array([2.0, np.inf]),
    feedthrough=np.array([[0.5], [0.0]]), name="mixed",
)  # fmt: skip


@pytest.mark.parametrize("constraints", [SPEED, MIXED], ids=["state", "mixed"])
def test_the_rows_are_the_constraints_of_the_next_states_by_step_by_step_simulation(constraints):
    As, Bs, cs, x, condensed = linearisation(0)
    rows = constraint_rows(constraints, As, Bs, cs, condensed, x)
    rng = np.random.default_rng(1)
    for _ in range(5):
        U = rng.uniform(-1, 1, N * A)
        state, outputs = x, []
        for t in range(N):
            u = U[t * A : (t + 1) * A]
            state = As[t] @ state + Bs[t] @ u + cs[t]
            outputs.append(constraints.output_matrix @ state + (
                0.0 if constraints.feedthrough is None else constraints.feedthrough @ u
            ))  # fmt: skip
        y = np.concatenate(outputs)
        kept = np.isfinite(np.tile(constraints.y_min, N)) | np.isfinite(np.tile(constraints.y_max, N))
        np.testing.assert_allclose(rows.G @ U + rows.h, y[kept], atol=1e-12)


def clarabel_lexicographic(condensed, rows):
    """Clarabel's answer to the same problem, as the issue states it: the least summed violation,
    then the least cost among the sequences that reach it."""
    U, s = cp.Variable(N * A), cp.Variable(len(rows.h), nonneg=True)
    y = rows.G @ U + rows.h
    bounds = [condensed.u_lower <= U, condensed.u_upper >= U]
    finite_low, finite_high = np.isfinite(rows.lower), np.isfinite(rows.upper)
    soft = [
        y[finite_low] >= rows.lower[finite_low] - s[finite_low],
        y[finite_high] <= rows.upper[finite_high] + s[finite_high],
    ]
    least = cp.Problem(cp.Minimize(cp.sum(s)), bounds + soft)
    least.solve(solver=cp.CLARABEL)
    violation = float(least.value)
    H = 0.5 * (condensed.H + condensed.H.T)
    cost = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(U, cp.psd_wrap(H)) + condensed.f @ U),
        [*bounds, *soft, cp.sum(s) <= violation + 1e-7 * (1 + violation)],
    )
    cost.solve(solver=cp.CLARABEL)
    return np.asarray(U.value), violation, float(cost.value)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_feasible_linearisation_is_solved_as_the_hard_problem_of_an_independent_solver(seed):
    As, Bs, cs, x, condensed = linearisation(seed)
    loose = Constraints(np.array([[0.0, 1.0]]), np.array([-50.0]), np.array([50.0]))
    rows = constraint_rows(loose, As, Bs, cs, condensed, x)
    rows = type(rows)(
        rows.G, rows.h, rows.G @ np.zeros(N * A) + rows.h - 0.05, rows.h + 0.05
    )  # tight: near U = 0
    ours = solve_soft(condensed, rows, penalty=1e4, settings=QPSettings())
    expected, violation, _ = clarabel_lexicographic(condensed, rows)
    assert violation == pytest.approx(0.0, abs=1e-7)  # U = 0 is feasible, so the hard problem is
    assert ours.ok and ours.violation == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(ours.U, expected, atol=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_infeasible_linearisation_gets_the_least_violating_plan_of_an_independent_solver(seed):
    As, Bs, cs, x, condensed = linearisation(seed)
    # every step's speed held to [5, 6]: out of reach of |u| <= 1 from these states
    rows = constraint_rows(
        Constraints(np.array([[0.0, 1.0]]), np.array([5.0]), np.array([6.0])), As, Bs, cs, condensed, x
    )
    ours = solve_soft(condensed, rows, penalty=1e4, settings=QPSettings())
    expected, least, cost = clarabel_lexicographic(condensed, rows)
    assert least > 1.0  # infeasible indeed
    assert ours.ok and ours.violation == pytest.approx(least, rel=1e-6)
    ours_cost = 0.5 * ours.U @ condensed.H @ ours.U + condensed.f @ ours.U
    assert ours_cost == pytest.approx(cost, rel=1e-4, abs=1e-4)
    np.testing.assert_allclose(ours.U, expected, atol=1e-3)


def test_the_qp_planner_keeps_the_real_drone_within_its_speed_limit():
    drone = gym.make("hybrid/DroneAltitude-v0")
    constraints = constraints_for("vertical_speed", drone.unwrapped)

    def agent(constrained: bool) -> HybridAgent:
        model = LinearDynamics(drone.unwrapped.observation_model())
        planner = QPPlanner(model, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=10))
        if constrained:
            planner.constrain(constraints)
        config = AgentConfig(imagination_horizon=5)
        return HybridAgent(Constant(20.0), model, planner, AlwaysPlan(), drone.action_space, config)

    free = evaluate(agent(False), "hybrid/DroneAltitude-v0", 2, seed=3, constraints=constraints, max_steps=60)
    kept = evaluate(agent(True), "hybrid/DroneAltitude-v0", 2, seed=3, constraints=constraints, max_steps=60)
    assert free.violations is not None and kept.violations is not None
    assert free.violations.sum() > 0
    assert kept.violations.tolist() == [0, 0]
    assert kept.fallback_share == 0.0
    with pytest.raises(ConfigError, match="the filter objective needs constraints"):
        agent(False).planner.constrain(None, "filter")  # type: ignore[union-attr]


def test_the_qp_filter_keeps_a_feasible_policy_action_and_otherwise_changes_it_least():
    """The exact drone (a linear model: the QP's linearisation is the model): at rest the hover
    thrust is feasible and kept as it is; rising at 0.9 m/s, full thrust passes 1 m/s at once,
    and the least change keeps ``v_1 = 0.9 + 0.05 (u - 9.81) <= 1``: ``u = 11.81`` N (as the
    CEM filter's test, without its 1/15 blend step)."""
    drone = gym.make("hybrid/DroneAltitude-v0")
    constraints = constraints_for("vertical_speed", drone.unwrapped)

    def filtered(thrust: float, obs: list[float]) -> float:
        model = LinearDynamics(drone.unwrapped.observation_model())
        planner = QPPlanner(model, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=10))
        config = AgentConfig(imagination_horizon=5)
        agent = HybridAgent(Constant(thrust), model, planner, AlwaysPlan(), drone.action_space, config)
        agent.constrain(constraints, "filter")
        choice = agent.choose(np.array(obs, dtype=np.float32))
        assert choice.source == "planner" and choice.plan is not None
        assert choice.plan.stats["planner/violation"] == 0.0
        return float(choice.action[0])

    assert filtered(9.81, [1.0, 0.0, 5.0]) == np.float32(9.81)
    assert filtered(20.0, [1.0, 0.9, 5.0]) == pytest.approx(11.81, abs=1e-3)


def test_margins_move_each_steps_bounds_inward_and_a_closed_interval_holds_its_middle():
    As, Bs, cs, x, condensed = linearisation(0)
    margins = np.array([[2.5, 0.1], [0.0, 0.2], [1.0, 0.3], [3.0, 0.0]])  # (N, p): MIXED's two outputs
    plain = constraint_rows(MIXED, As, Bs, cs, condensed, x)
    tight = constraint_rows(MIXED, As, Bs, cs, condensed, x, margins)
    np.testing.assert_array_equal(tight.G, plain.G)
    np.testing.assert_array_equal(tight.h, plain.h)
    # output 0 in [-2, 2]: margins 2.5 and 3.0 close it, at its middle 0; output 1 in [-0.3, inf)
    np.testing.assert_allclose(tight.lower, [0.0, -0.2, -2.0, -0.1, -1.0, 0.0, 0.0, -0.3])
    np.testing.assert_allclose(tight.upper, [0.0, np.inf, 2.0, np.inf, 1.0, np.inf, 0.0, np.inf])


class DisagreeingLine:
    """Three members: ``x' = x + g_e u`` with gains 0.5, 1 and 1.5 (the mean's gain is 1)."""

    observation_size, action_size, ensemble_size = 1, 1, 3
    device, dtype = torch.device("cpu"), torch.float64
    gains = torch.tensor([0.5, 1.0, 1.5], dtype=torch.float64)

    def predict(self, obs, action):
        obs = obs.to(self.dtype).expand(3, *obs.shape[-2:])
        action = action.to(self.dtype).expand(3, *action.shape[-2:])
        mean = obs + self.gains[:, None, None] * action
        return Prediction(mean, torch.zeros_like(mean), None)


def test_tightening_by_the_spread_keeps_the_iterate_inside_on_every_member():
    """Reward pulls x to 2 from 0.5, the bound is x' <= 1, the members' gains are 0.5, 1, 1.5.
    Iteration 1 (at u = 0, where the members agree) steps to the mean model's bound, u = 0.5,
    where the member of gain 1.5 overshoots. Iteration 2 linearises there: the members' spread of
    x' is sigma = 0.5 std(gains). Untightened it stays at 0.5 and the plan is the best feasible
    step toward it (u = 0.25); tightened by kappa = 1 its iterate is u = 0.5 - sigma, inside on
    every member, and the plan, with more predicted return."""
    task = Task("line", lambda s, a, s2: -((s2[..., 0] - 2.0) ** 2), None)
    space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float64)
    bound = Constraints(np.array([[1.0]]), np.array([-np.inf]), np.array([1.0]), name="x_max")
    obs = torch.tensor([0.5], dtype=torch.float64)
    sigma = 0.5 * float(DisagreeingLine.gains.std(unbiased=False))

    def planner(kappa: float) -> QPPlanner:
        config = QPPlannerConfig(horizon=1, sqp_iterations=2, constraint_tightening=kappa)
        chosen = QPPlanner(DisagreeingLine(), task, space, config)
        chosen.constrain(bound)
        return chosen

    local = planner(1.0).local_model(obs, torch.full((1, 1), 0.5, dtype=torch.float64))
    assert local is not None and local.output_spread is not None
    np.testing.assert_allclose(local.output_spread, [[sigma]], rtol=1e-12)
    assert planner(0.0).local_model(obs, torch.zeros(1, 1, dtype=torch.float64)).output_spread is None
    plain, tight = planner(0.0).plan(obs), planner(1.0).plan(obs)
    assert plain.ok and tight.ok
    assert plain.stats["planner/violation"] == tight.stats["planner/violation"] == 0.0
    assert float(plain.actions[0, 0]) == pytest.approx(0.25, abs=1e-6)
    assert float(tight.actions[0, 0]) == pytest.approx(0.5 - sigma, abs=1e-6)
    assert 0.5 + 1.5 * float(tight.actions[0, 0]) <= 1.0  # the worst member stays inside
    assert tight.expected_return > plain.expected_return
