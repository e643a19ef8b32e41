"""Setup errors as a user meets them: ``hybrid-train`` in a fresh process ends with one line that
says what to do, exit status 1, no traceback.

MuJoCo is installed for the tests, so its absence is made by the interpreter's own rule: a
``None`` in ``sys.modules`` makes ``import mujoco`` raise ``ImportError``, as on a base install.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.timeout(120)


def train_in_a_new_process(
    arguments: list[str], tmp_path, *, without: str | None = None
) -> subprocess.CompletedProcess:
    """``hybrid-train arguments`` in a fresh interpreter (``without`` a module it cannot import)."""
    hide = f"sys.modules[{without!r}] = None\n" if without else ""
    script = f"import sys\n{hide}from hybrid.training.cli import main\nmain({arguments!r})\n"
    return subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, stdin=subprocess.DEVNULL
    )


def one_line_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 1, (result.returncode, result.stderr[-3000:])
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    line = result.stderr.strip().splitlines()[-1]  # after the run's own lines (its preset)
    assert line.startswith("hybrid-train: ")
    return line


def test_a_missing_mujoco_says_which_extra_to_install(tmp_path) -> None:
    result = train_in_a_new_process(
        ["--env", "InvertedPendulum-v5", "--out", "run", "--no-progress"], tmp_path, without="mujoco"
    )
    assert 'pip install -e ".[mujoco]"' in one_line_error(result)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_machine_without_it_names_what_there_is(tmp_path) -> None:
    result = train_in_a_new_process(["--dynamics.device", "cuda", "--out", "run", "--no-progress"], tmp_path)
    line = one_line_error(result)
    assert "'cuda' is not available" in line and "device" in line


def test_an_unknown_env_id_says_how_to_name_a_custom_env(tmp_path) -> None:
    result = train_in_a_new_process(["--env", "NoSuchEnv-v0", "--out", "run", "--no-progress"], tmp_path)
    line = one_line_error(result)
    assert "not a registered gymnasium env" in line and "your_module:YourEnv-v0" in line


TINY_ENV_MODULE = """
import gymnasium as gym
import numpy as np


class Coin(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {}


gym.register(id="Coin-v0", entry_point="coinenv:Coin")
"""


def test_the_console_script_finds_an_env_module_in_the_working_folder(tmp_path) -> None:
    """``hybrid-train --env coinenv:Coin-v0`` run in the folder of ``coinenv.py`` imports it, as
    ``python -m`` would (a console script's path holds only its bin folder): the env is then
    refused for its Discrete actions, not for a module that cannot be found."""
    (tmp_path / "coinenv.py").write_text(TINY_ENV_MODULE)
    script = Path(sysconfig.get_path("scripts")) / "hybrid-train"
    result = subprocess.run(
        [str(script), "--env", "coinenv:Coin-v0", "--out", "run", "--no-progress"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    line = one_line_error(result)
    assert "Box" in line and "Discrete" in line, line
    assert not (tmp_path / "run").exists()
