"""Rows 28 and 29: training killed or interrupted, then loaded or resumed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid.checkpoint import list_checkpoints, read_checkpoint
from tests.runs import TINY
from training.loop import Trainer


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
