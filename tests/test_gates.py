"""Gates: the threshold rule, calibration, and the constant and random gates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybrid.errors import ConfigError, InputError
from hybrid.gates import (
    AlwaysPlan,
    DisagreementGate,
    NeverPlan,
    RandomGate,
    calibrate,
    make_gate,
)
from tests.builders import proposal


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.2, 0.25, 0.5, 0.9, 1.0])
def test_calibrate_hits_the_target_rate_on_its_own_scores(rate) -> None:
    scores = np.random.default_rng(0).exponential(size=1000)
    threshold = calibrate(scores, rate)
    gate = DisagreementGate(threshold)
    share = np.mean([gate.decide(proposal([s])).use_planner for s in scores])
    assert share <= rate + 1e-12
    assert share >= rate - 1 / len(scores)


def test_calibrate_with_ties_never_exceeds_the_rate() -> None:
    scores = np.repeat([0.1, 0.2, 0.3, 0.4], 25)
    for rate in (0.1, 0.25, 0.3, 0.5):
        threshold = calibrate(scores, rate)
        assert np.mean(scores > threshold) <= rate
    assert calibrate(scores, 0.5) == pytest.approx(0.2)  # 50 scores above 0.2
    with pytest.raises(ConfigError):
        calibrate(scores, 1.5)
    with pytest.raises(InputError):
        calibrate([math.nan], 0.1)


def test_random_gate_plans_at_its_rate_reproducibly() -> None:
    gate, again = RandomGate(0.3, seed=1), RandomGate(0.3, seed=1)
    first = [gate.decide(proposal([0.0])).use_planner for _ in range(5000)]
    second = [again.decide(proposal([0.0])).use_planner for _ in range(5000)]
    assert first == second
    assert abs(np.mean(first) - 0.3) < 0.02
    with pytest.raises(ConfigError):
        RandomGate(1.5)


def test_constant_gates_and_names() -> None:
    assert AlwaysPlan().decide(proposal([0.0])).use_planner is True
    assert NeverPlan().decide(proposal([9.0])).use_planner is False
    assert isinstance(make_gate("disagreement", threshold=0.1), DisagreementGate)
    assert isinstance(make_gate("never"), NeverPlan)
    with pytest.raises(ConfigError, match="needs a threshold"):
        make_gate("disagreement")
    with pytest.raises(ConfigError, match="unknown gate"):
        make_gate("sometimes")
