"""Env faults during training: an env that raises, returns NaN, or speaks the old gym API."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from hybrid.checkpoint import list_checkpoints, read_checkpoint
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.errors import ConfigError, EnvFailureError
from hybrid.training import Trainer
from tests.runs import TINY

pytestmark = pytest.mark.timeout(300)


class FaultyDrone(DroneAltitudeEnv):
    """The drone, raising (``mode="raise"``) or returning a NaN observation (``"nan"``) on the
    instance's steps in ``faults`` (counted from 1; a fault step does not advance the drone)."""

    def __init__(
        self, faults: tuple[int, ...] = (), first_fault: int | None = None, mode: str = "raise"
    ) -> None:
        super().__init__()
        self.faults, self.first_fault, self.mode, self.count = set(faults), first_fault, mode, 0

    def step(self, action):
        self.count += 1
        if self.count in self.faults or (self.first_fault is not None and self.count >= self.first_fault):
            if self.mode == "raise":
                raise RuntimeError(f"simulator crashed at step {self.count}")
            obs, reward, terminated, truncated, info = super().step(action)
            return np.full_like(obs, np.nan), reward, terminated, truncated, info
        return super().step(action)


class OldApiDrone(DroneAltitudeEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated or truncated, info


class IntFlagDrone(DroneAltitudeEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, int(terminated), truncated, info


def register(name: str, entry_point, **kwargs) -> str:
    env_id = f"hybrid-test/{name}-v0"
    gym.register(id=env_id, entry_point=entry_point, max_episode_steps=200, kwargs=kwargs)
    return env_id


def train(env_id: str, tmp_path, metrics: list | None = None):
    config = dataclasses.replace(TINY, env=env_id, out=str(tmp_path / env_id.replace("/", "_")))
    log = (lambda values, step: metrics.append(values)) if metrics is not None else None
    return Trainer(config, log).train()


@pytest.mark.reliability(19)
def test_an_env_that_raises_once_ends_that_episode_and_training_goes_on(tmp_path) -> None:
    env_id = register("RaisesOnce", FaultyDrone, faults=(260,))  # inside the first round
    metrics: list[dict[str, float]] = []
    result = train(env_id, tmp_path, metrics)
    assert sum(m.get("rollout/env_faults", 0.0) for m in metrics) == 1.0
    buffer = read_checkpoint(result.run).arrays["buffer"]
    assert len(buffer["obs"]) == 399  # the step that raised left no transition
    # the transition just before the fault ends its episode as truncated
    assert buffer["truncated"][259 - 1] or buffer["terminated"][259 - 1]


@pytest.mark.reliability(19)
def test_an_env_that_keeps_raising_stops_training_after_the_last_saved_round(tmp_path) -> None:
    env_id = register("RaisesForever", FaultyDrone, first_fault=320)  # from the second round on
    with pytest.raises(EnvFailureError, match=r"3 steps in a row.*--resume"):
        train(env_id, tmp_path)
    run = tmp_path / env_id.replace("/", "_")
    assert [p.name for p in list_checkpoints(run)] == ["iteration_0001"]


@pytest.mark.reliability(20)
def test_nan_observations_are_rejected_and_counted(tmp_path) -> None:
    env_id = register("NaNOnce", FaultyDrone, faults=(250, 280), mode="nan")
    metrics: list[dict[str, float]] = []
    result = train(env_id, tmp_path, metrics)
    assert sum(m.get("rollout/rejected_steps", 0.0) for m in metrics) == 2.0
    buffer = read_checkpoint(result.run).arrays["buffer"]
    assert np.isfinite(buffer["obs"]).all() and np.isfinite(buffer["next_obs"]).all()


@pytest.mark.reliability(21)
@pytest.mark.parametrize(("env", "message"), [(OldApiDrone, "old gym API"), (IntFlagDrone, "must be a bool")])
def test_old_api_and_non_bool_flags_are_refused_up_front(tmp_path, env, message) -> None:
    env_id = register(env.__name__, env)
    with pytest.raises(ConfigError, match=message):
        train(env_id, tmp_path)


@pytest.mark.reliability(19)
def test_a_fault_in_the_random_seed_steps_is_survived_too(tmp_path) -> None:
    env_id = register("RaisesEarly", FaultyDrone, faults=(50,))
    result = train(env_id, tmp_path)
    assert len(read_checkpoint(result.run).arrays["buffer"]["obs"]) == 399
