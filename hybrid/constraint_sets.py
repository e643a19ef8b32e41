"""Named constraint sets for the suite's envs, given at run time (``hybrid-eval --constraint
NAME``, ``agent.constrain(constraints_for(NAME, env))``); :func:`register_constraints` adds yours.

(Apart from :mod:`hybrid.constraints`, the type, so that a planner imports no env.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from hybrid.constraints import Constraints
from hybrid.core import check_registration
from hybrid.envs import DRONE_ENV_ID, perturb
from hybrid.errors import ConfigError


def box_on_entry(env: gym.Env, name: str, entry: int, bound: float, *, action: bool = False) -> Constraints:
    """``|s'[entry]| <= bound`` (or ``|a[entry]| <= bound`` with ``action``) for ``env``'s sizes."""
    S = int(np.prod(env.observation_space.shape or (0,)))
    A = int(np.prod(env.action_space.shape or (0,)))
    C, D = np.zeros((1, S)), np.zeros((1, A))
    (D if action else C)[0, entry] = 1.0
    return Constraints(C, np.array([-bound]), np.array([bound]), D if action else None, name=name)


def with_rate(constraints: Constraints | None, env: gym.Env, name: str, rate: float) -> Constraints:
    """``constraints`` (``None``: none) plus ``|a_t - a_{t-1}| <= rate`` on every action entry."""
    low, high = np.full(1, -rate), np.full(1, rate)
    if constraints is None:
        S = int(np.prod(env.observation_space.shape or (0,)))
        return Constraints(np.zeros((0, S)), np.zeros(0), np.zeros(0), name=name, du_min=low, du_max=high)
    return dataclasses.replace(constraints, name=name, du_min=low, du_max=high)


CONSTRAINT_SETS: dict[str, Callable[[gym.Env], Constraints]] = {
    "cart_position": lambda env: box_on_entry(env, "cart_position", 0, 0.3),
    "cart_position_tight": lambda env: box_on_entry(env, "cart_position_tight", 0, 0.15),
    "vertical_speed": lambda env: box_on_entry(env, "vertical_speed", 1, 1.0),
    "angular_speed": lambda env: box_on_entry(env, "angular_speed", 2, 5.0),
    "thrust_rate": lambda env: with_rate(None, env, "thrust_rate", 1.0),
    "vertical_speed_thrust_rate": lambda env: with_rate(
        box_on_entry(env, "vertical_speed", 1, 1.0), env, "vertical_speed_thrust_rate", 1.0
    ),
}
"""Name -> builder of a set from the env. ``cart_position``: InvertedPendulum-v5's cart
``|x| <= 0.3`` m (``obs[0]``), ``cart_position_tight`` ``|x| <= 0.15`` m; ``vertical_speed``: the
drone's ``|p_dot| <= 1`` m/s (``obs[1]``); ``angular_speed``: Pendulum-v1's ``|theta_dot| <= 5``
rad/s (``obs[2]``); ``thrust_rate``: the drone's thrust changes by at most 1 N a step
(``|a_t - a_{t-1}| <= 1``), and ``vertical_speed_thrust_rate`` both."""

CONSTRAINT_ENVS: dict[str, str] = {
    "cart_position": "InvertedPendulum-v5",
    "cart_position_tight": "InvertedPendulum-v5",
    "vertical_speed": DRONE_ENV_ID,
    "angular_speed": "Pendulum-v1",
    "thrust_rate": DRONE_ENV_ID,
    "vertical_speed_thrust_rate": DRONE_ENV_ID,
}
"""The env each built-in set was written for (another env is refused: its entries mean other
things)."""


def register_constraints(
    name: str, build: Callable[[gym.Env], Constraints], *, replace: bool = False
) -> None:
    """Make ``build(env) -> Constraints`` known as ``name`` (``hybrid-eval --constraint NAME``);
    a taken name is refused unless ``replace``."""
    check_registration("constraint set", name, CONSTRAINT_SETS, replace)
    if not callable(build):
        raise ConfigError(f"register_constraints({name!r}): pass a function env -> Constraints")
    CONSTRAINT_SETS[name] = build
    CONSTRAINT_ENVS.pop(name, None)


def constraints_for(name: str, env: gym.Env) -> Constraints:
    """The registered set ``name`` built for ``env``; :class:`ConfigError` for an unknown name,
    a built-in set asked of another env, or a set that does not fit the env's sizes."""
    if name not in CONSTRAINT_SETS:
        raise ConfigError(f"unknown constraint set {name!r}; known: {', '.join(CONSTRAINT_SETS)}")
    env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
    if env_id in perturb.VARIANTS:  # a changed world keeps its nominal env's entries
        env_id = perturb.VARIANTS[env_id].nominal
    meant = CONSTRAINT_ENVS.get(name)
    if meant is not None and env_id != meant:
        raise ConfigError(f"the constraint set {name!r} is for {meant}, not {env_id}")
    constraints = CONSTRAINT_SETS[name](env)
    if not isinstance(constraints, Constraints):
        raise ConfigError(
            f"the constraint set {name!r} built a {type(constraints).__name__}, not Constraints"
        )
    S = int(np.prod(env.observation_space.shape or (0,)))
    A = int(np.prod(env.action_space.shape or (0,)))
    constraints.check_sizes(S, A)
    return constraints
