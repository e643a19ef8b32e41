"""Gymnasium environments of ``hybrid``, registered on import.

``hybrid/DroneAltitude-v0``: the primer's drone altitude hold (:mod:`hybrid.envs.drone`),
200 steps of 0.05 s per episode. The changed worlds of :mod:`hybrid.envs.perturb`
(``hybrid/DroneAltitudePayload-v0``, ``hybrid/PendulumHeavy-v1``,
``hybrid/InvertedPendulumHeavyPole-v5``) are registered with it.
"""

from __future__ import annotations

import gymnasium as gym

from hybrid.envs.drone import DroneAltitudeEnv, DroneConfig

DRONE_ENV_ID = "hybrid/DroneAltitude-v0"

if DRONE_ENV_ID not in gym.registry:
    gym.register(id=DRONE_ENV_ID, entry_point="hybrid.envs.drone:DroneAltitudeEnv", max_episode_steps=200)

from hybrid.envs import perturb  # noqa: E402  (registers the changed worlds; needs the drone)

__all__ = ["DRONE_ENV_ID", "DroneAltitudeEnv", "DroneConfig", "perturb"]
