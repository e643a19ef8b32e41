"""The QP planner's constraints: each SQP iteration's condensed QP with the constraints of
:class:`~hybrid.constraints.Constraints` on the linearisation, made soft with an exact penalty.

On the linearisation ``x_{t+1} ~ A_t x_t + B_t u_t + c_t`` around the nominal, the constrained
outputs of step ``t`` are affine in the stage's ``z_t = (x_t, u_t)``::

    y_t = C (A_t x_t + B_t u_t + c_t) + D u_t = G_t z_t + C c_t,  G_t = C [A_t  B_t] + [0  D]

and the condensed QP's outputs are ``Z = Lambda x_0 + affine + Phi U`` (the planner's outputs
are the stages ``z_t``), so ``Y = Gbar Phi U + Gbar (Lambda x_0 + affine) + o``: rows of
inequalities in ``U``. Each row gets a slack ``s >= 0``::

    min_U,s  1/2 U^T H U + f^T U + penalty * sum(s)
    s.t.     y_min - s <= G U + h <= y_max + s,   u_min <= U <= u_max

The l1 penalty is exact: once ``penalty`` exceeds the largest multiplier of the hard
constraints, a linearisation that admits a feasible ``U`` gets the hard problem's solution
(every slack zero), and one that admits none gets a ``U`` of the least summed violation,
reported as such (:attr:`SoftSolution.violation`, measured on ``U``, not read off the slacks).

Rate bounds ``du_min <= u_t - u_{t-1} <= du_max`` are rows of differences of ``U``
(:func:`rate_rows`, the first from the action applied before), softened the same way: with
``du_min <= 0 <= du_max`` and the previous action inside the box they are always feasible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from proxsuite import proxqp

from hybrid.constraints import Constraints
from hybrid.mpc import QPSettings
from hybrid.mpc.condensing import CondensedQP

_UNBOUNDED = 1e20
"""Stand-in for an open bound: ProxSuite is never handed ``inf``."""


SOFT_PRIMAL_INFEASIBLE = 1e-12
"""ProxSuite's primal infeasibility tolerance for the soft QP, which is feasible by construction
(free slacks, a box that meets the rate rows): any infeasibility it declares is false. At the
solver's 1e-8 it declared one on a closed-loop drone step under speed and rate bounds
(``tests/test_rate_bounds.py``); at 1e-10 and below it solved that QP."""


@dataclass(frozen=True)
class ConstraintRows:
    """``lower <= G U + h <= upper``: the constraints of every step as rows in ``U``."""

    G: np.ndarray
    """``(m, n)``"""
    h: np.ndarray
    """``(m,)``"""
    lower: np.ndarray
    """``(m,)`` (``-inf`` where open)"""
    upper: np.ndarray
    """``(m,)`` (``inf`` where open)"""

    def violation(self, U: np.ndarray) -> float:
        """The summed amount by which ``U (n,)`` breaks the rows."""
        y = self.G @ U + self.h
        return float((np.maximum(y - self.upper, 0.0) + np.maximum(self.lower - y, 0.0)).sum())


def constraint_rows(
    constraints: Constraints,
    A: np.ndarray,
    B: np.ndarray,
    c: np.ndarray,
    condensed: CondensedQP,
    x: np.ndarray,
    margins: np.ndarray | None = None,
) -> ConstraintRows:
    """The rows of ``constraints`` over the horizon of the linearisation ``A (N, S, S)``,
    ``B (N, S, A)``, ``c (N, S)`` whose stage outputs ``z_t`` are ``condensed``'s, from ``x (S,)``
    (module docstring); rows with both sides open are left out. ``margins (N, p) >= 0`` move each
    step's bounds inward (the tightening by the ensemble's spread); where they close an
    interval, its row holds the output at the interval's middle."""
    N, S, _ = A.shape
    C = constraints.output_matrix
    D = constraints.feedthrough if constraints.feedthrough is not None else np.zeros((C.shape[0], B.shape[2]))
    stage = np.einsum("ps,tsz->tpz", C, np.concatenate([A, B], axis=2))  # (N, p, S + A)
    stage[:, :, S:] += D
    offsets = (c @ C.T).reshape(-1)  # (N p,)
    p, width = C.shape[0], stage.shape[2]
    Gbar = np.zeros((N * p, N * width))
    for t in range(N):
        Gbar[t * p : (t + 1) * p, t * width : (t + 1) * width] = stage[t]
    free_stages = condensed.Lambda @ x + condensed.affine
    G, h = Gbar @ condensed.Phi, Gbar @ free_stages + offsets
    lower, upper = np.tile(constraints.y_min, N), np.tile(constraints.y_max, N)
    kept = np.isfinite(lower) | np.isfinite(upper)
    if margins is not None:
        middle = 0.5 * (lower + upper)  # (inf where a side is open: such a row never closes)
        lower, upper = lower + margins.reshape(-1), upper - margins.reshape(-1)
        closed = lower > upper
        lower, upper = np.where(closed, middle, lower), np.where(closed, middle, upper)
    return ConstraintRows(G[kept], h[kept], lower[kept], upper[kept])


