"""The changing-world wrappers: each changes the dynamics as documented, at its step, reproducibly."""

from __future__ import annotations

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from gymnasium.utils.env_checker import check_env

import hybrid  # noqa: F401  (registers the envs)
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.envs.perturb import (
    VARIANTS,
    ActionDelay,
    ActuatorGain,
    ExternalForce,
    MassScale,
    ObservationNoise,
    variant,
)
from hybrid.errors import ConfigError

pytestmark = pytest.mark.timeout(60)

DT, G = 0.05, 9.81


def accelerations(env: gym.Env, thrusts: list[float]) -> tuple[np.ndarray, list[bool]]:
    """The drone's true vertical accelerations under ``thrusts`` (from ``info["state"]``), and
    whether each step ran in the changed world."""
    _, info = env.reset(seed=0, options={"height": 5.0, "reference": 5.0})
    velocities, active = [info["state"][1]], []
    for thrust in thrusts:
        _, _, _, _, info = env.step(np.array([thrust], dtype=np.float32))
        velocities.append(info["state"][1])
        active.append(next(iter(info["perturbations"].values()))["active"])
    return np.diff(velocities) / DT, active


def test_a_payload_divides_the_thrusts_acceleration_by_the_mass_ratio() -> None:
    env = MassScale(DroneAltitudeEnv(), 1.5, at_step=3)
    acceleration, active = accelerations(env, [15.0] * 6)
    expected = [15.0 - G] * 3 + [15.0 / 1.5 - G] * 3
    np.testing.assert_allclose(acceleration, expected, atol=1e-9)
    assert active == [False] * 3 + [True] * 3
    again, _ = accelerations(env, [15.0])  # reset restores the nominal drone
    np.testing.assert_allclose(again, [15.0 - G], atol=1e-9)


def test_a_force_adds_to_the_thrust_and_gusts_repeat_with_the_seed() -> None:
    acceleration, _ = accelerations(ExternalForce(DroneAltitudeEnv(), -3.0, at_step=2), [12.0] * 4)
    np.testing.assert_allclose(acceleration, [12.0 - G] * 2 + [9.0 - G] * 2, atol=1e-9)
    gusty = ExternalForce(DroneAltitudeEnv(), -3.0, gust_std=2.0)
    first, _ = accelerations(gusty, [12.0] * 400)
    second, _ = accelerations(gusty, [12.0] * 400)
    np.testing.assert_array_equal(first, second)  # same seed, same gusts
    forces = first + G - 12.0
    assert abs(forces.mean() + 3.0) < 0.3 and abs(forces.std() - 2.0) < 0.3
    other = ExternalForce(DroneAltitudeEnv(), -3.0, gust_std=2.0)
    other.reset(seed=1)
    _, _, _, _, info = other.step(np.array([12.0], dtype=np.float32))
    assert (info["state"][1] / DT + G - 12.0) != pytest.approx(forces[0])


def test_actuator_gain_scales_the_action() -> None:
    acceleration, _ = accelerations(ActuatorGain(DroneAltitudeEnv(), 0.5, at_step=1), [16.0] * 3)
    np.testing.assert_allclose(acceleration, [16.0 - G, 8.0 - G, 8.0 - G], atol=1e-6)


@pytest.mark.parametrize("at_step", [0, 4])
def test_a_delayed_action_arrives_delay_steps_later(at_step: int) -> None:
    thrusts = [float(t) for t in (12, 3, 17, 8, 14, 6, 19, 11, 2, 15)]
    delay = 3
    sent = [
        thrusts[k] if k < at_step else (thrusts[k - delay] if k - delay >= 0 else 10.0)
        for k in range(len(thrusts))
    ]
    delayed, active = accelerations(ActionDelay(DroneAltitudeEnv(), delay, at_step=at_step), thrusts)
    plain, _ = accelerations(MassScale(DroneAltitudeEnv(), 1.0), sent)  # a no-op wrapper for info
    np.testing.assert_allclose(delayed, plain, atol=1e-9)
    np.testing.assert_allclose(delayed, np.array(sent) - G, atol=1e-6)
    assert active == [k >= at_step for k in range(len(thrusts))]


def test_observation_noise_has_its_std_repeats_with_the_seed_and_leaves_the_world_alone() -> None:
    env = ObservationNoise(DroneAltitudeEnv(), [0.1, 0.2, 0.0], at_step=5)

    def episode(seed: int) -> tuple[np.ndarray, np.ndarray]:
        obs, info = env.reset(seed=seed, options={"height": 5.0, "reference": 5.0})
        seen, true = [obs], [np.append(info["state"], 5.0)]
        for _ in range(2000):
            obs, _, _, _, info = env.step(np.array([9.81], dtype=np.float32))
            seen.append(obs)
            true.append(np.append(info["state"], 5.0))
        return np.array(seen, dtype=np.float64), np.array(true)

    seen, true = episode(0)
    error = seen - true
    assert np.abs(error[:5]).max() < 1e-5  # float32 rounding only, before the change
    np.testing.assert_allclose(error[5:].std(axis=0), [0.1, 0.2, 0.0], atol=0.01)
    np.testing.assert_array_equal(episode(0)[0], seen)
    assert not np.array_equal(episode(1)[0][5:], seen[5:])


def pendulum_step(th: float, thdot: float, u: float, mass: float, length: float) -> float:
    """Gymnasium's Pendulum-v1 angular velocity update, written out (g = 10)."""
    gravity = 3 * 10.0 / (2 * length) * np.sin(th)
    return float(np.clip(thdot + (gravity + 3.0 / (mass * length**2) * u) * DT, -8, 8))


