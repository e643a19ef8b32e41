"""Rows 17 and 18: ensemble variance that explodes, collapses or is NaN, and bad gate thresholds."""

from __future__ import annotations

import math

import pytest
import torch

from hybrid.errors import ConfigError, InputError
from hybrid.gates import (
    DisagreementGate,
    PolicyDisagreementGate,
)
from models import EnsembleDynamics
from tests.builders import proposal
from tests.test_dynamics import SMALL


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


@pytest.mark.parametrize("bad", [math.nan, -0.1, math.inf, -math.inf])
def test_bad_thresholds_are_config_errors(bad) -> None:
    for make in (DisagreementGate, PolicyDisagreementGate):
        with pytest.raises(ConfigError, match="finite and >= 0"):
            make(bad)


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
