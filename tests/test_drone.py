"""The primer's drone env: physics in closed form, its exact LinearModel, and MPC on it."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hybrid  # noqa: F401  (registers the env)
from hybrid.envs.drone import DroneAltitudeEnv, DroneConfig
from hybrid.errors import ConfigError
from hybrid.eval.demo import DemoConfig, run
from hybrid.mpc import LinearMPC

pytestmark = [pytest.mark.timeout(60), pytest.mark.filterwarnings("ignore::UserWarning")]


def test_registered_env_passes_the_gymnasium_checker() -> None:
    env = gym.make("hybrid/DroneAltitude-v0")
    check_env(env.unwrapped)
    check_env(DroneAltitudeEnv(measurement_noise=0.05, disturbance=1.0))
    assert env.spec is not None and env.spec.max_episode_steps == 200


def test_free_fall_and_hover_follow_the_closed_form() -> None:
    env = DroneAltitudeEnv()
    g, dt = env.config.gravity, env.config.dt
    env.reset(seed=0, options={"height": 9.0, "reference": 2.0})
    for step in range(1, 21):
        env.step(np.array([0.0], dtype=np.float32))
        t = step * dt
        np.testing.assert_allclose(env.state, [9.0 - g * t * t / 2, -g * t], atol=1e-9)
    env.reset(seed=0, options={"height": 3.0})
    for _ in range(50):
        env.step(np.array([env.config.hover_thrust], dtype=np.float32))
    np.testing.assert_allclose(env.state, [3.0, 0.0], atol=1e-4)  # float32 thrust rounding


def test_linear_model_is_exact_with_a_disturbance() -> None:
    env = DroneAltitudeEnv(disturbance=-2.5, mass=1.3)
    model = env.linear_model()
    env.reset(seed=1, options={"height": 5.0})
    rng = np.random.default_rng(0)
    x = env.state
    for _ in range(40):
        thrust = rng.uniform(0, env.config.max_thrust, size=1).astype(np.float32)
        env.step(thrust)
        x = model.step(x, thrust.astype(np.float64))
        np.testing.assert_allclose(env.state, x, atol=1e-12)
    assert model.output(x, np.zeros(1))[0] == pytest.approx(x[0])


def test_thrust_is_clipped_and_reward_is_the_documented_one() -> None:
    env = DroneAltitudeEnv()
    env.reset(seed=0, options={"height": 3.0, "reference": 2.0})
    _, reward, *_ = env.step(np.array([1000.0], dtype=np.float32))
    config = env.config
    expected = -((3.0 - 2.0) ** 2 + config.thrust_weight * ((20.0 - config.hover_thrust) / 20.0) ** 2)
    assert reward == pytest.approx(expected)
    assert env.state[1] == pytest.approx(config.dt * (20.0 / config.mass - config.gravity))


def test_same_seed_same_episode_and_noise_only_on_the_observation() -> None:
    def episode(seed: int) -> tuple[np.ndarray, DroneAltitudeEnv]:
        env = DroneAltitudeEnv(measurement_noise=0.1)
        observations = [env.reset(seed=seed)[0]]
        for _ in range(10):
            observations.append(env.step(np.array([10.0], dtype=np.float32))[0])
        return np.array(observations), env

    first, env = episode(3)
    second, _ = episode(3)
    np.testing.assert_array_equal(first, second)
    assert not np.allclose(episode(4)[0], first)
    assert np.abs(first[-1, :2] - env.state).max() > 0  # noisy observation, clean state


def test_reference_schedule_and_termination() -> None:
    env = DroneAltitudeEnv(reference_schedule=((3, 4.5),))
    observation, _ = env.reset(seed=0, options={"reference": 2.0, "height": 1.0})
    references = [observation[2]]
    for _ in range(4):
        observation, *_ = env.step(np.array([10.0], dtype=np.float32))
        references.append(observation[2])
    assert references == [2.0, 2.0, 2.0, 4.5, 4.5]
    env.reset(seed=0, options={"height": 0.05})
    terminated = False
    for _ in range(10):
        _, _, terminated, *_ = env.step(np.array([0.0], dtype=np.float32))
        if terminated:
            break
    assert terminated and env.state[0] < 0


def test_bad_config_and_action_raise() -> None:
    with pytest.raises(ConfigError, match="mass"):
        DroneConfig(mass=0.0)
    with pytest.raises(ConfigError, match="reference_range"):
        DroneConfig(reference_range=(3.0, 20.0))
    env = DroneAltitudeEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


@pytest.mark.parametrize("disturbance", [0.0, 3.0])
def test_mpc_brings_the_drone_to_its_reference_within_bounds(disturbance: float) -> None:
    env = DroneAltitudeEnv(disturbance=disturbance)
    mpc = LinearMPC(
        env.linear_model(), 30, np.eye(1), np.eye(1) * 1e-3, u_min=0.0, u_max=env.config.max_thrust
    )
    env.reset(seed=0, options={"height": 1.0, "reference": 3.0})
    thrust = np.array([env.config.hover_thrust])
    heights = []
    for _ in range(120):
        thrust = mpc.control(env.state, env.reference, thrust)
        action = thrust.astype(np.float32)
        assert env.action_space.contains(action)
        env.step(action)
        heights.append(env.state[0])
    heights = np.array(heights)
    assert np.abs(heights[-40:] - 3.0).max() < 1e-3  # settled
    assert heights.max() < 3.0 + 0.2 * 2.0  # overshoot under 20% of the step


def test_demo_reports_settled_flight_and_writes_the_plot(tmp_path, capsys) -> None:
    metrics = run(DemoConfig(out=tmp_path))
    assert metrics["bound_violations"] == 0 and metrics["unverified_solves"] == 0
    assert metrics["settling_s_first"] < 3.0 and metrics["settling_s_second"] < 3.0
    assert metrics["final_error_m"] < 1e-3
    plot = tmp_path / "drone_mpc.png"
    assert plot.stat().st_size > 10_000
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "thrust bound violations: 0" in printed
    # docs/results.md quotes hybrid-demo's output: every line but the wall-clock and path ones
    # is what the demo prints (its defaults, deterministic)
    page = (Path(__file__).resolve().parents[1] / "docs" / "results.md").read_text()
    quoted = page.split("$ hybrid-demo\n", 1)[1].split("```", 1)[0].splitlines()
    kept = [line for line in quoted if not line.startswith(("solve time:", "plot:"))]
    assert len(kept) == 6 and all(line in printed.splitlines() for line in kept), kept
