"""A terminal cost for the planners from the model's own linearisation: the Riccati value of an
equilibrium, given at run time (``agent.set_terminal_cost``, ``hybrid-eval --terminal-cost NAME``).

**Why.** A short plan under a constraint cannot see past its horizon: on InvertedPendulum-v5 the
alive reward is flat while the pole stands, so no 5-step plan prefers the rest state over a lean
that a few steps later no plan can recover inside ``|x| <= 0.15`` m, and every constrained
planner dropped the pole within about 40 steps (docs/safety_measured.md), although an LQR on the
exact physics holds the cart within 0.0135 m from every start state
(``hybrid.eval.lqr_certificate``). MPC's textbook remedy is a terminal cost that knows what lies
beyond the horizon: the infinite-horizon cost-to-go ``x' P x`` of the linearisation at the
equilibrium the task holds, ``P`` the solution of the discrete algebraic Riccati equation.

**What.** :class:`TerminalCost` names the equilibrium ``(s*, a*)`` and the weights ``Q = diag
(state_weights)``, ``R = diag(control_weights)``. :func:`riccati_value` linearises the
ensemble mean at it (``A = d f / d s``, ``B = d f / d a`` by autograd), solves for ``P``
(:func:`riccati`) and returns :class:`RiccatiValue`, a :class:`~hybrid.core.ValueFunction`
whose members are the planner's own value's (none: zero) minus ``weight (s - s*)' P (s - s*)``.
The planners add it at the horizon as they add any value (``gamma^H V(s_H)``, alive rows only;
the QP planner quadratises it), so a terminated plan gets no terminal term: keep ``weight x' P
x`` below what falling loses (on InvertedPendulum ``P`` is about 40 at the bound's edge, the
value of standing about 100).

:data:`TERMINAL_COSTS` names the suite's: ``upright_lqr`` for InvertedPendulum-v5 (rest at the
upright, ``Q = diag(100, 10, 1, 1)``, ``R = 0.1``, the weights of the exact-physics LQR of
docs/safety_terminal.md, weight 1: in a probe on 3 start states of ``runs/ip0``, weight 0.1 let
the constrained planner drop the pole within 55 steps, weight 1 held it for 1,000), and
``cart_target_lqr`` for the new task ``cart_target`` (``hybrid.tasks``: rest with the cart at
``x = 0.2`` m, the same ``Q`` and ``R``, weight 0.5: its term at the task's start, the cart at
0, is then about 36. Probed for 300 steps on two of the study's own start states, seeds
10000-10001: 0.1 left the cart where the policy keeps it, 0.3 and 0.5 moved it to the target,
0.7 dropped the pole from one; then for 1,000 steps on seeds 500-502, never evaluated: 0.3
scored 745-759, 0.5 805-817, so 0.5. Too large for some starts: ``runs/ip0``'s value of the old
task is 29 at the zero state (97 where its policy rests, ``x = -0.12`` m), so from one start of
20 the term outweighs it and the plan falls, docs/safety_tasks.md).

Shapes: ``S`` observation size, ``A`` action size, ``E_v`` value members.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.core import DynamicsModel, ValueFunction
from hybrid.errors import ConfigError


@dataclass(frozen=True)
class TerminalCost:
    """The equilibrium and weights of a Riccati terminal cost (see the module docstring)."""

    state: tuple[float, ...]
    """``s* (S,)``: the equilibrium the plans should end near."""
    action: tuple[float, ...]
    """``a* (A,)``: the action that holds it (where the model is linearised with ``s*``)."""
    state_weights: tuple[float, ...]
    """``diag(Q) (S,)``, each finite and ``>= 0``."""
    control_weights: tuple[float, ...]
    """``diag(R) (A,)``, each finite and ``> 0``."""
    weight: float = 1.0
    """The terminal term is ``weight (s - s*)' P (s - s*)``, in the task's reward units."""
    env: str | None = None
    """The env it was written for (``None``: any with these sizes)."""

    def __post_init__(self) -> None:
        def finite(values: object) -> bool:
            return isinstance(values, (tuple, list)) and all(real(v) for v in values)

        def real(value: object) -> bool:
            return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)

        if not (finite(self.state) and finite(self.action) and self.state and self.action):
            raise ConfigError(
                f"TerminalCost needs a finite state and action, got {self.state!r:.80}, {self.action!r:.80}"
            )
        S, A = len(self.state), len(self.action)
        if not finite(self.state_weights) or len(self.state_weights) != S or min(self.state_weights) < 0:
            raise ConfigError(
                f"TerminalCost.state_weights must be {S} finite numbers >= 0, got {self.state_weights!r:.80}"
            )
        if (
            not finite(self.control_weights)
            or len(self.control_weights) != A
            or min(self.control_weights) <= 0
        ):
            raise ConfigError(
                f"TerminalCost.control_weights must be {A} finite numbers > 0, "
                f"got {self.control_weights!r:.80}"
            )
        if not (real(self.weight) and self.weight > 0.0):
            raise ConfigError(f"TerminalCost.weight must be finite and > 0, got {self.weight}")


def riccati(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tolerance: float = 1e-11
) -> tuple[np.ndarray, np.ndarray]:
    """``P (n, n)``, the fixed point of ``P = Q + A' P (A - B K)`` with ``K = (R + B' P B)^-1 B'
    P A`` ``(m, n)``, iterated from ``P = Q`` until an iteration moves ``P`` by less than
    ``tolerance`` of its largest entry; a :class:`ConfigError` if it does not settle in 100,000
    iterations (an unstabilisable pair)."""
    P = Q.astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging P is caught as non-finite
        for _ in range(100_000):
            K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
            following = Q + A.T @ P @ (A - B @ K)
            if not np.isfinite(following).all():
                break
            if np.abs(following - P).max() <= tolerance * max(1.0, float(np.abs(following).max())):
                return following, np.linalg.solve(R + B.T @ following @ B, B.T @ following @ A)
            P = following
    raise ConfigError("the Riccati iteration did not settle: (A, B) is not stabilisable with these weights")


def linearised_mean(model: DynamicsModel, state: Tensor, action: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``A (S, S)`` and ``B (S, A)``: the Jacobians of the ensemble-mean next state at ``state
    (S,)``, ``action (A,)``, in float64; :class:`ConfigError` where the prediction or its
    Jacobian is not finite."""
    S = model.observation_size

    def mean_step(joined: Tensor) -> Tensor:
        return model.predict(joined[None, :S], joined[None, S:]).mean.mean(dim=0)[0]

    joined = torch.cat([state, action]).to(device=model.device, dtype=model.dtype)
    with torch.no_grad():
        following = mean_step(joined)
    jacobian = torch.autograd.functional.jacobian(mean_step, joined)
    if not (bool(torch.isfinite(following).all()) and bool(torch.isfinite(jacobian).all())):
        raise ConfigError(
            f"the model's prediction at the equilibrium is not finite (next state {following.tolist()}): "
            "no linearisation there"
        )
    matrix = jacobian.detach().double().cpu().numpy()
    return matrix[:, :S], matrix[:, S:]


