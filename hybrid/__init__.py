"""``hybrid``: System 1 / System 2 control.

A fast learned policy acts; when a gate judges it unsure, the agent thinks with model-predictive
control. This release holds :class:`~hybrid.agent.HybridAgent` and its gates, the primer's
condensed linear MPC on ProxSuite
(:class:`~hybrid.mpc.LinearMPC`), the two planners that run on a learned dynamics ensemble
(:class:`~hybrid.planners.CEMPlanner`, :class:`~hybrid.planners.QPPlanner`), optionally with a
learned terminal value (:class:`~hybrid.core.ValueFunction`, ``hybrid.models.ValueEnsemble``), the shared
vocabulary of :mod:`hybrid.core`, and the primer's drone as a gymnasium env
(``hybrid/DroneAltitude-v0``, registered on import).
"""

from __future__ import annotations

from hybrid.agent import AgentConfig, Choice, HybridAgent
from hybrid.core import (
    Actor,
    DynamicsModel,
    Gate,
    GateDecision,
    Plan,
    Planner,
    Prediction,
    Proposal,
    ValueFunction,
)
from hybrid.envs import DRONE_ENV_ID, DroneAltitudeEnv, DroneConfig
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import (
    CheckpointCorruptError,
    CheckpointError,
    CheckpointIncompatibleError,
    CheckpointWriteError,
    ConcurrentUseError,
    ConfigError,
    EnvFailureError,
    HybridError,
    InputError,
    NoValidActionError,
    ObservationError,
    ObservationTypeError,
    OutputError,
    RunFolderError,
)
from hybrid.gates import (
    AlwaysPlan,
    DisagreementGate,
    NeverPlan,
    PolicyDisagreementGate,
    RandomGate,
    SurpriseGate,
    ValueDisagreementGate,
    calibrate,
    make_gate,
    register_signal,
)
from hybrid.imagination import imagine, imagine_batch
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.device import set_threads
from hybrid.mpc import LinearModel, LinearMPC, MPCSolution, QPSettings, SolveStatus
from hybrid.planners import (
    CEMPlanner,
    QPPlanner,
    QPPlannerConfig,
    SamplingConfig,
    make_planner,
    register_planner,
)
from hybrid.record import RunRecord, read_record
from hybrid.tasks import Task, register_task, task_for

__version__ = "0.3.0"
"""The one source of hybrid's version (``pyproject.toml`` reads it; records store it)."""

__all__ = [
    "DRONE_ENV_ID",
    "Actor",
    "AgentConfig",
    "AlwaysPlan",
    "CEMPlanner",
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointIncompatibleError",
    "CheckpointWriteError",
    "Choice",
    "ConcurrentUseError",
    "ConfigError",
    "DisagreementGate",
    "DroneAltitudeEnv",
    "DroneConfig",
    "DynamicsModel",
    "EnvFailureError",
    "EvalReport",
    "Gate",
    "GateDecision",
    "HybridAgent",
    "HybridError",
    "InputError",
    "LinearDynamics",
    "LinearMPC",
    "LinearModel",
    "MPCSolution",
    "NeverPlan",
    "NoValidActionError",
    "ObservationError",
    "ObservationTypeError",
    "OutputError",
    "Plan",
    "Planner",
    "PolicyDisagreementGate",
    "Prediction",
    "Proposal",
    "QPPlanner",
    "QPPlannerConfig",
    "QPSettings",
    "RandomGate",
    "RunFolderError",
    "RunRecord",
    "SamplingConfig",
    "SolveStatus",
    "SurpriseGate",
    "Task",
    "ValueDisagreementGate",
    "ValueFunction",
    "__version__",
    "calibrate",
    "evaluate",
    "imagine",
    "imagine_batch",
    "make_gate",
    "make_planner",
    "read_record",
    "register_planner",
    "register_signal",
    "register_task",
    "set_threads",
    "task_for",
]
