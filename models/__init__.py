"""``models``: torch modules only (no gymnasium): the dynamics ensemble and its fitting, the policy,
the critic of the current policy, the value ensemble and normalisers (and the error types of
:mod:`hybrid.errors` they raise)."""

from __future__ import annotations

from hybrid.errors import ConfigError, HybridError, InputError
from hybrid.models.critic import (
    ActorCriticFitConfig,
    CriticConfig,
    PolicyValue,
    QEnsemble,
    actor_critic_updates,
    critic_update,
)
from hybrid.models.device import resolve_device, set_threads
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics, Prediction, fit_ensemble
from hybrid.models.fitting import FitConfig, FitSchedule, TransitionData
from hybrid.models.layers import EnsembleLinear, Normalizer
from hybrid.models.policy import ActionObjective, Policy, PolicyConfig, PolicyFitConfig
from hybrid.models.value import ValueConfig, ValueEnsemble, ValueFitConfig

__all__ = [
    "ActionObjective",
    "ActorCriticFitConfig",
    "ConfigError",
    "CriticConfig",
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
    "PolicyFitConfig",
    "PolicyValue",
    "Prediction",
    "QEnsemble",
    "TransitionData",
    "ValueConfig",
    "ValueEnsemble",
    "ValueFitConfig",
    "actor_critic_updates",
    "critic_update",
    "fit_ensemble",
    "resolve_device",
    "set_threads",
]
