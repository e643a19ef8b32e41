"""Constraints given at run time: the type, the planners' feasible-first ranking, the safety gate,
the filter, and the violations the episode runner counts (hybrid.constraints, issue 37)."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import hybrid  # noqa: F401  (registers hybrid/DroneAltitude-v0)
from hybrid.agent import AgentConfig, HybridAgent
from hybrid.constraint_sets import constraints_for, register_constraints
from hybrid.constraints import Constraints, constraints_from_record
from hybrid.core import Proposal, Task
from hybrid.episodes import evaluate
from hybrid.errors import ConfigError, InputError
from hybrid.eval.safety import SafetyConfig, format_safety, safety_study, write_study
from hybrid.gates import AlwaysPlan, ConstraintGate, NeverPlan, RandomGate, TaskRewardGate
from hybrid.linear_dynamics import LinearDynamics
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.planners.rollout import TrajectoryScorer
from hybrid.residual import ResidualConfig
from hybrid.tasks import drone_task
from tests.fake_models import ScaledEnsemble

DOUBLE = torch.float64


def unit_box() -> Constraints:
    return Constraints(np.array([[1.0]]), np.array([-1.0]), np.array([1.0]), name="unit_box")


def toward_plus(obs, action, next_obs):
    """A reward that wants the state as large as it can be."""
    return next_obs[..., 0]


def test_violation_and_margin_are_the_closed_form_of_the_output_box():
    # y = [s0 + 2 a, s1] within [-1, 1] x [0, inf)
    constraints = Constraints(
        np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([-1.0, 0.0]), np.array([1.0, math.inf]),
        feedthrough=np.array([[2.0], [0.0]]),
    )  # fmt: skip
    next_obs = torch.tensor([[0.5, 3.0], [0.5, -0.25], [2.0, 1.0]], dtype=DOUBLE)
    action = torch.tensor([[0.1], [0.0], [-0.25]], dtype=DOUBLE)
    # y: (0.7, 3) inside; (0.5, -0.25) below by 0.25; (1.5, 1) above by 0.5
    assert constraints.violation(next_obs, action).tolist() == pytest.approx([0.0, 0.25, 0.5])
    assert constraints.margin(next_obs, action).tolist() == pytest.approx([0.3, -0.25, -0.5])
    with_function = Constraints(
        np.array([[1.0, 0.0]]), np.array([-10.0]), np.array([10.0]),
        state_functions=(lambda s: s[..., 0] ** 2 + s[..., 1] ** 2 - 4.0,),
    )  # fmt: skip
    # |s|^2 = 9.25 for the first: g = 5.25 violated; 0.3125 - 4 held for the second
    assert with_function.violation(next_obs[:2], action[:2]).tolist() == pytest.approx([5.25, 0.0])
    assert with_function.margin(next_obs[:2], action[:2]).tolist() == pytest.approx([-5.25, 3.6875])


def test_a_constraint_set_round_trips_through_its_record_and_a_tampered_one_is_refused():
    constraints = Constraints(
        np.array([[1.0, 0.0, 0.0]]), np.array([-0.5]), np.array([math.inf]),
        feedthrough=np.array([[0.0, 1.0]]), name="mixed",
    )  # fmt: skip
    record = json.loads(json.dumps(constraints.to_record()))  # what a JSON file holds
    assert record["y_max"] == [None]
    back = constraints_from_record(record, 3, 2)
    assert back.to_record() == constraints.to_record()
    np.testing.assert_array_equal(back.output_matrix, constraints.output_matrix)
    np.testing.assert_array_equal(back.y_max, [math.inf])
    tampered = {
        "y_min": ({**record, "y_min": [float("nan")]}, "constraints.y_min[0]"),
        "output_matrix": ({**record, "output_matrix": [[1.0, 0.0]]}, "constraints.output_matrix"),
        "feedthrough": ({**record, "feedthrough": [[0.0, "1"]]}, "constraints.feedthrough[0][1]"),
        "crossed": ({**record, "y_min": [2.0], "y_max": [1.0]}, "y_min[0] = 2.0 is above y_max[0]"),
        "unknown": ({**record, "shell": "rm -rf"}, "unknown fields ['shell']"),
        "text bound": ({**record, "y_min": ["-0.5"]}, "constraints.y_min[0]"),
    }
    for name, (data, message) in tampered.items():
        with pytest.raises(ConfigError, match=__import__("re").escape(message)):
            constraints_from_record(data, 3, 2)
        assert name
    with pytest.raises(ConfigError, match="state functions"):
        Constraints(np.eye(1), [-1.0], [1.0], state_functions=(lambda s: s[..., 0],)).to_record()


def test_a_sequence_feasible_on_one_member_only_is_infeasible():
    # member 0 steps s + a, member 1 s + 1.5 a: from 0, a = 0.8 keeps member 0 inside |s| <= 1 only
    model = ScaledEnsemble(1, 2)
    scorer = TrajectoryScorer(model, Task("toy", toward_plus, None), "all", constraints=unit_box())
    actions = torch.tensor([0.8, 0.5, -0.9], dtype=DOUBLE).reshape(1, 3, 1, 1)
    scores = scorer.score_batch(torch.zeros(1, 1, dtype=DOUBLE), actions)
    assert scores.violation is not None
    assert scores.violation[0].tolist() == pytest.approx([0.2, 0.0, 0.35])  # the worst member's


def test_every_feasible_candidate_ranks_above_every_infeasible_one():
    planner = CEMPlanner(ScaledEnsemble(1, 2), Task("toy", toward_plus, None), gym.spaces.Box(-1, 1, (1,)))
    planner.constrain(unit_box())
    generator = torch.Generator().manual_seed(0)
    returns = torch.randn(3, 200, generator=generator, dtype=DOUBLE) * 10
    violation = torch.where(
        torch.rand(3, 200, generator=generator) < 0.5,
        torch.zeros(3, 200, dtype=DOUBLE),
        torch.rand(3, 200, dtype=DOUBLE),
    )
    returns[0, :5] = -math.inf  # broken rollouts rank last whatever their violation
    order = planner._ranked(returns, returns, violation)
    for row in range(3):
        ranked_violation = violation[row, order[row]]
        ranked_returns = returns[row, order[row]]
        feasible = (ranked_violation == 0) & torch.isfinite(ranked_returns)
        count = int(feasible.sum())
        assert bool(feasible[:count].all())  # every feasible one first, by return
        assert bool((ranked_returns[: count - 1] >= ranked_returns[1:count]).all())
        rest = ranked_violation[count:][torch.isfinite(ranked_returns[count:])]
        assert bool((rest[:-1] <= rest[1:]).all())  # then by violation
    assert set(order[0, -5:].tolist()) == set(range(5))


def test_the_constrained_planner_gives_up_return_to_keep_every_member_feasible():
    model, task = ScaledEnsemble(1, 2), Task("toy", toward_plus, None)
    config = SamplingConfig(horizon=1, population=64, elites=8, iterations=6, policy_sequences=0)
    planner = CEMPlanner(model, task, gym.spaces.Box(-1, 1, (1,)), config)
    assert float(planner.plan(torch.zeros(1)).actions[0, 0]) > 0.9  # the return wants a = 1
    planner.constrain(unit_box())
    plan = planner.plan(torch.zeros(1))
    # member 1 (1.5 a <= 1) binds: a <= 2/3, and the return pushes a up to it
    assert 0.6 < float(plan.actions[0, 0]) <= 2 / 3
    assert plan.stats["planner/violation"] == 0.0 and plan.reason == ""
    # from 3 no action in the box keeps member 0 (3 + a <= 1) feasible: the least violating, said so
    planner.reset()
    stuck = planner.plan(torch.tensor([3.0]))
    assert "no sequence kept 'unit_box' on every member" in stuck.reason
    # the worst member is member 0 (3 + a - 1 >= 3 + 1.5 a - 1 for a <= 0); the mean's a = 0 breaks by 2
    action = float(stuck.actions[0, 0])
    assert action < -0.3
    assert stuck.stats["planner/violation"] == pytest.approx(2.0 + action)


class Constant:
    """A policy that knows nothing of the constraints: the same action everywhere."""

    def __init__(self, action: float) -> None:
        self.action = np.array([action], dtype=np.float32)

    def act(self, obs):
        return self.action

    def reset(self):
        pass


def drone_agent(gate, thrust: float = 20.0, population: int = 64):
    drone = gym.make("hybrid/DroneAltitude-v0")
    model = LinearDynamics(drone.unwrapped.observation_model())
    planner = CEMPlanner(
        model, drone_task(drone), drone.action_space,
        SamplingConfig(horizon=10, population=population, elites=8, iterations=4, policy_sequences=0),
    )  # fmt: skip
    config = AgentConfig(imagination_horizon=5)
    return drone, HybridAgent(Constant(thrust), model, planner, gate, drone.action_space, config)


def test_the_filter_keeps_the_policys_action_where_it_is_feasible_and_changes_it_least_where_not():
    drone, hovering = drone_agent(AlwaysPlan(), thrust=9.81)
    speed_limit = constraints_for("vertical_speed", drone.unwrapped)
    hovering.constrain(speed_limit, "filter")
    at_rest = np.array([1.0, 0.0, 5.0], dtype=np.float32)  # hover thrust keeps it at rest: feasible
    choice = hovering.choose(at_rest)
    assert choice.source == "planner" and choice.action.tolist() == [np.float32(9.81)]
    # rising at 0.9 m/s, full thrust (a = 20 - 9.81 m/s^2, dt = 0.05) passes 1 m/s at once; the
    # least change keeps v_1 = 0.9 + 0.05 (u - 9.81) <= 1: u <= 11.81 N, then hovers on
    _, full_throttle = drone_agent(AlwaysPlan(), thrust=20.0)
    full_throttle.constrain(speed_limit, "filter")
    rising = np.array([1.0, 0.9, 5.0], dtype=np.float32)
    filtered = full_throttle.choose(rising)
    assert filtered.plan is not None and filtered.plan.stats["planner/violation"] == 0.0
    # within the last blend's step (1/15 of the way from the policy's 20 N to the best feasible)
    assert 11.81 - (20.0 - 9.81) / 15 < float(filtered.action[0]) <= 11.81 + 1e-4


def test_the_safety_gate_plans_exactly_when_the_imagined_margin_falls_below_its_threshold():
    def proposal(margins):
        H = len(margins)
        return Proposal(
            torch.zeros(H, 1), torch.zeros(H + 1, 1), torch.zeros(H),
            constraint_margin=torch.tensor(margins, dtype=DOUBLE),
        )  # fmt: skip

    gate = ConstraintGate(0.2)
    for margins, plans in (
        ([0.5, 0.3, 0.25], False),
        ([0.5, 0.2, 0.9], False),  # equal to the threshold: keeps the policy
        ([0.5, 0.19, 0.9], True),
        ([-1.0], True),
        ([math.nan, 1.0], True),
    ):
        decision = gate.decide(proposal(margins))
        assert decision.use_planner is plans, margins
        assert (
            decision.score == pytest.approx(min(margins))
            or math.isnan(decision.score)
            or math.isnan(min(margins))
        )
    # with an uncertainty gate beside it: plans when either does
    assert ConstraintGate(0.2, AlwaysPlan()).decide(proposal([5.0])).use_planner
    assert not ConstraintGate(0.2, NeverPlan()).decide(proposal([5.0])).use_planner
    with pytest.raises(InputError, match=r"agent\.constrain"):
        gate.decide(Proposal(torch.zeros(1, 1), torch.zeros(2, 1), torch.zeros(1)))


def test_the_agents_margin_is_the_worst_member_distance_along_the_imagined_path():
    # members predict s + a and s + 1.5 a; the policy acts 0.3: path 0 -> 0.375 -> 0.75 (means)
    model = ScaledEnsemble(1, 2)
    space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    agent = HybridAgent(Constant(0.3), model, None, NeverPlan(), space, AgentConfig(imagination_horizon=2))
    agent.constrain(unit_box())
    margins = agent.propose(np.zeros(1)).constraint_margin
    assert margins is not None
    # step 1: members 0.3, 0.45 -> margin 0.55; step 2 from 0.375: 0.675, 0.825 -> 0.175
    assert margins.tolist() == pytest.approx([0.55, 0.175])
    with pytest.raises(ConfigError, match="columns"):
        agent.constrain(Constraints(np.eye(2), [-1.0, -1.0], [1.0, 1.0]))


def test_the_runner_counts_violations_as_a_step_by_step_replay_does():
    class Spin:
        """Full torque one way: Pendulum's speed passes 5 rad/s within an episode."""

        def act(self, obs):
            return np.array([2.0], dtype=np.float32)

        def reset(self):
            pass

    env = gym.make("Pendulum-v1")
    constraints = constraints_for("angular_speed", env)
    report = evaluate(Spin(), "Pendulum-v1", 3, seed=7, constraints=constraints, max_steps=120)
    expected_counts, expected_largest = [], []
    for episode in range(3):
        env.reset(seed=7 + episode)
        speeds = [abs(float(env.step(np.array([2.0], dtype=np.float32))[0][2])) for _ in range(120)]
        expected_counts.append(sum(s > 5.0 for s in speeds))
        expected_largest.append(max(max(s - 5.0 for s in speeds), 0.0))
    assert report.violations is not None and report.largest_violation is not None
    assert report.violations.tolist() == expected_counts
    assert report.largest_violation.tolist() == pytest.approx(expected_largest, abs=1e-6)
    assert sum(expected_counts) > 0  # the check sees violations, not only their absence


