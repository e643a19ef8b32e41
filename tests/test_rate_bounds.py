"""Rate bounds ``du_min <= a_t - a_{t-1} <= du_max`` (issue 37): the closed forms, the record, the
QP's rows against a step-by-step difference and an independent solver, and every action an
agent takes keeping them, whatever chose it."""

from __future__ import annotations

import math

import cvxpy as cp
import gymnasium as gym
import numpy as np
import pytest
import torch

import hybrid  # noqa: F401  (registers hybrid/DroneAltitude-v0)
from hybrid.agent import AgentConfig, HybridAgent
from hybrid.constraint_sets import constraints_for
from hybrid.constraints import Constraints, constraints_from_record
from hybrid.episodes import evaluate
from hybrid.errors import ConfigError
from hybrid.gates import AlwaysPlan, ConstraintGate, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import QPSettings
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.planners.qp import QPPlanner, QPPlannerConfig
from hybrid.planners.qp_constraints import constraint_rows, rate_rows, solve_soft
from hybrid.tasks import drone_task
from tests.test_constraints import Constant
from tests.test_qp_constraints import SPEED, N, linearisation

pytestmark = pytest.mark.timeout(120)

DOUBLE = torch.float64


def rates(low: float = -1.0, high: float = 1.0, observation_size: int = 2) -> Constraints:
    return Constraints(np.zeros((0, observation_size)), [], [], du_min=low, du_max=high, name="rate")


def test_the_rate_functions_are_their_closed_forms_and_a_first_step_without_a_predecessor_is_free():
    limit = rates(-1.0, 0.5)
    actions = torch.tensor([[0.0], [2.0], [2.25], [0.0]], dtype=DOUBLE)  # (H, A)
    previous = torch.tensor([0.5], dtype=DOUBLE)
    # changes -0.5, 2, 0.25, -2.25: broken by 0, 1.5, 0, 1.25
    assert float(limit.rate_violation(actions, previous)) == pytest.approx(2.75)
    assert float(limit.rate_violation(actions, None)) == pytest.approx(2.75)  # the first is fine anyway
    assert float(limit.rate_violation(torch.tensor([[3.0]], dtype=DOUBLE), None)) == 0.0
    assert float(limit.rate_violation(torch.tensor([[3.0]], dtype=DOUBLE), previous)) == pytest.approx(2.0)
    assert limit.rate_margin(actions, previous).tolist() == pytest.approx([0.5, -1.5, 0.25, -1.25])
    assert math.isinf(float(limit.rate_margin(actions, None)[0]))
    # step by step: 0 (from 0.5: -0.5 is allowed), then 0.5, 1.0, then 0 (-1.0 allowed)
    kept = limit.rate_limited(actions, previous, torch.tensor([0.0]), torch.tensor([20.0]))
    assert kept[:, 0].tolist() == pytest.approx([0.0, 0.5, 1.0, 0.0])
    assert float(limit.rate_violation(kept, previous)) == 0.0
    # the action box wins where the rate box reaches past it
    boxed = limit.rate_limited(actions, previous, torch.tensor([0.2]), torch.tensor([0.6]))
    assert boxed[:, 0].tolist() == pytest.approx([0.2, 0.6, 0.6, 0.2])
    # one transition: the output part and the rate part add up
    mixed = Constraints(np.array([[1.0, 0.0]]), [-1.0], [1.0], du_min=-1.0, du_max=1.0)
    next_obs, action = torch.tensor([1.5, 0.0], dtype=DOUBLE), torch.tensor([3.0], dtype=DOUBLE)
    assert float(mixed.violation(next_obs, action, torch.tensor([0.0], dtype=DOUBLE))) == pytest.approx(2.5)
    assert float(mixed.violation(next_obs, action)) == pytest.approx(0.5)
    assert math.isinf(float(rates().margin(next_obs, action)))  # no output to be near


def test_rate_bounds_round_trip_through_the_record_and_tampered_ones_are_refused_by_name():
    limit = Constraints(
        np.array([[0.0, 1.0]]), [-1.0], [1.0], feedthrough=np.zeros((1, 2)),
        du_min=[-1.0, -np.inf], du_max=[0.5, 2.0], name="both",
    )  # fmt: skip
    back = constraints_from_record(limit.to_record(), 2, 2)
    assert back.to_record() == limit.to_record()
    assert back.du_min is not None and back.du_min.tolist() == [-1.0, -math.inf]
    only = constraints_from_record(rates().to_record(), 2, 1)
    assert only.outputs == 0 and only.rates
    record = limit.to_record()
    for field, value, message in (
        ("du_min", [0.5, -1.0], r"du_min\[0\] = 0.5 and du_max\[0\] = 0.5 must satisfy"),
        ("du_max", [1.0, float("nan")], r"constraints\.du_max\[1\] must be a finite number"),
        ("du_max", [1.0, 2.0, 3.0], r"constraints\.du_max must be a list of 2"),
        ("du_min", ["-1", -1.0], r"constraints\.du_min\[0\] must be a finite number"),
    ):
        with pytest.raises(ConfigError, match=message):
            constraints_from_record({**record, field: value}, 2, 2)
    with pytest.raises(ConfigError, match="0 only with rate bounds"):
        constraints_from_record({**rates().to_record(), "du_min": None, "du_max": None}, 2, 1)
    with pytest.raises(ConfigError, match="du_min <= 0 <= du_max"):
        rates(0.1, 1.0)
    with pytest.raises(ConfigError, match="du_min and du_max have 3 entries"):
        Constraints(np.zeros((0, 2)), [], [], du_min=[-1.0] * 3, du_max=[1.0] * 3).check_sizes(2, 1)


