"""System 2: planners on a dynamics model (CEM / MPPI / random shooting, and a sequential QP)."""

from __future__ import annotations

import gymnasium as gym

from hybrid.core import DynamicsModel, Planner, Task, ValueFunction
from hybrid.errors import ConfigError
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.planners.qp import QPPlanner, QPPlannerConfig
from hybrid.planners.rollout import Scores, TrajectoryScorer

PLANNER_NAMES = ("cem", "qp")
"""The names :func:`make_planner` (and checkpoints, and the CLIs) know."""


def make_planner(
    name: str,
    model: DynamicsModel,
    task: Task,
    action_space: gym.Space,
    sampling: SamplingConfig | None = None,
    qp: QPPlannerConfig | None = None,
    value: ValueFunction | None = None,
) -> Planner:
    """``"cem"`` -> :class:`CEMPlanner` with ``sampling``; ``"qp"`` -> :class:`QPPlanner` with ``qp``;
    either with the terminal ``value`` when given."""
    if name == "cem":
        return CEMPlanner(model, task, action_space, sampling, value)
    if name == "qp":
        return QPPlanner(model, task, action_space, qp, value)
    raise ConfigError(f"unknown planner {name!r}; choose one of {', '.join(PLANNER_NAMES)}")


__all__ = [
    "PLANNER_NAMES",
    "CEMPlanner",
    "QPPlanner",
    "QPPlannerConfig",
    "SamplingConfig",
    "Scores",
    "TrajectoryScorer",
    "make_planner",
]