def test_the_constrained_planner_keeps_the_real_drone_within_its_speed_limit():
    drone, agent = drone_agent(AlwaysPlan())
    constraints = constraints_for("vertical_speed", drone.unwrapped)
    agent.constrain(constraints, "planner")
    _, unconstrained = drone_agent(AlwaysPlan())
    free = evaluate(
        unconstrained, "hybrid/DroneAltitude-v0", 2, seed=3, constraints=constraints, max_steps=60
    )
    kept = evaluate(agent, "hybrid/DroneAltitude-v0", 2, seed=3, constraints=constraints, max_steps=60)
    assert free.violations is not None and kept.violations is not None
    assert free.violations.sum() > 0  # the task alone would break the limit
    assert kept.violations.tolist() == [0, 0]


def test_registered_sets_are_refused_for_other_envs_and_names_are_checked():
    with pytest.raises(ConfigError, match="is for InvertedPendulum-v5"):
        constraints_for("cart_position", gym.make("Pendulum-v1"))
    with pytest.raises(ConfigError, match="unknown constraint set"):
        constraints_for("nothing", gym.make("Pendulum-v1"))
    with pytest.raises(ConfigError, match="taken"):
        register_constraints("angular_speed", lambda env: unit_box())


def test_a_random_gate_beside_the_safety_gate_is_a_plain_gate():
    gate = ConstraintGate(0.1, RandomGate(0.0))
    assert gate.fresh().margin == 0.1


