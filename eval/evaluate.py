"""Evaluating an agent on fixed start states: returns, planner share, time per step."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid.agent import HybridAgent
from hybrid.core import Actor


@dataclass(frozen=True)
class Evaluation:
    """Per-episode figures of one agent over the same seeded episodes."""

    returns: np.ndarray
    """``(episodes,)`` undiscounted returns."""
    planner_share: float
    """Share of steps whose action came from the planner (``"planner"`` or ``"fallback"``)."""
    ms_per_step: float
    """Mean wall time of ``choose`` per step."""
    steps: int
    """Env steps taken."""

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """``eval/return_mean`` and friends."""
        return {
            f"{prefix}/return_mean": float(self.returns.mean()),
            f"{prefix}/return_std": float(self.returns.std()),
            f"{prefix}/planner_share": self.planner_share,
            f"{prefix}/ms_per_step": self.ms_per_step,
        }


def evaluate(
    agent: HybridAgent | Actor,
    env_id: str,
    episodes: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> Evaluation:
    """Run ``episodes`` episodes, episode ``j`` reset with seed ``seed + j``: the same start
    states for every agent evaluated with the same ``seed``. A plain :class:`Actor` counts as
    never planning."""
    env = gym.make(env_id, **(env_kwargs or {}))
    returns, planned, steps, seconds = [], 0, 0, 0.0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        agent.reset()
        total, done = 0.0, False
        while not done:
            start = time.perf_counter()
            if isinstance(agent, HybridAgent):
                choice = agent.choose(obs)
                action, planned = choice.action, planned + (choice.source != "policy")
            else:
                action = agent.act(obs)
            seconds += time.perf_counter() - start
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
    env.close()
    return Evaluation(np.array(returns), planned / max(steps, 1), seconds / max(steps, 1) * 1e3, steps)
