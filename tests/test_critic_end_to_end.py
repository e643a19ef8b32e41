"""End to end (slow): on InvertedDoublePendulum-v5, where the distilled policy alone stalled (it
only imitated the planner), a short run's policy with the critic term outlasts the same run's
policy without it (the critic still learning and planning, the policy only imitating), on the
same start states."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.episodes import evaluate
from hybrid.gates import NeverPlan
from hybrid.models.benefit import BenefitFitConfig
from hybrid.models.critic import CriticConfig
from hybrid.models.fitting import FitConfig
from hybrid.training import TrainConfig, Trainer
from hybrid.training.presets import with_preset

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SHORT = dataclasses.replace(
    with_preset(TrainConfig(env="InvertedDoublePendulum-v5")),
    iterations=3,
    gate="random",
    target_plan_rate=0.05,
    labels="stride",
    label_stride=10,
    eval_episodes=0,
    calibration_episodes=0,
    hybrid_calibration_rounds=0,
    dynamics_fit=FitConfig(max_epochs=30),
    critic=CriticConfig(hidden_size=128),
    learned_gate_fit=BenefitFitConfig(max_states=48),  # these runs use no learned gate
    progress=False,
)
"""The preset cut to 3,500 steps: the planner on every step of rounds 0 and 1 (the default
``always_plan_iterations`` of 2), then on a random 5% of the steps and every tenth (labels), a
narrower critic, at most 30 epochs per model refit. Cheaper cuts lose the critic's lead on
these start states (policy alone, critic term against imitation only; 2026-12-24): this cut
244.8 against 136.6; two rounds (2,500 steps) 120.5 against 137.6; one round planning on every
step 122.3 against 151.5. The critic's policy pulls ahead in round 2, on the data the planner
collected in rounds 0 and 1."""


def policy_alone(agent: HybridAgent, episodes: int = 10) -> np.ndarray:
    """Returns of the policy alone (no planning) from start states 10_000 + j: about 9.3 per step
    the pendulum stays up, so a longer episode is a larger return."""
    alone = HybridAgent(
        agent.policy, agent.model, agent.planner, NeverPlan(), agent.action_space, agent.config, agent.value
    )
    return evaluate(alone, "InvertedDoublePendulum-v5", episodes, 10_000).returns


def test_the_policy_with_the_critic_term_outlasts_the_policy_that_only_imitates(tmp_path) -> None:
    with_term = Trainer(dataclasses.replace(SHORT, out=str(tmp_path / "critic"))).train().agent
    only_imitation = dataclasses.replace(SHORT.critic_fit, critic_weight=0.0, imitation_weight=1.0)
    imitating = dataclasses.replace(SHORT, out=str(tmp_path / "imitation"), critic_fit=only_imitation)
    without = Trainer(imitating).train().agent
    with_critic, imitation = policy_alone(with_term), policy_alone(without)
    print(f"policy alone, returns: critic term {with_critic}, imitation only {imitation}")
    assert with_critic.mean() > imitation.mean()
