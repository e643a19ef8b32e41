"""End to end (slow): on InvertedPendulum-v5, whose failures lie past a 5-step horizon (the cart
meets its rail), a short run with the learned value plans past its horizon (its planner
outlasts the same planner on the same model with the value taken away, on the same start
states), and its hybrid agent keeps the pole up for the whole episode."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.episodes import evaluate
from hybrid.gates import AlwaysPlan
from hybrid.models.benefit import BenefitFitConfig
from hybrid.planners import CEMPlanner
from hybrid.training import TrainConfig, Trainer
from hybrid.training.presets import with_preset

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

PRESET = with_preset(TrainConfig(env="InvertedPendulum-v5"))

SHORT = dataclasses.replace(
    PRESET,
    seed_steps=300,
    iterations=3,
    steps_per_iteration=300,
    eval_episodes=0,
    hybrid_calibration_rounds=0,
    reanalyse="every_round",
    labels="inline",
    dynamics_fit=dataclasses.replace(PRESET.dynamics_fit, max_epochs=200),
    learned_gate_fit=BenefitFitConfig(max_states=48),  # these runs use no learned gate
    progress=False,
)
"""The preset (5-step CEM, the value from round 2) cut to 1,200 steps, every stored state
relabelled every round. With the preset's one relabelling (``reanalyse="on_value"``, when the
value joins after round 1) so short a run's policy imitates the planner of round 1's value,
fitted to 900 steps: on 2026-12-18's installs it fell at 36 steps alone, and its hybrid at 36-39
(docs/value.md). Every state labelled and refits of up to 200 epochs, as the preset before 0.18:
with 0.18's every fourth state and 30 epochs, so short a run's hybrid fell at 297-306 steps
(2026-12-25); full runs of 9,900 steps hold 1,000 either way (docs/results_training_time.md)."""


def returns(agent: HybridAgent, steps: int, episodes: int = 3) -> np.ndarray:
    """``agent`` on the same start states (seeds 10_000 + j), ``steps`` steps at most."""
    return evaluate(agent, "InvertedPendulum-v5", episodes, 10_000, {"max_episode_steps": steps}).returns


def always_planning(agent: HybridAgent) -> HybridAgent:
    return HybridAgent(
        agent.policy, agent.model, agent.planner, AlwaysPlan(), agent.action_space, agent.config, agent.value
    )


def without_the_value(agent: HybridAgent) -> HybridAgent:
    """``agent`` with the same model, policy, gate and CEM settings, its planner scoring the
    horizon's rewards alone (the gate still reads the value's signals, if it reads any)."""
    assert isinstance(agent.planner, CEMPlanner) and agent.value is not None
    task = agent.planner.scorer.task
    planner = CEMPlanner(agent.model, task, agent.action_space, agent.planner.config)
    return HybridAgent(
        agent.policy, agent.model, planner, agent.gate, agent.action_space, agent.config, agent.value
    )


def test_a_short_run_with_the_value_plans_and_acts_past_its_horizon(tmp_path) -> None:
    """Planning on every step (300 steps at most), the run's planner outlasts itself without the
    value (the same model, paired start states); its hybrid keeps the pole up all 500 steps from
    every start state (measured on 10 start states: all 500, at 10% planning)."""
    valued = Trainer(dataclasses.replace(SHORT, out=str(tmp_path / "value"))).train().agent
    blind = without_the_value(valued)
    planned, planned_blind = returns(always_planning(valued), 300), returns(always_planning(blind), 300)
    hybrid = returns(valued, 500)
    print(f"planner always (300 steps): value {planned}, none {planned_blind}")
    print(f"hybrid, calibrated gate (500 steps): {hybrid}")
    assert planned.mean() > planned_blind.mean() + 50  # the same seeds, paired start states
    assert (hybrid == 500).all(), f"the value run's hybrid fell: {hybrid}"
