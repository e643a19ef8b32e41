"""``hybrid``: System 1 / System 2 control.

A fast learned policy acts; when a gate judges it unsure, the agent thinks with model-predictive
control. This release holds the primer's condensed linear MPC on ProxSuite
(:class:`~hybrid.mpc.LinearMPC`), the two planners that run on a learned dynamics ensemble
(:class:`~hybrid.planners.CEMPlanner`, :class:`~hybrid.planners.QPPlanner`), the shared
vocabulary of :mod:`hybrid.core`, and the primer's drone as a gymnasium env
(``hybrid/DroneAltitude-v0``, registered on import).
"""

from __future__ import annotations

from hybrid.core import Actor, DynamicsModel, Gate, GateDecision, Plan, Planner, Prediction, Proposal
from hybrid.envs import DRONE_ENV_ID, DroneAltitudeEnv, DroneConfig
from hybrid.errors import ConfigError, HybridError, InputError
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import LinearModel, LinearMPC, MPCSolution, QPSettings, SolveStatus
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.tasks import Task, task_for

__all__ = [
    "DRONE_ENV_ID",
    "Actor",
    "CEMPlanner",
    "ConfigError",
    "DroneAltitudeEnv",
    "DroneConfig",
    "DynamicsModel",
    "Gate",
    "GateDecision",
    "HybridError",
    "InputError",
    "LinearDynamics",
    "LinearMPC",
    "LinearModel",
    "MPCSolution",
    "Plan",
    "Planner",
    "Prediction",
    "Proposal",
    "QPPlanner",
    "QPPlannerConfig",
    "QPSettings",
    "SamplingConfig",
    "SolveStatus",
    "Task",
    "task_for",
]
