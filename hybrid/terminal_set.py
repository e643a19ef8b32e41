"""A terminal set for the safety filter: the largest level set of a terminal cost's Riccati value
inside the constraints, an ellipsoid that the LQR keeps the model's linearisation in.

**Why.** The predictive safety filter (Wabersich and Zeilinger 2021) keeps a learned policy's
action, or changes it least, so that a predicted trajectory stays inside the constraints. Only a
trajectory that *ends in a set it can stay in forever* makes that recursive: without one, a
short horizon keeps the cart inside ``|x| <= 0.15`` m for its few steps while the pole leans
where no later action recovers, and InvertedPendulum's filter dropped the pole
(docs/safety_terminal.md). MPC's remedy is a control-invariant terminal set.

**What.** For a :class:`~hybrid.terminal_cost.TerminalCost` with equilibrium ``(s*, a*)``,
:func:`terminal_set` linearises the model's ensemble mean there (``A``, ``B``), solves the
Riccati equation for ``P`` and the LQR gain ``K`` (:func:`hybrid.terminal_cost.riccati`) and
takes the ellipsoid ``E = {s : (s - s*)' P (s - s*) <= c}`` with the largest ``c`` for which

- every state bound of the constraints (a row of ``C s' + D a`` with ``D = 0``) holds on all
  of ``E``: ``c <= (y_bound - C_i s*)^2 / (C_i P^-1 C_i')`` for each finite side, and
- the LQR action ``a* - K (s - s*)`` stays inside the action box on all of ``E``.

On the linearisation, ``E`` is then invariant under the LQR: ``P = Q + K' R K + (A - B K)' P
(A - B K)`` makes ``(s - s*)' P (s - s*)`` fall along the closed loop, so from any state of
``E`` some action keeps every later state in ``E`` and inside the bounds. Added to the planner's
constraints as one state function (:meth:`TerminalSet.constraints_with`), ``g(s') = radius
(sqrt(q(s') / c) - 1) <= 0`` with ``q(s) = (s - s*)' P (s - s*)`` (``radius``: the set's reach
along the state bound it comes nearest, so that the safety gate's margin reads in that bound's
units), it asks every predicted state of every member to stay in ``E``. The set does not know
where the env's episode ends (InvertedPendulum's ``|angle| <= 0.2``): the planners' own ranking
of predicted terminations handles that. The
real physics is not the linearisation, and the learned model not the physics: the set is
invariant for the model's linear part only, which is what it is measured against.

Shapes: ``S`` observation size, ``A`` action size.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

from hybrid.constraints import Constraints
from hybrid.core import DynamicsModel
from hybrid.errors import ConfigError
from hybrid.terminal_cost import TerminalCost, linearised_lqr, quadratic_form


@dataclasses.dataclass(frozen=True, eq=False)
class TerminalSet:
    """``{s : (s - s*)' P (s - s*) <= level}`` (module docstring)."""

    P: np.ndarray
    """``(S, S)`` the Riccati solution of the model's linearisation at ``state``."""
    gain: np.ndarray
    """``K (A, S)``: the LQR action is ``a* - K (s - s*)``."""
    state: np.ndarray
    """``s* (S,)``."""
    level: float
    """``c > 0``: the largest level inside the state bounds with the LQR action in its box."""
    radius: float
    """The set's reach along the state bound it comes nearest, in that bound's units (the
    state function's scale; the action's units where no state is bounded)."""
    binding: str
    """What sets ``level``: ``"output i"`` (a state bound) or ``"action j"`` (the action box)."""

    def quadratic(self, obs: Tensor) -> Tensor:
        """``(s - s*)' P (s - s*)``: ``obs (..., S)`` -> ``(...)``."""
        return quadratic_form(obs, self.P, self.state)

    def outside(self, obs: Tensor) -> Tensor:
        """``g(s) = radius (sqrt(q(s) / level) - 1)``: ``obs (..., S)`` -> ``(...)``, ``<= 0``
        exactly on the set, in the units of the state bound it comes nearest (:attr:`radius`)."""
        return self.radius * (torch.sqrt(self.quadratic(obs).clamp_min(0.0) / self.level) - 1.0)

    def constraints_with(self, constraints: Constraints) -> Constraints:
        """``constraints`` plus :meth:`outside` among its state functions, named ``NAME+terminal_set``."""
        return dataclasses.replace(
            constraints,
            state_functions=(*constraints.state_functions, self.outside),
            name=f"{constraints.name}+terminal_set",
        )


def _largest_level(
    rows: np.ndarray, centre: np.ndarray, low: np.ndarray, high: np.ndarray, P_inverse: np.ndarray
) -> tuple[float, int, float]:
    """The largest ``c`` with ``low <= rows x <= high`` on ``{(x - centre)' P (x - centre) <=
    c}`` (``rows (k, S)``), the row that binds and its distance from the centre; ``inf`` when
    every side is open."""
    best, which, distance = math.inf, -1, math.inf
    for i, row in enumerate(rows):
        spread = float(row @ P_inverse @ row)  # max of (row . d)^2 over d' P d <= 1
        value = float(row @ centre)
        for bound in (low[i], high[i]):
            if math.isfinite(bound) and spread > 0.0:
                gap = abs(bound - value)
                if gap**2 / spread < best:
                    best, which, distance = gap**2 / spread, i, gap
    return best, which, distance


def terminal_set(
    model: DynamicsModel, cost: TerminalCost, constraints: Constraints, low: np.ndarray, high: np.ndarray
) -> TerminalSet:
    """The terminal set of ``cost``'s equilibrium under ``constraints``'s state bounds and the
    action box ``[low, high] (A,)`` (module docstring). :class:`ConfigError` for an equilibrium
    outside the bounds, a linearisation the Riccati iteration cannot stabilise or whose ``P`` is
    not positive definite (a state without weight), or constraints with no finite state bound
    and an unbounded action box (no set to bound)."""
    P, K = linearised_lqr(model, cost)
    S = model.observation_size
    state, action = np.array(cost.state, dtype=np.float64), np.array(cost.action, dtype=np.float64)
    if not np.linalg.eigvalsh((P + P.T) / 2.0).min() > 1e-12 * max(1.0, float(np.abs(P).max())):
        raise ConfigError(
            "the terminal set needs a positive-definite P (an ellipsoid, bounded every way): give every "
            "state a weight > 0 that the model's actions can steer"
        )
    P_inverse = np.linalg.inv(P)
    D = constraints.feedthrough
    pure = np.ones(constraints.outputs, dtype=bool) if D is None else ~np.any(D != 0.0, axis=1)
    rows = constraints.output_matrix[pure]
    y_low, y_high = constraints.y_min[pure], constraints.y_max[pure]
    outputs = rows @ state
    if np.any(outputs < y_low) or np.any(outputs > y_high):
        raise ConfigError(f"the equilibrium {cost.state} breaks a state bound of {constraints.name!r}")
    if np.any(action < low) or np.any(action > high):
        raise ConfigError(f"the equilibrium's action {cost.action} is outside the action box")
    by_state = _largest_level(rows, state, y_low, y_high, P_inverse)
    # the LQR action a* - K d ranges over +- sqrt(c K_j P^-1 K_j') on the set
    by_action = _largest_level(-K, np.zeros(S), low - action, high - action, P_inverse)
    if not math.isfinite(min(by_state[0], by_action[0])):
        raise ConfigError(f"{constraints.name!r} bounds no state and the action box is open: no set to bound")
    if by_state[0] <= by_action[0]:
        level, binding = by_state[0], f"output {int(np.flatnonzero(pure)[by_state[1]])}"
    else:
        level, binding = by_action[0], f"action {by_action[1]}"
    if not level > 0.0:
        raise ConfigError(
            f"the equilibrium lies on a bound of {constraints.name!r}: the terminal set is empty"
        )
    # the scale: the reach along the state bound the set comes nearest (reach / gap largest)
    reaches = [
        (math.sqrt(level * float(row @ P_inverse @ row)), min(abs(y_low[i] - out), abs(y_high[i] - out)))
        for i, (row, out) in enumerate(zip(rows, outputs, strict=True))
    ]
    finite = [(reach, gap) for reach, gap in reaches if math.isfinite(gap) and reach > 0.0]
    radius = max(finite, key=lambda pair: pair[0] / pair[1])[0] if finite else by_action[2]
    return TerminalSet(P, K, state, level, radius, binding)
