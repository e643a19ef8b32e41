"""The exact models (the pendulum's equations, a MuJoCo env's own physics) and the ceiling study
built on them."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.envs.perturb import HEAVY_PENDULUM_SCALE, variant
from hybrid.errors import ConfigError, InputError
from hybrid.eval import ceiling

HARD_PUSH = "hybrid/InvertedPendulumHardPush-v5"
HEAVY_POLE = "hybrid/InvertedPendulumHeavyPole-v5"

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


@pytest.mark.parametrize("world_id", ["hybrid/DroneAltitudePayload-v0", "hybrid/DroneAltitudeWind-v0"])
def test_the_drones_switched_model_predicts_its_changed_world_on_both_sides_of_the_change(world_id) -> None:
    """The ceiling's exact drone models (the payload's, the downdraft's), switched at the
    change step as the study switches them, predict every next observation of the changed env
    (float32 observations: 1e-4); the nominal one alone misses after the change."""
    world = variant(world_id)
    env = gym.make(world_id)
    model, switch = ceiling.WORLDS[world_id](gym.make(world_id))
    obs, _ = env.reset(seed=2)
    rng = np.random.default_rng(2)
    nominal_misses = []
    for step in range(world.change_step + 20):
        switch(False)
        action = rng.uniform(5.0, 15.0, size=1).astype(np.float32)
        inputs = torch.as_tensor(obs)[None], torch.as_tensor(action)[None]
        nominal = model.predict(*inputs).mean[0, 0].numpy()
        switch(step >= world.change_step)
        predicted = model.predict(*inputs).mean[0, 0].numpy()
        obs, *_ = env.step(action)
        np.testing.assert_allclose(predicted, obs, atol=1e-4)
        nominal_misses.append(float(np.abs(nominal - obs).max()))
    assert max(nominal_misses[: world.change_step]) < 1e-4 < min(nominal_misses[world.change_step :])


def test_the_equations_refuse_a_mass_that_is_not_finite_and_positive() -> None:
    for mass in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="mass must be finite and > 0"):
            PendulumEquations(mass=mass)


def test_the_ceiling_cli_refuses_fewer_than_two_episodes_and_a_bad_horizon(capsys) -> None:
    with pytest.raises(SystemExit):
        ceiling.main(["--episodes", "1"])
    assert "an interval needs two episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ceiling.main(["--horizon", "0"])
    error = capsys.readouterr().err
    assert error.startswith("hybrid.eval.ceiling: ") and "horizon" in error


def test_the_ceiling_cli_prints_both_worlds_and_the_paired_difference_and_renders_its_file(
    capsys, tmp_path
) -> None:
    file = tmp_path / "ceiling.json"
    ceiling.main(["--episodes", "2", "--horizon", "3", "--out", str(file)])
    out = capsys.readouterr().out
    assert "changed world" in out and "nominal world" in out
    assert out.count("(n = 2 episodes)") == 2
    assert "episodes > 0; per episode:" in out and "of 2" in out
    document = json.loads(file.read_text())
    changed, nominal = np.array(document["changed"]), np.array(document["nominal"])
    assert f"{(changed - nominal).mean():+.1f} [" in out  # the paired mean, from the episodes kept
    ceiling.main(["--render", str(file)])
    assert capsys.readouterr().out == out  # the docs' render is what the study printed
    document["changed"] = [1.0, float("nan")]  # a file hybrid did not write
    file.write_text(json.dumps(document))
    with pytest.raises(SystemExit):
        ceiling.main(["--render", str(file)])
    assert "equal lists of >= 2 finite returns" in capsys.readouterr().err


def balancing(obs: np.ndarray) -> np.ndarray:
    """A PD law that keeps InvertedPendulum-v5's pole up for about 40 steps under the hard push
    (past its change at step 20), with the cart away from its rail."""
    x, angle, velocity, spin = obs
    return np.clip([x + 2 * velocity + 10 * angle + spin], -3, 3).astype(np.float32)


@pytest.mark.parametrize("world_id", [HARD_PUSH, HEAVY_POLE])
def test_the_mujoco_model_predicts_the_changed_poles_every_step_as_the_study_switches_it(world_id) -> None:
    """In ``hybrid/InvertedPendulumHardPush-v5`` (the 7 N push from the change step on) and
    ``hybrid/InvertedPendulumHeavyPole-v5`` (the pole twice as heavy) the env's own physics with
    the study's switch predicts every next observation to float32 precision, batched with other
    rows; the unchanged model stops doing so at the change."""
    pytest.importorskip("mujoco")
    world = variant(world_id)
    env = gym.make(world_id)
    switched, switch = ceiling.WORLDS[world_id](env)
    nominal, _ = ceiling.WORLDS[world_id](gym.make(world_id))
    obs, _ = env.reset(seed=3)
    others = torch.as_tensor(np.random.default_rng(3).uniform(-0.1, 0.1, (4, 4)), dtype=torch.float32)
    nominal_errors, steps = [], 0
    while True:
        switch(steps >= world.change_step)
        action = balancing(obs)
        rows = torch.cat([torch.as_tensor(obs, dtype=torch.float32)[None], others])
        actions = torch.as_tensor(action).expand(len(rows), 1)
        predicted = switched.predict(rows, actions).mean[0]
        next_obs, _, terminated, _, _ = env.step(action)
        np.testing.assert_allclose(predicted[0].numpy(), next_obs, atol=1e-5)
        alone = switched.predict(rows[1:2], actions[1:2]).mean[0, 0]
        torch.testing.assert_close(predicted[1], alone)  # a row does not depend on the others
        nominal_prediction = nominal.predict(rows[:1], actions[:1]).mean[0, 0].numpy()
        nominal_errors.append(float(np.abs(nominal_prediction - next_obs).max()))
        obs, steps = next_obs, steps + 1
        if terminated:
            break
    assert steps > world.change_step + 10, "the PD law fell before the change had acted for long"
    assert max(nominal_errors[: world.change_step]) < 1e-5
    assert min(nominal_errors[world.change_step :]) > 1e-4  # each step misses the change


def test_the_mujoco_model_refuses_what_it_cannot_model() -> None:
    pytest.importorskip("mujoco")
    from hybrid.envs.mujoco_model import MujocoEquations

    with pytest.raises(ConfigError, match="needs a MuJoCo env"):
        MujocoEquations(gym.make("Pendulum-v1"))
    with pytest.raises(ConfigError, match="full state"):
        MujocoEquations(gym.make("Hopper-v5"))  # it hides the x position
    with pytest.raises(ConfigError, match="no body 'tail'"):
        MujocoEquations(gym.make("InvertedPendulum-v5"), body="tail")
    model = MujocoEquations(gym.make("InvertedPendulum-v5"))
    with pytest.raises(InputError, match="expected obs"):
        model.predict(torch.zeros(2, 3), torch.zeros(2, 1))


def test_the_ceiling_cli_refuses_a_run_of_another_env(trained, capsys) -> None:
    """``--run`` (whose CEM settings and value the ceiling plans with) must be a run of the
    world's nominal env: the drone run is refused for the pushed pole."""
    with pytest.raises(SystemExit):
        ceiling.main(["--world", HARD_PUSH, "--run", str(trained.run), "--episodes", "2"])
    assert "changes InvertedPendulum-v5, but the run" in capsys.readouterr().err


def test_every_world_of_the_ceiling_is_a_registered_changed_world_with_an_exact_model() -> None:
    pytest.importorskip("mujoco")
    for world_id, build in ceiling.WORLDS.items():
        world = variant(world_id)  # ConfigError for an id that is not registered
        env = gym.make(world_id)
        model, switch = build(env)
        obs, _ = env.reset(seed=0)
        for changed in (False, True):
            switch(changed)
            predicted = model.predict(torch.as_tensor(obs)[None], torch.zeros(1, model.action_size)).mean
            assert predicted.shape == (1, 1, len(obs)) and torch.isfinite(predicted).all(), world.env_id