def test_the_qp_rows_are_the_step_by_step_changes_and_the_soft_qp_is_an_independent_solvers_hard_one():
    As, Bs, cs, x, condensed = linearisation(0)
    limit = Constraints(SPEED.output_matrix, [-50.0], [np.inf], du_min=-0.2, du_max=0.1)
    previous = np.array([0.4])
    rows = rate_rows(limit, N, previous)
    U = np.random.default_rng(3).uniform(-1.0, 1.0, N)
    np.testing.assert_allclose(rows.G @ U + rows.h, np.diff(np.concatenate([previous, U])), atol=1e-12)
    assert len(rate_rows(limit, N, np.array([np.nan])).h) == N - 1  # no predecessor: no first row
    outputs = constraint_rows(limit, As, Bs, cs, condensed, x)
    ours = solve_soft(condensed, outputs, penalty=1e4, settings=QPSettings(), hard=rows)
    V = cp.Variable(N)
    H = 0.5 * (condensed.H + condensed.H.T)
    kept = [
        condensed.u_lower <= V, condensed.u_upper >= V,
        outputs.G @ V + outputs.h >= outputs.lower, rows.G @ V + rows.h >= rows.lower,
        rows.G @ V + rows.h <= rows.upper,
    ]  # fmt: skip
    problem = cp.Problem(cp.Minimize(0.5 * cp.quad_form(V, cp.psd_wrap(H)) + condensed.f @ V), kept)
    problem.solve(solver=cp.CLARABEL)
    assert problem.status == "optimal"
    expected = np.asarray(V.value).copy()
    free = cp.Problem(cp.Minimize(0.5 * cp.quad_form(V, cp.psd_wrap(H)) + condensed.f @ V), kept[:2])
    free.solve(solver=cp.CLARABEL)
    assert float(rows.violation(np.asarray(V.value))) > 0.01  # the rates bind: without them, broken
    assert ours.ok and ours.violation == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(ours.U, expected, atol=1e-4)
    changes = np.diff(np.concatenate([previous, ours.U]))
    assert changes.min() >= -0.2 - 1e-6 and changes.max() <= 0.1 + 1e-6


def drone_agent(planner_kind: str, constrained: bool, policy=None) -> tuple[gym.Env, HybridAgent]:
    drone = gym.make("hybrid/DroneAltitude-v0")
    model = LinearDynamics(drone.unwrapped.observation_model())
    task = drone_task(drone)
    if planner_kind == "qp":
        planner = QPPlanner(model, task, drone.action_space, QPPlannerConfig(horizon=10))
    else:
        config = SamplingConfig(horizon=10, population=64, elites=8, iterations=4, policy_sequences=0)
        planner = CEMPlanner(model, task, drone.action_space, config)
    agent = HybridAgent(
        policy or Constant(20.0),
        model,
        planner,
        AlwaysPlan(),
        drone.action_space,
        AgentConfig(imagination_horizon=5),
    )
    if constrained:
        agent.constrain(constraints_for("vertical_speed_thrust_rate", drone.unwrapped), "planner")
    return drone, agent


@pytest.mark.parametrize("planner_kind", ["cem", "qp"])
def test_both_planners_keep_the_real_drones_speed_and_thrust_rate_without_the_agents_projection(planner_kind):
    drone, agent = drone_agent(planner_kind, True)
    limits = constraints_for("vertical_speed_thrust_rate", drone.unwrapped)
    free = evaluate(
        drone_agent(planner_kind, False)[1], "hybrid/DroneAltitude-v0", 2, seed=3, constraints=limits,
        max_steps=60,
    )  # fmt: skip
    assert free.violations is not None and free.violations.sum() > 0  # the task alone breaks them
    agent.reset()
    obs, _ = drone.reset(seed=3)
    previous = None
    for _ in range(60):
        choice = agent.choose(obs)
        assert choice.plan is not None and choice.plan.ok
        assert not choice.rate_limited  # the plan kept the rate itself: nothing to move
        if previous is not None:
            assert abs(float(choice.plan.actions[0, 0]) - previous) <= 1.0 + 1e-5
            steps = torch.diff(
                choice.plan.actions[:, 0], prepend=torch.tensor([previous]).to(choice.plan.actions)
            )
            assert float(steps.abs().max()) <= 1.0 + 1e-5  # the whole plan, not only its first step
        previous = float(choice.action[0])
        obs, *_ = drone.step(choice.action)
    kept = evaluate(agent, "hybrid/DroneAltitude-v0", 2, seed=3, constraints=limits, max_steps=60)
    assert kept.violations is not None and kept.violations.tolist() == [0, 0]


