"""The combined and learned gates: labels against step-by-step simulation, the learned gate
against a random gate on a known benefit, training-time data only, and the saved round trip."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid import gate_learning
from hybrid.agent import HybridAgent
from hybrid.core import Proposal, Task
from hybrid.errors import ConfigError
from hybrid.gate_learning import combined_scales, fit_gate, split_models, thinking_benefit
from hybrid.gates import (
    COMBINED_QUANTILE,
    CombinedGate,
    GateFit,
    LearnedGate,
    calibrate,
    make_gate,
    signal_features,
)
from hybrid.models.benefit import BenefitConfig, BenefitFitConfig, BenefitModel
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.policy import Policy
from hybrid.planners import SamplingConfig, make_planner
from hybrid.tasks import drone_task
from hybrid.training import Trainer
from hybrid.training import fitting as training_fitting
from tests.fake_models import KnownValue, ScaledEnsemble
from tests.runs import TINY

pytestmark = pytest.mark.timeout(120)


def linear_policy(states: torch.Tensor) -> tuple[torch.Tensor, None]:
    """``a = 9.81 - 2 (h - h_ref) - v``: a hover controller of the drone (one action)."""
    return (9.81 - 2.0 * (states[:, :1] - states[:, 2:3]) - states[:, 1:2]), None


def simulated_return(model, reward, first_action, state, horizon, discount=1.0, value=None) -> float:
    """One member's ``first_action`` then :func:`linear_policy`, stepped one state at a time."""
    total, weight, action = 0.0, 1.0, first_action
    for step in range(horizon):
        if step > 0:
            action = linear_policy(state[None])[0][0]
        next_state = model(state, action)
        total += weight * float(reward(state, action, next_state))
        state, weight = next_state, weight * discount
    return total + (weight * float(value(state)) if value is not None else 0.0)


def test_benefit_labels_match_a_step_by_step_simulation_of_the_exact_drone(drone, exact) -> None:
    task = drone_task(drone)
    generator = torch.Generator().manual_seed(0)
    obs = torch.rand(6, 3, generator=generator, dtype=torch.float64) * torch.tensor([4.0, 2.0, 4.0])
    planned = torch.rand(6, 1, generator=generator, dtype=torch.float64) * 20.0
    benefit = thinking_benefit(exact, task, None, linear_policy, obs, planned, horizon=7)

    def step(state, action):
        return exact.A @ state + exact.B @ action + exact.c

    for row in range(6):
        policy_action = linear_policy(obs[row : row + 1])[0][0]
        expected = simulated_return(step, task.reward, planned[row], obs[row], 7) - simulated_return(
            step, task.reward, policy_action, obs[row], 7
        )
        assert float(benefit[row]) == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_benefit_labels_average_every_member_and_add_the_discounted_value() -> None:
    model = ScaledEnsemble(size=3, ensemble_size=3)  # member e: next = obs + (1 + 0.5 e) action
    value = KnownValue(3, lambda s: -s.abs().sum(-1), discount=0.9)
    obs = torch.tensor([[1.0, -0.5, 0.2], [0.0, 2.0, -1.0]], dtype=torch.float64)
    planned = torch.tensor([[0.3, 0.1, -0.2], [-0.4, 0.0, 0.5]], dtype=torch.float64)

    def policy(states):
        return -0.5 * states, None

    benefit = thinking_benefit(model, Task("toy", None, None), value, policy, obs, planned, horizon=4)
    for row in range(2):
        returns = []
        for first in (planned[row], -0.5 * obs[row]):
            members = []
            for gain in model.gains:
                state, total, weight, action = obs[row], 0.0, 1.0, first
                for step in range(4):
                    if step > 0:
                        action = -0.5 * state
                    state = state + gain * action
                    total += weight * float(-(state**2).sum())
                    weight *= 0.9
                members.append(total + weight * float(-state.abs().sum()))
            returns.append(np.mean(members))
        assert float(benefit[row]) == pytest.approx(returns[0] - returns[1], rel=1e-9)


def synthetic_proposals(count: int, seed: int) -> tuple[list[Proposal], np.ndarray]:
    """Proposals whose true benefit of thinking is known: it pays where the model disagrees
    *and* the state's first entry is positive (neither alone says so)."""
    rng = np.random.default_rng(seed)
    proposals, benefit = [], []
    for _ in range(count):
        disagreement = float(rng.lognormal(-2.0, 1.0))
        state = rng.normal(size=3)
        gain = 5.0 * disagreement * max(state[0], 0.0) + rng.normal(scale=0.02)
        proposals.append(
            Proposal(
                torch.zeros(4, 1, dtype=torch.float64),
                torch.as_tensor(np.tile(state, (5, 1))),
                torch.full((4,), disagreement, dtype=torch.float64),
            )
        )
        benefit.append(gain)
    return proposals, np.array(benefit)


