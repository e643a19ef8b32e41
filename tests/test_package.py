"""The package as a user meets it: its version, ``python -m hybrid``, exports, env specs."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version

import gymnasium as gym
import pytest

import hybrid

pytestmark = pytest.mark.timeout(60)


def test_one_version_everywhere() -> None:
    assert hybrid.__version__ == version("hybrid")
    shown = subprocess.run([sys.executable, "-m", "hybrid"], capture_output=True, text=True, check=True)
    assert shown.stdout.startswith(f"hybrid {hybrid.__version__} ")
    assert "hybrid-train" in shown.stdout and "hybrid-eval" in shown.stdout


def test_every_export_exists_and_the_errors_are_there() -> None:
    missing = [name for name in hybrid.__all__ if not hasattr(hybrid, name)]
    assert missing == []
    for name in ("SurpriseGate", "ConcurrentUseError", "RunFolderError", "OutputError", "EnvFailureError"):
        assert name in hybrid.__all__


@pytest.mark.parametrize(
    "env_id",
    [
        "hybrid/DroneAltitude-v0",
        "hybrid/DroneAltitudePayload-v0",
        "hybrid/PendulumHeavy-v1",
        "hybrid/InvertedPendulumHeavyPole-v5",
    ],
)
def test_the_registered_envs_have_serialisable_specs(env_id: str) -> None:
    spec = gym.spec(env_id)
    assert gym.envs.registration.EnvSpec.from_json(spec.to_json()).id == env_id


def test_training_does_not_import_eval() -> None:
    """The layers: ``training`` runs episodes through ``hybrid.episodes``, never ``eval``."""
    script = (
        "import sys, training.loop, training.cli\n"
        "leaked = sorted(m for m in sys.modules if m == 'eval' or m.startswith('eval.'))\n"
        "print(','.join(leaked))"
    )
    shown = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert shown.stdout.strip() == ""
