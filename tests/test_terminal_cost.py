"""The Riccati terminal cost (``hybrid.terminal_cost``): the Riccati solution against its closed
form, the linearisation against a known linear model, the value against its formula, a short
QP plan with it against the infinite-horizon LQR, and the agent's ``set_terminal_cost``."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.errors import ConfigError
from hybrid.eval.safety import SafetyConfig, format_safety, safety_study
from hybrid.gates import AlwaysPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.mpc import LinearModel
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.tasks import Task, never_terminates
from hybrid.terminal_cost import (
    TERMINAL_COSTS,
    RiccatiValue,
    TerminalCost,
    linearised_mean,
    riccati,
    riccati_value,
    terminal_cost_for,
)
from tests.fake_models import KnownValue, PoisonedDynamics

pytestmark = pytest.mark.timeout(60)

ACTIONS = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
"""``P`` of ``x' = x + u`` with ``Q = R = 1``: the positive root of ``P^2 - P - 1 = 0``."""


def integrator() -> LinearDynamics:
    """``x' = x + u``, one state, one action, exact."""
    return LinearDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), device="cpu")


def lq_task() -> Task:
    """Stage reward ``-(x^2 + u^2)`` on the state the action is taken in: the LQR cost."""
    return Task("lq", lambda o, a, n: -(o[..., 0] ** 2) - a[..., 0] ** 2, never_terminates)


UNIT = TerminalCost((0.0,), (0.0,), (1.0,), (1.0,))


