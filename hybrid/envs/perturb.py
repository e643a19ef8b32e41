"""Changing worlds: gymnasium wrappers that change an env at a chosen step of every episode.

Each wrapper is a :class:`Perturbation`: the world is nominal until env step ``at_step`` of the
episode and changed from then on (``at_step=0``: from the start); every ``reset`` restores the
nominal world. Step ``k`` is the transition from the ``k``-th observation (the reset one is
``k = 0``): with ``at_step = k`` the action taken at observation ``k`` already acts in the
changed world, and an observation wrapper changes observations ``k, k + 1, ...``. Every
``reset`` and ``step`` reports the state of every wrapper in the stack::

    info["perturbations"] = {"mass_scale": {"active": True, "change_step": 100}, ...}

Wrappers compose (``ObservationNoise(ActionDelay(MassScale(env)))``). Random ones (gusts, noise)
draw from their own generator, seeded by ``reset(seed=...)``: the same seed gives the same
episode, and the env's own randomness is untouched.

- :class:`MassScale`: the drone carries a payload (``scale - 1`` times its mass); Pendulum-v1's
  bob mass (and optionally its length) is scaled; MuJoCo bodies' masses and inertias are scaled
  through ``env.unwrapped.model``.
- :class:`ExternalForce`: a constant or gusting force (the drone: vertical, in N; MuJoCo: a
  Cartesian force on a named body).
- :class:`ActuatorGain`: every action is multiplied by ``gain`` (a weaker or stronger actuator).
- :class:`ActionDelay`: the env receives the action of ``delay`` steps earlier.
- :class:`ObservationNoise`: Gaussian noise on the observation.

:data:`VARIANTS` are the registered changed worlds of the studies (``hybrid-eval --perturb``).
"""

from __future__ import annotations

import typing
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from hybrid.envs import REGISTRATIONS
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.errors import ConfigError


def _check_step(at_step: object) -> int:
    if not (isinstance(at_step, int | np.integer) and at_step >= 0):
        raise ConfigError(f"at_step must be an integer >= 0, got {at_step!r}")
    return int(at_step)


def _check_number(name: str, value: float, minimum: float | None = None) -> float:
    if not (np.isfinite(value) and (minimum is None or value >= minimum)):
        bound = "" if minimum is None else f" and >= {minimum}"
        raise ConfigError(f"{name} must be finite{bound}, got {value}")
    return float(value)


def _mujoco_model(env: gym.Env) -> Any | None:
    """``env.unwrapped.model`` when it is a MuJoCo model, else ``None``."""
    model = getattr(env.unwrapped, "model", None)
    return model if model is not None and hasattr(model, "body_mass") else None


def _body_ids(env: gym.Env, bodies: Sequence[str] | None) -> np.ndarray:
    """Ids of the named MuJoCo bodies (``None``: every body with mass)."""
    import mujoco

    model = typing.cast(Any, env.unwrapped).model  # a MuJoCo env's
    if bodies is None:
        return np.flatnonzero(model.body_mass > 0)
    ids = []
    for name in bodies:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(model.nbody)]
            raise ConfigError(f"no body {name!r} in {env.spec.id if env.spec else env}: it has {names}")
        ids.append(body)
    return np.array(ids)


