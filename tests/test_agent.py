"""HybridAgent: the reliability invariant, the fallback chain and the gate's control of planning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid.agent import HybridAgent
from hybrid.core import GateDecision, Proposal
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.envs.perturb import MassScale
from hybrid.errors import (
    ConfigError,
)
from hybrid.gates import AlwaysPlan, DisagreementGate, NeverPlan, PolicyDisagreementGate, SurpriseGate
from tests.builders import RaisingPlanner, make_agent


def test_never_plan_never_calls_the_planner(drone) -> None:
    agent = make_agent(drone, NeverPlan(), planner=RaisingPlanner())
    obs, _ = drone.reset(seed=0)
    for _ in range(20):
        choice = agent.choose(obs)
        assert choice.source == "policy" and choice.plan is None and choice.planner_ms == 0.0
        obs, *_ = drone.step(choice.action)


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
    assert agent.planner.memory.shifted(0) is not None
    agent.choose(obs)
    assert agent.planner.memory.shifted(0) is None  # the policy acted: the plan is stale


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


def test_surprise_is_the_models_miss_on_the_last_real_transition() -> None:
    """On the exact model the surprise stays at float32 rounding; a payload picked up at step 5
    makes the next transitions miss by orders of magnitude; reset forgets the last step."""
    world = MassScale(DroneAltitudeEnv(), 1.5, at_step=5)
    agent = make_agent(world, NeverPlan(), policy=HoverActor())
    obs, _ = world.reset(seed=0, options={"height": 3.0, "reference": 3.0})
    surprises = []
    for _ in range(10):
        choice = agent.choose(obs)
        surprises.append(choice.proposal.surprise)
        obs, *_ = world.step(choice.action)
    assert surprises[0] is None
    nominal, changed = [float(s) for s in surprises[1:6]], [float(s) for s in surprises[6:]]
    assert max(nominal) < 1.0 and min(changed) > 1e3
    assert SurpriseGate(1.0).decide(agent.propose(obs)).use_planner is False  # no last step in propose
    agent.reset()
    assert agent.choose(obs).proposal.surprise is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_an_unavailable_device_is_a_one_line_config_error(trained) -> None:
    with pytest.raises(ConfigError, match=r"'cuda' is not available: this machine has 0 CUDA") as raised:
        HybridAgent.from_checkpoint(trained.run, device="cuda")
    assert "\n" not in str(raised.value)
    with pytest.raises(ConfigError, match="device must be"):
        HybridAgent.from_checkpoint(trained.run, device="gpu7")
