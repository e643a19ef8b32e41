"""Fixtures shared by test modules: one small trained run, trained once per session."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import pytest

from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.device import set_threads
from hybrid.training.loop import Trainer, TrainResult
from tests.runs import TINY, TINY_VALUE

# One torch thread for the whole session, as training sets it: with torch's default two, the slow
# end-to-end planning tests ran many times slower whenever another process shared the 2 cores (the
# first training fixture used to switch to one thread part-way through the fast suite).
set_threads(1)

LONGEST_FIRST = ("tests/test_value_end_to_end.py",)
"""Modules whose tests take longest (the value's end-to-end run: two training runs, ~3.5 min):
collected first, so that a worker of ``pytest -n 2`` starts them at once and the other worker
plays the rest meanwhile (collected last, it started after the others: the slow suite took
360 s on CI's two cores, the value test alone about 220)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Move the tests of :data:`LONGEST_FIRST` to the front (a stable sort: the rest keep their
    order)."""
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in LONGEST_FIRST)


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
