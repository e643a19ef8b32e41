"""Online adaptation: a known force recovered on the exact drone, MPC on the adapted model
tracking again, restore and guards, determinism, and the nominal world left nearly alone."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.adaptation import AdaptationConfig, AdaptiveDynamics
from hybrid.agent import HybridAgent
from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.envs.perturb import ExternalForce, MassScale
from hybrid.errors import ConfigError, InputError
from hybrid.gates import AlwaysPlan, NeverPlan
from hybrid.linear_dynamics import LinearDynamics
from tests.builders import make_agent, qp
from tests.fake_models import PoisonedDynamics

pytestmark = pytest.mark.timeout(120)

FORCE = -4.0
"""N, pushing the drone down: hovering needs 4 N more thrust than the model thinks."""


def pushed_drone() -> gym.Env:
    return ExternalForce(gym.make("hybrid/DroneAltitude-v0"), force=FORCE)


def force_estimate(model: AdaptiveDynamics, drone) -> float:
    """The force the bias residual stands for: its velocity entry times ``m / dt``."""
    config = drone.unwrapped.config
    residual = model.residual(torch.zeros(3), torch.zeros(1))
    assert residual is not None
    return float(residual[1]) * config.mass / config.dt


@pytest.mark.parametrize("kind", ["bias", "linear"])
def test_the_residual_recovers_a_constant_force_on_the_exact_drone(drone, kind) -> None:
    env = pushed_drone()
    model = AdaptiveDynamics(
        LinearDynamics(drone.unwrapped.observation_model()), AdaptationConfig(kind, window=16)
    )
    obs, _ = env.reset(seed=0, options={"height": 2.0, "reference": 3.0})
    rng = np.random.default_rng(0)
    for step in range(16):
        action = np.array([rng.uniform(8.0, 16.0)], dtype=np.float32)
        next_obs, *_ = env.step(action)
        model.observe(torch.as_tensor(obs), torch.as_tensor(action), torch.as_tensor(next_obs))
        obs = next_obs
        if step == 0 and kind == "bias":  # noise-free: one transition already tells the force
            assert force_estimate(model, drone) == pytest.approx(FORCE, abs=1e-3)
    if kind == "bias":
        assert force_estimate(model, drone) == pytest.approx(FORCE, abs=1e-3)
    # either kind now predicts the pushed drone's next state (float32 observations: 1e-4)
    action = torch.tensor([12.0])
    predicted = model.predict(torch.as_tensor(obs)[None], action[None]).mean[0, 0]
    truth = env.step(action.numpy())[0]
    np.testing.assert_allclose(predicted.numpy(), truth, atol=1e-4)


@pytest.mark.parametrize("restart", [10.0, None])
def test_a_change_point_restarts_the_window_so_the_force_is_known_at_once(drone, restart) -> None:
    """The exact drone hovers 40 steps in its own world, then a 4 N push starts: with the
    change-point restart the window forgets the 40 unpushed steps at the push's first transition
    (its surprise is far above the window's), so the bias tells the whole force one step after
    the change; without it the window mean knows 1/32 of it then, and 1/2 after 16 steps."""
    env = ExternalForce(gym.make("hybrid/DroneAltitude-v0"), force=FORCE, at_step=40)
    exact = LinearDynamics(drone.unwrapped.observation_model())
    model = AdaptiveDynamics(exact, AdaptationConfig("bias", window=32, restart=restart))
    agent = HybridAgent(
        make_agent(drone, AlwaysPlan()).policy, model, qp(model, drone), AlwaysPlan(), drone.action_space
    )
    obs, _ = env.reset(seed=0, options={"height": 2.0, "reference": 2.0})
    agent.reset()
    estimates = []
    for _ in range(40 + 17):
        obs, *_ = env.step(agent.act(obs))
        estimates.append(force_estimate(model, drone) if model.adapted else 0.0)
    # estimates[k]: after step k, when the agent has seen the transitions of steps 0..k-1; step
    # 40 is the first pushed one
    assert abs(estimates[40]) < 1e-3
    if restart is None:
        assert model.restarts == 0
        assert estimates[41] == pytest.approx(FORCE / 32, abs=1e-3)
        assert estimates[56] == pytest.approx(FORCE / 2, abs=1e-3)
    else:
        assert model.restarts == 1  # the change, and only the change
        assert estimates[41] == pytest.approx(FORCE, abs=1e-3)
        assert estimates[56] == pytest.approx(FORCE, abs=1e-3)


def restarts_under_a_push(drone, force: float, config: AdaptationConfig, steps: int = 100) -> list[int]:
    """The exact drone hovering, pushed by ``force`` N from step 40: the window's restarts after
    each of ``steps`` steps, the QP planner acting on the adapted model."""
    env = ExternalForce(gym.make("hybrid/DroneAltitude-v0"), force=force, at_step=40)
    model = AdaptiveDynamics(LinearDynamics(drone.unwrapped.observation_model()), config)
    agent = HybridAgent(
        make_agent(drone, AlwaysPlan()).policy, model, qp(model, drone), AlwaysPlan(), drone.action_space
    )
    obs, _ = env.reset(seed=0, options={"height": 2.0, "reference": 2.0})
    agent.reset()
    restarts = []
    for _ in range(steps):
        obs, *_ = env.step(agent.act(obs))
        restarts.append(model.restarts)
    return restarts


def test_the_restart_floor_ignores_small_misses_and_still_catches_a_real_change(drone) -> None:
    """A 0.02 N push (surprise about 340: the exact model has no spread to normalise by) is a
    small miss the bias absorbs; with no floor it restarts the window, and again once the adapted
    model has pushed the window's median surprise to about 1e-4, at step 98: the hair-trigger).
    A floor of 1,000 (given, or by default ``restart`` times a nominal surprise of 100) never
    restarts on it, and a 4 N push (surprise about 7e4) still restarts at its first transition
    (after step 41)."""
    config = AdaptationConfig("bias", window=32, restart=10.0)
    assert restarts_under_a_push(drone, -0.02, config)[-1] == 2
    floored = AdaptationConfig("bias", window=32, restart=10.0, restart_floor=1000.0)
    assert restarts_under_a_push(drone, -0.02, floored)[-1] == 0
    exact = LinearDynamics(drone.unwrapped.observation_model())
    assert AdaptiveDynamics(exact, config, nominal_surprise=100.0).restart_floor == 1000.0
    assert AdaptiveDynamics(exact, config).restart_floor == 0.0  # nothing known: no floor
    real = restarts_under_a_push(drone, FORCE, floored, steps=50)
    assert real[40] == 0 and real[41] == 1 and real[-1] == 1
    with pytest.raises(ConfigError, match="restart_floor"):
        AdaptationConfig(restart_floor=-1.0)


def test_the_qp_planner_on_the_adapted_model_tracks_the_reference_again(drone) -> None:
    errors = {}
    for name in ("stale", "adapted"):
        exact = LinearDynamics(drone.unwrapped.observation_model())
        model = AdaptiveDynamics(exact) if name == "adapted" else exact
        planner = qp(model, drone)
        env = pushed_drone()
        obs, _ = env.reset(seed=0, options={"height": 1.0, "reference": 3.0})
        heights = []
        for _ in range(150):
            action = planner.plan(torch.as_tensor(obs, dtype=torch.float64)).actions[0].numpy()
            next_obs, *_ = env.step(action.astype(np.float32))
            if isinstance(model, AdaptiveDynamics):
                model.observe(torch.as_tensor(obs), torch.as_tensor(action), torch.as_tensor(next_obs))
            obs = next_obs
            heights.append(float(obs[0]))
        errors[name] = abs(np.mean(heights[-50:]) - 3.0)
    assert errors["adapted"] < 0.02  # offset-free: the push is compensated
    assert errors["stale"] > 10 * errors["adapted"]  # the trained model's plans sag below it


class HoverPolicy:
    """A PD hover for the nominal drone: exactly gravity's thrust at the reference, so no
    steady-state error in its own world, and a sag of ``-FORCE / GAIN`` m under the push."""

    GAIN = 6.0

    def __init__(self, config) -> None:
        self.config = config

    def act(self, obs: np.ndarray) -> np.ndarray:
        height, velocity, reference = (float(x) for x in obs)
        thrust = self.config.mass * self.config.gravity + self.GAIN * (reference - height) - 4.0 * velocity
        return np.array([np.clip(thrust, 0.0, self.config.max_thrust)], dtype=np.float32)

    def reset(self) -> None:
        pass


@pytest.mark.parametrize("compensate", [True, False])
def test_compensation_adds_the_pushs_thrust_to_the_policy(drone, compensate) -> None:
    """A policy trained in the nominal world, acting alone in the pushed world: with
    ``compensate`` its action gets 4 N more thrust as soon as the bias knows the push (closed
    form: the force), and it holds the reference as in its own world; without, it sags by
    ``-FORCE / GAIN`` (step by step simulation)."""
    env, policy = pushed_drone(), HoverPolicy(drone.unwrapped.config)
    exact = LinearDynamics(drone.unwrapped.observation_model())
    model = AdaptiveDynamics(exact, AdaptationConfig("bias", compensate=compensate))
    agent = HybridAgent(policy, model, None, NeverPlan(), drone.action_space)
    obs, _ = env.reset(seed=0, options={"height": 2.0, "reference": 3.0})
    agent.reset()
    heights, extra = [], []
    for _ in range(150):
        action = agent.act(obs)
        extra.append(float(action[0] - policy.act(obs)[0]))
        obs, *_ = env.step(action)
        heights.append(float(obs[0]))
    error = np.mean(heights[-50:]) - 3.0
    if compensate:
        assert extra[0] == 0.0  # nothing known yet
        np.testing.assert_allclose(extra[1:], -FORCE, atol=1e-3)  # the action never hit a bound
        assert abs(error) < 0.01
    else:
        assert extra == [0.0] * 150
        assert error == pytest.approx(FORCE / HoverPolicy.GAIN, abs=0.01)


def test_the_linear_residual_recovers_a_heavier_pendulums_torque_gain() -> None:
    """Pendulum-v1's bob 1.5 times heavier: a torque ``u`` changes the angular velocity by
    ``3 dt u / 1.5`` instead of ``3 dt u``, so the exact model's miss in it is ``-0.05 u``,
    linear in the action. Fitted to a full window of random-torque transitions, the linear
    residual's slope in the torque is that gain change to within 10% (the ridge's shrinkage at
    32 rows; a penalty that grew with the window would halve it)."""
    env = MassScale(gym.make("Pendulum-v1"), 1.5)
    model = AdaptiveDynamics(PendulumEquations(), AdaptationConfig("linear", window=32, restart=None))
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(32):
        action = rng.uniform(-2.0, 2.0, size=1).astype(np.float32)
        next_obs, *_ = env.step(action)
        model.observe(torch.as_tensor(obs), torch.as_tensor(action), torch.as_tensor(next_obs))
        obs = next_obs
    state = torch.as_tensor(obs)
    low, high = (model.residual(state, torch.tensor([u])) for u in (-0.5, 0.5))
    assert low is not None and high is not None
    assert float(high[2] - low[2]) == pytest.approx(-0.05, rel=0.1)


@pytest.mark.parametrize("kind", ["linear", "gradient"])
def test_reset_restores_the_trained_predictions_bit_for_bit_and_the_weights_are_untouched(
    trained, tmp_path, kind
) -> None:
    agent = HybridAgent.from_checkpoint(trained.run, adaptation=AdaptationConfig(kind, window=8))
    model = agent.model
    assert isinstance(model, AdaptiveDynamics)
    weights = {k: v.clone() for k, v in model.base.state_dict().items()}
    obs, action = torch.tensor([[1.0, 0.5, 3.0]]), torch.tensor([[11.0]])
    before = model.predict(obs, action).mean.clone()
    env = pushed_drone()
    state, _ = env.reset(seed=1)
    agent.reset()
    for _ in range(12):
        state, *_ = env.step(agent.act(state))
    assert model.adapted and not torch.equal(model.predict(obs, action).mean, before)
    agent.reset()
    assert not model.adapted and torch.equal(model.predict(obs, action).mean, before)
    assert all(torch.equal(weights[k], v) for k, v in model.base.state_dict().items())
    with pytest.raises(ConfigError, match="one env"):
        agent.choose_batch(np.stack([state, state]))
    with pytest.raises(ConfigError, match="adaptation= when loading"):
        agent.save(tmp_path / "adaptive")


def test_non_finite_transitions_never_enter_and_a_non_finite_fit_is_dropped(drone) -> None:
    model = AdaptiveDynamics(LinearDynamics(drone.unwrapped.observation_model()), AdaptationConfig(window=4))
    obs, action = torch.tensor([1.0, 0.0, 3.0]), torch.tensor([10.0])
    assert model.observe(obs, action, obs + 0.01)
    good = model.residual(obs, action)
    assert not model.observe(obs, action, torch.tensor([math.nan, 0.0, 3.0]))
    assert not model.observe(obs, torch.tensor([math.inf]), obs)
    assert "non-finite" in model.last_reason and model.dropped == 2
    assert torch.equal(model.residual(obs, action), good)  # the window kept only the finite one
    huge = torch.tensor([1e308, 0.0, 3.0], dtype=torch.float64)
    model.observe(obs, action, huge)  # a finite fit: kept
    kept = model.residual(obs, action)
    model.observe(obs, action, huge)  # the window's mean overflows to inf: dropped
    assert "not finite" in model.last_reason and torch.equal(model.residual(obs, action), kept)
    assert torch.isfinite(model.predict(obs[None], action[None]).mean).all()


def test_a_non_finite_compensation_leaves_the_policys_action(drone) -> None:
    """The model is NaN above 10 N: the forward difference at 10 N is, and so the correction."""
    poisoned = PoisonedDynamics(drone.unwrapped.observation_model(), threshold=10.0)
    model = AdaptiveDynamics(poisoned, AdaptationConfig(compensate=True))
    obs, action = torch.tensor([1.0, 0.0, 3.0]), torch.tensor([5.0])
    assert model.observe(obs, action, obs + 0.01) and model.adapted
    assert torch.isfinite(model.compensate(obs, action, torch.tensor([0.02]))).all()
    edge = torch.tensor([10.0])
    assert torch.equal(model.compensate(obs, edge, torch.tensor([0.02])), edge)
    assert "compensation was not finite" in model.last_reason
    with pytest.raises(InputError, match="compensate needs"):
        model.compensate(obs[None], edge, torch.tensor([0.02]))


def test_the_same_transitions_give_the_same_adaptation(drone) -> None:
    rng = np.random.default_rng(3)
    transitions = [torch.as_tensor(rng.normal(size=7)) for _ in range(20)]
    fits = []
    for _ in range(2):
        model = AdaptiveDynamics(
            LinearDynamics(drone.unwrapped.observation_model()), AdaptationConfig("linear", window=10)
        )
        for row in transitions:
            model.observe(row[:3], row[3:4], row[4:])
        fits.append(model.residual(torch.ones(3), torch.ones(1)))
    assert torch.equal(fits[0], fits[1])


def transitions(agent: HybridAgent, env: gym.Env, steps: int, seed: int) -> list[tuple[torch.Tensor, ...]]:
    """``steps`` real transitions ``(obs, action, next_obs)`` of ``agent`` in ``env``, from
    episodes reset with seeds ``seed``, ``seed + 1``, ...: an episode that ends (the tiny run's
    drone can crash under the push within 20 steps) is followed by the next."""
    episodes = 0
    obs, _ = env.reset(seed=seed)
    rows = []
    while len(rows) < steps:
        action = agent.act(obs)
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((torch.as_tensor(obs), torch.as_tensor(action), torch.as_tensor(next_obs)))
        obs = next_obs
        if terminated or truncated:
            episodes += 1
            agent.reset()
            obs, _ = env.reset(seed=seed + episodes)
    return rows


def one_step_means(model, rows) -> tuple[torch.Tensor, torch.Tensor]:
    """The members' mean prediction of each row's next state, and the truth, ``(N, S)`` each."""
    states, actions, truth = (torch.stack(column).double() for column in zip(*rows, strict=True))
    with torch.no_grad():
        return model.predict(states, actions).mean.mean(dim=0), truth


@pytest.mark.parametrize("kind", ["bias", "linear", "gradient"])
def test_in_the_training_world_adaptation_barely_changes_predictions(trained, kind) -> None:
    """On nominal drone transitions (the tiny model's one-step error is 0.017), adaptation
    moves held-out predictions by less than that error on average and does not make them worse
    (at most 1.1x the error; measured 1.01-1.04x, and 0.66x for ``linear``, which learns the
    tiny model's own error)."""
    base = HybridAgent.from_checkpoint(trained.run, gate=AlwaysPlan())
    model = AdaptiveDynamics(base.model, AdaptationConfig(kind, window=32))
    rows = transitions(base, gym.make("hybrid/DroneAltitude-v0"), 80, seed=5)
    for row in rows[:32]:
        model.observe(*row)
    assert model.adapted
    trained_mean, truth = one_step_means(base.model, rows[32:])
    adapted_mean, _ = one_step_means(model, rows[32:])
    trained_error = float((trained_mean - truth).abs().mean())
    change = float((adapted_mean - trained_mean).abs().mean())
    assert change <= max(trained_error, 1e-3)
    assert float((adapted_mean - truth).abs().mean()) <= 1.1 * trained_error + 1e-4


def test_gradient_steps_learn_the_pushed_drone_and_are_deterministic(trained) -> None:
    """On the pushed drone the trained network's one-step error on held-out transitions at
    least halves after gradient adaptation on 32 others; the same transitions give the same
    weights bit for bit, and the trained network is untouched."""
    base = HybridAgent.from_checkpoint(trained.run, gate=AlwaysPlan())
    rows = transitions(base, pushed_drone(), 64, seed=2)
    trained_weights = [p.clone() for p in base.model.parameters()]
    tuned = []
    for _ in range(2):
        model = AdaptiveDynamics(base.model, AdaptationConfig("gradient", window=32, gradient_steps=10))
        for row in rows[:32]:
            model.observe(*row)
        tuned.append(model)
    first, second = (m.adapted_state() for m in tuned)
    assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)
    assert all(torch.equal(a, b) for a, b in zip(base.model.parameters(), trained_weights, strict=True))
    trained_mean, truth = one_step_means(base.model, rows[32:])
    adapted_mean, _ = one_step_means(tuned[0], rows[32:])
    trained_error = float((trained_mean - truth).abs().mean())
    assert float((adapted_mean - truth).abs().mean()) <= 0.5 * trained_error


def test_a_gradient_step_whose_loss_is_not_finite_is_dropped(trained, drone) -> None:
    base = HybridAgent.from_checkpoint(trained.run, gate=AlwaysPlan())
    model = AdaptiveDynamics(base.model, AdaptationConfig("gradient", window=8))
    obs, action = torch.tensor([1.0, 0.0, 3.0]), torch.tensor([10.0])
    assert model.observe(obs, action, obs + 0.01) and model.adapted and model.last_reason == ""
    kept = model.predict(obs[None], action[None]).mean.clone()
    model.observe(obs, action, torch.tensor([3e38, 0.0, 3.0]))  # finite, but its square is not
    assert "loss was not finite" in model.last_reason and model.dropped == 1
    assert torch.equal(model.predict(obs[None], action[None]).mean, kept)
    with pytest.raises(ConfigError, match="torch network"):
        AdaptiveDynamics(LinearDynamics(drone.unwrapped.observation_model()), AdaptationConfig("gradient"))
