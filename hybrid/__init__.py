"""``hybrid``: System 1 / System 2 control.

A fast learned policy acts; when a gate judges it unsure, the agent thinks with model-predictive
control. This release holds the primer's condensed linear MPC on ProxSuite
(:class:`~hybrid.mpc.LinearMPC`) and the primer's drone as a gymnasium env
(``hybrid/DroneAltitude-v0``, registered on import).
"""

from __future__ import annotations

from hybrid.envs import DRONE_ENV_ID, DroneAltitudeEnv, DroneConfig
from hybrid.errors import ConfigError, HybridError, InputError
from hybrid.mpc import LinearModel, LinearMPC, MPCSolution, QPSettings, SolveStatus

__all__ = [
    "DRONE_ENV_ID",
    "ConfigError",
    "DroneAltitudeEnv",
    "DroneConfig",
    "HybridError",
    "InputError",
    "LinearMPC",
    "LinearModel",
    "MPCSolution",
    "QPSettings",
    "SolveStatus",
]
