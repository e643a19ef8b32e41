"""The run record: HybridAgent.save/load round trips, and format-1 checkpoints still load."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid import HybridAgent
from hybrid.checkpoint import FORMAT_VERSION, read_checkpoint
from hybrid.errors import CheckpointCorruptError, ConfigError
from hybrid.gates import (
    AlwaysPlan,
    Budget,
    BudgetedGate,
    DisagreementGate,
    RandomGate,
    ValueDisagreementGate,
    calibrate,
)
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.models.value import ValueConfig, ValueEnsemble
from hybrid.planners import PLAIN_CEM, CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.record import migrate, read_record
from hybrid.tasks import task_for
from hybrid.training import Trainer
from hybrid.training.run_state import stored_config
from tests.runs import TINY

pytestmark = pytest.mark.timeout(120)

FIXTURE = Path(__file__).parent / "fixtures"


def drone_states(count: int) -> np.ndarray:
    """``(count, 3)`` drone observations along random-thrust episodes."""
    env = gym.make("hybrid/DroneAltitude-v0")
    env.action_space.seed(1)
    states, (obs, _) = [], env.reset(seed=1)
    while len(states) < count:
        states.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset(seed=len(states))
    return np.array(states, dtype=np.float32)


def hand_built(planner: str, gate_name: str) -> HybridAgent:
    """An untrained agent made of hybrid's parts, as the README builds one."""
    env = gym.make("hybrid/DroneAltitude-v0")
    torch.manual_seed(0)
    S, A = env.observation_space.shape[0], env.action_space.shape[0]
    model = EnsembleDynamics(S, A, EnsembleConfig(ensemble_size=3, hidden_size=32, hidden_layers=2))
    low, high = torch.as_tensor(env.action_space.low), torch.as_tensor(env.action_space.high)
    policy = Policy(S, low, high, PolicyConfig(heads=2, hidden_size=16))
    value = ValueEnsemble(S, ValueConfig(ensemble_size=2, hidden_size=8))
    if planner == "cem":
        chosen = CEMPlanner(
            model,
            task_for(env),
            env.action_space,
            SamplingConfig(population=40, elites=4, iterations=2, seed=3),
            value,
        )
    else:
        chosen = QPPlanner(
            model, task_for(env), env.action_space, QPPlannerConfig(horizon=5, sqp_iterations=2), value
        )
    agent = HybridAgent(policy, model, chosen, RandomGate(0.3, seed=5), env.action_space, value=value)
    if gate_name == "random":
        return agent
    if gate_name == "budgeted":
        agent.gate = BudgetedGate(DisagreementGate(0.0), Budget(0.3, window=50, cap=(2, 5), seed=7))
        return agent
    scorer = {"disagreement": DisagreementGate, "value_disagreement": ValueDisagreementGate}[gate_name]
    scores = [scorer(0.0).decide(agent.propose(obs)).score for obs in drone_states(100)]
    agent.gate = scorer(calibrate(np.array(scores), 0.5))  # plans on about half of the states
    return agent


@pytest.mark.parametrize(
    ("planner", "gate"),
    [("cem", "disagreement"), ("cem", "random"), ("qp", "value_disagreement"), ("cem", "budgeted")],
)
def test_a_hand_built_agent_round_trips_with_identical_actions(tmp_path, planner, gate) -> None:
    """Saved before it acts and loaded: the same actions on 100 observations, planned steps
    included (the planner's and a random gate's streams start from their seeds in both)."""
    agent = hand_built(planner, gate)
    agent.save(tmp_path / "agent")
    loaded = HybridAgent.load(tmp_path / "agent")
    sources = []
    for obs in drone_states(100):
        first, second = agent.choose(obs), loaded.choose(obs)
        np.testing.assert_array_equal(first.action, second.action)
        assert first.source == second.source
        sources.append(first.source)
    assert "planner" in sources and "policy" in sources  # both systems were compared
    record = read_record(read_checkpoint(tmp_path / "agent"))
    assert record.kind == "agent"
    if gate == "budgeted":
        assert isinstance(loaded.gate, BudgetedGate) and loaded.gate.budget == agent.gate.budget
        assert record.gate.budget == Budget(0.3, window=50, cap=(2, 5), seed=7)


