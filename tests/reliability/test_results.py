"""Rows 40-43: no result lost, none wrong. Outputs checked before the work, sweep rows kept as
they finish, the table printed before any file, atomic result files; calibration and
evaluation under training's env-fault rule, NaN never averaged; one agent per thread;
repeated seeds refused."""

from __future__ import annotations

import dataclasses
import errno
import json
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import hybrid.eval.cli as hybrid_eval
import hybrid.eval.sweep as sweep_module
import hybrid.outputs as outputs
import hybrid.training.cli as hybrid_train
from hybrid.agent import HybridAgent
from hybrid.checkpoint import read_checkpoint
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.episodes import evaluate
from hybrid.errors import ConcurrentUseError, ConfigError, EnvFailureError, HybridError
from hybrid.eval.sweep import SweepConfig
from hybrid.training import Trainer, TrainResult
from tests.reliability.test_env_faults import FaultyDrone, register
from tests.runs import TINY

pytestmark = pytest.mark.timeout(180)
SMALL_SWEEP = [
    "--gates",
    "disagreement",
    "--rates",
    "0.5",
    "--seeds",
    "0",
    "1",
    "--episodes",
    "1",
    "--calibration-episodes",
    "1",
]
SMALL_SWEEP += ["--workers", "1", "--no-progress"]


@pytest.mark.reliability(40)
def test_hybrid_eval_refuses_an_unwritable_out_before_the_work(trained, tmp_path, monkeypatch) -> None:
    def never(*args, **kwargs):
        raise AssertionError("the sweep ran although its results could not be saved")

    monkeypatch.setattr(hybrid_eval, "sweep", never)
    blocked = tmp_path / "a_file"
    blocked.write_text("not a folder")
    for flag in ([], ["--oracle"]):
        with pytest.raises(SystemExit, match="cannot write into"):
            hybrid_eval.main(
                ["--run", str(trained.run), "--out", str(blocked / "sweep"), *flag, *SMALL_SWEEP]
            )


@pytest.mark.reliability(40)
def test_a_crash_mid_sweep_keeps_the_finished_rows(trained, tmp_path, monkeypatch) -> None:
    run_cell, calls = sweep_module.run_cell, [0]

    def crashing(cell):
        calls[0] += 1
        if calls[0] == 3:
            raise MemoryError("the machine ran out of memory")
        return run_cell(cell)

    monkeypatch.setattr(sweep_module, "run_cell", crashing)
    out = tmp_path / "sweep"
    with pytest.raises(MemoryError):
        hybrid_eval.main(["--run", str(trained.run), "--out", str(out), *SMALL_SWEEP])
    rows = [json.loads(line) for line in (out / hybrid_eval.PARTIAL_ROWS).read_text().splitlines()]
    assert [row["seed"] for row in rows] == [0, 1]  # the two cells that finished
    assert not (out / "sweep.csv").exists()


@pytest.mark.reliability(40)
def test_a_full_disk_at_the_end_still_prints_the_table_and_keeps_the_rows(
    trained, tmp_path, monkeypatch, capsys
) -> None:
    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(hybrid_eval, "write_rows", full_disk)
    out = tmp_path / "sweep"
    with pytest.raises(SystemExit, match="the table above is the sweep's result") as exited:
        hybrid_eval.main(["--run", str(trained.run), "--out", str(out), *SMALL_SWEEP])
    assert "No space left" in str(exited.value.code)
    printed = capsys.readouterr().out
    assert "disagreement" in printed and "always" in printed
    rows = (out / hybrid_eval.PARTIAL_ROWS).read_text().splitlines()
    assert len(rows) == 2 * 1 + 2 * 2 + 2  # gate cells, never / always, matched controls


@pytest.mark.reliability(40)
def test_hybrid_train_prints_the_table_first_and_never_leaves_a_partial_result_file(
    trained, tmp_path, monkeypatch, capsys
) -> None:
    out = tmp_path / "run"
    finished = TrainResult(out, trained.agent, 400, {})
    monkeypatch.setattr(Trainer, "train", lambda self: finished)
    replace = outputs.os.replace

    def full_disk(source, target):
        if Path(target).name == "evaluation.json":
            raise OSError(errno.ENOSPC, "No space left on device")
        replace(source, target)

    monkeypatch.setattr(outputs.os, "replace", full_disk)
    with pytest.raises(SystemExit, match="the table above is the result"):
        hybrid_train.main(["--out", str(out), "--no-progress"])
    assert "planner share" in capsys.readouterr().out
    assert not (out / "evaluation.json").exists()
    assert [p.name for p in out.iterdir() if p.name.startswith(".evaluation")] == []


class NanRewardDrone(FaultyDrone):
    """The drone, with a NaN reward on the instance's steps in ``faults``."""

    def step(self, action):
        self.count += 1
        obs, reward, terminated, truncated, info = super(FaultyDrone, self).step(action)
        bad = self.count in self.faults or (self.first_fault is not None and self.count >= self.first_fault)
        return obs, float("nan") if bad else reward, terminated, truncated, info


