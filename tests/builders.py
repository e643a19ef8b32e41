"""Small drone planners, agents and gate proposals that several test modules build."""

from __future__ import annotations

import numpy as np
import torch

from hybrid.agent import AgentConfig, HybridAgent
from hybrid.core import Plan, Proposal
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.tasks import drone_task

HORIZON = 15


def cem(model, drone, **overrides) -> CEMPlanner:
    return CEMPlanner(
        model, drone_task(drone), drone.action_space, SamplingConfig(horizon=HORIZON, **overrides)
    )


def qp(model, drone, **overrides) -> QPPlanner:
    return QPPlanner(
        model, drone_task(drone), drone.action_space, QPPlannerConfig(horizon=HORIZON, **overrides)
    )


STATES = [
    np.array(s, dtype=np.float32)
    for s in ([1.0, 0.0, 2.0], [3.0, 1.0, 1.0], [0.5, -0.5, 4.0], [2.0, 0.0, 2.0])
]


SMALL_CEM = SamplingConfig(horizon=5, population=16, elites=4, iterations=1)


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


def proposal(disagreement: list[float], spread: list[float] | None = None) -> Proposal:
    H = len(disagreement)
    return Proposal(
        torch.zeros(H, 1),
        torch.zeros(H + 1, 3),
        torch.tensor(disagreement),
        None if spread is None else torch.tensor(spread),
    )