def test_set_task_changes_the_planners_objective_and_not_the_policy():
    drone, agent = drone_agent(AlwaysPlan(), thrust=9.81)
    state = np.array([2.0, 0.0, 2.0], dtype=np.float32)  # at its reference, at rest
    before = agent.choose(state)
    config = drone.unwrapped.config

    def climb(obs, action, next_obs):
        """A task the policy never saw: be as high as possible."""
        return next_obs[..., 0]

    agent.reset()
    agent.set_task(Task("climb", climb, None))
    after = agent.choose(state)
    assert after.proposal is not None and after.proposal.task_rewards is not None
    np.testing.assert_allclose(
        after.proposal.task_rewards.numpy(), after.proposal.states[1:, 0].numpy(), rtol=1e-6
    )  # the task's reward along the policy's imagined path
    assert after.proposal.actions.tolist() == before.proposal.actions.tolist()  # the policy is the same
    assert abs(float(before.action[0]) - config.hover_thrust) < 2.0  # the trained task holds still
    assert float(after.action[0]) > 19.0  # the new one climbs at full thrust
    agent.reset()
    agent.set_task(None)
    assert abs(float(agent.choose(state).action[0]) - config.hover_thrust) < 2.0


@pytest.mark.parametrize(
    ("reward", "message"),
    [
        (lambda obs, action, next_obs: next_obs[..., 5], "fails on observations of size 3"),
        (lambda obs, action, next_obs: next_obs, "must be a tensor of shape \\(1,\\)"),
        (lambda obs, action, next_obs: next_obs[..., 0] / 0.0, "not finite"),
    ],
)
def test_set_task_refuses_a_task_that_does_not_fit_the_agents_sizes(reward, message):
    _, agent = drone_agent(AlwaysPlan())
    with pytest.raises(ConfigError, match=message):
        agent.set_task(Task("wrong", reward, None))
    assert agent.task is None