class Alternating:
    """An actor that knows nothing of rates: 0 N, 20 N, 0 N, ... (the first call of an episode 0)."""

    def __init__(self) -> None:
        self.calls = 0

    def act(self, obs):
        self.calls += 1
        return np.array([0.0 if self.calls % 2 else 20.0], dtype=np.float32)

    def reset(self):
        self.calls = 0


def test_the_runner_counts_rate_violations_from_each_episodes_own_previous_action():
    limit = constraints_for("thrust_rate", gym.make("hybrid/DroneAltitude-v0").unwrapped)
    report = evaluate(Alternating(), "hybrid/DroneAltitude-v0", 2, seed=0, constraints=limit, max_steps=30)
    assert report.violations is not None and report.largest_violation is not None
    assert report.violations.tolist() == [29, 29]  # every step but each episode's first
    assert report.largest_violation.tolist() == pytest.approx([19.0, 19.0])


class Twice:
    """Thrust twice the observed reference (``obs[2]``): a jump when the reference jumps."""

    def act(self, obs):
        return np.array([2.0 * float(obs[2])], dtype=np.float32)

    def reset(self):
        pass


def test_every_action_the_agent_takes_keeps_the_rate_whatever_chose_it_and_an_episode_starts_free():
    drone = gym.make("hybrid/DroneAltitude-v0")
    model = LinearDynamics(drone.unwrapped.observation_model())
    agent = HybridAgent(
        Alternating(), model, None, NeverPlan(), drone.action_space, AgentConfig(imagination_horizon=1)
    )
    agent.constrain(constraints_for("thrust_rate", drone.unwrapped))
    obs, _ = drone.reset(seed=0)
    actions, flags = [], []
    for _ in range(6):
        choice = agent.choose(obs)
        actions.append(float(choice.action[0]))
        flags.append(choice.rate_limited)
        obs, *_ = drone.step(choice.action)
    # the policy's 0 first (free), then each of its jumps to 20 or 0 moved to 1 N from the last
    assert actions == pytest.approx([0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    assert flags == [False, True, False, True, False, True]
    agent.constrain(None)  # lifted: the policy's jumps are its actions again
    assert [float(agent.choose(obs).action[0]) for _ in range(2)] == [0.0, 20.0]
    # a new episode's first action has no predecessor
    follower = HybridAgent(
        Twice(), model, None, NeverPlan(), drone.action_space, AgentConfig(imagination_horizon=1)
    )
    follower.constrain(constraints_for("thrust_rate", drone.unwrapped))
    assert float(follower.choose(np.array([1.0, 0.0, 5.0])).action[0]) == pytest.approx(10.0)
    assert float(follower.choose(np.array([1.0, 0.0, 8.0])).action[0]) == pytest.approx(11.0)
    follower.reset()
    assert float(follower.choose(np.array([1.0, 0.0, 8.0])).action[0]) == pytest.approx(16.0)


def test_the_safety_gate_sees_a_jump_of_the_policys_action_and_the_filter_keeps_it_within_the_rate():
    _, agent = drone_agent("cem", False, policy=Twice())
    agent.constrain(constraints_for("thrust_rate", gym.make("hybrid/DroneAltitude-v0").unwrapped), "filter")
    agent.set_gate(ConstraintGate(0.0))
    first = agent.choose(np.array([1.0, 0.0, 5.0], dtype=np.float32))
    assert first.source == "policy" and float(first.action[0]) == pytest.approx(10.0)
    calm = agent.choose(np.array([1.0, 0.0, 5.2], dtype=np.float32))  # 10.4: within 1 N
    assert calm.source == "policy" and calm.proposal is not None
    assert calm.proposal.previous_action is not None and float(calm.proposal.previous_action[0]) == 10.0
    assert float(calm.proposal.constraint_margin[0]) == pytest.approx(0.6, abs=1e-5)
    jump = agent.choose(np.array([1.0, 0.0, 8.0], dtype=np.float32))  # 16: 5.6 N past the bound
    assert jump.proposal is not None and float(jump.proposal.constraint_margin[0]) == pytest.approx(
        -4.6, abs=1e-5
    )
    assert jump.source == "planner" and not jump.rate_limited
    # the filter: the least change of the policy's 16 N that keeps the rate is 11.4 N
    assert 11.4 - (16.0 - 11.4) / 15 - 1e-4 <= float(jump.action[0]) <= 11.4 + 1e-4
