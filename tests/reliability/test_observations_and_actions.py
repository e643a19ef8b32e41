"""Rows 1-5 and 11 of RELIABILITY.md: bad observations, bad action spaces, and the act() invariant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hybrid.agent import HybridAgent
from hybrid.core import Plan
from hybrid.errors import (
    HybridError,
    InputError,
    NoValidActionError,
    ObservationError,
    ObservationTypeError,
)
from hybrid.gates import AlwaysPlan, DisagreementGate, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from models.policy import Policy, PolicyConfig
from tests.builders import RaisingPlanner, make_agent


class OutOfBoxPlanner:
    """Returns a float64 plan a hair outside the thrust box (as ProxSuite's 'solved' can)."""

    def plan(self, obs, proposal=None) -> Plan:
        return Plan(torch.full((5, 1), 20.0 + 1e-5, dtype=torch.float64), 0.0, True, "")

    def reset(self) -> None:
        pass


def test_a_raising_planner_falls_back_to_the_policy_and_says_why(drone) -> None:
    agent = make_agent(drone, AlwaysPlan(), planner=RaisingPlanner())
    choice = agent.choose(drone.reset(seed=0)[0])
    assert choice.source == "fallback" and "planner exploded" in choice.reason
    assert drone.action_space.contains(choice.action)


def test_actions_are_clipped_and_cast_into_the_space(drone) -> None:
    choice = make_agent(drone, AlwaysPlan(), planner=OutOfBoxPlanner()).choose(drone.reset(seed=0)[0])
    assert choice.action.dtype == np.float32 and choice.action[0] == np.float32(20.0)
    assert drone.action_space.contains(choice.action)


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
