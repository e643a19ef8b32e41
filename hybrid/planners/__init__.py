"""System 2: planners on a dynamics model (CEM / MPPI / random shooting, and a sequential QP)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from hybrid.core import DynamicsModel, Planner, Task, ValueFunction, check_registration
from hybrid.errors import ConfigError

if TYPE_CHECKING:
    from hybrid.planners.cem import CEMPlanner, SamplingConfig
    from hybrid.planners.qp import QPPlanner, QPPlannerConfig
    from hybrid.planners.rollout import Scores, TrajectoryScorer

PlannerBuilder = Callable[
    [DynamicsModel, Task, gym.Space, "SamplingConfig", "QPPlannerConfig", ValueFunction | None], Planner
]
"""``(model, task, action_space, sampling, qp, value) -> Planner``: what a registry entry builds
from (a planner reads the settings it needs; the record stores both)."""


@dataclass(frozen=True)
class PlannerEntry:
    """A registered planner."""

    build: PlannerBuilder
    kind: str
    """``module.QualifiedName`` of the class its planners are (how :meth:`HybridAgent.save`
    names a planner object; a name, so that the registry imports no planner)."""
    settings: Callable[[Any], tuple[SamplingConfig, QPPlannerConfig]]
    """A planner's ``(sampling, qp)`` settings to record (rebuilt with ``build``)."""

    def built(self, planner: object) -> bool:
        """Whether ``planner`` is one of this entry's (its class exactly)."""
        return class_name(type(planner)) == self.kind


def class_name(kind: type) -> str:
    """``module.QualifiedName`` of ``kind``."""
    return f"{kind.__module__}.{kind.__qualname__}"


def _default_settings(
    sampling: SamplingConfig | None = None, qp: QPPlannerConfig | None = None
) -> tuple[SamplingConfig, QPPlannerConfig]:
    from hybrid.planners.cem import SamplingConfig
    from hybrid.planners.qp import QPPlannerConfig

    return sampling or SamplingConfig(), qp or QPPlannerConfig()


def _module(name: str) -> Any:
    """``hybrid.planners.<name>``, imported on first use (the QP planner's imports ProxSuite)."""
    return importlib.import_module(f"hybrid.planners.{name}")


PLANNERS: dict[str, PlannerEntry] = {
    "cem": PlannerEntry(
        lambda model, task, space, sampling, qp, value: _module("cem").CEMPlanner(
            model, task, space, sampling, value
        ),
        "hybrid.planners.cem.CEMPlanner",
        lambda planner: _default_settings(sampling=planner.config),
    ),
    "qp": PlannerEntry(
        lambda model, task, space, sampling, qp, value: _module("qp").QPPlanner(
            model, task, space, qp, value
        ),
        "hybrid.planners.qp.QPPlanner",
        lambda planner: _default_settings(qp=planner.config),
    ),
}
"""The planner registry: name -> entry, read by :func:`make_planner`, ``hybrid-train
--planner``, the record and the sweep. Add to it with :func:`register_planner`."""


def register_planner(
    name: str,
    build: PlannerBuilder,
    kind: type,
    settings: Callable[[Any], tuple[SamplingConfig, QPPlannerConfig]] | None = None,
    *,
    replace: bool = False,
) -> None:
    """Make ``name`` a planner of every part of hybrid: ``build`` makes one (a callable of
    ``(model, task, action_space, sampling, qp, value)``), ``kind`` is its class, ``settings``
    gives a planner's settings to record (a callable; default: the defaults, for a planner that
    keeps its own). A name already taken is refused unless ``replace`` (as in every registry of
    hybrid: planners, signals, tasks)."""
    check_registration("planner", name, PLANNERS, replace)
    if not callable(build):
        raise ConfigError(f"register_planner({name!r}): build must be callable, got {type(build).__name__}")
    if not isinstance(kind, type):
        raise ConfigError(f"register_planner({name!r}): kind must be the planner's class, got {kind!r}")
    if settings is not None and not callable(settings):
        raise ConfigError(
            f"register_planner({name!r}): settings must be a callable of the planner, got "
            f"{type(settings).__name__}"
        )
    defaults = settings or (lambda planner: _default_settings())
    PLANNERS[name] = PlannerEntry(build, class_name(kind), defaults)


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
    sampling, qp = _default_settings(sampling, qp)
    return PLANNERS[name].build(model, task, action_space, sampling, qp, value)


_LAZY = {
    "CEMPlanner": "hybrid.planners.cem",
    "PLAIN_CEM": "hybrid.planners.cem",
    "SamplingConfig": "hybrid.planners.cem",
    "QPPlanner": "hybrid.planners.qp",
    "QPPlannerConfig": "hybrid.planners.qp",
    "Scores": "hybrid.planners.rollout",
    "TrajectoryScorer": "hybrid.planners.rollout",
}
"""The planners and their settings, imported when first used: the QP planner imports ProxSuite,
which a CEM user never needs."""


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_LAZY[name]), name)


__all__ = [
    "PLAIN_CEM",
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