def test_a_heavier_longer_pendulum_follows_its_equations() -> None:
    env = MassScale(PendulumEnv(), 1.5, at_step=1, length_scale=1.2)
    env.reset(seed=0)
    for step, (mass, length) in enumerate([(1.0, 1.0), (1.5, 1.2), (1.5, 1.2)]):
        th, thdot = env.unwrapped.state
        env.step(np.array([1.5], dtype=np.float32))
        assert env.unwrapped.state[1] == pytest.approx(
            pendulum_step(th, thdot, 1.5, mass, length), abs=1e-6
        ), step
    env.reset(seed=0)
    assert (env.unwrapped.m, env.unwrapped.l) == (1.0, 1.0)


def test_mujoco_body_masses_change_as_if_the_model_were_edited() -> None:
    """The pole's mass and inertia double at the change step, and the state goes on from where
    the change found it (``mj_setConst`` on the env's own data had put the cart and pole back at
    ``qpos0``, upright at the rail's centre, in mid-episode)."""
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 1)).astype(np.float32)
    wrapped = gym.make("hybrid/InvertedPendulumHeavyPole-v5")
    reference = gym.make("InvertedPendulum-v5")
    observed, expected = [wrapped.reset(seed=3)[0]], [reference.reset(seed=3)[0]]
    model = reference.unwrapped.model
    pole = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pole")
    for step, action in enumerate(actions):
        if step == 20:  # the variant's change step, made by hand on the reference
            model.body_mass[pole] *= 2.0
            model.body_inertia[pole] *= 2.0
            mujoco.mj_setConst(model, mujoco.MjData(model))  # scratch data: the state stays
        observed.append(wrapped.step(action)[0])
        expected.append(reference.step(action)[0])
    assert np.abs(observed[20][:2]).max() > 0.05  # away from qpos0, where a reset would show
    np.testing.assert_allclose(observed, expected, atol=1e-9)
    assert wrapped.unwrapped.model.body_mass[pole] == pytest.approx(2 * 5.01859164, rel=1e-6)
    wrapped.reset(seed=3)
    assert wrapped.unwrapped.model.body_mass[pole] == pytest.approx(5.01859164, rel=1e-6)


def test_a_force_pushes_a_mujoco_body() -> None:
    pushed = ExternalForce(gym.make("InvertedPendulum-v5"), (20.0, 0.0, 0.0), body="cart")
    plain = gym.make("InvertedPendulum-v5")
    pushed.reset(seed=0)
    plain.reset(seed=0)
    zero = np.zeros(1, dtype=np.float32)
    for _ in range(5):
        pushed_obs, *_ = pushed.step(zero)
        plain_obs, *_ = plain.step(zero)
    assert pushed_obs[2] > plain_obs[2] + 0.01  # the cart moves faster along +x


def test_wrappers_compose_and_report_each_change() -> None:
    env = ObservationNoise(ActionDelay(MassScale(DroneAltitudeEnv(), 1.2, at_step=2), 1), 0.01, at_step=4)
    _, info = env.reset(seed=0)
    assert info["perturbations"] == {
        "mass_scale": {"active": False, "change_step": 2},
        "action_delay": {"active": True, "change_step": 0},
        "observation_noise": {"active": False, "change_step": 4},
    }
    for _ in range(4):
        _, _, _, _, info = env.step(np.array([10.0], dtype=np.float32))
    assert all(state["active"] for state in info["perturbations"].values())


@pytest.mark.parametrize("env_id", sorted(VARIANTS))
def test_registered_variants_pass_the_checker_and_repeat_with_the_seed(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on wrapped envs and unbounded boxes
        check_env(env, skip_render_check=True)

    def episode() -> np.ndarray:
        env.action_space.seed(1)
        observations = [env.reset(seed=7)[0]]
        for _ in range(VARIANTS[env_id].change_step + 10):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            observations.append(obs)
            if terminated or truncated:
                break
        return np.array(observations)

    first = episode()
    np.testing.assert_array_equal(episode(), first)
    assert variant(env_id).nominal in gym.registry and variant(env_id).description


def test_bad_arguments_are_config_errors() -> None:
    drone = DroneAltitudeEnv()
    for build, message in (
        (lambda: MassScale(drone, 0.0), "must be > 0"),
        (lambda: MassScale(gym.make("MountainCarContinuous-v0"), 2.0), "knows the drone"),
        (lambda: MassScale(drone, 2.0, length_scale=2.0), "Pendulum-v1 only"),
        (lambda: MassScale(gym.make("InvertedPendulum-v5"), 2.0, bodies=["wheel"]), "no body 'wheel'"),
        (lambda: ExternalForce(PendulumEnv(), 1.0), "knows the drone and MuJoCo"),
        (lambda: ExternalForce(drone, (1.0, 2.0)), "one vertical value"),
        (lambda: ExternalForce(drone, 1.0, gust_std=-1.0), "gust_std must be finite and >= 0"),
        (lambda: ActionDelay(drone, 0), "delay must be an integer >= 1"),
        (lambda: ActuatorGain(drone, float("nan")), "gain must be finite"),
        (lambda: ObservationNoise(drone, -0.1), "std must be finite and >= 0"),
        (lambda: MassScale(drone, 2.0, at_step=-1), "at_step must be an integer >= 0"),
        (lambda: variant("hybrid/Nowhere-v0"), "unknown changed world"),
    ):
        with pytest.raises(ConfigError, match=message):
            build()
