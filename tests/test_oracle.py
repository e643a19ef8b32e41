"""The oracle: its statistics against brute force, and zero benefit when thinking changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.core import Plan
from hybrid.errors import ConfigError
from hybrid.eval.oracle import OracleConfig, check_cloneable, oracle, regret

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
    assert set(report.auroc) == {
        "disagreement",
        "policy_disagreement",
        "surprise",
    }  # no value: no value signal


def test_the_real_planner_changes_outcomes(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    report = oracle(
        agent, "hybrid/DroneAltitude-v0", OracleConfig(episodes=1, states_per_episode=8, horizon=10)
    )
    assert np.any(report.benefit != 0.0) and np.isfinite(report.benefit).all()
    for values in report.scores.values():
        assert values.shape == report.benefit.shape and (values >= 0).all()


def test_envs_whose_copies_drift_are_refused() -> None:
    check_cloneable("Pendulum-v1")
    check_cloneable("hybrid/DroneAltitude-v0")
    with pytest.raises(ConfigError, match="deep copy"):
        check_cloneable("InvertedPendulum-v5")