class Perturbation(gym.Wrapper):
    """The world of ``env`` changes at step ``at_step`` of every episode (see the module docstring).

    Subclasses override :meth:`_change` (the world itself), :meth:`_action` (what reaches the
    env) or :meth:`_observation` (what the agent sees).
    """

    name: ClassVar[str] = "perturbation"
    changes_observations: ClassVar[bool] = False
    """Whether the change is to what the agent sees (then ``active`` from observation
    ``at_step`` on) rather than to the transitions (from transition ``at_step`` on)."""

    def __init__(self, env: gym.Env, at_step: int = 0) -> None:
        super().__init__(env)
        self.at_step = _check_step(at_step)
        self.steps = 0
        """Steps taken in the current episode."""
        self.active = False
        """Whether the world is changed now."""
        self.generator = np.random.default_rng()
        """This wrapper's own randomness (reseeded by ``reset(seed=...)``)."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self.generator = np.random.default_rng([seed, sum(map(ord, self.name))])
        self.steps = 0
        self._set(False)
        obs, info = self.env.reset(seed=seed, options=options)
        if self.at_step == 0:
            self._set(True)
        return self._observation(obs), self._info(info)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if not self.changes_observations and not self.active and self.steps >= self.at_step:
            self._set(True)  # this transition runs in the changed world
        obs, reward, terminated, truncated, info = self.env.step(self._action(action))
        self.steps += 1
        if self.changes_observations and not self.active and self.steps >= self.at_step:
            self._set(True)  # this observation is changed
        return self._observation(obs), float(reward), terminated, truncated, self._info(info)

    def _set(self, active: bool) -> None:
        self.active = active
        self._change(active)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        mine = {"active": self.active, "change_step": self.at_step}
        return {**info, "perturbations": {**info.get("perturbations", {}), self.name: mine}}

    def _change(self, active: bool) -> None:
        """Put the world in its changed (``active``) or nominal state."""

    def _action(self, action: Any) -> Any:
        """The action that reaches the env."""
        return action

    def _observation(self, obs: Any) -> Any:
        """The observation the agent sees."""
        return obs


class MassScale(Perturbation):
    """Heavier (``scale > 1``) or lighter bodies from ``at_step`` on.

    - ``hybrid/DroneAltitude-v0``: a payload of ``(scale - 1) * mass``: the same thrust gives
      ``1 / scale`` of the acceleration, and hovering needs ``scale`` times the thrust.
    - Pendulum-v1: the bob's mass ``m`` times ``scale`` (the torque's effect divided by it), and
      its length ``l`` times ``length_scale``.
    - MuJoCo envs: the masses and rotational inertias of ``bodies`` (names; ``None``: every body
      with mass) times ``scale`` (a uniformly denser body), through ``env.unwrapped.model``.

    Raises :class:`~hybrid.errors.ConfigError` for another env or a non-positive scale.
    """

    name = "mass_scale"

    def __init__(
        self,
        env: gym.Env,
        scale: float,
        at_step: int = 0,
        *,
        length_scale: float = 1.0,
        bodies: Sequence[str] | None = None,
    ) -> None:
        self.scale = _check_number("scale", scale, 0.0)
        self.length_scale = _check_number("length_scale", length_scale, 0.0)
        if self.scale == 0 or self.length_scale == 0:
            raise ConfigError(f"scale and length_scale must be > 0, got {scale}, {length_scale}")
        raw = typing.cast(Any, env.unwrapped)  # a MuJoCo env
        if self.length_scale != 1.0 and not isinstance(raw, PendulumEnv):
            raise ConfigError("length_scale applies to Pendulum-v1 only")
        if isinstance(raw, DroneAltitudeEnv):
            self._nominal: Any = raw.config.payload
        elif isinstance(raw, PendulumEnv):
            self._nominal = (raw.m, raw.l)
        elif _mujoco_model(env) is not None:
            self.body_ids = _body_ids(env, bodies)
            """The ids of the MuJoCo bodies made heavier."""
            self._nominal = (raw.model.body_mass.copy(), raw.model.body_inertia.copy())
        else:
            raise ConfigError(
                f"MassScale knows the drone, Pendulum-v1 and MuJoCo envs, not {type(raw).__name__}"
            )
        super().__init__(env, at_step)

    def _change(self, active: bool) -> None:
        raw, factor = self.env.unwrapped, self.scale if active else 1.0
        if isinstance(raw, DroneAltitudeEnv):
            raw.change_physics(payload=self._nominal + (factor - 1.0) * raw.config.mass)
        elif isinstance(raw, PendulumEnv):
            mass, length = self._nominal
            raw.m, raw.l = mass * factor, length * (self.length_scale if active else 1.0)
        else:
            import mujoco

            mass, inertia = self._nominal
            physics = typing.cast(Any, raw)  # a MuJoCo env
            physics.model.body_mass[:] = mass
            physics.model.body_inertia[:] = inertia
            physics.model.body_mass[self.body_ids] *= factor
            physics.model.body_inertia[self.body_ids] *= factor
            # mj_setConst works in the data it is given, setting qpos to qpos0: on a scratch one,
            # so that the env's state goes on from where the change finds it
            mujoco.mj_setConst(physics.model, mujoco.MjData(physics.model))


class ExternalForce(Perturbation):
    """A constant force, plus independent Gaussian gusts of std ``gust_std`` each step.

    - ``hybrid/DroneAltitude-v0``: ``force`` is vertical, in N (negative pushes down).
    - MuJoCo envs: ``force`` is a Cartesian ``(3,)`` force in N on ``body``, applied through
      ``data.xfrc_applied``.

    Raises :class:`~hybrid.errors.ConfigError` for other envs (Pendulum-v1 has no force input:
    use :class:`MassScale` or :class:`ActuatorGain`).
    """

    name = "external_force"

    def __init__(
        self,
        env: gym.Env,
        force: float | Sequence[float],
        at_step: int = 0,
        *,
        gust_std: float = 0.0,
        body: str | None = None,
    ) -> None:
        raw = typing.cast(Any, env.unwrapped)  # a MuJoCo env
        self.gust_std = _check_number("gust_std", gust_std, 0.0)
        self.force = np.asarray(force, dtype=np.float64)
        if not np.isfinite(self.force).all():
            raise ConfigError(f"force must be finite, got {force}")
        if isinstance(raw, DroneAltitudeEnv):
            if self.force.shape != ():
                raise ConfigError(f"the drone's force is one vertical value in N, got {force}")
            self._nominal: Any = raw.config.disturbance
        elif _mujoco_model(env) is not None:
            if self.force.shape != (3,) or body is None:
                raise ConfigError("on a MuJoCo env give force=(fx, fy, fz) and the body it pushes")
            self._body = int(_body_ids(env, [body])[0])
        else:
            raise ConfigError(f"ExternalForce knows the drone and MuJoCo envs, not {type(raw).__name__}")
        self.body = body
        """The MuJoCo body pushed, by name (``None`` on the drone)."""
        super().__init__(env, at_step)

    def _change(self, active: bool) -> None:
        if not active:
            self._apply(np.zeros_like(self.force))

    def _action(self, action: Any) -> Any:
        if self.active:
            gust = self.generator.normal(0.0, self.gust_std, self.force.shape) if self.gust_std else 0.0
            self._apply(self.force + gust)
        return action

    def _apply(self, force: np.ndarray) -> None:
        raw = typing.cast(Any, self.env.unwrapped)  # a MuJoCo env
        if isinstance(raw, DroneAltitudeEnv):
            raw.change_physics(disturbance=self._nominal + float(force))
        else:
            raw.data.xfrc_applied[self._body, :3] = force


class ActuatorGain(Perturbation):
    """Every action times ``gain`` (about zero; the env clips as it always does): ``gain < 1`` is
    actuator loss, e.g. a motor giving 70% of the commanded thrust at ``gain = 0.7``."""

    name = "actuator_gain"

    def __init__(self, env: gym.Env, gain: float, at_step: int = 0) -> None:
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ConfigError(f"ActuatorGain needs a Box action space, got {env.action_space}")
        self.gain = _check_number("gain", gain, 0.0)
        super().__init__(env, at_step)

    def _action(self, action: Any) -> Any:
        if not self.active:
            return action
        return (np.asarray(action, dtype=np.float64) * self.gain).astype(self.env.action_space.dtype)


class ActionDelay(Perturbation):
    """From ``at_step`` on the env receives the action the agent chose ``delay`` steps earlier
    (before the episode's first action: the middle of the action box)."""

    name = "action_delay"

    def __init__(self, env: gym.Env, delay: int, at_step: int = 0) -> None:
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or not np.isfinite([space.low, space.high]).all():
            raise ConfigError(f"ActionDelay needs a bounded Box action space, got {space}")
        if not (isinstance(delay, int | np.integer) and delay >= 1):
            raise ConfigError(f"delay must be an integer >= 1, got {delay!r}")
        self.delay = int(delay)
        self._middle = ((space.low.astype(np.float64) + space.high) / 2).astype(space.dtype)
        self._history: deque[np.ndarray] = deque()
        super().__init__(env, at_step)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._history = deque([self._middle.copy() for _ in range(self.delay)])
        return super().reset(seed=seed, options=options)

    def _action(self, action: Any) -> Any:
        self._history.append(np.asarray(action, dtype=self.env.action_space.dtype).copy())
        delayed = self._history.popleft()
        return delayed if self.active else action


class ObservationNoise(Perturbation):
    """Gaussian noise of std ``std`` (a scalar or one per observation entry) on observations
    ``at_step, at_step + 1, ...`` (cast back to the observation dtype)."""

    name = "observation_noise"
    changes_observations = True

    def __init__(self, env: gym.Env, std: float | Sequence[float], at_step: int = 0) -> None:
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box):
            raise ConfigError(f"ObservationNoise needs a Box observation space, got {space}")
        self.std = np.broadcast_to(np.asarray(std, dtype=np.float64), space.shape).copy()
        if not (np.isfinite(self.std).all() and (self.std >= 0).all()):
            raise ConfigError(f"std must be finite and >= 0, got {std}")
        super().__init__(env, at_step)

    def _observation(self, obs: Any) -> Any:
        if not self.active:
            return obs
        noisy = np.asarray(obs, dtype=np.float64) + self.generator.normal(0.0, 1.0, self.std.shape) * self.std
        return noisy.astype(self.env.observation_space.dtype)


