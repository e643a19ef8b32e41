"""The primer's drone: altitude hold with one thrust knob, as a gymnasium env.

State ``x = [p, p_dot]`` (height in m, vertical velocity in m/s), control ``u`` = thrust in N,
``0 <= u <= max_thrust``. With the drone's mass ``m`` plus a carried ``payload`` (together
``M = m + payload``), gravity ``g`` and a constant external force ``d`` the acceleration is
``(u + d) / M - g``, held constant over a step of ``dt`` seconds, so the discrete dynamics are
exact (zero-order hold)::

    p'     = p + dt p_dot + dt^2 / 2 ((u + d) / M - g)
    p_dot' = p_dot + dt ((u + d) / M - g)

which is :meth:`DroneAltitudeEnv.linear_model`: ``A = [[1, dt], [0, 1]]``,
``B = [dt^2 / (2M), dt / M]``, gravity and ``d`` in the affine term ``c``, ``C = [1, 0]``.
:meth:`DroneAltitudeEnv.change_physics` changes ``payload`` and ``d`` mid-episode (what the
wrappers of :mod:`hybrid.envs.perturb` do).

The commanded thrust is clipped to its bounds before it acts.
Observation ``[p, p_dot, r]`` with the reference height ``r`` (float32; optional Gaussian noise
on ``p`` and ``p_dot``). Reward at each step, from the observation and the action::

    -((p - r)^2 + velocity_weight p_dot^2 + thrust_weight ((u - m g) / max_thrust)^2)

(``m g``: the drone's own hover thrust, whatever it carries: the task does not change with the
world.)

The episode terminates when the drone leaves ``[0, ceiling]`` (a crash) and is truncated by the
registered time limit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid.errors import ConfigError
from hybrid.mpc import LinearModel


@dataclass(frozen=True)
class DroneConfig:
    """Physical and task parameters of :class:`DroneAltitudeEnv`."""

    mass: float = 1.0
    """Mass in kg."""
    gravity: float = 9.81
    """Gravitational acceleration in m/s^2."""
    dt: float = 0.05
    """Control period in s."""
    max_thrust: float = 20.0
    """Upper thrust bound in N (the lower bound is 0)."""
    disturbance: float = 0.0
    """Constant external vertical force in N (e.g. a wind gust or an unmodelled payload)."""
    payload: float = 0.0
    """Carried mass in kg, added to ``mass`` in the dynamics (not in the reward's hover thrust);
    ``> -mass``."""
    measurement_noise: float = 0.0
    """Standard deviation of Gaussian noise added to the observed ``p`` and ``p_dot``."""
    ceiling: float = 10.0
    """The episode terminates when the height leaves ``[0, ceiling]``."""
    reference_range: tuple[float, float] = (1.0, 5.0)
    """The reference height is drawn uniformly from this range at reset."""
    start_height_range: tuple[float, float] = (0.5, 1.5)
    """The start height is drawn uniformly from this range at reset (velocity 0)."""
    reference_schedule: tuple[tuple[int, float], ...] = ()
    """``(step, height)`` pairs: at that step of the episode the reference becomes ``height``."""
    velocity_weight: float = 0.1
    """Reward weight of ``p_dot^2``."""
    thrust_weight: float = 0.01
    """Reward weight of the thrust's deviation from hover, relative to ``max_thrust``."""

    def __post_init__(self) -> None:
        for name in ("mass", "gravity", "dt", "max_thrust", "ceiling"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be positive and finite, got {value}")
        for name in ("disturbance", "measurement_noise", "velocity_weight", "thrust_weight"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be finite, got {getattr(self, name)}")
        if not (np.isfinite(self.payload) and self.mass + self.payload > 0):
            raise ConfigError(f"payload must be finite and > -mass, got {self.payload}")
        if self.measurement_noise < 0:
            raise ConfigError(f"measurement_noise must be >= 0, got {self.measurement_noise}")
        for name in ("reference_range", "start_height_range"):
            low, high = getattr(self, name)
            if not (0 <= low <= high <= self.ceiling):
                raise ConfigError(f"{name} must satisfy 0 <= low <= high <= ceiling, got {(low, high)}")
        for step, height in self.reference_schedule:
            if step < 0 or not (0 <= height <= self.ceiling):
                raise ConfigError(f"reference_schedule entry {(step, height)} is out of range")

    @property
    def hover_thrust(self) -> float:
        """Thrust that holds the drone still without disturbance, ``m g``."""
        return self.mass * self.gravity


class DroneAltitudeEnv(gym.Env[np.ndarray, np.ndarray]):
    """The primer's drone altitude example; see the module docstring for the equations."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's declaration)

    def __init__(self, config: DroneConfig | None = None, **overrides: Any) -> None:
        base = config if config is not None else DroneConfig()
        self.config = DroneConfig(**{**base.__dict__, **overrides}) if overrides else base
        self.action_space = gym.spaces.Box(0.0, self.config.max_thrust, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(
            low=np.array([-np.inf, -np.inf, 0.0], dtype=np.float32),
            high=np.array([np.inf, np.inf, self.config.ceiling], dtype=np.float32),
            dtype=np.float32,
        )
        self._model = self.linear_model()
        self._state = np.zeros(2)
        self._reference = 0.0
        self._step_count = 0

    def linear_model(self) -> LinearModel:
        """The exact discrete dynamics, gravity and the disturbance in the affine term."""
        config = self.config
        dt, m = config.dt, config.mass + config.payload
        acceleration_offset = config.disturbance / m - config.gravity
        return LinearModel(
            A=np.array([[1.0, dt], [0.0, 1.0]]),
            B=np.array([[dt * dt / (2 * m)], [dt / m]]),
            C=np.array([[1.0, 0.0]]),
            c=np.array([dt * dt / 2 * acceleration_offset, dt * acceleration_offset]),
        )

    def observation_model(self) -> LinearModel:
        """The exact dynamics of the noise-free observation ``[p, p_dot, r]`` with the reference
        held (``r' = r``), ``C = I``: what a model learned from observations should recover."""
        model = self.linear_model()
        return LinearModel(
            A=np.block([[model.A, np.zeros((2, 1))], [np.zeros((1, 2)), np.ones((1, 1))]]),
            B=np.vstack([model.B, np.zeros((1, 1))]),
            C=np.eye(3),
            c=np.append(model.c, 0.0),
        )

    def change_physics(self, *, payload: float | None = None, disturbance: float | None = None) -> None:
        """Carry ``payload`` kg and feel the external force ``disturbance`` N from the next step on
        (``None`` keeps the current value). Raises :class:`~hybrid.errors.ConfigError` like
        :class:`DroneConfig`."""
        changes: dict[str, Any] = {"payload": payload, "disturbance": disturbance}
        self.config = dataclasses.replace(self.config, **{k: v for k, v in changes.items() if v is not None})
        self._model = self.linear_model()

    @property
    def state(self) -> np.ndarray:
        """The true state ``[p, p_dot]`` (float64), without measurement noise."""
        return self._state.copy()

    @property
    def reference(self) -> float:
        """The current reference height."""
        return self._reference

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start at rest at a random height. ``options``: ``height``, ``reference`` override."""
        super().reset(seed=seed)
        options = options or {}
        config = self.config
        height = options.get("height", self.np_random.uniform(*config.start_height_range))
        self._reference = float(options.get("reference", self.np_random.uniform(*config.reference_range)))
        self._state = np.array([float(height), 0.0])
        self._step_count = 0
        self._apply_schedule()
        return self._observation(), {"state": self.state}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (1,) or not np.isfinite(action).all():
            raise ValueError(f"action must be one finite thrust, got {action!r}")
        thrust = float(np.clip(action[0], 0.0, self.config.max_thrust))
        reward = self._reward(thrust)
        self._state = self._model.step(self._state, np.array([thrust]))
        self._step_count += 1
        self._apply_schedule()
        height = self._state[0]
        terminated = bool(height < 0.0 or height > self.config.ceiling)
        return self._observation(), reward, terminated, False, {"state": self.state}

    def _reward(self, thrust: float) -> float:
        config = self.config
        height, velocity = self._state
        thrust_error = (thrust - config.hover_thrust) / config.max_thrust
        return -float(
            (height - self._reference) ** 2
            + config.velocity_weight * velocity**2
            + config.thrust_weight * thrust_error**2
        )

    def _apply_schedule(self) -> None:
        for step, height in self.config.reference_schedule:
            if step == self._step_count:
                self._reference = float(height)

    def _observation(self) -> np.ndarray:
        measured = self._state.copy()
        if self.config.measurement_noise > 0:
            measured += self.np_random.normal(0.0, self.config.measurement_noise, size=2)
        return np.array([measured[0], measured[1], self._reference], dtype=np.float32)
