"""The MPC problem written out explicitly (states as variables, no condensing), solved by cvxpy.

An independent reference for ``LinearMPC``: it shares no code with ``hybrid.mpc`` beyond the
model's matrices, and uses another solver (Clarabel, an interior-point method).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from hybrid.mpc import LinearMPC


def solve_explicit(mpc: LinearMPC, x0: np.ndarray, reference: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
    """Optimal controls ``(N, nu)`` of the same problem as ``mpc.solve(x0, reference, u_prev)``.

    ``reference`` is ``(N, ny)``.
    """
    model, N = mpc.model, mpc.horizon
    A, B, c = model.sequences(N)
    X = cp.Variable((N, model.nx))
    U = cp.Variable((N, model.nu))
    Q = np.broadcast_to(mpc.Q, (N, model.ny, model.ny))
    constraints = [X[0] == x0]
    constraints += [X[k + 1] == A[k] @ X[k] + B[k] @ U[k] + c[k] for k in range(N - 1)]
    cost = 0
    previous = u_prev
    for k in range(N):
        y = model.C @ X[k] + model.D @ U[k]
        change = U[k] - previous
        cost += cp.quad_form(y - reference[k], cp.psd_wrap(Q[k]))
        cost += cp.quad_form(change, cp.psd_wrap(mpc.S)) + cp.quad_form(U[k], cp.psd_wrap(mpc.R))
        for lower, upper, value in (
            (mpc.u_min, mpc.u_max, U[k]),
            (mpc.du_min, mpc.du_max, change),
        ):
            constraints += _finite_bounds(lower, upper, value)
        if k > 0 or np.abs(model.D).max() > 0:
            constraints += _finite_bounds(mpc.y_min, mpc.y_max, y)
        previous = U[k]
    problem = cp.Problem(cp.Minimize(cost), constraints)
    try:
        problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    except cp.error.SolverError:  # a badly scaled random problem can stall the interior point
        problem.solve(solver=cp.OSQP, eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000, polishing=True)
    assert problem.status == cp.OPTIMAL, problem.status
    return np.asarray(U.value)


def _finite_bounds(lower: np.ndarray, upper: np.ndarray, value: cp.Expression) -> list[cp.Constraint]:
    constraints = []
    for index in range(len(lower)):
        if np.isfinite(lower[index]):
            constraints.append(value[index] >= lower[index])
        if np.isfinite(upper[index]):
            constraints.append(value[index] <= upper[index])
    return constraints