@dataclass(frozen=True)
class Variant:
    """A registered changed world."""

    env_id: str
    """Its gymnasium id."""
    nominal: str
    """The id of the world an agent is trained in."""
    change_step: int
    """The step of every episode at which the world changes."""
    max_episode_steps: int
    description: str
    """What changes (the docstring of its builder)."""


def drone_payload(at_step: int, **kwargs: Any) -> gym.Env:
    """hybrid/DroneAltitude-v0 picking up a payload of half its mass (0.5 kg) at step 100 of
    200: the same thrust then lifts 1/1.5 as fast, and hovering needs 14.7 N instead of 9.81 N."""
    return MassScale(DroneAltitudeEnv(**kwargs), 1.5, at_step=at_step)


HEAVY_PENDULUM_SCALE = 1.5
"""How many times heavier ``hybrid/PendulumHeavy-v1``'s bob becomes at its change."""


def heavy_pendulum(at_step: int, **kwargs: Any) -> gym.Env:
    """Pendulum-v1 whose bob becomes 1.5 times heavier at step 20 of 200, in the middle of the
    swing-up (its torque moves it 2/3 as much; gravity's pull on the angle is unchanged)."""
    return MassScale(PendulumEnv(**kwargs), HEAVY_PENDULUM_SCALE, at_step=at_step)


