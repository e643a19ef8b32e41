"""A newcomer's path from a built wheel, in a project folder of their own (with its own
``models.py``, ``eval.py`` and ``training.py``) outside the repository: ``hybrid-train --preset
smoke`` on an env of a module in that folder, loading the run and acting, a 4-env
``gymnasium.vector`` loop in gymnasium's default autoreset mode, and the README's training from
Python."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_package import users_folder

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parent.parent
USER_ENV = """import gymnasium as gym

gym.register(
    id="UserPendulum-v0",
    entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv",
    max_episode_steps=60,
)
"""
"""``userenv.py``: the newcomer's own env, a short pendulum registered by its module."""
CHECK = """import sys, numpy as np, hybrid, models
assert models.OWNER == 'the user (models)'
agent = hybrid.HybridAgent.load(sys.argv[1], trust_env_module=True)
assert agent.action_space.contains(agent.act(np.array([1.0, 0.0, 0.0], dtype=np.float32)))
print(hybrid.__file__)
"""
"""Load the run in the project folder beside its own ``models.py`` and act; prints the ``hybrid`` used."""
VECTOR_LOOP = """import sys, gymnasium as gym, numpy as np, userenv, hybrid
envs = gym.make_vec("UserPendulum-v0", 4, "sync")  # gymnasium's default autoreset: NEXT_STEP
agent = hybrid.HybridAgent.load(sys.argv[1], trust_env_module=True)
obs, _ = envs.reset(seed=3)
ended_before, starts = np.zeros(4, bool), np.zeros(4, bool)
at_starts, elsewhere = [], []
for _ in range(150):
    choices = agent.choose_batch(obs)
    for row, choice in enumerate(choices):
        surprise = choice.proposal.surprise
        (at_starts if starts[row] else elsewhere).append(0.0 if surprise is None else float(surprise))
    obs, _, terminated, truncated, _ = envs.step(np.stack([choice.action for choice in choices]))
    agent.after_step(terminated, truncated)  # NEXT_STEP, the default mode
    # a row that ended is reset by the next step, so the decision after that is a new episode's first
    starts, ended_before = ended_before, terminated | truncated
print(len(at_starts), max(at_starts), float(np.mean(elsewhere)))
"""
"""A ``gymnasium.vector`` loop as docs/api_batches.md writes it, on the newcomer's env: the surprise (how
far the model's prediction missed) at the first step of every new episode, and its mean elsewhere."""


def run(argv: list[str], folder: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(
        argv, cwd=folder, capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=280
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_a_newcomers_path_works_from_a_wheel_in_a_folder_of_their_own(tmp_path) -> None:
    folder = users_folder(tmp_path)
    (folder / "userenv.py").write_text(USER_ENV)
    wheels, target = tmp_path / "wheels", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", str(ROOT), "-w", str(wheels)], check=True
    )
    (wheel,) = wheels.glob("hybrid-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(target)}

    # the console script the wheel installs, on an env whose module lies in the current folder
    started = time.perf_counter()
    train = [str(target / "bin" / "hybrid-train"), "--preset", "smoke", "--env", "userenv:UserPendulum-v0"]
    trained = run([*train, "--out", "runs/smoke", "--no-progress"], folder, env)
    print(f"hybrid-train --preset smoke from the wheel: {time.perf_counter() - started:.1f} s")
    assert "preset smoke" in trained.stdout + trained.stderr
    table = (folder / "runs" / "smoke" / "result.txt").read_text()
    assert all(row in table for row in ("policy alone", "planner always", "hybrid"))

    used = run([sys.executable, "-c", CHECK, "runs/smoke"], folder, env).stdout.strip()
    assert used.startswith(str(target))  # the wheel's hybrid, not this checkout's

    starts, largest_at_starts, mean_elsewhere = run(
        [sys.executable, "-c", VECTOR_LOOP, "runs/smoke"], folder, env
    ).stdout.split()
    assert int(starts) >= 8  # 150 steps of 60-step episodes: every env started again twice
    assert float(largest_at_starts) == 0.0 < float(mean_elsewhere)  # no false surprise there

    readme = (ROOT / "README.md").read_text()
    (training,) = [b for b in re.findall(r"```python\n(.*?)```", readme, flags=re.DOTALL) if "Trainer(" in b]
    printed = run([sys.executable, "-c", training], folder, env).stdout.split()
    assert float(printed[-1]) < 0.0  # the hybrid's mean return on Pendulum-v1 (rewards are <= 0)
    assert (folder / "runs" / "from_python" / "tensorboard").is_dir()
