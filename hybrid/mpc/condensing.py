"""Condensing: the MPC problem as one QP in ``U`` (the primer's ``H`` and ``f``), and the
checks of the weights and bounds that go into it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hybrid.errors import ConfigError
from hybrid.mpc.model import LinearModel, prediction_matrices


class CondensingSettings(Protocol):
    """The horizon, weights and bounds a :class:`Condensation` reads (a
    :class:`~hybrid.mpc.LinearMPC` has them)."""

    horizon: int
    M: np.ndarray
    """``(N nu, N nu)`` the difference matrix: ``M U - b`` are the control changes."""
    Sbar: np.ndarray
    """``(N nu, N nu)`` block-diagonal weight of the control changes."""
    Rbar: np.ndarray
    """``(N nu, N nu)`` block-diagonal weight of the controls."""
    du_bounded: np.ndarray
    """``(nu,)`` bool: which control changes have a finite bound."""
    y_bounded: np.ndarray
    """``(ny,)`` bool: which outputs have a finite bound."""
    du_min: np.ndarray
    du_max: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    boxed: bool
    """Whether the controls have a finite box bound."""


def block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """``(N, d, d)`` blocks -> ``(N d, N d)`` block-diagonal matrix."""
    n, d, _ = blocks.shape
    out = np.zeros((n * d, n * d))
    for k in range(n):
        out[k * d : (k + 1) * d, k * d : (k + 1) * d] = blocks[k]
    return out


def check_psd(name: str, matrix: np.ndarray) -> None:
    if not np.allclose(matrix, np.swapaxes(matrix, -1, -2), rtol=1e-10, atol=1e-12):
        raise ConfigError(f"{name} must be symmetric, got {matrix!r}")
    eigenvalues = np.linalg.eigvalsh(matrix)
    scale = max(1.0, float(np.abs(eigenvalues).max(initial=0.0)))
    if eigenvalues.min(initial=0.0) < -1e-10 * scale:
        raise ConfigError(
            f"{name} must be positive semi-definite, its smallest eigenvalue is "
            f"{eigenvalues.min():.3g}; use e.g. M @ M.T or a diagonal of non-negative weights"
        )


def _bound_vector(name: str, value: object, size: int, fill: float) -> np.ndarray:
    """A bound given as ``None``, a scalar or ``(size,)`` -> ``(size,)`` with ``fill`` for ``None``."""
    if value is None:
        return np.full(size, fill)
    array = np.array(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(size, float(array))
    if array.shape != (size,):
        raise ConfigError(f"{name} must be a scalar or have shape ({size},), got {array.shape}")
    if np.isnan(array).any():
        raise ConfigError(f"{name} must not contain NaN (use +-inf for no bound), got {array}")
    return array


def bound_pair(name: str, lower: object, upper: object, size: int) -> tuple[np.ndarray, np.ndarray]:
    low = _bound_vector(f"{name}_min", lower, size, -np.inf)
    high = _bound_vector(f"{name}_max", upper, size, np.inf)
    if (low > high).any():
        index = int(np.argmax(low > high))
        raise ConfigError(
            f"{name}_min must not exceed {name}_max, got {low[index]} > {high[index]} at index {index}"
        )
    if np.isposinf(low).any() or np.isneginf(high).any():
        raise ConfigError(f"{name}_min must be < inf and {name}_max > -inf, got {low}, {high}")
    return low, high


@dataclass(frozen=True, eq=False)
class CondensedQP:
    """The condensed problem at one step, named as in the primer.

    ``N`` is the horizon, ``n = N nu`` the number of decision variables ``U``.
    """

    Lambda: np.ndarray
    """``(N ny, nx)``: outputs from the initial state."""
    Phi: np.ndarray
    """``(N ny, n)``: outputs from the controls (block lower triangular)."""
    affine: np.ndarray
    """``(N ny,)``: outputs from the affine term ``c`` (zero for a linear model)."""
    M: np.ndarray
    """``(n, n)``: finite-difference matrix, ``Delta U = M U - b``."""
    b: np.ndarray
    """``(n,)``: ``[u_{t-1}, 0, ..., 0]``."""
    a: np.ndarray
    """``(N ny,)``: ``Lambda x + affine - R``, the tracking error fixed at time ``t``."""
    Qbar: np.ndarray
    """``(N ny, N ny)``: block-diagonal output weights."""
    Sbar: np.ndarray
    """``(n, n)``: block-diagonal control-change weights."""
    Rbar: np.ndarray
    """``(n, n)``: block-diagonal control weights (zero unless ``R`` is given)."""
    H: np.ndarray
    """``(n, n)``: ``2 (Phi^T Qbar Phi + M^T Sbar M + Rbar)``."""
    f: np.ndarray
    """``(n,)``: ``2 (Phi^T Qbar a - M^T Sbar b)``."""
    u_lower: np.ndarray
    """``(n,)``: box lower bound on ``U`` (``-inf`` where unbounded)."""
    u_upper: np.ndarray
    """``(n,)``: box upper bound on ``U``."""
    constraint_matrix: np.ndarray
    """``(m, n)``: general inequalities ``lower <= G U <= upper`` (rows of ``M`` and ``Phi``)."""
    constraint_lower: np.ndarray
    """``(m,)``: lower bounds of the general inequalities."""
    constraint_upper: np.ndarray
    """``(m,)``: upper bounds of the general inequalities."""

    def cost(self, U: np.ndarray) -> float:
        """The primer's ``J(U)`` including its constant terms, for ``U (n,)``."""
        error = self.a + self.Phi @ U
        change = self.M @ U - self.b
        return float(error @ self.Qbar @ error + change @ self.Sbar @ change + U @ self.Rbar @ U)


