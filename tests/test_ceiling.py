"""The exact pendulum equations and the ceiling study built on them."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.envs.perturb import HEAVY_PENDULUM_SCALE, variant
from hybrid.errors import ConfigError
from hybrid.eval import ceiling

pytestmark = pytest.mark.timeout(120)


def test_the_equations_predict_the_heavier_worlds_every_step_as_the_study_switches_them() -> None:
    """In ``hybrid/PendulumHeavy-v1`` the model with the study's switch (1.5 times the mass
    from the change step on) predicts every next observation of the env to float32 precision;
    the nominal model stops doing so at the change (so the switch is where the env's is)."""
    world = variant(ceiling.CHANGED)
    env = gym.make(ceiling.CHANGED)
    switched, nominal = PendulumEquations(), PendulumEquations()
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(4)
    nominal_errors = []
    for step in range(60):
        switched.mass = HEAVY_PENDULUM_SCALE if step >= world.change_step else 1.0
        action = rng.uniform(-2.5, 2.5, size=1).astype(np.float32)  # beyond the bounds too: clipped alike
        inputs = torch.as_tensor(obs)[None], torch.as_tensor(action)[None]
        predicted = switched.predict(*inputs).mean[0, 0].numpy()
        next_obs, *_ = env.step(action)
        np.testing.assert_allclose(predicted, next_obs, atol=1e-5)
        nominal_errors.append(float(np.abs(nominal.predict(*inputs).mean[0, 0].numpy() - next_obs).max()))
        obs = next_obs
    assert max(nominal_errors[: world.change_step]) < 1e-5
    assert max(nominal_errors[world.change_step :]) > 1e-3


def test_the_equations_refuse_a_mass_that_is_not_finite_and_positive() -> None:
    for mass in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="mass must be finite and > 0"):
            PendulumEquations(mass=mass)


def test_the_ceiling_cli_refuses_fewer_than_two_episodes(capsys) -> None:
    with pytest.raises(SystemExit):
        ceiling.main(["--episodes", "1"])
    assert "an interval needs two episodes" in capsys.readouterr().err


def test_the_ceiling_cli_prints_both_worlds_and_the_paired_difference(capsys) -> None:
    ceiling.main(["--episodes", "2", "--horizon", "3"])
    out = capsys.readouterr().out
    assert "heavier world" in out and "nominal world" in out
    assert out.count("(n = 2 episodes)") == 2
    assert "episodes > 0; per episode:" in out and "of 2" in out