def test_the_task_gate_plans_where_the_imagined_reward_under_the_task_is_low():
    gate = TaskRewardGate(0.5)

    def proposal(rewards):
        H = len(rewards)
        return Proposal(
            torch.zeros(H, 1), torch.zeros(H + 1, 1), torch.zeros(H),
            task_rewards=torch.tensor(rewards, dtype=DOUBLE),
        )  # fmt: skip

    assert not gate.decide(proposal([0.9, 0.5, 0.1])).use_planner  # mean 0.5: not below
    assert gate.decide(proposal([0.9, 0.4, 0.1])).use_planner
    assert gate.decide(proposal([math.nan])).use_planner


def test_the_study_writes_its_table_and_files_and_the_random_control_matches_the_share(trained, tmp_path):
    study = safety_study(
        trained.run, SafetyConfig("vertical_speed", episodes=3, max_steps=60), lambda line: None
    )
    paths = write_study(study, tmp_path)
    assert [path.name for path in paths] == ["safety.json", "safety.png"]
    assert json.loads(paths[0].read_text()) == json.loads(json.dumps(study))
    assert paths[1].stat().st_size > 0
    rows = study["rows"]
    assert list(rows) == [
        "policy alone", "planner always, blind", "planner always",
        "safety gate + filter", "safety gate + planner", "random gate + filter",
    ]  # fmt: skip
    table = format_safety(study)
    for name, row in rows.items():
        assert len(row["returns"]) == len(row["violating_steps"]) == 3, name
        assert f"{name:<24}" in table
    assert rows["planner always"]["planner_share"] == 1.0
    gated, control = rows["safety gate + filter"], rows["random gate + filter"]
    assert abs(control["planner_share"] - gated["planner_share"]) < 0.15  # 180 draws at its share
    back = constraints_from_record(study["constraints"], 3, 1)  # the study's record reads back
    assert back.name == "vertical_speed"


