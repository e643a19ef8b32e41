"""The planner and gate-signal registries: a new planner or signal is one class plus one
registration, and every part of hybrid (the CLIs, training, the record, the sweep) takes it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import pytest
import torch

from hybrid import HybridAgent
from hybrid.core import GateDecision, Plan, Proposal
from hybrid.errors import ConfigError
from hybrid.eval.cli import main as eval_main
from hybrid.eval.sweep import SweepConfig, sweep
from hybrid.gates import SIGNALS, checked_threshold, make_gate, register_signal
from hybrid.planners import PLANNERS, register_planner
from hybrid.training import Trainer
from hybrid.training.cli import parse
from tests.runs import TINY

pytestmark = pytest.mark.timeout(300)


class HoldPlanner:
    """Plans the proposal's actions unchanged (the box middle without one): a toy System 2."""

    def __init__(self, model, task, action_space, sampling, qp, value) -> None:
        self.low, self.high = torch.as_tensor(action_space.low), torch.as_tensor(action_space.high)
        self.horizon, self.scorer = sampling.horizon, None

    def plan(self, obs: torch.Tensor, proposal: Proposal | None = None) -> Plan:
        if proposal is not None:
            actions = proposal.actions.clone()
        else:
            actions = ((self.low + self.high) / 2).expand(self.horizon, -1).clone()
        return Plan(actions, 0.0, True, "", {"planner/ms": 0.0})

    def reset(self, rows=None) -> None:
        pass


@dataclasses.dataclass(frozen=True)
class FirstActionGate:
    """Plans when the proposal's first action is above ``threshold``: a toy gate signal."""

    threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))

    def decide(self, proposal: Proposal) -> GateDecision:
        score = float(proposal.actions[0].abs().sum())
        return GateDecision(not score <= self.threshold, score)


@pytest.fixture
def registered() -> Iterator[None]:
    register_planner("hold", HoldPlanner, HoldPlanner)
    register_signal("first_action", FirstActionGate)
    try:
        yield
    finally:
        del PLANNERS["hold"], SIGNALS["first_action"]


def test_registered_names_are_in_the_clis_and_taken_names_are_refused(registered, capsys) -> None:
    with pytest.raises(SystemExit):
        parse(["--help"])
    shown = capsys.readouterr().out
    assert "hold" in shown and "first_action" in shown
    with pytest.raises(SystemExit):
        eval_main(["--help"])
    shown = capsys.readouterr().out
    assert "hold" in shown and "first_action" in shown
    config = parse(["--planner", "hold", "--gate", "first_action"])
    assert (config.planner, config.gate) == ("hold", "first_action")
    assert isinstance(make_gate("first_action", threshold=1.0), FirstActionGate)
    with pytest.raises(ConfigError, match="is taken"):
        register_planner("cem", HoldPlanner, HoldPlanner)
    with pytest.raises(ConfigError, match="one of hybrid's own gates"):
        register_signal("random", FirstActionGate)
    with pytest.raises(ConfigError, match="--planner must be one of"):
        dataclasses.replace(TINY, planner="unregistered")


def test_a_run_trains_saves_loads_and_sweeps_with_a_registered_planner_and_signal(
    registered, tmp_path
) -> None:
    config = dataclasses.replace(TINY, out=str(tmp_path / "run"), planner="hold", gate="first_action")
    result = Trainer(config).train()
    agent = HybridAgent.from_checkpoint(result.run)
    assert isinstance(agent.planner, HoldPlanner) and isinstance(agent.gate, FirstActionGate)
    agent.save(tmp_path / "agent", env_id="hybrid/DroneAltitude-v0")  # the toy has no task
    loaded = HybridAgent.load(tmp_path / "agent")
    assert isinstance(loaded.planner, HoldPlanner) and loaded.gate == agent.gate
    small = SweepConfig(
        gates=("first_action",), rates=(0.5,), seeds=(0, 1), episodes=1, calibration_episodes=1, workers=1
    )
    rows = sweep(result.run, small, show_progress=False)
    gates = sorted({row["gate"] for row in rows})
    assert gates == ["always", "first_action", "never", "random@first_action"]
    assert all(math.isfinite(row["return_mean"]) for row in rows)
