"""``models``: torch modules only (no gymnasium): the dynamics ensemble and its fitting, the policy,
normalisers, and the project's error types."""

from __future__ import annotations

from models.device import resolve_device
from models.dynamics import EnsembleConfig, EnsembleDynamics, Prediction
from models.errors import ConfigError, HybridError, InputError
from models.fitting import FitConfig, FitSchedule, TransitionData, fit_ensemble
from models.layers import EnsembleLinear
from models.normalizer import Normalizer
from models.policy import Policy, PolicyConfig

__all__ = [
    "ConfigError",
    "EnsembleConfig",
    "EnsembleDynamics",
    "EnsembleLinear",
    "FitConfig",
    "FitSchedule",
    "HybridError",
    "InputError",
    "Normalizer",
    "Policy",
    "PolicyConfig",
    "Prediction",
    "TransitionData",
    "fit_ensemble",
    "resolve_device",
]
