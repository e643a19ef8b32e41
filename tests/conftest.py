"""Fixtures shared by test modules: one small trained run, trained once per session."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import pytest

from hybrid.envs.perturb import VARIANTS, variant
from hybrid.eval import ceiling
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.device import set_threads
from hybrid.training import Trainer, TrainResult
from tests.runs import TINY, TINY_VALUE

# One torch thread for the whole session, as training sets it: with torch's default two, the slow
# end-to-end planning tests ran many times slower whenever another process shared the 2 cores (the
# first training fixture used to switch to one thread part-way through the fast suite).
set_threads(1)

RUN_FIRST = (
    "tests/test_critic_end_to_end.py",
    "tests/test_value_end_to_end.py",
    "tests/test_learned_planning.py::test_pendulum_ensemble",
    "tests/test_learned_planning.py::test_drone_ensemble",
)
"""Collected first, in this order: the longest slow tests (the critic's end-to-end runs, 530 s
with two other trainings on the 2 cores; the value's, 200-220 s alone in the CI rehearsals of
2026-12-21), the pendulum's planning test (85-95 s) and the drone's (about 45 s); the README's
quick start (95-115 s) and the smoke preset's (about 45 s) follow in file order. ``pytest -n 2
--dist loadgroup`` deals tests out one at a time to each worker in turn until each holds two,
then the next to the first worker left with one: the critic's run shares its worker with the
pendulum's, and the other worker plays the value's, the drone's, the quick start and the smoke
preset. (With only the value test moved first it shared a worker with the pendulum's and the
slow suite took 375 s on CI's two cores, against 256-284 s when it moved the others too.)"""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Move the tests of :data:`RUN_FIRST` to the front, in its order (a stable sort: the rest
    keep theirs)."""

    def rank(item: pytest.Item) -> int:
        matches = [n for n, prefix in enumerate(RUN_FIRST) if item.nodeid.startswith(prefix)]
        return matches[0] if matches else len(RUN_FIRST)

    items.sort(key=rank)


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> TrainResult:
    """The drone trained with :data:`TINY` (about 5 s)."""
    out = tmp_path_factory.mktemp("run")
    return Trainer(dataclasses.replace(TINY, out=str(out))).train()


@pytest.fixture(scope="session")
def trained_with_value(tmp_path_factory) -> TrainResult:
    """The drone trained with :data:`TINY_VALUE`: the same, with the learned value."""
    out = tmp_path_factory.mktemp("run_with_value")
    return Trainer(dataclasses.replace(TINY_VALUE, out=str(out))).train()


@pytest.fixture(scope="module")
def drone() -> gym.Env:
    return gym.make("hybrid/DroneAltitude-v0")


@pytest.fixture(scope="module")
def exact(drone) -> LinearDynamics:
    return LinearDynamics(drone.unwrapped.observation_model())


@pytest.fixture
def short_wind(monkeypatch) -> str:
    """``hybrid/DroneAltitudeWind-v0`` cut to 60 steps, the downdraft from step 30, registered as a
    changed world for the test (studies and sweeps of the changed world play whole episodes: the
    registered 200 steps took a minute of the fast suite for ``hybrid-eval --perturb`` alone)."""
    env_id = "tests/DroneAltitudeWindShort-v0"
    if env_id not in gym.registry:
        gym.register(env_id, "hybrid.envs.perturb:drone_wind", max_episode_steps=60, kwargs={"at_step": 30})
    world = variant("hybrid/DroneAltitudeWind-v0")
    monkeypatch.setitem(
        VARIANTS, env_id, dataclasses.replace(world, env_id=env_id, change_step=30, max_episode_steps=60)
    )
    monkeypatch.setitem(ceiling.WORLDS, env_id, ceiling.WORLDS[world.env_id])  # its exact model
    return env_id
