"""``models``: torch modules only (no gymnasium): the dynamics ensemble, its fitting, normalisers."""

from __future__ import annotations

from models.device import resolve_device
from models.dynamics import EnsembleConfig, EnsembleDynamics, EnsembleLinear, Prediction
from models.errors import ConfigError, HybridError, InputError
from models.fitting import FitConfig, TransitionData, fit_ensemble
from models.normalizer import Normalizer

__all__ = [
    "ConfigError",
    "EnsembleConfig",
    "EnsembleDynamics",
    "EnsembleLinear",
    "FitConfig",
    "HybridError",
    "InputError",
    "Normalizer",
    "Prediction",
    "TransitionData",
    "fit_ensemble",
    "resolve_device",
]