def heavy_pole(at_step: int, **kwargs: Any) -> gym.Env:
    """InvertedPendulum-v5 (MuJoCo) whose pole becomes twice as heavy (mass and inertia) at
    step 20."""
    from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv

    return MassScale(InvertedPendulumEnv(**kwargs), 2.0, at_step=at_step, bodies=["pole"])


def drone_wind(at_step: int, **kwargs: Any) -> gym.Env:
    """hybrid/DroneAltitude-v0 pushed down by a constant 4 N (a downdraft) from step 100 of
    200: the drift term changes, hovering needs 13.8 N instead of 9.81 N."""
    return ExternalForce(DroneAltitudeEnv(**kwargs), -4.0, at_step=at_step)


def pushed_pole(at_step: int, **kwargs: Any) -> gym.Env:
    """InvertedPendulum-v5 (MuJoCo) whose pole is pushed sideways by a constant 5 N at its centre
    of mass from step 20: the drift term changes; the pole stays up only leaning about 0.1 rad
    into the push (of the 0.2 allowed) while the cart's motor holds the push."""
    return _pole_pushed_by(5.0, at_step, kwargs)


def hard_pushed_pole(at_step: int, **kwargs: Any) -> gym.Env:
    """InvertedPendulum-v5 (MuJoCo) whose pole is pushed sideways by a constant 7 N at its
    centre of mass from step 20: the pole must lean about 0.14 rad into it (of the 0.2 allowed)
    and the cart's motor must hold the push, or the cart drifts into its rail; the preset run's
    5-step planner on this world's exact physics holds 354.8 of the 980 pushed steps over 10
    start states (``python -m hybrid.eval.ceiling``, docs/adaptation_policy.md)."""
    return _pole_pushed_by(7.0, at_step, kwargs)


def _pole_pushed_by(newtons: float, at_step: int, kwargs: dict[str, Any]) -> gym.Env:
    """InvertedPendulum-v5 whose pole is pushed along +x by ``newtons`` at its centre of mass
    from ``at_step`` on."""
    from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv

    return ExternalForce(InvertedPendulumEnv(**kwargs), (newtons, 0.0, 0.0), at_step=at_step, body="pole")


_BUILDERS = {
    build.__name__: build
    for build in (drone_payload, drone_wind, heavy_pendulum, heavy_pole, pushed_pole, hard_pushed_pole)
}
"""The changed worlds' builders by name (the entry points of :data:`hybrid.envs.REGISTRATIONS`)."""

VARIANTS: dict[str, Variant] = {
    registration.env_id: Variant(
        registration.env_id,
        registration.nominal,
        registration.kwargs["at_step"],
        registration.max_episode_steps,
        " ".join((_BUILDERS[registration.entry_point.rsplit(":", 1)[1]].__doc__ or "").split()),
    )
    for registration in REGISTRATIONS
    if registration.nominal is not None
}
"""The changed worlds of the studies, by gymnasium id (registered in :mod:`hybrid.envs`)."""


def variant(name: str) -> Variant:
    """The registered variant ``name`` (its id), else :class:`~hybrid.errors.ConfigError` listing them."""
    if name not in VARIANTS:
        raise ConfigError(f"unknown changed world {name!r}; registered: {sorted(VARIANTS)}")
    return VARIANTS[name]
