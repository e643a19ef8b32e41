"""Transitions and policy labels as numpy arrays: what the replay buffer holds and checkpoints store."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from hybrid.errors import InputError


@dataclass(frozen=True)
class Transitions:
    """``N`` env transitions (the :class:`hybrid.models.fitting.TransitionData` fields, plus truncation)."""

    obs: np.ndarray
    """``(N, S)`` float32"""
    action: np.ndarray
    """``(N, A)`` float32"""
    next_obs: np.ndarray
    """``(N, S)`` float32"""
    reward: np.ndarray
    """``(N,)`` float32"""
    terminated: np.ndarray
    """``(N,)`` bool"""
    truncated: np.ndarray
    """``(N,)`` bool"""

    @staticmethod
    def empty(observation_size: int, action_size: int) -> Transitions:
        """No transitions, with the right shapes."""
        return Transitions(
            np.zeros((0, observation_size), np.float32),
            np.zeros((0, action_size), np.float32),
            np.zeros((0, observation_size), np.float32),
            np.zeros(0, np.float32),
            np.zeros(0, bool),
            np.zeros(0, bool),
        )

    @staticmethod
    def from_steps(steps: list[tuple], observation_size: int, action_size: int) -> Transitions:
        """Consecutive ``(obs, action, next_obs, reward, terminated, truncated)`` steps; the last
        is marked truncated (whoever collected them stopped there)."""
        if not steps:
            return Transitions.empty(observation_size, action_size)
        obs, action, next_obs, reward, terminated, truncated = (np.array(c) for c in zip(*steps, strict=True))
        truncated[-1] = True
        return Transitions(
            obs.astype(np.float32).reshape(-1, observation_size),
            action.astype(np.float32).reshape(-1, action_size),
            next_obs.astype(np.float32).reshape(-1, observation_size),
            reward.astype(np.float32),
            terminated.astype(bool),
            truncated.astype(bool),
        )

    def __len__(self) -> int:
        return len(self.obs)

    def __add__(self, other: Transitions) -> Transitions:
        return Transitions(
            *(np.concatenate([getattr(self, f.name), getattr(other, f.name)]) for f in fields(self))
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """Field name -> array (for ``.npz``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray]) -> Transitions:
        """Inverse of :meth:`arrays`; raises :class:`InputError` for missing fields."""
        missing = [f.name for f in fields(Transitions) if f.name not in arrays]
        if missing:
            raise InputError(f"transition arrays lack {', '.join(missing)}")
        return Transitions(**{f.name: np.asarray(arrays[f.name]) for f in fields(Transitions)})


@dataclass(frozen=True)
class Labels:
    """The planner's actions at visited states: what the policy is distilled from (DAgger)."""

    obs: np.ndarray
    """``(N, S)`` float32"""
    action: np.ndarray
    """``(N, A)`` float32"""

    def __len__(self) -> int:
        return len(self.obs)

    def __add__(self, other: Labels) -> Labels:
        return Labels(np.concatenate([self.obs, other.obs]), np.concatenate([self.action, other.action]))
