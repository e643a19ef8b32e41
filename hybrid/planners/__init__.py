"""System 2: planners on a dynamics model (CEM / MPPI / random shooting, and a sequential QP)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from hybrid.core import DynamicsModel, Planner, Task, ValueFunction
from hybrid.errors import ConfigError
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.planners.qp import QPPlanner, QPPlannerConfig
from hybrid.planners.rollout import Scores, TrajectoryScorer

PlannerBuilder = Callable[
    [DynamicsModel, Task, gym.Space, SamplingConfig, QPPlannerConfig, ValueFunction | None], Planner
]
"""``(model, task, action_space, sampling, qp, value) -> Planner``: what a registry entry builds
from (a planner reads the settings it needs; the record stores both)."""


@dataclass(frozen=True)
class PlannerEntry:
    """A registered planner."""

    build: PlannerBuilder
    kind: type
    """The class its planners are (how :meth:`HybridAgent.save` names a planner object)."""
    settings: Callable[[Any], tuple[SamplingConfig, QPPlannerConfig]]
    """A planner's ``(sampling, qp)`` settings to record (rebuilt with ``build``)."""


PLANNERS: dict[str, PlannerEntry] = {
    "cem": PlannerEntry(
        lambda model, task, space, sampling, qp, value: CEMPlanner(model, task, space, sampling, value),
        CEMPlanner,
        lambda planner: (planner.config, QPPlannerConfig()),
    ),
    "qp": PlannerEntry(
        lambda model, task, space, sampling, qp, value: QPPlanner(model, task, space, qp, value),
        QPPlanner,
        lambda planner: (SamplingConfig(), planner.config),
    ),
}
"""The planner registry: name -> entry, read by :func:`make_planner`, ``hybrid-train
--planner``, the record and the sweep. Add to it with :func:`register_planner`."""


def register_planner(
    name: str,
    build: PlannerBuilder,
    kind: type,
    settings: Callable[[Any], tuple[SamplingConfig, QPPlannerConfig]] | None = None,
) -> None:
    """Make ``name`` a planner of every part of hybrid: ``build`` makes one, ``kind`` is its
    class, ``settings`` gives a planner's settings to record (default: the defaults, for a
    planner that keeps its own). A name already taken is refused."""
    if not name or not name.replace("_", "").isalnum() or name in PLANNERS:
        raise ConfigError(f"planner name {name!r} must be a new identifier (taken: {', '.join(PLANNERS)})")
    defaults = settings or (lambda planner: (SamplingConfig(), QPPlannerConfig()))
    PLANNERS[name] = PlannerEntry(build, kind, defaults)


def planner_names() -> tuple[str, ...]:
    """The registered planners' names."""
    return tuple(PLANNERS)


def make_planner(
    name: str,
    model: DynamicsModel,
    task: Task,
    action_space: gym.Space,
    sampling: SamplingConfig | None = None,
    qp: QPPlannerConfig | None = None,
    value: ValueFunction | None = None,
) -> Planner:
    """The planner registered as ``name`` (``"cem"``: :class:`CEMPlanner` with ``sampling``;
    ``"qp"``: :class:`QPPlanner` with ``qp``), with the terminal ``value`` when given."""
    if name not in PLANNERS:
        raise ConfigError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    sampling = sampling if sampling is not None else SamplingConfig()
    qp = qp if qp is not None else QPPlannerConfig()
    return PLANNERS[name].build(model, task, action_space, sampling, qp, value)


__all__ = [
    "PLANNERS",
    "CEMPlanner",
    "PlannerEntry",
    "QPPlanner",
    "QPPlannerConfig",
    "SamplingConfig",
    "Scores",
    "TrajectoryScorer",
    "make_planner",
    "planner_names",
    "register_planner",
]
