"""Gymnasium environments of ``hybrid``, registered on import.

``hybrid/DroneAltitude-v0``: the primer's drone altitude hold (:mod:`hybrid.envs.drone`),
200 steps of 0.05 s per episode. The changed worlds of :mod:`hybrid.envs.perturb`
(``hybrid/DroneAltitudePayload-v0``, ``hybrid/DroneAltitudeWind-v0``, ``hybrid/PendulumHeavy-v1``,
``hybrid/InvertedPendulumHeavyPole-v5``, ``hybrid/InvertedPendulumPushedPole-v5``,
``hybrid/InvertedPendulumHardPush-v5``) are registered with it.
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from hybrid.errors import ConfigError

if TYPE_CHECKING:
    from hybrid.envs import perturb
    from hybrid.envs.drone import DroneAltitudeEnv, DroneConfig

DRONE_ENV_ID = "hybrid/DroneAltitude-v0"


@dataclass(frozen=True)
class Registration:
    """One env id of hybrid: what ``gym.register`` gets (a string entry point, so that the env
    code is imported only by ``gym.make`` and ``EnvSpec.to_json`` works)."""

    env_id: str
    entry_point: str
    max_episode_steps: int
    kwargs: dict[str, Any] = field(default_factory=dict)
    nominal: str | None = None
    """For a changed world (:data:`hybrid.envs.perturb.VARIANTS`): the world it starts as."""


REGISTRATIONS = (
    Registration(DRONE_ENV_ID, "hybrid.envs.drone:DroneAltitudeEnv", 200),
    Registration(
        "hybrid/DroneAltitudePayload-v0",
        "hybrid.envs.perturb:drone_payload",
        200,
        {"at_step": 100},
        DRONE_ENV_ID,
    ),
    Registration(
        "hybrid/DroneAltitudeWind-v0", "hybrid.envs.perturb:drone_wind", 200, {"at_step": 100}, DRONE_ENV_ID
    ),
    Registration(
        "hybrid/PendulumHeavy-v1", "hybrid.envs.perturb:heavy_pendulum", 200, {"at_step": 20}, "Pendulum-v1"
    ),
    Registration(
        "hybrid/InvertedPendulumHeavyPole-v5",
        "hybrid.envs.perturb:heavy_pole",
        1000,
        {"at_step": 20},
        "InvertedPendulum-v5",
    ),
    Registration(
        "hybrid/InvertedPendulumPushedPole-v5",
        "hybrid.envs.perturb:pushed_pole",
        1000,
        {"at_step": 20},
        "InvertedPendulum-v5",
    ),
    Registration(
        "hybrid/InvertedPendulumHardPush-v5",
        "hybrid.envs.perturb:hard_pushed_pole",
        1000,
        {"at_step": 20},
        "InvertedPendulum-v5",
    ),
)
"""hybrid's env ids, registered when ``hybrid`` is imported (importing neither the envs' code nor
MuJoCo)."""

for _registration in REGISTRATIONS:
    if _registration.env_id not in gym.registry:
        gym.register(
            id=_registration.env_id,
            entry_point=_registration.entry_point,
            max_episode_steps=_registration.max_episode_steps,
            kwargs=dict(_registration.kwargs),
        )

_LAZY = {"DroneAltitudeEnv": "hybrid.envs.drone", "DroneConfig": "hybrid.envs.drone"}


def __getattr__(name: str) -> Any:
    """The env classes and :mod:`hybrid.envs.perturb`, imported when first used."""
    if name == "perturb":
        return importlib.import_module("hybrid.envs.perturb")
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def importable_from_working_directory() -> None:
    """Put the working directory first on ``sys.path``, as ``python -m`` does, so that
    ``--env your_module:YourEnv-v0`` finds ``your_module.py`` in the folder a command runs in
    (a console script's own path holds only its bin folder). The CLIs call it at start."""
    here = os.getcwd()
    if here not in sys.path and "" not in sys.path:
        sys.path.insert(0, here)


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)``, with a one-line :class:`ConfigError` that says what to
    do for an unknown id, a missing dependency (MuJoCo: ``pip install -e ".[mujoco]"``) or a
    module that cannot be imported (``module:EnvId``)."""
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.DependencyNotInstalled as error:
        raise ConfigError(
            f"{env_id} needs a package that is not installed ({error}); for the MuJoCo envs: "
            'pip install -e ".[mujoco]"'
        ) from error
    except gym.error.Error as error:  # unregistered ids, namespaces, versions
        raise ConfigError(
            f"{env_id!r} is not a registered gymnasium env ({error}); a custom env: --env "
            "your_module:YourEnv-v0 (imports your_module, which registers it)"
        ) from error
    except ImportError as error:
        raise ConfigError(f"cannot import the module of {env_id!r}: {error}") from error
    except (TypeError, ValueError) as error:
        if not kwargs:
            raise
        raise ConfigError(f"{env_id} rejected the env kwargs {kwargs} ({error})") from error


__all__ = [
    "DRONE_ENV_ID",
    "REGISTRATIONS",
    "DroneAltitudeEnv",
    "DroneConfig",
    "Registration",
    "importable_from_working_directory",
    "make_env",
    "perturb",
]