def rate_rows(constraints: Constraints, horizon: int, previous: np.ndarray) -> ConstraintRows:
    """The rate bounds ``du_min <= u_t - u_{t-1} <= du_max`` as rows in ``U (horizon A,)``, the
    first from ``previous (A,)`` (an entry that is NaN: no row); rows with both sides open are
    left out, and a set without rates has none. Linear in ``U`` with no model in them, so
    every linearisation keeps them exactly when it keeps them at all."""
    A = previous.shape[0]
    n = horizon * A
    if not constraints.rates:
        return ConstraintRows(np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros(0))
    assert constraints.du_min is not None and constraints.du_max is not None
    G = np.eye(n) - np.eye(n, k=-A)  # row t A + a: u_t[a] - u_{t-1}[a]
    h = np.zeros(n)
    h[:A] = -np.nan_to_num(previous, nan=0.0)
    lower = np.tile(np.broadcast_to(constraints.du_min, (A,)), horizon)
    upper = np.tile(np.broadcast_to(constraints.du_max, (A,)), horizon)
    kept = np.isfinite(lower) | np.isfinite(upper)
    kept[:A] &= np.isfinite(previous)
    return ConstraintRows(G[kept], h[kept], lower[kept], upper[kept])


@dataclass(frozen=True)
class SoftSolution:
    """What :func:`solve_soft` found."""

    U: np.ndarray
    """``(n,)`` inside the box."""
    violation: float
    """The summed violation of the rows by :attr:`U` (0 when the linearisation is kept feasible,
    up to the solver's tolerance)."""
    ok: bool
    """ProxSuite solved it (else :attr:`U` is not to be used)."""
    reason: str


def solve_soft(
    condensed: CondensedQP,
    rows: ConstraintRows,
    penalty: float,
    settings: QPSettings,
    hard: ConstraintRows | None = None,
) -> SoftSolution:
    """The soft-constrained QP of the module docstring on ProxSuite's dense solver (variables
    ``[U, s]``, ``s`` boxed to ``[0, inf)``), built anew for each call; ``hard`` rows (the
    rates, always feasible) without slacks."""
    H, f = condensed.H, condensed.f
    n, m = len(f), len(rows.h)
    if hard is None:
        hard = ConstraintRows(np.zeros((0, n)), np.zeros(0), np.zeros(0), np.zeros(0))
    k = len(hard.h)
    hessian = np.zeros((n + m, n + m))
    hessian[:n, :n] = H
    linear = np.concatenate([f, np.full(m, penalty)])
    identity = np.eye(m)
    inequalities = np.block([[rows.G, identity], [rows.G, -identity], [hard.G, np.zeros((k, m))]])
    lower = np.concatenate([
        np.maximum(rows.lower - rows.h, -_UNBOUNDED), np.full(m, -_UNBOUNDED),
        np.maximum(hard.lower - hard.h, -_UNBOUNDED),
    ])  # fmt: skip
    upper = np.concatenate([
        np.full(m, _UNBOUNDED), np.minimum(rows.upper - rows.h, _UNBOUNDED),
        np.minimum(hard.upper - hard.h, _UNBOUNDED),
    ])  # fmt: skip
    box_lower = np.concatenate([np.maximum(condensed.u_lower, -_UNBOUNDED), np.zeros(m)])
    box_upper = np.concatenate([np.minimum(condensed.u_upper, _UNBOUNDED), np.full(m, _UNBOUNDED)])
    qp = proxqp.dense.QP(n + m, 0, 2 * m + k, True)
    settings.configure(qp)
    qp.settings.eps_primal_inf = min(qp.settings.eps_primal_inf, SOFT_PRIMAL_INFEASIBLE)
    qp.init(
        H=hessian,
        g=linear,
        A=None,
        b=None,
        C=inequalities,
        l=lower,
        u=upper,
        l_box=box_lower,
        u_box=box_upper,
    )
    qp.solve()
    status = qp.results.info.status
    if status not in (proxqp.PROXQP_SOLVED, proxqp.PROXQP_MAX_ITER_REACHED):
        return SoftSolution(np.zeros(n), np.inf, False, f"ProxSuite returned {status.name}")
    U = np.clip(np.array(qp.results.x[:n]), condensed.u_lower, condensed.u_upper)
    if not np.isfinite(U).all():
        return SoftSolution(np.zeros(n), np.inf, False, "ProxSuite returned a non-finite U")
    reason = "" if status == proxqp.PROXQP_SOLVED else "max_iter: ProxSuite's iteration cap"
    return SoftSolution(U, rows.violation(U) + hard.violation(U), True, reason)
