"""End to end (slow): planners on an ensemble fitted to random steps plan like on the true model."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.models import EnsembleDynamics, FitConfig
from hybrid.planners import CEMPlanner, QPPlanner, QPPlannerConfig
from hybrid.tasks import task_for
from tests.transitions import random_transitions

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def episode_return(env: gym.Env, planner, seed: int, steps: int = 100) -> float:
    """``planner``'s return over ``steps`` steps from ``env.reset(seed=seed)``. 100 steps hold the
    pendulum's swing-up; over 200 the returns differed by 0.2 at most (the pendulum stays up)."""
    planner.reset()
    obs, _ = env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        action = planner.plan(torch.as_tensor(obs)).actions[0].float().numpy()
        obs, reward, terminated, _, _ = env.step(action)
        total += reward
        if terminated:
            break
    return total


def test_pendulum_ensemble_from_200_random_steps_plans_like_the_true_model() -> None:
    env = gym.make("Pendulum-v1")
    task = task_for(env)
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1)
    model.fit(random_transitions("Pendulum-v1", 200, seed=0), FitConfig())
    planners = {
        "CEM": CEMPlanner,
        "QP": lambda m, t, s: QPPlanner(m, t, s, QPPlannerConfig(sqp_iterations=5)),
    }
    for seed in (0, 3):  # start angles 0.86 and -2.6 rad
        for name, make in planners.items():
            true_return = episode_return(env, make(PendulumEquations(), task, env.action_space), seed)
            learned_return = episode_return(env, make(model, task, env.action_space), seed)
            print(f"Pendulum seed {seed} {name}: true model {true_return:.1f}, learned {learned_return:.1f}")
            assert learned_return > true_return - 0.05 * abs(true_return) - 2.0, (seed, name)


def test_drone_ensemble_flies_cem_to_the_reference() -> None:
    env = gym.make("hybrid/DroneAltitude-v0")
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1)
    model.fit(random_transitions("hybrid/DroneAltitude-v0", 3000, seed=0), FitConfig())
    planner = CEMPlanner(model, task_for(env), env.action_space)
    obs, _ = env.reset(seed=0, options={"height": 1.0, "reference": 2.5})
    for _ in range(100):
        plan = planner.plan(torch.as_tensor(obs))
        assert plan.ok and np.all(plan.actions.numpy() >= 0) and np.all(plan.actions.numpy() <= 20)
        obs, _, terminated, _, _ = env.step(plan.actions[0].numpy())
        assert not terminated
    assert abs(obs[0] - 2.5) < 0.1
