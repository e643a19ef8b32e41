"""Gymnasium environments of ``hybrid``, registered on import.

``hybrid/DroneAltitude-v0``: the primer's drone altitude hold (:mod:`hybrid.envs.drone`),
200 steps of 0.05 s per episode. The changed worlds of :mod:`hybrid.envs.perturb`
(``hybrid/DroneAltitudePayload-v0``, ``hybrid/PendulumHeavy-v1``,
``hybrid/InvertedPendulumHeavyPole-v5``) are registered with it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from hybrid.envs.drone import DroneAltitudeEnv, DroneConfig
from hybrid.errors import ConfigError

DRONE_ENV_ID = "hybrid/DroneAltitude-v0"

if DRONE_ENV_ID not in gym.registry:
    gym.register(id=DRONE_ENV_ID, entry_point="hybrid.envs.drone:DroneAltitudeEnv", max_episode_steps=200)

from hybrid.envs import perturb  # noqa: E402  (registers the changed worlds; needs the drone)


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


__all__ = ["DRONE_ENV_ID", "DroneAltitudeEnv", "DroneConfig", "make_env", "perturb"]
