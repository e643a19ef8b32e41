"""System 1 learning from the plans at run time (hybrid.residual, HybridAgent.learn_from_plans):
the fit against numpy's least squares, and an agent whose policy ends up acting as the planner."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid.core import Plan
from hybrid.errors import ConfigError, InputError
from hybrid.gates import AlwaysPlan, NeverPlan
from hybrid.residual import PlanResidual, ResidualConfig
from tests.builders import make_agent

pytestmark = pytest.mark.timeout(60)

S, A = 3, 2
MEAN, STD = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([2.0, 0.5, 1.0])


def _labels(count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    generator = np.random.default_rng(seed)
    states = generator.normal(size=(count, S)) * STD.numpy() + MEAN.numpy()
    policy = generator.normal(size=(count, A))
    planned = generator.normal(size=(count, A))
    return states, policy, planned


def _weighted_ridge(states, labels, ridge: float, weights: np.ndarray) -> np.ndarray:
    """``W (F, A)`` of ``min sum_i w_i |W' phi_i - y_i|^2 + ridge |W|^2`` by numpy's lstsq on the
    stacked system ``[sqrt(w) Phi; sqrt(ridge) I] W = [sqrt(w) Y; 0]``."""
    phi = np.hstack([(states - MEAN.numpy()) / STD.numpy(), np.ones((len(states), 1))])
    F = phi.shape[1]
    root = np.sqrt(weights)[:, None]
    system = np.vstack([root * phi, np.sqrt(ridge) * np.eye(F)])
    target = np.vstack([root * labels, np.zeros((F, labels.shape[1]))])
    return np.linalg.lstsq(system, target, rcond=None)[0]


@pytest.mark.parametrize("forgetting", [1.0, 0.9])
def test_the_fit_is_the_weighted_ridge_solution(forgetting: float) -> None:
    config = ResidualConfig(ridge=0.5, forgetting=forgetting, min_labels=1)
    residual = PlanResidual(config, MEAN, STD, A)
    states, policy, planned = _labels(25)
    for state, a, b in zip(states, policy, planned, strict=True):
        residual.observe(4, torch.tensor(state), torch.tensor(a), torch.tensor(b))
    weights = forgetting ** np.arange(len(states))[::-1]
    expected_w = _weighted_ridge(states, planned - policy, 0.5, weights)
    probes = np.random.default_rng(1).normal(size=(6, S))
    phi = np.hstack([(probes - MEAN.numpy()) / STD.numpy(), np.ones((6, 1))])
    got = residual.correction(torch.tensor(probes), [4] * 6).numpy()
    np.testing.assert_allclose(got, phi @ expected_w, rtol=1e-9, atol=1e-9)


def test_a_linear_gap_is_recovered_and_rows_stay_apart() -> None:
    """Plans that differ from the policy by ``K s + c`` are learnt as that law (ridge 1e-6, 50
    labels): the correction at unseen states matches it to 1e-4; another row stays at zero until
    it has ``min_labels`` labels of its own, and ``reset`` forgets only the rows named."""
    gain, offset = np.array([[0.5, -1.0], [2.0, 0.0], [0.0, 0.3]]), np.array([0.7, -0.2])
    residual = PlanResidual(ResidualConfig(ridge=1e-6, forgetting=1.0, min_labels=5), MEAN, STD, A)
    states, policy, _ = _labels(50)
    for state, a in zip(states, policy, strict=True):
        residual.observe(0, torch.tensor(state), torch.tensor(a), torch.tensor(a + state @ gain + offset))
    probes = np.random.default_rng(2).normal(size=(4, S))
    both = torch.tensor(np.vstack([probes, probes]))
    got = residual.correction(both, [0] * 4 + [1] * 4).numpy()
    np.testing.assert_allclose(got[:4], probes @ gain + offset, atol=1e-4)
    assert np.all(got[4:] == 0.0)
    for state, a in zip(states[:4], policy[:4], strict=True):
        residual.observe(1, torch.tensor(state), torch.tensor(a), torch.tensor(a + 1.0))
    assert np.all(residual.correction(both[4:], [1] * 4).numpy() == 0.0)  # 4 < min_labels
    residual.reset([1])
    assert residual.labels(1) == 0 and residual.labels(0) == 50
    residual.reset()
    assert residual.labels(0) == 0


def test_bad_settings_and_labels_are_refused() -> None:
    for bad in (
        {"ridge": 0.0},
        {"ridge": float("nan")},
        {"forgetting": 0.0},
        {"forgetting": 1.5},
        {"min_labels": 0},
        {"ridge": "1"},
        {"forgetting": True},
    ):
        with pytest.raises(ConfigError):
            ResidualConfig(**bad)
    with pytest.raises(ConfigError):
        PlanResidual(ResidualConfig(), MEAN, torch.tensor([1.0, 0.0, 1.0]), A)
    residual = PlanResidual(ResidualConfig(), MEAN, STD, A)
    with pytest.raises(InputError):
        residual.observe(0, torch.zeros(S), torch.zeros(A), torch.tensor([float("nan"), 0.0]))
    with pytest.raises(InputError):
        residual.observe(0, torch.zeros(S + 1), torch.zeros(A), torch.zeros(A))
    assert residual.labels(0) == 0


class LinearLawPlanner:
    """Plans ``a = K s + c`` (the drone's one thrust), whatever the model: a known System 2."""

    gain = np.array([-0.5, -1.2, 0.8])
    offset = 3.0

    def plan(self, obs, proposal=None) -> Plan:
        action = float(obs.double().numpy() @ self.gain + self.offset)
        return Plan(torch.tensor([[action]]), 0.0, True, "")

    def plan_batch(self, obs, proposals=None, rows=None) -> list[Plan]:
        return [self.plan(row) for row in obs]

    def reset(self, rows=None) -> None:
        pass


class LinearActor:
    """A System 1 of another linear law, so that the gap to the planner is linear."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([obs.astype(np.float64) @ np.array([0.3, 0.1, -0.2]) + 8.0])

    def reset(self) -> None:
        pass


def test_the_agent_acts_as_the_planner_after_learning_from_it(drone) -> None:
    """An agent that plans on 40 steps with learning on then acts with the policy alone: its
    actions at fresh states are the planner's law (1e-3 N of 20 N, ridge 1e-6), where without
    learning they are the policy's own; ``reset()`` returns it to the policy's."""
    agent = make_agent(drone, AlwaysPlan(), planner=LinearLawPlanner(), policy=LinearActor())
    agent.learn_from_plans(ResidualConfig(ridge=1e-6, forgetting=1.0, min_labels=5))
    generator = np.random.default_rng(0)
    states = [
        np.array([h, v, t], np.float32) for h, v, t in generator.uniform([0.5, -1, 0.5], [4, 1, 4], (40, 3))
    ]
    for state in states:
        assert agent.choose(state).source == "planner"
    agent.set_gate(NeverPlan())
    probes = generator.uniform([0.5, -1, 0.5], [4, 1, 4], (5, 3)).astype(np.float32)
    law = probes.astype(np.float64) @ LinearLawPlanner.gain + LinearLawPlanner.offset
    assert np.all((law > 0.5) & (law < 19.5))  # inside the thrust box, so clipping plays no part
    learnt = np.array([agent.choose(p).action[0] for p in probes])
    np.testing.assert_allclose(learnt, law, atol=1e-3)
    agent.reset()
    own = np.array([agent.choose(p).action[0] for p in probes])
    np.testing.assert_allclose(own, [LinearActor().act(p)[0] for p in probes], atol=1e-5)
    assert np.abs(own - law).max() > 0.5
    agent.learn_from_plans(None)
    assert agent.residual is None


def test_each_env_row_learns_from_its_own_plans_and_a_masked_reset_forgets_only_its_rows(drone) -> None:
    agent = make_agent(drone, AlwaysPlan(), planner=LinearLawPlanner(), policy=LinearActor())
    agent.learn_from_plans(ResidualConfig(min_labels=3))
    batch = np.array([[1.0, 0.0, 2.0], [3.0, 0.5, 1.0]], np.float32)
    for _ in range(3):
        agent.choose_batch(batch)
    assert agent.residual is not None
    assert agent.residual.labels(0) == agent.residual.labels(1) == 3
    agent.reset(np.array([False, True]))
    assert agent.residual.labels(0) == 3 and agent.residual.labels(1) == 0