def test_save_replaces_an_agent_but_never_a_users_folder(tmp_path) -> None:
    agent = hand_built("cem", "disagreement")
    agent.save(tmp_path / "agent")
    agent.save(tmp_path / "agent")  # a second save replaces the first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ConfigError, match="not a hybrid checkpoint folder"):
        agent.save(tmp_path / "mine")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_what_cannot_be_saved_is_refused_with_the_reason(tmp_path) -> None:
    agent = hand_built("cem", "disagreement")
    agent.planner = CEMPlanner(agent.model, agent.planner.scorer.task, agent.action_space)  # no value
    with pytest.raises(ConfigError, match="plans without the agent's value"):
        agent.save(tmp_path / "a")
    agent = hand_built("cem", "disagreement")
    agent.gate = type("MyGate", (), {"decide": lambda self, proposal: None})()
    with pytest.raises(ConfigError, match="cannot save a MyGate"):
        agent.save(tmp_path / "b")
    with pytest.raises(ConfigError, match="spaces are not those of 'Pendulum-v1'"):
        hand_built("cem", "disagreement").save(tmp_path / "c", env_id="Pendulum-v1")


def test_a_format_1_run_loads_and_acts_as_it_did() -> None:
    """The fixture was written by hybrid 0.2.0 (format 1, no ``kind``): it is migrated on read,
    and its agent acts exactly as it did then (policy and planner actions recorded then)."""
    run = FIXTURE / "run_v1"
    checkpoint = read_checkpoint(run)
    assert checkpoint.format_version == 1 < FORMAT_VERSION and "kind" not in checkpoint.record
    record = read_record(checkpoint)
    assert record.kind == "run" and record.counters is not None and record.train["use_value"]
    expected = json.loads((FIXTURE / "run_v1_actions.json").read_text())
    obs = np.array(expected["obs"], dtype=np.float32)
    never = HybridAgent.from_checkpoint(run, gate="never")
    always = HybridAgent.from_checkpoint(run, gate=AlwaysPlan())
    np.testing.assert_array_equal([never.act(o) for o in obs], np.array(expected["policy"], np.float32))
    np.testing.assert_array_equal([always.act(o) for o in obs], np.array(expected["planner"], np.float32))


def test_sampling_settings_written_before_icem_keep_plain_cem() -> None:
    """A record's sampling settings without the iCEM fields (any record written before them)
    read back as plain CEM, whatever today's defaults; written ones are kept as they are."""
    record = read_record(read_checkpoint(FIXTURE / "run_v1"))
    stored = record.planner.sampling
    assert (stored.noise_exponent, stored.population_decay, stored.keep_elites) == (0.0, 1.0, 0.0)
    assert (stored.shift_elites, stored.policy_sequences) == (False, 0)
    assert record.train["sampling"]["policy_sequences"] == 0
    written = {"planner": {"sampling": {"policy_sequences": 5}}, "train": {"sampling": {}}}
    migrated = migrate(written, FORMAT_VERSION)
    assert migrated["planner"]["sampling"] == {**PLAIN_CEM, "policy_sequences": 5}
    assert migrated["train"]["sampling"] == PLAIN_CEM


def test_a_format_1_run_resumes(tmp_path) -> None:
    """``--resume`` of a format-1 run (with one more round) trains on and writes format 2,
    keeping the run's settings and recording the change."""
    run = tmp_path / "run"
    shutil.copytree(FIXTURE / "run_v1", run)
    stored = stored_config(run)
    assert stored.iterations == read_record(read_checkpoint(run)).train["iterations"]
    longer = dataclasses.replace(stored, iterations=stored.iterations + 1, allow_changes=True)
    newest = read_checkpoint(Trainer(longer).train().run)
    assert newest.format_version == FORMAT_VERSION and newest.record["kind"] == "run"
    assert read_record(newest).changes[-1]["field"] == "iterations"


def test_an_agent_folder_is_not_a_run_to_resume(tmp_path) -> None:
    hand_built("cem", "disagreement").save(tmp_path / "checkpoints" / "iteration_0001")
    with pytest.raises(CheckpointCorruptError, match="an agent saved alone, not a run"):
        Trainer(dataclasses.replace(TINY, resume=str(tmp_path))).train()