@pytest.mark.reliability(41)
def test_a_nan_reward_in_evaluation_is_a_fault_never_averaged(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run, gate="never")
    once = register("NanRewardOnce", NanRewardDrone, faults=(5,))
    report = evaluate(agent, once, 3, seed=0, lockstep=1)  # one env instance: its 5th step is NaN
    assert report.faults == 1 and len(report.returns) == 2
    assert np.isfinite(report.returns).all() and report.metrics()["eval/faults"] == 1.0
    clean = evaluate(agent, "hybrid/DroneAltitude-v0", 3, seed=0, lockstep=1)
    assert np.allclose(report.returns, clean.returns[1:])  # the same start states, the faulted one left out
    always = register("NanRewardAlways", NanRewardDrone, first_fault=1)
    with pytest.raises(EnvFailureError, match="faulted in all 3 evaluation episodes"):
        evaluate(agent, always, 3, seed=0)


class FaultyInCalibration(FaultyDrone):
    """:class:`FaultyDrone` once reset with a calibration seed (training's are below 500,000;
    its calibration episodes' at or above): faults count the steps since the first such reset."""

    def __init__(self, **faults) -> None:
        super().__init__(**faults)
        self.calibrating = False

    def reset(self, *, seed=None, options=None):
        if seed is not None and seed >= 500_000 and not self.calibrating:
            self.calibrating, self.count = True, 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if not self.calibrating:
            return DroneAltitudeEnv.step(self, action)
        return super().step(action)


@pytest.mark.reliability(41)
def test_an_env_that_raises_during_calibration_follows_the_fault_rule(tmp_path) -> None:
    """The calibration episodes (policy-only, then the hybrid's) run on the episode runner: a
    raising step ends only its episode and calibration goes on; an env that never steps stops
    training with :class:`EnvFailureError`."""
    env_id = register("CalibrationFault", FaultyInCalibration, faults=(5, 30))
    config = dataclasses.replace(TINY, env=env_id, out=str(tmp_path / "run"), hybrid_calibration_rounds=1)
    result = Trainer(config).train()
    record = read_checkpoint(result.run, parts=()).record
    # Each calibration env raises at its 5th and 30th step; each faulted episode is replaced by
    # one from the next seed: 5 + 25 + 200 steps, for the policy-only and the hybrid episode.
    assert record["counters"]["calibration_steps"] == 2 * (5 + 25 + 200)
    assert np.isfinite(record["gate"]["threshold"])
    always = register("CalibrationBroken", FaultyInCalibration, first_fault=1)
    # one round reaches the calibration, where this env never steps
    broken = dataclasses.replace(config, env=always, out=str(tmp_path / "broken"), iterations=1)
    with pytest.raises(EnvFailureError, match="3 steps in a row"):
        Trainer(broken).train()


@pytest.mark.reliability(42)
def test_one_agent_refuses_a_second_thread(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    obs, _ = gym.make("hybrid/DroneAltitude-v0").reset(seed=0)
    agent.reset()
    agent.act(obs)
    errors: list[BaseException] = []

    def other_thread(steps: list) -> None:
        try:
            steps.append(agent.act(obs))
        except BaseException as error:
            errors.append(error)

    thread = threading.Thread(target=other_thread, args=([],))
    thread.start()
    thread.join()
    assert len(errors) == 1 and isinstance(errors[0], ConcurrentUseError)
    assert "one agent per thread" in str(errors[0])
    handed_over: list = []
    thread = threading.Thread(target=lambda: (agent.reset(), other_thread(handed_over)))
    thread.start()
    thread.join()
    assert len(handed_over) == 1 and agent.action_space.contains(handed_over[0])  # reset hands it over


@pytest.mark.reliability(42)
def test_two_threads_racing_on_one_agent_get_actions_or_the_documented_error(trained) -> None:
    agent = HybridAgent.from_checkpoint(trained.run)
    obs, _ = gym.make("hybrid/DroneAltitude-v0").reset(seed=0)
    outcomes: list[object] = []

    def play() -> None:
        for _ in range(30):
            try:
                agent.reset()
                outcomes.append(agent.act(obs))
            except HybridError as error:
                outcomes.append(error)

    threads = [threading.Thread(target=play) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(outcomes) == 60
    for outcome in outcomes:
        assert isinstance(outcome, ConcurrentUseError) or agent.action_space.contains(outcome)


@pytest.mark.reliability(43)
def test_repeated_seeds_are_refused(trained, tmp_path, capsys) -> None:
    with pytest.raises(ConfigError, match=r"seeds \[0\] are repeated"):
        SweepConfig(seeds=(0, 0))
    with pytest.raises(SystemExit) as exited:
        hybrid_eval.main(["--run", str(trained.run), "--out", str(tmp_path), "--seeds", "0", "0"])
    assert exited.value.code != 0 and "fakes statistical power" in str(exited.value.code)
