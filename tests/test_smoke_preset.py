"""``hybrid-train --preset smoke``: the whole pipeline end to end, as a user checks a set-up,
from a project folder with its own ``models.py``, ``eval.py`` and ``training.py``, both from
this (editable) install and from a built wheel."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_package import users_folder

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parent.parent
CHECK = (
    "import sys, numpy as np, hybrid, models\n"
    "assert models.OWNER == 'the user (models)'\n"
    "agent = hybrid.HybridAgent.load(sys.argv[1])\n"
    "assert agent.action_space.contains(agent.act(np.array([1.0, 0.0, 0.0], dtype=np.float32)))\n"
    "print(hybrid.__file__)"
)


def smoke(folder: Path, env: dict[str, str], out: Path) -> float:
    """Run ``hybrid-train --preset smoke`` in ``folder``; seconds taken."""
    started = time.perf_counter()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "hybrid.training.cli",
            "--preset",
            "smoke",
            "--out",
            str(out),
            "--no-progress",
        ],
        cwd=folder,
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=280,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "preset smoke" in done.stdout + done.stderr
    table = (out / "result.txt").read_text()
    assert all(row in table for row in ("policy alone", "planner always", "hybrid"))
    return time.perf_counter() - started


def load(folder: Path, env: dict[str, str], run: Path) -> str:
    """Load ``run`` and act, in ``folder`` beside its own ``models.py``; the ``hybrid`` used."""
    loaded = subprocess.run(
        [sys.executable, "-c", CHECK, str(run)], cwd=folder, capture_output=True, text=True, env=env
    )
    assert loaded.returncode == 0, loaded.stderr[-2000:]
    return loaded.stdout.strip()


def test_the_smoke_preset_runs_from_a_users_folder_editable_and_from_a_wheel(tmp_path) -> None:
    folder = users_folder(tmp_path)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    seconds = smoke(folder, env, tmp_path / "editable")
    print(f"hybrid-train --preset smoke: {seconds:.1f} s")  # the target is <= 60 s
    load(folder, env, tmp_path / "editable")

    wheels, target = tmp_path / "wheels", tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", str(ROOT), "-w", str(wheels)], check=True
    )
    (wheel,) = wheels.glob("hybrid-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True)
    installed = {**env, "PYTHONPATH": str(target)}
    smoke(folder, installed, tmp_path / "from_wheel")
    used = load(folder, installed, tmp_path / "from_wheel")
    assert used.startswith(str(target))  # the wheel's hybrid, not this checkout's