class RiccatiValue:
    """``V_e(s) = base_e(s) - weight (s - s*)' P (s - s*)``: a
    :class:`~hybrid.core.ValueFunction` of ``E_v`` members (``base``'s, or one of zeros).

    Args:
        P: ``(S, S)`` symmetric.
        state: ``s* (S,)``.
        weight: the scale of the quadratic term.
        base: the value it adds to, or ``None``.
        discount: ``gamma`` (``base``'s when given).
    """

    def __init__(
        self, P: Tensor, state: Tensor, weight: float, base: ValueFunction | None, discount: float = 1.0
    ) -> None:
        S = int(state.shape[0])
        if P.shape != (S, S):
            raise ConfigError(f"P must be ({S}, {S}) for a state of {S} entries, got {tuple(P.shape)}")
        if base is not None and base.observation_size != S:
            raise ConfigError(f"the base value reads {base.observation_size} entries, the state has {S}")
        self.P, self.state, self.weight, self.base = P, state, float(weight), base
        self.observation_size = S
        self.ensemble_size = 1 if base is None else base.ensemble_size
        self.discount = float(discount if base is None else base.discount)

    def quadratic(self, obs: Tensor) -> Tensor:
        """``(s - s*)' P (s - s*)``: ``obs (..., S)`` -> ``(...)``."""
        return quadratic_form(obs, self.P, self.state)

    def values(self, obs: Tensor) -> Tensor:
        """Every member's value: ``obs (..., S)`` -> ``(E_v, ...)``; differentiable by autograd."""
        cost = self.weight * self.quadratic(obs)
        if self.base is None:
            return -cost.unsqueeze(0)
        return self.base.values(obs) - cost.unsqueeze(0)