class Condensation:
    """Everything of the QP that depends on the model and the weights but not on ``x``.

    ``f = f_from_x x + f_from_reference R + f_from_u_prev u_prev + f_constant`` (the first three
    are column blocks of :attr:`f_from_inputs`, so a solve makes ``f`` in one product); the general
    inequality rows are the ``du`` rows with a finite bound, then the ``y`` rows with a finite
    bound that the controls can move (a row of ``Phi`` that is all zero is fixed by ``x``).
    """

    def __init__(self, mpc: CondensingSettings, model: LinearModel, Qbar: np.ndarray) -> None:
        N, nu = mpc.horizon, model.nu
        self.Qbar = Qbar
        self.Lambda, self.Phi, self.affine = prediction_matrices(model, N)
        weighted_phi = self.Phi.T @ Qbar
        self.H = 2.0 * (weighted_phi @ self.Phi + mpc.M.T @ mpc.Sbar @ mpc.M + mpc.Rbar)
        self.H = 0.5 * (self.H + self.H.T)
        self.H_finite = bool(np.isfinite(self.H).all())
        from_x = 2.0 * weighted_phi @ self.Lambda
        from_reference = -2.0 * weighted_phi
        from_held_reference = from_reference.reshape(-1, N, model.ny).sum(axis=1)
        from_u_prev = -2.0 * (mpc.M.T @ mpc.Sbar)[:, :nu]
        constant = 2.0 * weighted_phi @ self.affine
        self.f_from_inputs = np.hstack([from_x, from_reference, from_u_prev, constant[:, None]])
        """``(n, nx + N ny + nu + 1)``: ``f`` from ``[x, reference, u_prev, 1]``, one product a solve."""
        self.f_from_held_inputs = np.hstack([from_x, from_held_reference, from_u_prev, constant[:, None]])
        """``(n, nx + ny + nu + 1)``: the same with one reference ``(ny,)`` held over the horizon."""
        nx, end = model.nx, model.nx + N * model.ny
        self.f_from_x = self.f_from_inputs[:, :nx]
        self.f_from_reference = self.f_from_inputs[:, nx:end]
        self.f_from_u_prev = self.f_from_inputs[:, end:-1]
        self.f_constant = self.f_from_inputs[:, -1]

        du_rows = np.flatnonzero(np.tile(mpc.du_bounded, N))
        controllable = np.abs(self.Phi).max(axis=1) > 0
        y_rows = np.flatnonzero(np.tile(mpc.y_bounded, N) & controllable)
        self.du_rows, self.y_rows = du_rows, y_rows
        self.constraint_matrix = np.vstack([mpc.M[du_rows], self.Phi[y_rows]])
        self.du_lower = np.tile(mpc.du_min, N)[du_rows]
        self.du_upper = np.tile(mpc.du_max, N)[du_rows]
        self.y_lower = np.tile(mpc.y_min, N)[y_rows]
        self.y_upper = np.tile(mpc.y_max, N)[y_rows]
        first_step = du_rows < nu
        n_du, n_general = len(du_rows), len(du_rows) + len(y_rows)
        self.dual_blocks = [
            (slice(start, stop), step)
            for start, stop, step in (
                (0, n_du, int(mpc.du_bounded.sum())),
                (n_du, n_general, int(mpc.y_bounded.sum())),
                (n_general, n_general + N * nu if mpc.boxed else n_general, nu),
            )
            if stop > start
        ]
        """Slices of ProxSuite's duals ``z`` (du rows, y rows, box) and their entries per step."""
        self.first_du_rows, self.first_du_components = np.flatnonzero(first_step), du_rows[first_step]

    def linear_term(self, inputs: np.ndarray) -> np.ndarray:
        """``f (n,)`` from ``inputs = [x, reference, u_prev, 1]``: ``(nx + N ny + nu + 1,)``, or
        ``(nx + ny + nu + 1,)`` for one reference held over the horizon."""
        held = len(inputs) == self.f_from_held_inputs.shape[1]
        return np.dot(self.f_from_held_inputs if held else self.f_from_inputs, inputs)

    def constraint_bounds(
        self, free_outputs: np.ndarray, u_prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the general rows given ``Lambda x + affine`` ``(N ny,)`` and ``u_prev``."""
        du_lower, du_upper = self.du_lower.copy(), self.du_upper.copy()
        shift = u_prev[self.first_du_components]
        du_lower[self.first_du_rows] += shift
        du_upper[self.first_du_rows] += shift
        fixed = free_outputs[self.y_rows]
        lower = np.concatenate([du_lower, self.y_lower - fixed])
        upper = np.concatenate([du_upper, self.y_upper - fixed])
        return lower, upper
