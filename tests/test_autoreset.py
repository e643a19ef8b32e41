"""A ``gymnasium.vector`` loop in either autoreset mode: ``agent.after_step`` resets the rows
whose new episode starts, so a new episode's first observation is never compared with the old
one's last (a false surprise that would make every such row plan)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from hybrid.agent import HybridAgent
from hybrid.errors import ConfigError
from hybrid.gates import make_gate

pytestmark = pytest.mark.timeout(180)

ENVS, STEPS = 4, 430


def vector_loop(agent: HybridAgent, mode: AutoresetMode, tell: bool) -> tuple[list[float], list[float]]:
    """Play ``STEPS`` steps of 4 drones; the surprise scores at episode starts (after the first
    reset) and elsewhere. ``tell``: call ``agent.after_step`` after every step."""
    envs = gym.make_vec("hybrid/DroneAltitude-v0", ENVS, "sync", vector_kwargs={"autoreset_mode": mode})
    obs, _ = envs.reset(seed=7)
    agent.reset()
    done_before = np.zeros(ENVS, bool)  # NEXT_STEP: rows that the coming step resets
    starts = np.zeros(ENVS, bool)
    at_starts, elsewhere = [], []
    for _ in range(STEPS):
        choices = agent.choose_batch(obs)
        for row, choice in enumerate(choices):
            score = 0.0 if choice.proposal.surprise is None else float(choice.proposal.surprise)
            (at_starts if starts[row] else elsewhere).append(score)
        obs, _, terminated, truncated, _ = envs.step(np.stack([choice.action for choice in choices]))
        done = terminated | truncated
        if tell:
            agent.after_step(terminated, truncated, mode)
        starts = done_before.copy() if mode == AutoresetMode.NEXT_STEP else done
        if mode == AutoresetMode.NEXT_STEP:
            done_before = done
    envs.close()
    return at_starts, elsewhere


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_no_false_surprise_at_episode_starts_in_either_autoreset_mode(trained, mode) -> None:
    agent = HybridAgent.from_checkpoint(trained.run, gate=make_gate("surprise", threshold=1e9))
    at_starts, elsewhere = vector_loop(agent, mode, tell=True)
    assert len(at_starts) >= ENVS  # every drone started again at least once (200-step episodes)
    assert max(at_starts) == 0.0  # no previous step: no surprise, so no plan there
    assert np.mean(elsewhere) > 0.0  # the surprise is alive on real steps
    if mode == AutoresetMode.NEXT_STEP:  # without it, the reset observation looks like a jump
        untold, untold_elsewhere = vector_loop(agent, mode, tell=False)
        assert min(untold) > np.quantile(untold_elsewhere, 0.99)


def test_after_step_refuses_what_it_cannot_follow(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    with pytest.raises(ConfigError, match="reset"):
        agent.after_step(np.zeros(2, bool), np.zeros(2, bool), AutoresetMode.DISABLED)
    with pytest.raises(ConfigError, match="autoreset"):
        agent.after_step(np.zeros(2, bool), np.zeros(2, bool), "sometimes")
