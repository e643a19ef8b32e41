"""The training loop end to end (small), its checkpoints, resume, and the rebuilt agent."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from eval.evaluate import evaluate
from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint, write_checkpoint
from hybrid.errors import CheckpointCorruptError, CheckpointIncompatibleError, CheckpointWriteError
from tests.runs import TINY
from training.cli import main
from training.loop import Trainer

pytestmark = pytest.mark.timeout(300)


class RandomActor:
    def __init__(self, space: gym.Space) -> None:
        self.space = space
        space.seed(0)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.space.sample()

    def reset(self) -> None:
        pass


def test_trained_drone_agent_beats_a_random_policy_by_a_wide_margin(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)  # trained.agent stays unused for the next test
    hybrid = evaluate(agent, "hybrid/DroneAltitude-v0", episodes=4, seed=100)
    space = gym.make("hybrid/DroneAltitude-v0").action_space
    random = evaluate(RandomActor(space), "hybrid/DroneAltitude-v0", episodes=4, seed=100)
    assert hybrid.returns.mean() > 0.3 * random.returns.mean()  # returns are negative: 3x smaller cost
    calibration = read_checkpoint(trained.run).record["counters"]["calibration_steps"]
    assert 0 < calibration <= 200  # one calibration episode (a crash ends it early)
    assert trained.env_steps == 200 + 2 * 100 + calibration  # seed steps, two rounds, calibration


def test_checkpoint_rebuilds_the_agent_exactly(trained) -> None:
    loaded = HybridAgent.from_checkpoint(trained.run)
    env = gym.make("hybrid/DroneAltitude-v0")
    obs, _ = env.reset(seed=5)
    trained.agent.reset()
    for _ in range(30):
        expected, actual = trained.agent.choose(obs), loaded.choose(obs)
        assert expected.source == actual.source and expected.score == actual.score
        np.testing.assert_array_equal(expected.action, actual.action)
        obs, *_ = env.step(expected.action)


def test_a_run_stores_what_it_promises(trained) -> None:
    checkpoints = list_checkpoints(trained.run)
    assert [p.name for p in checkpoints] == ["iteration_0001", "iteration_0002", "iteration_0002_calibrated"]
    checkpoint = read_checkpoint(trained.run)
    record = checkpoint.record
    assert record["env_id"] == "hybrid/DroneAltitude-v0" and record["gate"]["threshold"] >= 0
    counters = record["counters"]
    assert counters["iteration"] == 2 and counters["episodes"] >= 3  # a crash starts another episode
    assert counters["env_steps"] == 400 + counters["calibration_steps"] == trained.env_steps
    assert len(checkpoint.arrays["buffer"]["obs"]) == 400
    assert set(record["versions"]) >= {"torch", "gymnasium", "proxsuite", "numpy"}
    assert (trained.run / "tensorboard").exists() is False  # only the CLI owns a writer


def test_truncated_flipped_or_non_finite_checkpoints_are_refused(trained, tmp_path) -> None:
    source = list_checkpoints(trained.run)[-1]
    for damage in ("truncate", "flip", "empty", "missing"):
        copy = tmp_path / damage
        copy.mkdir()
        for file in source.iterdir():
            (copy / file.name).write_bytes(file.read_bytes())
        target = copy / "policy.safetensors"
        data = target.read_bytes()
        if damage == "truncate":
            target.write_bytes(data[: len(data) // 2])
        elif damage == "flip":
            middle = len(data) // 2
            target.write_bytes(data[:middle] + bytes([data[middle] ^ 0x01]) + data[middle + 1 :])
        elif damage == "empty":
            target.write_bytes(b"")
        else:
            target.unlink()
        with pytest.raises(CheckpointCorruptError, match=r"policy\.safetensors"):
            HybridAgent.from_checkpoint(copy)
    state = read_checkpoint(source)
    poisoned = {k: v.clone() for k, v in state.tensors["policy"].items()}
    poisoned["heads.bias"][0, 0, 0] = float("nan")
    write_checkpoint(tmp_path / "nan", "iteration_0001", state.record, {**state.tensors, "policy": poisoned})
    with pytest.raises(CheckpointCorruptError, match="NaN or inf"):
        HybridAgent.from_checkpoint(tmp_path / "nan")


def test_a_newer_format_is_refused(trained, tmp_path) -> None:
    state = read_checkpoint(trained.run)
    path = write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(CheckpointIncompatibleError, match="upgrade hybrid"):
        HybridAgent.from_checkpoint(path)


def test_weights_are_never_unpickled(trained, monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", refuse)
    HybridAgent.from_checkpoint(trained.run)


def test_a_failed_write_leaves_the_previous_checkpoint_and_no_temporary(
    trained, tmp_path, monkeypatch
) -> None:
    state = read_checkpoint(trained.run)
    write_checkpoint(tmp_path, "iteration_0001", state.record, state.tensors)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(CheckpointWriteError, match="previous checkpoints are intact"):
        write_checkpoint(tmp_path, "iteration_0002", state.record, state.tensors)
    monkeypatch.undo()
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["iteration_0001"]
    HybridAgent.from_checkpoint(tmp_path)


def test_resume_after_an_interruption_ends_with_the_same_data(trained, tmp_path, monkeypatch) -> None:
    out = tmp_path / "interrupted"
    config = dataclasses.replace(TINY, out=str(out))
    calls = {"n": 0}
    original = Trainer._iterate

    def interrupt_second(self, state, bar):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, state, bar)

    monkeypatch.setattr(Trainer, "_iterate", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        Trainer(config).train()
    monkeypatch.undo()
    assert [p.name for p in list_checkpoints(out)] == ["iteration_0001"]
    resumed = Trainer(dataclasses.replace(TINY, resume=str(out))).train()
    assert resumed.env_steps == trained.env_steps
    expected, actual = read_checkpoint(trained.run), read_checkpoint(out)
    for name, array in expected.arrays["buffer"].items():
        np.testing.assert_array_equal(actual.arrays["buffer"][name], array, err_msg=name)
    assert actual.record["counters"] == expected.record["counters"]
    assert actual.record["gate"]["threshold"] == expected.record["gate"]["threshold"]


def test_resume_refuses_a_run_of_another_env(trained) -> None:
    other = dataclasses.replace(TINY, env="Pendulum-v1", resume=str(trained.run))
    with pytest.raises(CheckpointIncompatibleError, match=r"train\.env") as raised:
        Trainer(other).train()
    assert "spaces" in str(raised.value)


def test_cli_writes_tensorboard_and_the_result_table(tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    main(
        [
            "--env",
            "hybrid/DroneAltitude-v0",
            "--out",
            str(out),
            "--seed-steps",
            "100",
            "--iterations",
            "1",
            "--steps-per-iteration",
            "50",
            "--eval-episodes",
            "1",
            "--calibration-episodes",
            "1",
            "--no-progress",
            "--dynamics.hidden-size",
            "32",
            "--policy.hidden-size",
            "32",
            "--dynamics-fit.max-epochs",
            "5",
            "--policy-fit.max-epochs",
            "5",
            "--sampling.population",
            "40",
            "--sampling.elites",
            "4",
        ]
    )
    text = capsys.readouterr().out
    for row in ("policy alone", "planner always", "hybrid"):
        assert row in text
    assert any(Path(out / "tensorboard").iterdir())
    assert (out / "result.txt").read_text().strip() == text.strip()
    assert json.loads((out / "evaluation.json").read_text())["hybrid"]["returns"]


def test_cli_refuses_an_env_without_box_actions(tmp_path) -> None:
    with pytest.raises(SystemExit, match="must be a gymnasium Box"):
        main(["--env", "CartPole-v1", "--out", str(tmp_path / "cartpole"), "--no-progress"])
