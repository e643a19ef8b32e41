"""evaluate(): the same seeded episodes as a plain loop, and the sources counted right."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import AgentConfig, HybridAgent
from hybrid.episodes import evaluate
from hybrid.errors import EnvFailureError
from hybrid.gates import AlwaysPlan, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models import Policy, PolicyConfig
from hybrid.planners import CEMPlanner, SamplingConfig
from hybrid.tasks import drone_task
from hybrid.training import Trainer
from tests.reliability.test_env_faults import FaultyDrone, register
from tests.runs import TINY
from tests.test_agent import RaisingPlanner

ENV = "hybrid/DroneAltitude-v0"


def agent(gate, planner=None) -> HybridAgent:
    env = gym.make(ENV)
    model = LinearDynamics(env.unwrapped.observation_model())
    torch.manual_seed(0)
    policy = Policy(3, torch.tensor([0.0]), torch.tensor([20.0]), PolicyConfig(hidden_size=16))
    planner = planner or CEMPlanner(
        model,
        drone_task(env),
        env.action_space,
        SamplingConfig(horizon=5, population=16, elites=4, iterations=1),
    )
    return HybridAgent(policy, model, planner, gate, env.action_space, AgentConfig(imagination_horizon=2))


def test_returns_match_a_plain_loop_on_the_same_seeds() -> None:
    never = agent(NeverPlan())
    report = evaluate(never, ENV, episodes=3, seed=7)
    env = gym.make(ENV)
    expected, steps = [], 0
    for episode in range(3):
        obs, _ = env.reset(seed=7 + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(never.act(obs))
            total += reward
            steps += 1
            done = terminated or truncated
        expected.append(total)
    # Envs in lockstep: the policy sees all rows in one float32 matmul, whose rounding differs
    # from one row's by ~1e-7 relative; over 200 steps of a chaotic drone that grows to ~1e-6.
    np.testing.assert_allclose(report.returns, expected, rtol=1e-5)
    one_by_one = evaluate(never, ENV, episodes=3, seed=7, lockstep=1)
    np.testing.assert_array_equal(one_by_one.returns, expected)  # the plain loop, bit for bit
    assert report.planner_share == 0.0 and report.fallback_share == 0.0
    assert report.steps == steps and 0 < report.ms_per_step <= report.ms_p95  # an untrained policy crashes


def test_planner_and_fallback_shares() -> None:
    always = evaluate(agent(AlwaysPlan()), ENV, episodes=1, seed=0)
    assert always.planner_share == 1.0 and always.fallback_share == 0.0
    broken = evaluate(agent(AlwaysPlan(), RaisingPlanner()), ENV, episodes=1, seed=0)
    assert broken.planner_share == 1.0 and broken.fallback_share == 1.0
    assert set(always.metrics("eval/x")) >= {"eval/x/return_mean", "eval/x/ms_p95", "eval/x/fallback_share"}


def test_an_env_factory_makes_the_envs_and_a_trainer_uses_it_too(tmp_path) -> None:
    """``evaluate(..., env_factory=)`` plays the factory's envs (the same returns as by id for
    the same env); a Trainer with a factory trains, calibrates and evaluates on it."""
    made: list[gym.Env] = []

    def factory() -> gym.Env:
        made.append(gym.make(ENV))
        return made[-1]

    never = agent(NeverPlan())
    by_id = evaluate(never, ENV, episodes=3, seed=7)
    by_factory = evaluate(never, ENV, episodes=3, seed=7, env_factory=factory)
    np.testing.assert_array_equal(by_id.returns, by_factory.returns)
    assert len(made) == 3  # one env per lockstep episode
    made.clear()
    config = dataclasses.replace(TINY, out=str(tmp_path / "run"), iterations=1, eval_episodes=2)
    result = Trainer(config, env_factory=factory).train()
    # the run's env, the API probe, the calibration episode's env, 3 agents x 2 lockstep envs
    assert len(made) == 2 + 1 + 3 * 2
    assert set(result.evaluations) == {"policy alone", "planner always", "hybrid"}


def test_max_steps_ends_every_episode_there_and_its_return_counts() -> None:
    never = agent(NeverPlan())
    report = evaluate(never, ENV, episodes=3, seed=7, trace=True, max_steps=7)
    assert report.trace is not None and report.steps == 21 and report.trace["step"].max() == 6
    per_episode = [report.trace["reward"][report.trace["episode"] == j].sum() for j in range(3)]
    np.testing.assert_allclose(report.returns, per_episode, rtol=1e-12)


def test_faulted_episodes_are_replaced_from_the_next_seeds_when_asked() -> None:
    """Calibration's rule: both first episodes fault (each env raises at its 5th step), each is
    replaced by one more episode, and the clean ones are what the report's returns hold."""
    env_id = register("FaultsAtFive", FaultyDrone, faults=(5,))
    never = agent(NeverPlan())
    report = evaluate(never, env_id, episodes=2, seed=7, replace_faults=True, max_steps=20)
    assert report.faults == 2 and len(report.returns) == 2
    clean = evaluate(never, ENV, episodes=4, seed=7, lockstep=1, max_steps=20)
    np.testing.assert_allclose(report.returns, clean.returns[2:], rtol=1e-5)  # seeds 9 and 10
    with pytest.raises(EnvFailureError, match="faulted in all 2"):
        evaluate(never, env_id, episodes=2, seed=7, max_steps=20)  # without: every episode faulted
