"""Rows 53 and 54: a user's planner or gate that misbehaves makes the agent fall back with the
reason, exactly as hybrid's own planners do; registration refuses what it can tell is wrong; bad
resets and batches are a clear ``InputError``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.core import GateDecision, Plan
from hybrid.errors import ConfigError, InputError, ObservationError, ObservationTypeError
from hybrid.gates import AlwaysPlan, register_signal
from hybrid.planners import register_planner
from hybrid.tasks import register_task

pytestmark = pytest.mark.timeout(60)


class ScriptedPlanner:
    """Returns what ``result(obs)`` gives, for ``plan`` and ``plan_batch`` alike."""

    def __init__(self, result) -> None:
        self.result = result

    def plan(self, obs, proposal=None):
        return self.result(obs)

    def plan_batch(self, obs, proposals=None, rows=None):
        return self.result(obs)

    def reset(self, rows=None) -> None:
        pass


def plan_of(actions) -> Plan:
    return Plan(actions, 0.0, True, "")


def agent_with(trained, planner=None, gate=None) -> HybridAgent:
    parts = trained.agent
    return HybridAgent(parts.policy, parts.model, planner, gate or AlwaysPlan(), parts.action_space)


A = 1  # the drone's action size
MALFORMED = {
    "wrong_shape": (lambda obs: plan_of(torch.zeros(15, A + 2)), "has shape (15, 3)"),
    "empty": (lambda obs: plan_of(torch.zeros(0, A)), "has shape (0, 1)"),
    "numpy": (lambda obs: plan_of(np.zeros((15, A))), "is a ndarray, not a torch tensor"),
    "not_a_plan": (lambda obs: {"actions": torch.zeros(15, A)}, "returned a dict, not a Plan"),
    "integers": (lambda obs: plan_of(torch.zeros(15, A, dtype=torch.int64)), "not real numbers"),
    "none": (lambda obs: None, "returned a NoneType"),
}


@pytest.mark.reliability(53)
@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_a_users_planner_returning_nonsense_falls_back_with_the_reason(trained, case) -> None:
    result, reason = MALFORMED[case]
    agent = agent_with(trained, ScriptedPlanner(result))
    choice = agent.choose(np.array([1.0, 0.0, 5.0]))
    assert choice.source == "fallback" and reason in choice.reason, choice.reason
    assert agent.action_space.contains(choice.action)
    agent.reset()
    batch = agent.choose_batch(np.array([[1.0, 0.0, 5.0], [2.0, 0.0, 4.0]]))
    assert all(c.source == "fallback" for c in batch)


@pytest.mark.reliability(53)
@pytest.mark.parametrize("count", [0, 1, 3])
def test_a_batch_of_the_wrong_count_falls_back_every_row(trained, count) -> None:
    agent = agent_with(trained, ScriptedPlanner(lambda obs: [plan_of(torch.zeros(15, A))] * count))
    choices = agent.choose_batch(np.array([[1.0, 0.0, 5.0], [2.0, 0.0, 4.0]]))
    assert [c.source for c in choices] == ["fallback", "fallback"]
    assert all(f"returned {count} plans for 2 rows" in c.reason for c in choices)
    assert all(agent.action_space.contains(c.action) for c in choices)


class RaisingGate:
    def decide(self, proposal):
        raise KeyError("a bug in the user's gate")


class WordGate:
    def decide(self, proposal):
        return "plan"


class HalfGate:
    def decide(self, proposal):
        return GateDecision("yes", 1.0)  # type: ignore[arg-type]


@pytest.mark.reliability(53)
@pytest.mark.parametrize(
    ("gate", "reason"),
    [
        (RaisingGate(), "the gate raised KeyError"),
        (WordGate(), "the gate returned a str"),
        (HalfGate(), "the gate returned a GateDecision, not a GateDecision(bool, float)"),
    ],
    ids=["raises", "str", "bad_fields"],
)
def test_a_users_gate_that_raises_or_returns_nonsense_keeps_the_policy_and_says_why(
    trained, gate, reason
) -> None:
    agent = agent_with(trained, trained.agent.planner, gate)
    choice = agent.choose(np.array([1.0, 0.0, 5.0]))
    assert choice.source == "fallback" and reason in choice.reason
    assert agent.action_space.contains(choice.action)
    assert np.array_equal(
        choice.action, agent_with(trained).propose(np.array([1.0, 0.0, 5.0])).actions[0].numpy()
    )


class NoThreshold:
    def __init__(self) -> None:
        pass

    def decide(self, proposal):
        return GateDecision(False, 0.0)


@pytest.mark.reliability(53)
def test_registration_refuses_what_it_can_tell_is_wrong_and_every_registry_treats_a_taken_name_alike() -> (
    None
):
    with pytest.raises(ConfigError, match="build must be callable"):
        register_planner("x", 5, 5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="kind must be the planner's class"):
        register_planner("x", ScriptedPlanner, 5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="settings must be a callable"):
        register_planner("x", ScriptedPlanner, ScriptedPlanner, settings=7)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="pass the gate's class, not a RaisingGate"):
        register_signal("instance_gate", RaisingGate())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"NoThreshold\(threshold\) must work"):
        register_signal("no_threshold", NoThreshold)
    for register in (
        lambda: register_planner("cem", ScriptedPlanner, ScriptedPlanner),
        lambda: register_signal("disagreement", NoThreshold),
        lambda: register_task("Pendulum-v1", None, None),
    ):
        with pytest.raises(ConfigError, match="is taken: choose another, or pass replace=True"):
            register()


@pytest.mark.reliability(54)
def test_bad_reset_masks_and_batches_are_clear_input_errors(trained) -> None:
    agent = agent_with(trained, trained.agent.planner)
    agent.choose_batch(np.tile([0.0, 0.0, 5.0], (3, 1)))
    for mask, match in (
        (np.array([True, False]), "has 2 entries, but this agent acts for 3 envs"),
        (np.array([1, 0, 1]), "boolean"),
        (np.ma.masked_array([True, False, True], mask=[0, 1, 0]), "masked"),
        ([[True, False, True]], "boolean"),
    ):
        with pytest.raises(InputError, match=match):
            agent.reset(mask)
    agent.reset(np.array([True, False, True]))  # the right length is accepted
    with pytest.raises(ObservationError, match=r"the batch is empty \(shape \(0, 3\)\)"):
        agent.act(np.zeros((0, 3)))
    with pytest.raises(ObservationTypeError, match="'meta' device"):
        agent.act(torch.zeros(3, device="meta"))
    with pytest.raises(ObservationTypeError, match="masked array"):
        agent.act(np.ma.masked_array([1.0, 0.0, 5.0], mask=[0, 1, 0]))
