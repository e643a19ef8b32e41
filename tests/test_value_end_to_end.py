"""End to end (slow): on InvertedPendulum-v5, whose failures lie past a 5-step horizon (the cart
meets its rail), a short run with the learned value plans past its horizon; the same run
without the value does not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.episodes import evaluate
from hybrid.gates import AlwaysPlan
from training.loop import TrainConfig, Trainer
from training.presets import with_preset

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SHORT = dataclasses.replace(
    with_preset(TrainConfig(env="InvertedPendulum-v5")),
    seed_steps=300,
    iterations=3,
    steps_per_iteration=300,
    eval_episodes=0,
    hybrid_calibration_rounds=0,
    progress=False,
)
"""The preset (5-step CEM, the value from round 2) cut to 1,200 steps."""


def planner_returns(result, episodes: int = 3) -> np.ndarray:
    """System 2 on every step, on the same start states (seeds 10_000 + j), 200 steps at most."""
    agent = result.agent
    planner = HybridAgent(
        agent.policy, agent.model, agent.planner, AlwaysPlan(), agent.action_space, agent.config, agent.value
    )
    return evaluate(planner, "InvertedPendulum-v5", episodes, 10_000, {"max_episode_steps": 200}).returns


def test_a_short_run_with_the_value_plans_past_its_horizon(tmp_path) -> None:
    with_value = planner_returns(Trainer(dataclasses.replace(SHORT, out=str(tmp_path / "value"))).train())
    without = Trainer(dataclasses.replace(SHORT, use_value=False, out=str(tmp_path / "none"))).train()
    without_value = planner_returns(without)
    print(f"planner always, 3 start states: value {with_value}, none {without_value}")
    assert with_value.mean() > without_value.mean() + 50
