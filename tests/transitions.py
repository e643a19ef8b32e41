"""Random-action transitions of a gymnasium env, for fitting models in tests."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

import hybrid  # noqa: F401  (registers hybrid/DroneAltitude-v0)


@dataclass(frozen=True)
class RandomTransitions:
    """``N`` transitions as numpy arrays (the :class:`hybrid.models.fitting.TransitionData` fields)."""

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray


def random_transitions(env_id: str, steps: int, seed: int = 0, **env_kwargs: object) -> RandomTransitions:
    """``steps`` transitions of uniformly random actions, resetting at episode ends."""
    env = gym.make(env_id, **env_kwargs)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, reward, terminated))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    obs, action, next_obs, reward, terminated = (np.array(column) for column in zip(*rows, strict=True))
    return RandomTransitions(
        obs.astype(np.float32),
        action.astype(np.float32),
        next_obs.astype(np.float32),
        reward.astype(np.float32),
        terminated.astype(bool),
    )