def test_the_learned_gate_beats_a_random_gate_at_the_same_share_on_a_known_benefit() -> None:
    train, train_benefit = synthetic_proposals(2000, seed=0)
    test, test_benefit = synthetic_proposals(1000, seed=1)
    features = torch.stack([signal_features(p, ("disagreement",)) for p in train])
    torch.manual_seed(0)
    model = BenefitModel(features.shape[1], BenefitConfig(hidden_size=32))
    metrics = model.fit(features, torch.as_tensor(train_benefit), BenefitFitConfig(max_epochs=100))
    assert metrics["gate/benefit_rank_correlation"] > 0.8
    probe = LearnedGate(0.0, model, ("disagreement",))
    threshold = calibrate([probe.decide(p).score for p in train], 0.2)
    gate = LearnedGate(threshold, model, ("disagreement",))
    planned = np.array([gate.decide(p).use_planner for p in test])
    share = planned.mean()
    assert 0.15 <= share <= 0.25  # the calibrated share holds on unseen states
    rng = np.random.default_rng(2)
    random_gains = [test_benefit[rng.random(len(test)) < share].mean() for _ in range(200)]
    best = np.sort(test_benefit)[::-1][: planned.sum()].mean()
    assert test_benefit[planned].mean() > np.quantile(random_gains, 0.999)
    assert test_benefit[planned].mean() > 0.7 * best  # most of what the oracle's choice gains
    # disagreement alone ranks worse: half its high scores have a negative first entry
    by_disagreement = np.argsort([-float(p.disagreement.mean()) for p in test])[: planned.sum()]
    assert test_benefit[planned].mean() > test_benefit[by_disagreement].mean()


def small_cem(drone):
    """A CEM planner factory on any model of the drone (the learned gate's fresh plans)."""
    sampling = SamplingConfig(population=40, elites=5, iterations=2, horizon=8)
    return lambda model: make_planner("cem", model, drone_task(drone), drone.action_space, sampling)


def test_fit_gate_learns_from_training_data_alone(drone, exact, monkeypatch) -> None:
    def no_env(*args, **kwargs):
        raise AssertionError("fitting the learned gate made an env: its labels must not see one")

    monkeypatch.setattr(gym, "make", no_env)
    rng = np.random.default_rng(0)
    round_obs = (rng.random((300, 3)) * [4.0, 2.0, 4.0]).astype(np.float32)
    round_scores = {"disagreement": rng.random(50), "surprise": np.r_[np.zeros(10), rng.random(40)]}
    fit, metrics = fit_gate(
        exact,
        drone_task(drone),
        None,
        linear_policy,
        3,
        small_cem(drone),
        round_obs,
        round_scores,
        ("disagreement",),
        BenefitConfig(hidden_size=16),
        BenefitFitConfig(max_epochs=20, max_states=200),
    )
    assert fit.benefit is not None and fit.benefit_signals == ("disagreement",)
    assert metrics["gate/benefit_rows"] == 200  # max_states of the round's states, each planned
    assert metrics["gate/label_scoring_members"] == 0  # the exact model plans and scores on itself
    for name, scores in round_scores.items():
        assert fit.scales[name] == pytest.approx(np.quantile(scores, COMBINED_QUANTILE))
    too_few, _ = fit_gate(
        exact, drone_task(drone), None, linear_policy, 3, small_cem(drone), round_obs[:5], {},
        ("disagreement",), BenefitConfig(), BenefitFitConfig(),
    )  # fmt: skip
    assert too_few.benefit is None
    with pytest.raises(ConfigError, match="benefit model"):
        make_gate("learned", threshold=0.1, fit=too_few)


def test_the_labels_plan_on_some_members_and_are_scored_on_the_others(drone, monkeypatch) -> None:
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1, EnsembleConfig(ensemble_size=4, hidden_size=16, hidden_layers=2))
    planning, scoring, count = split_models(model, seed=3)
    assert (planning.ensemble_size, scoring.ensemble_size, count) == (2, 2, 2)
    obs = torch.rand(6, 3, dtype=torch.float32) * 4.0
    action = torch.rand(6, 1) * 20.0
    every = model.predict(obs, action).mean

    def members_of(part) -> set[int]:
        means = part.predict(obs, action).mean
        return {e for e in range(4) for row in means if torch.allclose(row, every[e])}

    plan_members, score_members = members_of(planning), members_of(scoring)
    assert len(plan_members) == len(score_members) == 2 and plan_members.isdisjoint(score_members)
    planned_on, scored_on = [], []
    factory = small_cem(drone)

    def recording_planner(part):
        planned_on.append(members_of(part))
        return factory(part)

    real_benefit = gate_learning.thinking_benefit

    def recording_benefit(part, *args, **kwargs):
        scored_on.append(members_of(part))
        return real_benefit(part, *args, **kwargs)

    monkeypatch.setattr(gate_learning, "thinking_benefit", recording_benefit)
    rng = np.random.default_rng(1)
    round_obs = (rng.random((40, 3)) * [4.0, 2.0, 4.0]).astype(np.float32)
    fit_gate(
        model, drone_task(drone), None, linear_policy, 3, recording_planner, round_obs, {},
        ("disagreement",), BenefitConfig(hidden_size=8),
        BenefitFitConfig(max_epochs=2, least_states=8, seed=3),
    )  # fmt: skip
    assert planned_on == [plan_members] and scored_on == [score_members]


