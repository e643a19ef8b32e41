"""End to end (slow): on InvertedPendulum-v5, a short run with the learned value beats the same
run without it, on the same seeds and the same unseen start states."""

from __future__ import annotations

import dataclasses

import pytest

from eval.evaluate import evaluate
from hybrid.planners import SamplingConfig
from models.dynamics import EnsembleConfig
from models.fitting import FitConfig
from models.policy import PolicyConfig, PolicyFitConfig
from models.value import ValueConfig, ValueFitConfig
from training.loop import TrainConfig, Trainer

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SHORT = TrainConfig(
    env="InvertedPendulum-v5",
    preset="none",
    seed_steps=300,
    iterations=3,
    steps_per_iteration=400,
    always_plan_iterations=2,
    target_plan_rate=0.5,
    calibration_episodes=1,
    eval_episodes=0,
    progress=False,
    dynamics=EnsembleConfig(ensemble_size=3, hidden_size=64, hidden_layers=2),
    dynamics_fit=FitConfig(max_epochs=60),
    policy=PolicyConfig(heads=3, hidden_size=64),
    policy_fit=PolicyFitConfig(max_epochs=60),
    sampling=SamplingConfig(horizon=5, population=100, elites=10, iterations=3, choose="final_mean"),
    value=ValueConfig(ensemble_size=3, hidden_size=64),
    value_fit=ValueFitConfig(target_updates=10),
)


def test_the_value_lets_a_five_step_planner_keep_the_pole_up_longer(tmp_path) -> None:
    returns = {}
    for use_value in (True, False):
        config = dataclasses.replace(SHORT, use_value=use_value, out=str(tmp_path / f"value_{use_value}"))
        agent = Trainer(config).train().agent
        report = evaluate(agent, "InvertedPendulum-v5", 5, 40_000, env_kwargs={"max_episode_steps": 300})
        returns[use_value] = report.returns
        print(
            f"use_value={use_value}: returns {report.returns.tolist()}, planning {report.planner_share:.0%}"
        )
    assert returns[True].mean() > returns[False].mean() + 20.0
