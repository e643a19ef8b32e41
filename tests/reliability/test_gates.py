"""Rows 17 and 18: ensemble variance that explodes, collapses or is NaN, and bad gate thresholds."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import AgentConfig, HybridAgent
from hybrid.errors import ConfigError, InputError
from hybrid.gates import (
    DisagreementGate,
    PolicyDisagreementGate,
    SurpriseGate,
)
from hybrid.models import EnsembleDynamics
from hybrid.planners import CEMPlanner, SamplingConfig
from hybrid.tasks import Task
from tests.builders import proposal
from tests.fake_models import ScaledEnsemble
from tests.test_dynamics import SMALL


@pytest.mark.reliability(17, 18)
def test_thresholded_gates_plan_strictly_above_the_threshold() -> None:
    gate = DisagreementGate(0.5)
    assert gate.decide(proposal([0.25, 0.75])).use_planner is False  # mean 0.5: a tie keeps the policy
    assert gate.decide(proposal([0.25, 0.75])).score == 0.5
    assert gate.decide(proposal([0.5, 0.6])).use_planner is True
    assert gate.decide(proposal([0.1, 0.2])).use_planner is False
    assert gate.decide(proposal([math.nan, 0.1])).use_planner is True  # a broken score thinks
    heads = PolicyDisagreementGate(0.25)  # exactly representable in float32
    assert heads.decide(proposal([0.0], [0.25])).use_planner is False
    assert heads.decide(proposal([0.0], [0.3])).use_planner is True
    with pytest.raises(InputError, match="heads"):
        heads.decide(proposal([0.0]))
    surprised = SurpriseGate(0.5)
    at = dataclasses.replace(proposal([0.0]), surprise=torch.tensor(0.5))
    assert surprised.decide(at).use_planner is False and surprised.decide(at).score == 0.5
    above = dataclasses.replace(at, surprise=torch.tensor(0.51))
    assert surprised.decide(above).use_planner is True
    assert surprised.decide(proposal([9.0])).score == 0.0  # an episode's first step: no surprise
    assert surprised.decide(dataclasses.replace(at, surprise=torch.tensor(math.nan))).use_planner is True


@pytest.mark.reliability(18)
@pytest.mark.parametrize("bad", [math.nan, -0.1, math.inf, -math.inf])
def test_bad_thresholds_are_config_errors(bad) -> None:
    for make in (DisagreementGate, PolicyDisagreementGate, SurpriseGate):
        with pytest.raises(ConfigError, match="finite and >= 0"):
            make(bad)


@pytest.mark.reliability(17)
def test_log_variance_stays_inside_its_soft_bounds() -> None:
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1, SMALL)
    huge = torch.full((5, 3), 1e6)
    with torch.no_grad():
        prediction = model.predict(huge, torch.full((5, 1), -1e6))
        _, log_variance, _ = model(model.normalized_inputs(huge, torch.full((5, 1), -1e6)))
    assert bool(torch.isfinite(prediction.std).all())
    # soft bounds: at most softplus(min - max) ~ 3e-5 beyond them
    assert bool((log_variance <= model.max_log_variance + 1e-3).all())
    assert bool((log_variance >= model.min_log_variance - 1e-3).all())


class Members(ScaledEnsemble):
    """Three members whose gains are ``gains`` (``next = obs + gain * action``); NaN gains
    make every prediction NaN."""

    def __init__(self, gains: list[float]) -> None:
        super().__init__(size=2, ensemble_size=3)
        self.gains = torch.tensor(gains, dtype=torch.float64)


class Constant:
    """A policy that always pushes the same way."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.array([0.5, -0.5], dtype=np.float32)

    def reset(self) -> None:
        pass


@pytest.mark.reliability(17)
@pytest.mark.parametrize(
    ("gains", "sources"),
    [
        ([1.0, 1.0, 1.0], {"policy"}),  # collapsed: no disagreement, the policy acts
        ([1.0, 1e6, 1e12], {"planner", "fallback"}),  # exploding: it thinks
        ([math.nan] * 3, {"fallback"}),  # NaN: it thinks, the planner fails, the fallback acts
    ],
    ids=["collapsed", "exploding", "nan"],
)
def test_collapsed_exploding_or_nan_disagreement_routes_the_agent(gains, sources) -> None:
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    model = Members(gains)
    planner = CEMPlanner(
        model, Task("scaled", None, None), space, SamplingConfig(horizon=5, population=32, elites=4)
    )
    agent = HybridAgent(Constant(), model, planner, DisagreementGate(0.1), space, AgentConfig(3))
    choice = agent.choose(np.array([0.3, -0.2]))
    assert choice.source in sources, choice.reason
    assert (choice.score > 0.1 or math.isnan(choice.score)) == (choice.source != "policy")
    assert space.contains(choice.action) and np.isfinite(choice.action).all()
    if choice.source == "fallback":
        assert "finite" in choice.reason
