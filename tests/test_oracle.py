"""The oracle: its statistics against brute force, and zero benefit when thinking changes nothing."""

from __future__ import annotations

import copy
import json

import gymnasium as gym
import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.core import Plan
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.errors import ConfigError
from hybrid.eval.cli import main as hybrid_eval
from hybrid.eval.oracle import OracleConfig, check_cloneable, clone, oracle, regret

pytestmark = pytest.mark.timeout(300)


def test_regret_is_zero_for_the_oracle_and_positive_against_it() -> None:
    benefit = np.array([3.0, -1.0, 0.5, 2.0, 0.0, -2.0, 1.0, 0.2, -0.5, 4.0])
    assert regret(benefit, benefit, 0.3) == 0.0
    # planning on the 3 lowest-benefit states instead of the 3 highest (4, 3, 2): (9 - (-3.5)) / 10
    assert regret(-benefit, benefit, 0.3) == pytest.approx((9.0 + 3.5) / 10)
    assert regret(benefit, benefit, 0.0) == 0.0


class PolicyEcho:
    """A planner that returns the policy's own proposal: thinking changes nothing."""

    def plan(self, obs, proposal=None) -> Plan:
        return Plan(proposal.actions.clone(), 0.0, True, "")

    def reset(self) -> None:
        pass


def test_benefit_is_zero_where_the_planner_returns_the_policy_action(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    agent.planner = PolicyEcho()
    config = OracleConfig(episodes=1, states_per_episode=8, horizon=10)
    report = oracle(agent, "hybrid/DroneAltitude-v0", config)
    assert len(report.benefit) >= 1 and np.all(report.benefit == 0.0)
    # no value: no value signal; the run's fit: the combined and learned gates too
    assert set(report.auroc) == {"disagreement", "policy_disagreement", "surprise", "combined", "learned"}


def test_the_real_planner_changes_outcomes(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    report = oracle(
        agent, "hybrid/DroneAltitude-v0", OracleConfig(episodes=1, states_per_episode=8, horizon=10)
    )
    assert np.any(report.benefit != 0.0) and np.isfinite(report.benefit).all()
    for values in report.scores.values():
        assert values.shape == report.benefit.shape and (values >= 0).all()
    assert not np.any(report.helped & (report.benefit <= 0.0))  # helped means a gain, by a margin
    assert set(report.rank_correlation) == set(report.auroc)
    strict = OracleConfig(episodes=1, states_per_episode=8, horizon=10, helped_margin=1e12)
    never_helped = oracle(agent, "hybrid/DroneAltitude-v0", strict)
    assert not never_helped.helped.any() and all(np.isnan(v) for v in never_helped.auroc.values())


SHARED_NOISE = np.random.default_rng(0)


class GlobalNoiseDrone(DroneAltitudeEnv):
    """The drone with noise from a module-level generator, which no copy of the env holds: a
    clone and its original draw different noise."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs + np.float32(SHARED_NOISE.normal(0.0, 1e-3)), reward, terminated, truncated, info


def test_clones_step_bit_for_bit_and_an_env_that_cannot_be_cloned_is_refused() -> None:
    for env_id in ("Pendulum-v1", "hybrid/DroneAltitude-v0", "hybrid/PendulumHeavy-v1"):
        check_cloneable(env_id)
    gym.register(id="hybrid-test/GlobalNoiseDrone-v0", entry_point=GlobalNoiseDrone, max_episode_steps=200)
    with pytest.raises(ConfigError, match="stepped differently from the original at step 0"):
        check_cloneable("hybrid-test/GlobalNoiseDrone-v0")


def test_mujoco_clones_step_bit_for_bit_before_and_after_a_change() -> None:
    """A deep copy alone steps differently (it loses the physics state and the heavier pole);
    :func:`clone` copies them: 200 random actions with resets, cloned after 0, 5 and 25 steps
    (the pole gets heavier at step 20)."""
    pytest.importorskip("mujoco")
    for env_id in ("InvertedPendulum-v5", "hybrid/InvertedPendulumHeavyPole-v5"):
        check_cloneable(env_id)
    env = gym.make("hybrid/InvertedPendulumHeavyPole-v5")
    env.reset(seed=0)
    for _ in range(21):
        env.step(np.zeros(1, dtype=np.float32))
    copied, deep = clone(env), copy.deepcopy(env)
    stepped = [e.step(np.full(1, 0.5, dtype=np.float32))[0] for e in (env, copied, deep)]
    np.testing.assert_array_equal(stepped[0], stepped[1])
    assert not np.array_equal(stepped[0], stepped[2])


def test_the_oracle_runs_in_a_changed_world(trained, tmp_path, capsys) -> None:
    world = "hybrid/DroneAltitudePayload-v0"
    sampled = ["--oracle-config.episodes", "1", "--oracle-config.states-per-episode", "4"]
    hybrid_eval(
        [
            *("--run", str(trained.run), "--oracle", "--perturb", world, "--out", str(tmp_path)),
            *(*sampled, "--oracle-config.horizon", "5", "--no-progress"),
        ]
    )
    assert capsys.readouterr().out.startswith(f"{world}: n = ")
    assert json.loads((tmp_path / "oracle.json").read_text())["states"] >= 1