@pytest.mark.timeout(300)
def test_the_learned_gates_labels_are_at_states_no_policy_fit_has_seen(tmp_path, monkeypatch) -> None:
    """In training, every round's benefit labels are at states the policy was never fitted on
    (before that round's fit, which then does see them)."""
    seen: set[bytes] = set()
    overlaps: list[int] = []
    real_fit, real_gate_fit = Policy.fit, training_fitting.fit_gates

    def recording_fit(policy, obs, *args, **kwargs):
        seen.update(row.tobytes() for row in np.asarray(obs, np.float32))
        return real_fit(policy, obs, *args, **kwargs)

    def recording_gate_fit(*args, **kwargs):
        labelled = {row.tobytes() for row in np.asarray(args[6], np.float32)}
        overlaps.append(len(labelled & seen) if labelled else -1)
        return real_gate_fit(*args, **kwargs)

    monkeypatch.setattr(Policy, "fit", recording_fit)
    monkeypatch.setattr(training_fitting, "fit_gates", recording_gate_fit)
    Trainer(dataclasses.replace(TINY, iterations=3, out=str(tmp_path / "run"))).train()
    assert overlaps == [0, 0, 0] and seen  # three rounds, none of their states fitted before


def test_the_combined_gate_thinks_when_any_signal_is_high_for_itself() -> None:
    gate = CombinedGate(1.0, {"disagreement": 0.1, "surprise": 10.0})
    quiet = Proposal(torch.zeros(2, 1), torch.zeros(3, 3), torch.full((2,), 0.05), surprise=torch.tensor(5.0))
    surprised = Proposal(
        torch.zeros(2, 1), torch.zeros(3, 3), torch.full((2,), 0.05), surprise=torch.tensor(30.0)
    )
    unsure = Proposal(torch.zeros(2, 1), torch.zeros(3, 3), torch.full((2,), 0.3), surprise=torch.tensor(1.0))
    assert not gate.decide(quiet).use_planner and gate.decide(quiet).score == pytest.approx(0.5)
    assert gate.decide(surprised).use_planner and gate.decide(surprised).score == pytest.approx(3.0)
    assert gate.decide(unsure).use_planner and gate.decide(unsure).score == pytest.approx(3.0)
    assert combined_scales({"disagreement": np.array([0.0, 0.0]), "surprise": np.arange(11.0)}) == {
        "surprise": pytest.approx(9.0)
    }  # a signal whose quantile is 0 cannot scale
    with pytest.raises(ConfigError, match="scale"):
        CombinedGate(1.0, {"disagreement": float("nan")})
    with pytest.raises(ConfigError, match="scales"):
        make_gate("combined", threshold=1.0)


def test_a_saved_agent_keeps_its_learned_and_combined_gates(trained, tmp_path) -> None:
    agent = HybridAgent.from_checkpoint(trained.run, gate="learned", threshold=0.5)
    assert isinstance(agent.gate, LearnedGate) and agent.gate_fit is not None
    folder = agent.save(tmp_path / "agent")
    loaded = HybridAgent.load(folder)
    assert isinstance(loaded.gate, LearnedGate) and loaded.gate.threshold == 0.5
    assert loaded.gate_fit is not None and loaded.gate_fit.scales == agent.gate_fit.scales
    obs = np.array([1.0, 0.0, 2.0], dtype=np.float32)
    assert loaded.choose(obs).score == agent.choose(obs).score  # bit for bit
    combined = HybridAgent.from_checkpoint(folder, gate="combined", threshold=1.0)
    assert isinstance(combined.gate, CombinedGate) and set(combined.gate.scales) >= {
        "disagreement",
        "surprise",
    }
    with pytest.raises(ConfigError, match="gate_fit"):
        HybridAgent(
            agent.policy,
            agent.model,
            agent.planner,
            agent.gate,
            agent.action_space,
            agent.config,
            None,
            GateFit(),
        ).save(tmp_path / "other")
