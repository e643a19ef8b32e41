"""``hybrid-train --preset smoke``: the whole pipeline end to end, as a user checks a set-up."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hybrid import HybridAgent

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_the_smoke_preset_trains_evaluates_and_saves_a_loadable_run(tmp_path) -> None:
    train = Path(sys.executable).with_name("hybrid-train")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    started = time.perf_counter()
    done = subprocess.run(
        [str(train), "--preset", "smoke", "--out", str(tmp_path / "run"), "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=280,
    )
    seconds = time.perf_counter() - started
    assert done.returncode == 0, done.stderr[-2000:]
    print(f"hybrid-train --preset smoke: {seconds:.1f} s")  # the target is <= 60 s
    table = (tmp_path / "run" / "result.txt").read_text()
    assert all(row in table for row in ("policy alone", "planner always", "hybrid"))
    assert "preset smoke" in done.stdout + done.stderr
    agent = HybridAgent.from_checkpoint(tmp_path / "run")  # Pendulum-v1: (cos, sin, velocity)
    assert agent.action_space.contains(agent.act(np.array([1.0, 0.0, 0.0], dtype=np.float32)))