def quadratic_form(obs: Tensor, P: Tensor | np.ndarray, state: Tensor | np.ndarray) -> Tensor:
    """``(s - s*)' P (s - s*)``: ``obs (..., S)``, ``P (S, S)``, ``state s* (S,)`` -> ``(...)``,
    in ``obs``'s dtype and device (as ``(d P) . d``: a quarter of an einsum's time on the
    planners' ``(E, N, S)`` batches)."""
    deviation = obs - torch.as_tensor(state, dtype=obs.dtype, device=obs.device)
    return ((deviation @ torch.as_tensor(P, dtype=obs.dtype, device=obs.device)) * deviation).sum(dim=-1)


def linearised_lqr(model: DynamicsModel, cost: TerminalCost) -> tuple[np.ndarray, np.ndarray]:
    """``P (S, S)`` and the LQR gain ``K (A, S)`` of ``model``'s ensemble-mean linearisation at
    ``cost``'s equilibrium with its weights (:func:`linearised_mean`, :func:`riccati`);
    :class:`ConfigError` for a cost of other sizes than the model's."""
    S, A = model.observation_size, model.action_size
    if (len(cost.state), len(cost.action)) != (S, A):
        raise ConfigError(
            f"the terminal cost is for states of {len(cost.state)} and actions of {len(cost.action)} "
            f"entries, the model's are {S} and {A}"
        )
    state = torch.tensor(cost.state, dtype=torch.float64)
    a_matrix, b_matrix = linearised_mean(model, state, torch.tensor(cost.action, dtype=torch.float64))
    return riccati(a_matrix, b_matrix, np.diag(cost.state_weights), np.diag(cost.control_weights))


def riccati_value(
    model: DynamicsModel, cost: TerminalCost, base: ValueFunction | None, discount: float = 1.0
) -> RiccatiValue:
    """:class:`RiccatiValue` of ``model``'s linearisation at ``cost``'s equilibrium (``base``:
    the value it adds to; ``discount``: its ``gamma`` without one). :class:`ConfigError` for a
    cost of other sizes than the model's."""
    P, _ = linearised_lqr(model, cost)
    return RiccatiValue(
        torch.as_tensor(P), torch.tensor(cost.state, dtype=torch.float64), cost.weight, base, discount
    )


def _pole_upright_at(cart: float, weight: float) -> TerminalCost:
    """InvertedPendulum-v5 at rest with the cart at ``cart`` m and the pole upright, with the
    exact-physics LQR's weights (module docstring)."""
    return TerminalCost(
        (cart, 0.0, 0.0, 0.0), (0.0,), (100.0, 10.0, 1.0, 1.0), (0.1,), weight, "InvertedPendulum-v5"
    )


TERMINAL_COSTS: dict[str, Callable[[gym.Env], TerminalCost]] = {
    "upright_lqr": lambda env: _pole_upright_at(0.0, 1.0),
    "cart_target_lqr": lambda env: _pole_upright_at(0.2, 0.5),
}
"""Name -> builder of a terminal cost from the env (``hybrid-eval --terminal-cost NAME``)."""


def terminal_cost_for(name: str, env: gym.Env) -> TerminalCost:
    """The registered terminal cost ``name`` for ``env``; :class:`ConfigError` for an unknown
    name or another env than the one it was written for."""
    if name not in TERMINAL_COSTS:
        raise ConfigError(
            f"unknown terminal cost {name!r:.40}; the registered ones: {', '.join(TERMINAL_COSTS)}"
        )
    cost = TERMINAL_COSTS[name](env)
    env_id = env.spec.id if env.spec is not None else None
    if cost.env is not None and env_id != cost.env:
        raise ConfigError(f"the terminal cost {name!r} is for {cost.env}, not {env_id}")
    return cost
