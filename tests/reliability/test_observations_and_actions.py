"""Rows 1-5 and 11 of RELIABILITY.md: bad observations, bad action spaces, and the act() invariant."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hybrid.agent import HybridAgent
from hybrid.core import Plan
from hybrid.errors import (
    ConfigError,
    HybridError,
    InputError,
    NoValidActionError,
    ObservationError,
    ObservationTypeError,
)
from hybrid.gates import AlwaysPlan, DisagreementGate, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.tasks import drone_task
from tests.builders import HORIZON, RaisingPlanner, make_agent


class OutOfBoxPlanner:
    """Returns a float64 plan a hair outside the thrust box (as ProxSuite's 'solved' can)."""

    def plan(self, obs, proposal=None) -> Plan:
        return Plan(torch.full((5, 1), 20.0 + 1e-5, dtype=torch.float64), 0.0, True, "")

    def reset(self) -> None:
        pass


@pytest.mark.reliability("invariant")
def test_a_raising_planner_falls_back_to_the_policy_and_says_why(drone) -> None:
    agent = make_agent(drone, AlwaysPlan(), planner=RaisingPlanner())
    choice = agent.choose(drone.reset(seed=0)[0])
    assert choice.source == "fallback" and "planner exploded" in choice.reason
    assert drone.action_space.contains(choice.action)


@pytest.mark.reliability("invariant", 11)
def test_actions_are_clipped_and_cast_into_the_space(drone) -> None:
    choice = make_agent(drone, AlwaysPlan(), planner=OutOfBoxPlanner()).choose(drone.reset(seed=0)[0])
    assert choice.action.dtype == np.float32 and choice.action[0] == np.float32(20.0)
    assert drone.action_space.contains(choice.action)


@pytest.mark.reliability("invariant")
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


@pytest.mark.reliability(1, 2, 3, 4)
def test_documented_errors_for_bad_observations(drone) -> None:
    agent = make_agent(drone, DisagreementGate(0.1))
    obs, info = drone.reset(seed=0)
    with pytest.raises(InputError, match=r"\(obs, info\)"):
        agent.act((obs, info))
    with pytest.raises(ObservationError, match=r"observation\[1\] = nan"):
        agent.act(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ObservationError, match=r"shape \(3,\)"):
        agent.choose(np.ones((1, 3)))  # one observation: a batch is never broadcast
    assert agent.act(np.ones((1, 3))).shape == (1, 1)  # act takes a batch (N, S) -> (N, A)
    with pytest.raises(ObservationError, match=r"shape \(N, 3\)"):
        agent.act(np.ones((2, 4)))
    with pytest.raises(ObservationError, match=r"observation\[1, 2\] = nan"):
        agent.act(np.array([[1.0, 0.0, 2.0], [1.0, 0.0, np.nan]]))  # the row and column named
    with pytest.raises(ObservationTypeError):
        agent.act(np.array(["a", "b", "c"]))
    with pytest.raises(ObservationTypeError):
        agent.act(np.array([1 + 1j, 0, 0]))
    for fine in ([1.0, 0.0, 2.0], np.array([1, 0, 2]), torch.tensor([1.0, 0.0, 2.0]), obs.astype(np.float64)):
        assert drone.action_space.contains(agent.act(fine))


@pytest.mark.reliability(1, 3)
def test_float64_beyond_float32_is_an_observation_error_and_half_precision_is_read(drone) -> None:
    agent = make_agent(drone, DisagreementGate(0.1))
    with pytest.raises(ObservationError, match=r"observation\[2\] = 1e\+300 is beyond float32's range"):
        agent.act(np.array([1.0, 0.0, np.float64(1e300)]))
    for dtype in (torch.bfloat16, torch.float16):
        action = agent.act(torch.tensor([1.0, 0.0, 2.0], dtype=dtype))
        assert drone.action_space.contains(action)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@pytest.mark.reliability("invariant", 1, 2, 3)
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
    rows = action if np.ndim(obs) == 2 else action[None]  # a batch (N, S) acts row by row
    assert len(rows) == (len(obs) if np.ndim(obs) == 2 else 1)
    assert all(np.isfinite(row).all() and drone.action_space.contains(row) for row in rows)


class NaNPlanner:
    """Claims success with a NaN plan (a planner bug)."""

    def __init__(self) -> None:
        self.resets = 0

    def plan(self, obs, proposal=None) -> Plan:
        return Plan(torch.full((5, 1), math.nan, dtype=torch.float64), 0.0, True, "looked fine")

    def reset(self) -> None:
        self.resets += 1


@pytest.mark.reliability("invariant")
def test_a_non_finite_plan_falls_back_to_the_policy_and_clears_the_planner(drone) -> None:
    planner = NaNPlanner()
    agent = make_agent(drone, AlwaysPlan(), planner=planner)
    obs = drone.reset(seed=0)[0]
    choice = agent.choose(obs)
    assert choice.source == "fallback" and "non-finite action (looked fine)" in choice.reason
    assert planner.resets == 1 and drone.action_space.contains(choice.action)
    np.testing.assert_array_equal(choice.action, agent.propose(obs).actions[0].numpy().astype(np.float32))


def box_with(low: float, high: float, shape: tuple[int, ...] = (1,)) -> gym.spaces.Box:
    """A Box whose bounds are set after construction (gymnasium itself refuses some of these)."""
    space = gym.spaces.Box(0.0, 20.0, shape=shape, dtype=np.float32)
    space.low, space.high = np.full(shape, low, np.float32), np.full(shape, high, np.float32)
    return space


@pytest.mark.reliability(5)
@pytest.mark.parametrize(
    ("space", "message"),
    [
        (gym.spaces.Box(-np.inf, np.inf, (1,), np.float32), "must be finite"),
        (box_with(0.0, np.inf), "must be finite"),
        (box_with(np.nan, 20.0), "must be finite"),
        (box_with(20.0, 0.0), "low > high"),
        (gym.spaces.Box(0.0, 20.0, (2,), np.float32), r"the model acts in \(1,\)"),
        (gym.spaces.Box(0.0, 20.0, (1, 1), np.float32), "must be 1-D"),
        (gym.spaces.Discrete(3), "must be a gymnasium Box"),
    ],
    ids=["unbounded", "inf", "nan", "inverted", "shape", "2-D", "discrete"],
)
def test_bad_action_spaces_are_config_errors_at_construction(drone, exact, space, message) -> None:
    task = drone_task(drone)
    policy = Policy(3, torch.tensor([0.0]), torch.tensor([20.0]), PolicyConfig(hidden_size=8))
    builders = {
        "agent": lambda: HybridAgent(policy, exact, None, NeverPlan(), space),
        "cem": lambda: CEMPlanner(exact, task, space, SamplingConfig(horizon=HORIZON)),
        "qp": lambda: QPPlanner(exact, task, space, QPPlannerConfig(horizon=HORIZON)),
    }
    for build in builders.values():
        with pytest.raises(ConfigError, match=message):
            build()
