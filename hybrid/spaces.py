"""Checks at the env boundary: the action box planners sample and clip in."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from hybrid.errors import ConfigError


def box_bounds(action_space: gym.Space) -> tuple[np.ndarray, np.ndarray]:
    """``(low (A,), high (A,))`` float64 of a 1-D Box with finite bounds, ``low <= high``.

    Raises :class:`~hybrid.errors.ConfigError` for any other space: planners need a bounded box
    to sample in and to hand to the QP's box constraints.
    """
    if not isinstance(action_space, gym.spaces.Box):
        raise ConfigError(f"the action space must be a gymnasium Box, got {type(action_space).__name__}")
    if len(action_space.shape) != 1:
        raise ConfigError(f"the action space must be 1-D, got shape {action_space.shape}")
    low = np.asarray(action_space.low, dtype=np.float64)
    high = np.asarray(action_space.high, dtype=np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ConfigError(
            f"the action bounds must be finite (low={low}, high={high}); wrap the env in "
            "gymnasium.wrappers.ClipAction or RescaleAction with finite bounds"
        )
    if (low > high).any():
        raise ConfigError(f"the action bounds have low > high: low={low}, high={high}")
    return low, high
