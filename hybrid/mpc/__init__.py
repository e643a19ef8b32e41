"""The primer's condensed linear MPC, solved as a box-constrained QP with ProxSuite.

The model (time-invariant, affine, or time-varying over the horizon)::

    x_{k+1} = A_k x_k + B_k u_k + c_k,        y_k = C x_k + D u_k,        k = 0 .. N-1

and the primer's cost over the outputs ``Y = [y_t, ..., y_{t+N-1}]``::

    J(U) = (Y - R)^T Qbar (Y - R) + (M U - b)^T Sbar (M U - b) + U^T Rbar U

Stacking gives ``Y = Lambda x + Phi U + affine`` and, up to a constant,
``J(U) = 1/2 U^T H U + U^T f`` with ``H = 2 (Phi^T Qbar Phi + M^T Sbar M + Rbar)`` and
``f = 2 (Phi^T Qbar a - M^T Sbar b)``, ``a = Lambda x + affine - R``. Bounds on ``u`` go to
ProxSuite's box interface; bounds on ``du`` and ``y`` become general inequalities.

Numerical limit of condensing. ``Lambda`` and ``Phi`` hold products of ``A`` up to the
horizon, so for an unstable ``A`` the entries of ``H`` grow like ``rho(A)^(2N)`` and its
condition number with them. The predictions ``Lambda x + Phi U`` stay accurate to ~1e-15
relative (measured up to ``rho^N = 2e6``), but the QP's solution degrades. Measured on
random 2-state systems against an independent solver on the explicit (non-condensed) problem:
up to ``rho^N ~ 2e2`` (``rho = 1.2, N = 30``; ``rho = 1.1, N = 50``; ``cond(H) <~ 1e7``) the
condensed solution matches to 1e-9; at ``rho = 1.2, N = 50`` (``rho^N ~ 9e3``,
``cond(H) ~ 7e9``) ProxSuite ends at its iteration cap, our stationarity check rejects the
point and the solve falls back (``ok=False``). :class:`LinearMPC` warns
(:class:`ConditioningWarning`) when ``cond(H) > 1e8``. Keep ``rho(A)^N`` below ~1e2, or
pre-stabilise the model (``u = K x + v``) before condensing.

ProxSuite facts this module is written around (ProxSuite 0.8, measured here): it never raises
on NaN or inf and spins for seconds on them, so non-finite data never reaches it; ``max_iter``
caps only the outer loop (work is ``max_iter * max_iter_in``), so both are always set; its
default infeasibility tolerance reports feasible MPC problems infeasible, so it is tightened; with box
constraints, a ``WARM_START`` that passes duals corrupts memory, so duals are warm-started only
by shifting the stored result in place (``WARM_START_WITH_PREVIOUS_RESULT``);
``SOLVED`` is not trusted without checking the bounds ourselves.
"""

from hybrid.mpc.condensing import CondensedQP
from hybrid.mpc.model import LinearModel, difference_matrix, prediction_matrices
from hybrid.mpc.solver import (
    MAX_CONDENSED_SIZE,
    ConditioningWarning,
    LinearMPC,
    MPCSolution,
    QPSettings,
    SolveStatus,
)

__all__ = [
    "MAX_CONDENSED_SIZE",
    "CondensedQP",
    "ConditioningWarning",
    "LinearMPC",
    "LinearModel",
    "MPCSolution",
    "QPSettings",
    "SolveStatus",
    "difference_matrix",
    "prediction_matrices",
]