def test_the_study_with_learning_adds_the_gated_row_and_its_control_learning_from_their_plans(trained):
    config = SafetyConfig("vertical_speed", episodes=2, max_steps=40, learn_from_plans=True)
    study = safety_study(trained.run, config, lambda line: None)
    rows = study["rows"]
    assert list(rows)[-2:] == ["safety gate + filter, learning", "random gate + filter, learning"]
    gated, control = rows["safety gate + filter, learning"], rows["random gate + filter, learning"]
    assert abs(control["planner_share"] - gated["planner_share"]) < 0.2  # 80 draws at its share
    assert study["learn_from_plans"]["forgetting"] == ResidualConfig().forgetting
    table = format_safety(study)
    assert "safety gate + filter, learning minus its matched random control" in table


def test_the_study_with_the_qp_planner_keeps_a_rate_bound_on_every_constrained_row(trained):
    config = SafetyConfig("thrust_rate", episodes=2, max_steps=30, planner="qp")
    study = safety_study(trained.run, config, lambda line: None)
    assert study["planner"] == "qp" and "planner qp" in format_safety(study).splitlines()[0]
    for name, row in study["rows"].items():
        if name not in ("policy alone", "planner always, blind"):
            assert row["violating_steps"] == [0, 0], name
            assert row["fallback_share"] == 0.0, name
    with pytest.raises(ConfigError, match="plans with 'cem' or 'qp'"):
        SafetyConfig("thrust_rate", planner="mppi")


def test_ending_the_episode_is_no_way_out_of_a_constraint_unless_the_set_says_so():
    # member 0 steps s + a, member 1 s + 1.5 a; the episode ends below -0.5; bound s <= 0.5
    def falls(obs, action, next_obs):
        return next_obs[..., 0] < -0.5

    actions = torch.tensor([-0.8, 0.4], dtype=DOUBLE).reshape(1, 2, 1, 1)  # a fall; a small violation
    violations = {}
    for ended in (math.inf, 0.0):
        bound = Constraints(np.array([[1.0]]), [-2.0], [0.5], termination_violation=ended, name="bound")
        scorer = TrajectoryScorer(
            ScaledEnsemble(1, 2), Task("toy", toward_plus, falls), "all", constraints=bound
        )
        violations[ended] = scorer.score_batch(torch.zeros(1, 1, dtype=DOUBLE), actions).violation[0].tolist()
    assert violations[math.inf] == [math.inf, pytest.approx(0.1)]  # the fall ranks last
    assert violations[0.0] == [0.0, pytest.approx(0.1)]  # a goal-like end is feasible
    record = Constraints(np.eye(1), [-1.0], [1.0], termination_violation=2.5).to_record()
    assert constraints_from_record(record, 1, 1).termination_violation == 2.5
    assert (
        constraints_from_record({**record, "termination_violation": None}, 1, 1).termination_violation
        == math.inf
    )
    # every sequence ends the episode: the plan says so, not a number
    planner = CEMPlanner(
        ScaledEnsemble(1, 2),
        Task("toy", toward_plus, lambda o, a, n: n[..., 0] < 100.0),
        gym.spaces.Box(-1, 1, (1,)),
    )
    planner.constrain(Constraints(np.eye(1), [-2.0], [0.5], name="bound"))
    plan = planner.plan(torch.zeros(1))
    assert "without ending the episode" in plan.reason and plan.stats["planner/violation"] == math.inf
