"""HybridAgent: the reliability invariant, the fallback chain and the gate's control of planning."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hybrid.agent import AgentConfig, HybridAgent
from hybrid.core import GateDecision, Plan, Proposal
from hybrid.errors import (
    ConfigError,
    HybridError,
    InputError,
    NoValidActionError,
    ObservationError,
    ObservationTypeError,
)
from hybrid.gates import AlwaysPlan, DisagreementGate, NeverPlan, PolicyDisagreementGate
from hybrid.linear_dynamics import LinearDynamics
from hybrid.planners import CEMPlanner, SamplingConfig
from hybrid.tasks import drone_task
from models.policy import Policy, PolicyConfig

SMALL_CEM = SamplingConfig(horizon=5, population=16, elites=4, iterations=1)


@pytest.fixture(scope="module")
def drone() -> gym.Env:
    return gym.make("hybrid/DroneAltitude-v0")


def make_agent(drone, gate, planner="cem", policy=None) -> HybridAgent:
    model = LinearDynamics(drone.unwrapped.observation_model())
    torch.manual_seed(0)
    policy = policy or Policy(3, torch.tensor([0.0]), torch.tensor([20.0]), PolicyConfig(hidden_size=16))
    chosen = (
        CEMPlanner(model, drone_task(drone), drone.action_space, SMALL_CEM) if planner == "cem" else planner
    )
    return HybridAgent(policy, model, chosen, gate, drone.action_space, AgentConfig(imagination_horizon=3))


class RaisingPlanner:
    def plan(self, obs, proposal=None) -> Plan:
        raise RuntimeError("planner exploded")

    def reset(self) -> None:
        pass


class OutOfBoxPlanner:
    """Returns a float64 plan a hair outside the thrust box (as ProxSuite's 'solved' can)."""

    def plan(self, obs, proposal=None) -> Plan:
        return Plan(torch.full((5, 1), 20.0 + 1e-5, dtype=torch.float64), 0.0, True, "")

    def reset(self) -> None:
        pass


def test_never_plan_never_calls_the_planner(drone) -> None:
    agent = make_agent(drone, NeverPlan(), planner=RaisingPlanner())
    obs, _ = drone.reset(seed=0)
    for _ in range(20):
        choice = agent.choose(obs)
        assert choice.source == "policy" and choice.plan is None and choice.planner_ms == 0.0
        obs, *_ = drone.step(choice.action)


def test_a_raising_planner_falls_back_to_the_policy_and_says_why(drone) -> None:
    agent = make_agent(drone, AlwaysPlan(), planner=RaisingPlanner())
    choice = agent.choose(drone.reset(seed=0)[0])
    assert choice.source == "fallback" and "planner exploded" in choice.reason
    assert drone.action_space.contains(choice.action)


def test_actions_are_clipped_and_cast_into_the_space(drone) -> None:
    choice = make_agent(drone, AlwaysPlan(), planner=OutOfBoxPlanner()).choose(drone.reset(seed=0)[0])
    assert choice.action.dtype == np.float32 and choice.action[0] == np.float32(20.0)
    assert drone.action_space.contains(choice.action)


def test_the_gate_decides_and_labels_are_planned_without_acting_on_them(drone) -> None:
    obs = drone.reset(seed=0)[0]
    planned = make_agent(drone, AlwaysPlan()).choose(obs)
    assert planned.source == "planner" and planned.plan is not None and planned.plan.ok
    np.testing.assert_array_equal(planned.action, planned.plan.actions[0].numpy().astype(np.float32))
    agent = make_agent(drone, NeverPlan())
    labelled = agent.choose(obs, label=True)
    assert labelled.source == "policy" and labelled.plan is not None
    policy_action = agent.propose(obs).actions[0].numpy().astype(np.float32)
    np.testing.assert_allclose(labelled.action, policy_action, rtol=1e-6)


def test_skipping_planning_clears_the_warm_start(drone) -> None:
    class Scripted:
        def __init__(self, plans: list[bool]) -> None:
            self.plans = plans

        def decide(self, proposal: Proposal) -> GateDecision:
            return GateDecision(self.plans.pop(0), 0.0)

    agent = make_agent(drone, Scripted([True, False, True]))
    obs = drone.reset(seed=0)[0]
    agent.choose(obs)
    assert agent.planner.memory.shifted() is not None
    agent.choose(obs)
    assert agent.planner.memory.shifted() is None  # the policy acted: the plan is stale


def test_a_non_finite_policy_asks_the_planner_or_raises(drone) -> None:
    broken = Policy(3, torch.tensor([0.0]), torch.tensor([20.0]), PolicyConfig(hidden_size=16))
    with torch.no_grad():
        broken.heads.bias.fill_(math.nan)
    choice = make_agent(drone, NeverPlan(), policy=broken).choose(drone.reset(seed=0)[0])
    assert choice.source == "fallback" and "not finite" in choice.reason
    assert drone.action_space.contains(choice.action)
    with pytest.raises(NoValidActionError):
        HybridAgent(
            broken, LinearDynamics(drone.unwrapped.observation_model()), None, NeverPlan(), drone.action_space
        ).choose(drone.reset(seed=0)[0])


def test_documented_errors_for_bad_observations(drone) -> None:
    agent = make_agent(drone, DisagreementGate(0.1))
    obs, info = drone.reset(seed=0)
    with pytest.raises(InputError, match=r"\(obs, info\)"):
        agent.act((obs, info))
    with pytest.raises(ObservationError, match=r"observation\[1\] = nan"):
        agent.act(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ObservationError, match=r"shape \(3,\)"):
        agent.act(np.ones((1, 3)))  # batched: never broadcast
    with pytest.raises(ObservationTypeError):
        agent.act(np.array(["a", "b", "c"]))
    with pytest.raises(ObservationTypeError):
        agent.act(np.array([1 + 1j, 0, 0]))
    for fine in ([1.0, 0.0, 2.0], np.array([1, 0, 2]), torch.tensor([1.0, 0.0, 2.0]), obs.astype(np.float64)):
        assert drone.action_space.contains(agent.act(fine))


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    obs=st.one_of(
        arrays(np.float64, st.integers(0, 5), elements=finite_or_not),
        arrays(np.float32, 3, elements=st.floats(-1e6, 1e6, width=32)),
        arrays(np.int64, st.sampled_from([(3,), (2, 3)]), elements=st.integers(-1000, 1000)),
        st.lists(finite_or_not, min_size=0, max_size=4),
    ),
    plan=st.booleans(),
)
def test_act_returns_a_valid_action_or_a_documented_error(drone, obs, plan) -> None:
    agent = make_agent(drone, AlwaysPlan() if plan else NeverPlan())
    try:
        action = agent.act(obs)
    except HybridError as error:
        assert isinstance(error, InputError | ObservationTypeError)
        return
    assert isinstance(action, np.ndarray) and action.dtype == drone.action_space.dtype
    assert np.isfinite(action).all() and drone.action_space.contains(action)


class HoverActor:
    """A policy trained elsewhere: holds the hover thrust."""

    def __init__(self) -> None:
        self.resets = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([9.81], dtype=np.float32)

    def reset(self) -> None:
        self.resets += 1


def test_any_actor_can_be_the_policy(drone) -> None:
    actor = HoverActor()
    agent = make_agent(drone, DisagreementGate(0.0), policy=actor)
    agent.reset()
    choice = agent.choose(drone.reset(seed=0)[0])
    assert actor.resets == 1 and choice.proposal is not None and choice.proposal.action_spread is None
    torch.testing.assert_close(choice.proposal.actions, torch.full((3, 1), 9.81, dtype=torch.float64))
    assert choice.source == "policy"  # one exact member: no disagreement, 0 is not above 0
    with pytest.raises(ConfigError, match="heads"):
        make_agent(drone, PolicyDisagreementGate(0.1), policy=actor)
