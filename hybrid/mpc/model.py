"""The linear model of the MPC (``x_{k+1} = A_k x_k + B_k u_k + c_k``, ``y_k = C x_k + D u_k``)
and its stacked predictions over the horizon (the primer's ``Lambda``, ``Phi`` and ``M``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybrid.errors import ConfigError


def as_matrix(name: str, value: object, shape: tuple[int, ...] | None = None) -> np.ndarray:
    array = np.array(value, dtype=np.float64)
    if shape is not None and array.shape != shape:
        raise ConfigError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ConfigError(f"{name} must be finite, got {array!r}")
    array.setflags(write=False)
    return array


def _sequence_or_constant(name: str, value: object, ndim: int) -> np.ndarray:
    """A constant matrix/vector (``ndim`` dims) or a sequence of them (``ndim + 1`` dims)."""
    array = as_matrix(name, value)
    if array.ndim not in (ndim, ndim + 1):
        raise ConfigError(
            f"{name} must have {ndim} dims (constant) or {ndim + 1} (one per step of the "
            f"horizon), got shape {array.shape}"
        )
    return array


@dataclass(frozen=True, eq=False)
class LinearModel:
    """``x_{k+1} = A_k x_k + B_k u_k + c_k``, ``y_k = C x_k + D u_k``.

    Each of ``A (nx, nx)``, ``B (nx, nu)`` and ``c (nx,)`` may instead be a sequence over the
    horizon, ``(N, nx, nx)``, ``(N, nx, nu)``, ``(N, nx)``: a time-varying model, such as the
    linearisation of a neural model along a trajectory. ``C (ny, nx)`` and ``D (ny, nu)`` are
    constant. ``D`` and ``c`` default to zeros. Every entry must be finite.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray = None  # type: ignore[assignment]  # None: zeros, filled in at construction
    c: np.ndarray = None  # type: ignore[assignment]  # None: zeros, filled in at construction

    def __post_init__(self) -> None:
        A = _sequence_or_constant("A", self.A, 2)
        B = _sequence_or_constant("B", self.B, 2)
        C = as_matrix("C", self.C)
        if C.ndim != 2:
            raise ConfigError(f"C must be a (ny, nx) matrix, got shape {C.shape}")
        nx, nu, ny = A.shape[-1], B.shape[-1], C.shape[0]
        if A.shape[-2:] != (nx, nx):
            raise ConfigError(f"A must be square (nx, nx), got shape {A.shape}")
        if B.shape[-2] != nx:
            raise ConfigError(f"B must have {nx} rows like A, got shape {B.shape}")
        if C.shape[1] != nx:
            raise ConfigError(f"C must have {nx} columns like A, got shape {C.shape}")
        D = as_matrix("D", np.zeros((ny, nu)) if self.D is None else self.D, (ny, nu))
        c = _sequence_or_constant("c", np.zeros(nx) if self.c is None else self.c, 1)
        if c.shape[-1] != nx:
            raise ConfigError(f"c must have {nx} entries like A, got shape {c.shape}")
        lengths = {array.shape[0] for array, ndim in ((A, 3), (B, 3), (c, 2)) if array.ndim == ndim}
        if len(lengths) > 1:
            raise ConfigError(f"time-varying A, B and c must share one length, got {sorted(lengths)}")
        for name, array in (("A", A), ("B", B), ("C", C), ("D", D), ("c", c)):
            object.__setattr__(self, name, array)

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.A.shape[-1]

    @property
    def nu(self) -> int:
        """Control dimension."""
        return self.B.shape[-1]

    @property
    def ny(self) -> int:
        """Output dimension."""
        return self.C.shape[0]

    @property
    def horizon(self) -> int | None:
        """Length of the time-varying sequences, ``None`` for a time-invariant model."""
        for array, ndim in ((self.A, 3), (self.B, 3), (self.c, 2)):
            if array.ndim == ndim:
                return array.shape[0]
        return None

    def sequences(self, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``A (N, nx, nx)``, ``B (N, nx, nu)``, ``c (N, nx)`` over a horizon of ``N`` steps."""
        if self.horizon is not None and self.horizon != horizon:
            raise ConfigError(
                f"this time-varying model covers {self.horizon} steps, the MPC horizon is {horizon}"
            )
        A = np.broadcast_to(self.A, (horizon, self.nx, self.nx))
        B = np.broadcast_to(self.B, (horizon, self.nx, self.nu))
        c = np.broadcast_to(self.c, (horizon, self.nx))
        return A, B, c

    def step(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        """Next state ``(nx,)`` from state ``x (nx,)`` and control ``u (nu,)`` at step ``k``."""
        A = self.A[k] if self.A.ndim == 3 else self.A
        B = self.B[k] if self.B.ndim == 3 else self.B
        c = self.c[k] if self.c.ndim == 2 else self.c
        return A @ x + B @ u + c

    def output(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Output ``y (ny,)`` of state ``x (nx,)`` under control ``u (nu,)``."""
        return self.C @ x + self.D @ u


def prediction_matrices(model: LinearModel, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Lambda (N ny, nx)``, ``Phi (N ny, N nu)``, ``affine (N ny,)``: ``Y = Lambda x + Phi U + affine``.

    One routine for time-invariant and time-varying models: the stacked state map is built
    step by step (``X_{k+1} = A_k X_k``, then ``B_k`` enters column ``k``), which for a
    constant ``A`` gives exactly the primer's powers ``C A^k`` and ``C A^(k-j-1) B``.
    """
    A, B, c = model.sequences(horizon)
    nx, nu, ny = model.nx, model.nu, model.ny
    state_from_x = np.empty((horizon, nx, nx))
    state_from_u = np.zeros((horizon, nx, horizon * nu))
    state_affine = np.zeros((horizon, nx))
    state_from_x[0] = np.eye(nx)
    for k in range(horizon - 1):
        state_from_x[k + 1] = A[k] @ state_from_x[k]
        state_from_u[k + 1] = A[k] @ state_from_u[k]
        state_from_u[k + 1, :, k * nu : (k + 1) * nu] += B[k]
        state_affine[k + 1] = A[k] @ state_affine[k] + c[k]
    Lambda = np.einsum("yx,kxz->kyz", model.C, state_from_x).reshape(horizon * ny, nx)
    Phi = np.einsum("yx,kxz->kyz", model.C, state_from_u).reshape(horizon * ny, horizon * nu)
    Phi += np.kron(np.eye(horizon), model.D)
    affine = (state_affine @ model.C.T).reshape(horizon * ny)
    return Lambda, Phi, affine


def difference_matrix(horizon: int, nu: int) -> np.ndarray:
    """The primer's ``M (N nu, N nu)``: ``M U - b = [u_t - u_{t-1}, ..., u_{t+N-1} - u_{t+N-2}]``."""
    return np.kron(np.eye(horizon) - np.eye(horizon, k=-1), np.eye(nu))