def test_riccati_matches_the_scalar_closed_form_and_refuses_what_it_cannot_stabilise() -> None:
    """Scalar ``x' = a x + b u``: ``P`` is the positive root of ``b^2 P^2 + (r - a^2 r - q b^2) P
    - q r = 0`` and ``K = a b P / (r + b^2 P)``; ``b = 0`` with ``|a| > 1`` has no stabilising gain."""
    a, b, q, r = 1.2, 0.5, 2.0, 0.3
    P, K = riccati(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    c1, c0 = r - a * a * r - q * b * b, -q * r
    root = (-c1 + math.sqrt(c1 * c1 - 4 * b * b * c0)) / (2 * b * b)
    assert P[0, 0] == pytest.approx(root, rel=1e-8)
    assert K[0, 0] == pytest.approx(a * b * root / (r + b * b * root), rel=1e-8)
    with pytest.raises(ConfigError, match="stabilisable"):
        riccati(np.array([[2.0]]), np.array([[0.0]]), np.eye(1), np.eye(1))


def test_the_linearisation_of_a_linear_model_is_its_matrices() -> None:
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    model = LinearDynamics(LinearModel(A, B, np.eye(3), c=rng.normal(size=3)), device="cpu")
    a_matrix, b_matrix = linearised_mean(
        model, torch.ones(3, dtype=torch.float64), torch.zeros(2, dtype=torch.float64)
    )
    np.testing.assert_allclose(a_matrix, A, atol=1e-12)
    np.testing.assert_allclose(b_matrix, B, atol=1e-12)


def test_the_value_is_the_base_minus_the_weighted_quadratic_for_every_member() -> None:
    rng = np.random.default_rng(1)
    M = rng.normal(size=(2, 2))
    P, state = torch.as_tensor(M @ M.T), torch.tensor([0.5, -1.0], dtype=torch.float64)
    base = KnownValue(2, lambda obs: obs[..., 0] * 3.0, 0.9, offsets=(0.0, 1.0, -2.0))
    value = RiccatiValue(P, state, 0.7, base)
    obs = torch.as_tensor(rng.normal(size=(4, 6, 2)))
    deviation = (obs - state).numpy()
    quadratic = np.einsum("...i,ij,...j->...", deviation, P.numpy(), deviation)
    expected = base.values(obs).numpy() - 0.7 * quadratic[None]
    assert value.values(obs).shape == (3, 4, 6) and value.discount == 0.9 and value.ensemble_size == 3
    np.testing.assert_allclose(value.values(obs).numpy(), expected, rtol=1e-12)
    alone = RiccatiValue(P, state, 0.7, None, discount=0.95)
    assert alone.ensemble_size == 1 and alone.discount == 0.95
    np.testing.assert_allclose(alone.values(obs).numpy(), -0.7 * quadratic[None], rtol=1e-12)


def test_a_short_qp_plan_with_the_riccati_cost_is_the_infinite_horizon_lqr() -> None:
    """``x' = x + u``, stage cost ``x^2 + u^2``: with ``P x_H^2`` at the end, the 4-step plan from
    0.5 is the LQR's closed loop ``u_t = -K x_t``, ``x_{t+1} = (1 - K) x_t`` with ``K = P / (1 +
    P)``; without it the last action is 0 (nothing after the horizon)."""
    model, x = integrator(), 0.5
    K = GOLDEN / (1.0 + GOLDEN)
    lqr = np.array([[-K * x * (1.0 - K) ** t] for t in range(4)])
    planner = QPPlanner(model, lq_task(), ACTIONS, QPPlannerConfig(horizon=4, regularization=1e-10))
    blind = planner.plan(torch.tensor([x], dtype=torch.float64))
    assert blind.ok and abs(float(blind.actions[-1, 0])) < 1e-6
    planner.set_value(riccati_value(model, UNIT, None))
    planner.reset()
    plan = planner.plan(torch.tensor([x], dtype=torch.float64))
    assert plan.ok
    np.testing.assert_allclose(plan.actions.numpy(), lqr, atol=1e-6)
    assert plan.expected_return == pytest.approx(-GOLDEN * x * x, rel=1e-6)  # the LQR cost-to-go


def test_a_cem_plans_return_is_its_simulated_rewards_plus_the_riccati_term() -> None:
    """The return CEM predicts for its plan, replayed by hand on ``x' = x + u``: the stage
    rewards, then ``-P x_H^2`` (discount 1)."""
    model, x = integrator(), 0.5
    planner = CEMPlanner(model, lq_task(), ACTIONS, SamplingConfig(horizon=4, seed=0))
    planner.set_value(riccati_value(model, UNIT, None))
    plan = planner.plan(torch.tensor([x], dtype=torch.float64))
    state, total = x, 0.0
    for u in plan.actions[:, 0].tolist():
        total -= state**2 + u**2
        state += u
    assert plan.ok and plan.expected_return == pytest.approx(total - GOLDEN * state**2, rel=1e-9)


def agent_on(planner) -> HybridAgent:
    policy = Policy(1, torch.tensor([-1.0]), torch.tensor([1.0]), PolicyConfig(hidden_size=8))
    return HybridAgent(policy, planner.model, planner, AlwaysPlan(), ACTIONS)


@pytest.mark.parametrize("kind", ["cem", "qp"])
def test_the_agent_adds_the_cost_to_the_built_value_and_none_restores_it(kind: str) -> None:
    model, built = integrator(), KnownValue(1, lambda obs: obs[..., 0], 1.0)
    if kind == "cem":
        planner = CEMPlanner(model, lq_task(), ACTIONS, SamplingConfig(horizon=3, seed=0), built)
    else:
        planner = QPPlanner(model, lq_task(), ACTIONS, QPPlannerConfig(horizon=3), built)
    agent = agent_on(planner)
    agent.set_terminal_cost(UNIT)
    value = planner.scorer.value
    assert isinstance(value, RiccatiValue) and value.base is built and agent.terminal_cost == UNIT
    assert float(value.P[0, 0]) == pytest.approx(GOLDEN, rel=1e-8)
    action = agent.act(np.array([0.5], np.float32))
    assert ACTIONS.contains(action)
    agent.set_terminal_cost(None)
    assert planner.scorer.value is built and agent.terminal_cost is None


def test_a_cost_of_other_sizes_an_unknown_name_or_another_env_is_refused() -> None:
    agent = agent_on(QPPlanner(integrator(), lq_task(), ACTIONS, QPPlannerConfig(horizon=3)))
    with pytest.raises(ConfigError, match="states of 2"):
        agent.set_terminal_cost(TerminalCost((0.0, 0.0), (0.0,), (1.0, 1.0), (1.0,)))
    for bad in (
        {"state_weights": (-1.0,)},
        {"control_weights": (0.0,)},
        {"weight": math.nan},
        {"state": (math.inf,)},
        {"state": 0.0},
        {"action": (True,)},
        {"weight": "1"},
    ):
        with pytest.raises(ConfigError):
            TerminalCost(
                **{
                    **{"state": (0.0,), "action": (0.0,), "state_weights": (1.0,), "control_weights": (1.0,)},
                    **bad,
                }
            )
    env = gym.make("Pendulum-v1")
    with pytest.raises(ConfigError, match="InvertedPendulum-v5"):
        terminal_cost_for("upright_lqr", env)
    with pytest.raises(ConfigError, match="upright_lqr"):
        terminal_cost_for("nope", env)
    assert terminal_cost_for("upright_lqr", gym.make("InvertedPendulum-v5")).state == (0.0,) * 4


@pytest.mark.parametrize("name", sorted(TERMINAL_COSTS))
def test_every_registered_cost_rests_where_the_envs_own_physics_rests(name: str) -> None:
    """Each registered equilibrium is a rest state of the env's MuJoCo step (independent of any
    learned model: it moves by under 2e-3 in a step, the drift of a pole drawn 1 mm off
    vertical, ``fromto="0 0 0 0.001 0 0.6"``), and ``cart_target_lqr`` rests where the new task
    ``cart_target`` pays its full reward of 1."""
    pytest.importorskip("mujoco")
    from hybrid.envs.mujoco_model import MujocoEquations
    from hybrid.tasks import new_task

    env = gym.make("InvertedPendulum-v5")
    cost = terminal_cost_for(name, env)
    state = torch.tensor([cost.state], dtype=torch.float64)
    action = torch.tensor([cost.action], dtype=torch.float64)
    following = MujocoEquations(env).predict(state, action).mean[0]
    assert torch.allclose(following.double(), state, atol=2e-3)
    if name == "cart_target_lqr":
        reward = new_task("cart_target", env).reward
        assert reward is not None
        assert float(reward(state, action, following)) == pytest.approx(1.0, abs=1e-4)


def test_a_planner_without_set_value_is_refused() -> None:
    class Fixed:
        def plan(self, obs, proposal=None):
            raise AssertionError("never asked")

        def reset(self) -> None:
            pass

    agent = HybridAgent(
        Policy(1, torch.tensor([-1.0]), torch.tensor([1.0]), PolicyConfig(hidden_size=8)),
        integrator(),
        Fixed(),
        AlwaysPlan(),
        ACTIONS,
    )
    with pytest.raises(ConfigError, match="set_value"):
        agent.set_terminal_cost(UNIT)


def test_saving_an_agent_with_a_run_time_terminal_cost_is_refused_with_the_way_out(tmp_path) -> None:
    model = EnsembleDynamics(1, 1, EnsembleConfig(ensemble_size=2, hidden_size=8, hidden_layers=1))
    agent = agent_on(QPPlanner(model, lq_task(), ACTIONS, QPPlannerConfig(horizon=3)))
    agent.set_terminal_cost(UNIT)
    with pytest.raises(ConfigError, match=r"set_terminal_cost\(None\), save"):
        agent.save(tmp_path / "agent")
    assert not (tmp_path / "agent").exists()


def test_the_safety_study_plays_every_row_with_a_registered_terminal_cost(trained, monkeypatch) -> None:
    """``hybrid-eval --terminal-cost NAME``'s path: the study sets the cost on the run's agent,
    records its name and says it in the table's caption; a cost for another env is refused."""
    hover = TerminalCost((2.0, 0.0, 2.0), (9.81,), (1.0, 1.0, 0.0), (0.01,), 0.1, "hybrid/DroneAltitude-v0")
    monkeypatch.setitem(TERMINAL_COSTS, "hover", lambda env: hover)
    config = SafetyConfig("vertical_speed", episodes=2, max_steps=10, terminal_cost="hover")
    study = safety_study(trained.run, config, lambda line: None)
    assert study["terminal_cost"] == "hover"
    assert "terminal cost 'hover'" in format_safety(study).splitlines()[0]
    assert all(len(row["returns"]) == 2 for row in study["rows"].values())
    with pytest.raises(ConfigError, match="is for InvertedPendulum-v5"):
        safety_study(trained.run, SafetyConfig("vertical_speed", episodes=2, terminal_cost="upright_lqr"))


def test_a_model_that_is_not_finite_at_the_equilibrium_is_refused_before_any_plan() -> None:
    """A NaN prediction at the equilibrium (whose autograd Jacobian is 0, not NaN) has no
    linearisation: refused, and the agent's planner keeps the value it had."""
    poisoned = PoisonedDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), threshold=0.5)
    planner = QPPlanner(poisoned, lq_task(), ACTIONS, QPPlannerConfig(horizon=3))
    agent = agent_on(planner)
    with pytest.raises(ConfigError, match="not finite"):
        agent.set_terminal_cost(TerminalCost((0.0,), (0.9,), (1.0,), (1.0,)))
    assert planner.scorer.value is None and agent.terminal_cost is None
