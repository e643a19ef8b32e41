"""Training under a constraint set (``hybrid-train --constraint NAME``, issue 37): every planner
of the run keeps it, the run's record stores it, and the loaded agent acts under it; a saved
constrained agent loads constrained, and a tampered record is refused."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

from hybrid.agent import HybridAgent
from hybrid.checkpoint import read_checkpoint
from hybrid.constraint_sets import CONSTRAINT_SETS, constraints_for
from hybrid.constraints import Constraints
from hybrid.episodes import evaluate
from hybrid.errors import CheckpointCorruptError, ConfigError
from hybrid.gates import AlwaysPlan
from hybrid.planners import PLANNERS, SamplingConfig, register_planner
from hybrid.training import Trainer
from hybrid.training.cli import report
from hybrid.training.loop import RoundEnd
from tests.reliability.test_untrusted_checkpoints import with_record
from tests.runs import TINY
from tests.test_registries import HoldPlanner

pytestmark = pytest.mark.timeout(300)

DRONE = "hybrid/DroneAltitude-v0"
SET = "vertical_speed_thrust_rate"


def test_a_run_under_a_constraint_plans_under_it_stores_it_and_loads_constrained(tmp_path) -> None:
    planners = []

    def seen(end: RoundEnd) -> None:  # the agent that acted in each round, as the run built it
        agent = end.agent()
        planners.append((agent.constraints, getattr(agent.planner, "constraints", None)))

    config = dataclasses.replace(
        TINY,
        out=str(tmp_path / "run"),
        constraint=SET,
        eval_episodes=2,
        env_kwargs={"max_episode_steps": 50},  # each round, the calibration and the table: short episodes
        sampling=SamplingConfig(population=32, elites=4, iterations=2, horizon=8),  # the wiring, cheaply
    )
    result = Trainer(config, callbacks=[seen]).train()
    expected = constraints_for(SET, gym.make(DRONE).unwrapped).to_record()
    assert len(planners) == 2 and all(
        agent is not None and planner is agent and agent.to_record() == expected
        for agent, planner in planners
    )
    record = read_checkpoint(tmp_path / "run").record
    assert record["constraints"] == {**expected, "objective": "planner"}
    assert record["train"]["constraint"] == SET
    # every agent row of the final table counts its violations, and the table says so
    assert all(report.violations is not None for report in result.evaluations.values())
    assert "under the run's constraints, violating steps per episode: policy alone" in report(result)
    result.save(report(result))
    evaluation = json.loads((tmp_path / "run" / "evaluation.json").read_text())
    assert {"violating_steps_mean", "violating_episodes", "largest_violation"} <= set(evaluation["hybrid"])
    # the loaded agent acts under the set: whatever chose an action, its rate bound holds
    loaded = HybridAgent.from_checkpoint(tmp_path / "run")  # its env: 50 steps, as trained
    assert loaded.constraints is not None and loaded.constraints.to_record() == expected
    assert (
        loaded.constraint_objective == "planner" and getattr(loaded.planner, "constraints", None) is not None
    )
    rates_only = constraints_for("thrust_rate", gym.make(DRONE).unwrapped)
    played = evaluate(loaded, DRONE, 2, seed=7, constraints=rates_only, max_steps=40)
    assert played.violations is not None and played.violations.tolist() == [0, 0]
    # planning on every step (sampled sequences jump by far more than 1 N a step) it keeps the
    # bound too, and the same agent freed of the set breaks it: the bound is the set's
    loaded.gate = AlwaysPlan()
    planned = evaluate(loaded, DRONE, 2, seed=7, constraints=rates_only, max_steps=40)
    assert planned.violations is not None and planned.violations.tolist() == [0, 0]
    loaded.constrain(None)
    free = evaluate(loaded, DRONE, 2, seed=7, constraints=rates_only, max_steps=40)
    assert free.violations is not None and free.violations.sum() > 0


def test_a_set_the_run_cannot_train_under_is_refused_before_anything_is_written(
    tmp_path, monkeypatch
) -> None:
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="unknown constraint set 'nothing'"):
        Trainer(dataclasses.replace(TINY, out=str(out), constraint="nothing"))
    with pytest.raises(ConfigError, match="is for InvertedPendulum-v5"):
        Trainer(dataclasses.replace(TINY, out=str(out), constraint="cart_position"))
    with pytest.raises(ConfigError, match="--constraint must name"):
        dataclasses.replace(TINY, out=str(out), constraint="")

    def with_function(env: gym.Env) -> Constraints:
        speed = constraints_for("vertical_speed", env)
        return dataclasses.replace(speed, name="with_function", state_functions=(lambda s: s[..., 0] - 9.0,))

    monkeypatch.setitem(CONSTRAINT_SETS, "tests_with_function", with_function)  # registered for this test
    with pytest.raises(ConfigError, match="a record cannot hold"):
        Trainer(dataclasses.replace(TINY, out=str(out), constraint="tests_with_function"))
    register_planner("tests_hold", HoldPlanner, HoldPlanner)  # a planner of one's own, without constrain
    try:
        with pytest.raises(ConfigError, match="'tests_hold' planner takes no constraints"):
            Trainer(
                dataclasses.replace(TINY, out=str(out), constraint="vertical_speed", planner="tests_hold")
            )
    finally:
        PLANNERS.pop("tests_hold")
    assert not out.exists()


def test_a_saved_constrained_agent_loads_under_its_set_and_a_tampered_set_is_refused(
    trained, tmp_path
) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    constraints = constraints_for(SET, gym.make(DRONE).unwrapped)
    agent.constrain(constraints, "filter")
    folder = agent.save(tmp_path / "agent")
    loaded = HybridAgent.load(folder)
    assert loaded.constraints is not None and loaded.constraints.to_record() == constraints.to_record()
    assert loaded.constraint_objective == "filter" and getattr(loaded.planner, "objective", None) == "filter"
    obs, _ = gym.make(DRONE).reset(seed=1)
    np.testing.assert_array_equal(loaded.act(obs), agent.act(obs))  # the same agent, decision for decision
    record = json.loads((folder / "record.json").read_text())
    for field, value, named in (
        ("objective", "best", "constraints.objective"),
        ("du_max", [-1.0], "du_max"),
        ("y_min", ["low"], "y_min"),
        ("output_matrix", [[1.0, 0.0]], "output_matrix"),
    ):
        tampered = {**record["constraints"], field: value}  # then re-hashed, as an attacker would
        with_record(folder, lambda stored, tampered=tampered: stored.update(constraints=tampered))
        with pytest.raises(CheckpointCorruptError, match=named):
            HybridAgent.load(folder)
