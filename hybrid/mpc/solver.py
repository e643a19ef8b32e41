"""The ProxSuite driver: :class:`LinearMPC` builds, updates, warm-starts and verifies the
condensed QP (the facts about ProxSuite it is written around: ``hybrid.mpc``)."""

from __future__ import annotations

import enum
import functools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from proxsuite import proxqp

from hybrid.errors import ConfigError, InputError
from hybrid.models.limits import MAX_HORIZON, MAX_SOLVER_ITERATIONS
from hybrid.mpc.condensing import Condensation, CondensedQP, block_diagonal, bound_pair, check_psd
from hybrid.mpc.model import LinearModel, as_matrix, difference_matrix

_UNBOUNDED = 1e20
"""Stand-in for an infinite bound: ProxSuite is never handed ``inf``."""

MAX_CONDENSED_SIZE = 20_000
"""Most rows of Phi (horizon x outputs) or columns (horizon x controls): Phi^T Phi of that size
is 3.2 GB in float64."""

_WARN_CONDITION = 1e8
"""Condition number of ``H`` above which :class:`LinearMPC` warns at construction."""

FACTORISATION_TIMINGS = 3
"""Timed factorisations whose fastest estimates an iteration's cost under a time budget."""


class ConditioningWarning(UserWarning):
    """The condensed Hessian is so ill-conditioned that solves may stop unconverged."""


class SolveStatus(enum.Enum):
    """Outcome of one QP solve, ProxSuite's statuses plus the checks made around it."""

    SOLVED = "solved"
    """Converged, and the returned ``u`` passed our own bound checks."""
    MAX_ITER = "max_iter"
    """Iteration cap reached; ``ok`` only if our own residual and bound checks pass."""
    TIME_LIMIT = "time_limit"
    """Iterations were cut to fit the time budget; ``ok`` only if the checks pass."""
    PRIMAL_INFEASIBLE = "primal_infeasible"
    """The constraints admit no ``u``; the fallback sequence is returned."""
    DUAL_INFEASIBLE = "dual_infeasible"
    """The cost is unbounded below; the fallback sequence is returned."""
    CLOSEST_FEASIBLE = "closest_feasible"
    """ProxSuite's closest primal-feasible point: not feasible, so the fallback is returned."""
    INACCURATE = "inaccurate"
    """ProxSuite said solved but the point breaks the bounds by more than the tolerance."""
    NONFINITE = "nonfinite_qp"
    """``H`` or ``f`` held NaN/inf (e.g. an overflowing model); the solver was not called."""
    NOT_RUN = "not_run"
    """ProxSuite reported that it did not run."""


_ONE = np.ones(1)
"""The last entry of a solve's inputs: the constant term's column of ``f``."""

_FLOAT64 = np.dtype(np.float64)
"""numpy's float64 dtype: the one object every float64 array of native byte order holds."""

_smallest, _largest, _total = np.minimum.reduce, np.maximum.reduce, np.add.reduce
"""The reductions of a solve, called as ufunc methods (``U.min()`` adds a Python wrapper)."""

_X_WARM_START = proxqp.InitialGuess.WARM_START
_RESULT_WARM_START = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT

_SOLVED = proxqp.PROXQP_SOLVED
"""ProxSuite's status of a solved QP (one object: tested by identity before the table)."""

_STATUS_FROM_PROXSUITE = {
    proxqp.PROXQP_SOLVED: SolveStatus.SOLVED,
    proxqp.PROXQP_MAX_ITER_REACHED: SolveStatus.MAX_ITER,
    proxqp.PROXQP_PRIMAL_INFEASIBLE: SolveStatus.PRIMAL_INFEASIBLE,
    proxqp.PROXQP_DUAL_INFEASIBLE: SolveStatus.DUAL_INFEASIBLE,
    proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: SolveStatus.CLOSEST_FEASIBLE,
    proxqp.PROXQP_NOT_RUN: SolveStatus.NOT_RUN,
}


@dataclass(frozen=True)
class QPSettings:
    """Solver settings of :class:`LinearMPC`. Both iteration caps are always finite."""

    eps_abs: float = 1e-9
    """ProxSuite's absolute tolerance on the primal and dual residuals."""
    eps_rel: float = 0.0
    """ProxSuite's relative tolerance."""
    duality_gap_tolerance: float | None = 1e-9
    """Also stop only once the duality gap is below this (ProxSuite's ``check_duality_gap``).
    Without it ProxSuite stops on residuals alone and can end ~1e-6 inside an active bound
    at a cost ~1e-8 above the optimum (measured here); ``None`` turns the check off."""
    eps_primal_infeasible: float = 1e-8
    """ProxSuite's primal infeasibility tolerance. Its default, 1e-4, declared feasible MPC QPs
    infeasible on 10 of 30 steps of a closed loop with ``du`` and ``y`` bounds (measured here)."""
    max_iter: int = 200
    """Cap on ProxSuite's outer (proximal) iterations."""
    max_iter_in: int = 100
    """Cap on inner (semi-smooth Newton) iterations per outer one: work <= max_iter * max_iter_in."""
    time_budget_ms: float | None = None
    """Wall-clock budget of one solve. ProxSuite cannot be interrupted, so the iteration caps
    are cut to fit from the measured cost of an iteration on this problem; ``None``: no budget."""
    feasibility_tolerance: float = 1e-6
    """Our own check after every solve: bounds may be broken by at most this (times 1 + |bound|)."""
    dual_tolerance: float = 1e-6
    """When an iteration cap was hit, the point is kept only if ``|H U + f + G^T z_G + z_box|``
    is at most this (absolute: a relative test passes wrong answers of ill-conditioned QPs)."""
    warm_start: bool = True
    """Start each solve from the previous solution shifted by one step (cold after ``reset``)."""

    def configure(self, qp: proxqp.dense.QP) -> None:
        """Write the tolerances and iteration caps into a ProxSuite QP's settings."""
        qp.settings.max_iter, qp.settings.max_iter_in = self.max_iter, self.max_iter_in
        qp.settings.eps_abs, qp.settings.eps_rel = self.eps_abs, self.eps_rel
        qp.settings.eps_primal_inf = self.eps_primal_infeasible
        qp.settings.check_duality_gap = self.duality_gap_tolerance is not None
        if self.duality_gap_tolerance is not None:
            qp.settings.eps_duality_gap_abs = self.duality_gap_tolerance
            qp.settings.eps_duality_gap_rel = 0.0
        qp.settings.verbose = False

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_primal_infeasible", "feasibility_tolerance", "dual_tolerance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value}")
        if not (np.isfinite(self.eps_rel) and self.eps_rel >= 0):
            raise ConfigError(f"eps_rel must be finite and >= 0, got {self.eps_rel}")
        for name in ("max_iter", "max_iter_in"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int) and 1 <= value <= MAX_SOLVER_ITERATIONS
            ):
                raise ConfigError(
                    f"{name} must be an integer in [1, {MAX_SOLVER_ITERATIONS}], got {value!r:.40}"
                )
        for name in ("time_budget_ms", "duality_gap_tolerance"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be positive and finite or None, got {value}")


@dataclass(eq=False)
class MPCSolution:
    """Result of :meth:`LinearMPC.solve`. ``u`` is always finite and inside its box (and
    read-only: it is the warm start of the next solve).

    The predicted outputs ``y`` and the cost are computed when first read (the closed loop
    that only applies ``u[0]`` never pays for them). Not frozen: a frozen dataclass's
    ``__init__`` alone was a tenth of a 30-step solve (``python -m hybrid.eval.benchmarks.qp``).
    """

    u: np.ndarray
    """``(N, nu)``: the optimal control sequence, or the fallback sequence when not ``ok``."""
    ok: bool
    """Whether ``u`` is a verified solution of the QP (else it is the fallback)."""
    status: SolveStatus
    """What happened; see :class:`SolveStatus`."""
    reason: str
    """A sentence saying why the solution is or is not trusted."""
    iterations: int
    """ProxSuite's inner iterations (0 when the solver was not called)."""
    solve_ms: float
    """Wall time of the whole call in milliseconds."""
    evaluate: Callable[[], tuple[np.ndarray, float]] = field(repr=False)
    """``() -> (y, cost)`` of ``u``: what :attr:`y` and :attr:`cost` read, once."""

    @functools.cached_property
    def _outputs_and_cost(self) -> tuple[np.ndarray, float]:
        return self.evaluate()

    @property
    def y(self) -> np.ndarray:
        """``(N, ny)``: outputs predicted under ``u``."""
        return self._outputs_and_cost[0]

    @property
    def cost(self) -> float:
        """The primer's ``J(u)``, constant terms included."""
        return self._outputs_and_cost[1]


class LinearMPC:
    """The primer's condensed linear MPC on ProxSuite's dense QP.

    Args:
        model: the linear (affine, or time-varying over exactly ``horizon`` steps) model.
        horizon: ``N``, the number of controls planned and of outputs costed.
        Q: output-error weight ``(ny, ny)``, or one per step ``(N, ny, ny)``; PSD.
        S: control-change weight ``(nu, nu)``; PSD.
        R: optional control weight ``(nu, nu)``; PSD.
        u_min, u_max: box on each control, scalar or ``(nu,)``; ``+-inf`` for none.
        du_min, du_max: bounds on ``u_k - u_{k-1}``, scalar or ``(nu,)``.
        y_min, y_max: bounds on each output, scalar or ``(ny,)``; imposed on the outputs the
            controls can move (with ``D = 0``, ``y_t`` is fixed by ``x_t`` and not constrained).
        settings: solver tolerances, iteration caps, time budget, warm start.

    The ProxSuite QP is built once and kept: for a time-invariant model each :meth:`solve` only
    updates ``f`` and the bounds and warm-starts from the previous solution shifted by one
    step; a solve with a new ``model`` or ``Q`` also updates ``H`` (sequential QP re-solves the
    same step with ``advance=False``, unshifted).
    """

    def __init__(
        self,
        model: LinearModel,
        horizon: int,
        Q: np.ndarray,
        S: np.ndarray,
        *,
        R: np.ndarray | None = None,
        u_min: object = None,
        u_max: object = None,
        du_min: object = None,
        du_max: object = None,
        y_min: object = None,
        y_max: object = None,
        settings: QPSettings | None = None,
    ) -> None:
        if not isinstance(model, LinearModel):
            raise ConfigError(f"model must be a LinearModel, got {type(model).__name__}")
        if not (isinstance(horizon, int | np.integer) and 1 <= horizon <= MAX_HORIZON):
            raise ConfigError(f"horizon must be an integer >= 1 and <= {MAX_HORIZON}, got {horizon!r}")
        if int(horizon) * max(model.nu, model.ny) > MAX_CONDENSED_SIZE:
            raise ConfigError(
                f"horizon {horizon} x {max(model.nu, model.ny)} (controls or outputs per step) exceeds "
                f"{MAX_CONDENSED_SIZE}: the dense condensed matrices would not fit in memory"
            )
        self.model, self.horizon = model, int(horizon)
        self._state_shape, self._control_shape = (model.nx,), (model.nu,)
        self._array_references = ((model.ny,), (int(horizon), model.ny))
        """The shapes of a reference array the solve reads as it is (a scalar is held over ``ny``)."""
        self.settings = settings if settings is not None else QPSettings()
        N, nu, ny = self.horizon, model.nu, model.ny
        S = as_matrix("S", S, (nu, nu))
        R = as_matrix("R", np.zeros((nu, nu)) if R is None else R, (nu, nu))
        for name, matrix in (("S", S), ("R", R)):
            check_psd(name, matrix)
        self.Q, self.S, self.R = self._checked_weights(Q), S, R
        self.Qbar = block_diagonal(np.broadcast_to(self.Q, (N, ny, ny)))
        self.Sbar = np.kron(np.eye(N), S)
        self.Rbar = np.kron(np.eye(N), R)
        self.M = difference_matrix(N, nu)
        self._weights_u = bool(np.any(R))

        self.u_min, self.u_max = bound_pair("u", u_min, u_max, nu)
        self.du_min, self.du_max = bound_pair("du", du_min, du_max, nu)
        self.y_min, self.y_max = bound_pair("y", y_min, y_max, ny)
        self.du_bounded = np.isfinite(self.du_min) | np.isfinite(self.du_max)
        self.y_bounded = np.isfinite(self.y_min) | np.isfinite(self.y_max)
        self.u_lower, self.u_upper = np.tile(self.u_min, N), np.tile(self.u_max, N)
        self._box_lower = np.maximum(self.u_lower, -_UNBOUNDED)
        self._box_upper = np.minimum(self.u_upper, _UNBOUNDED)
        self.boxed: bool = bool(np.isfinite(self.u_lower).any() or np.isfinite(self.u_upper).any())
        self._box_inner = (float(self.u_min.max()), float(self.u_max.min()))
        """The box every control's own box contains: a ``U`` between these is inside."""
        finite_bounds = np.abs(np.concatenate([self.u_min, self.u_max]))
        self._box_scale = 1.0 + float(finite_bounds[np.isfinite(finite_bounds)].max(initial=0.0))

        self._fixed = None if model.horizon is not None else Condensation(self, model, self.Qbar)
        if self._fixed is not None and self._fixed.H_finite:
            condition = float(np.linalg.cond(self._fixed.H))
            if condition > _WARN_CONDITION:
                warnings.warn(
                    f"cond(H) = {condition:.1e}: condensing over {N} steps with spectral radius "
                    f"{max(abs(np.linalg.eigvals(model.A))):.3g} makes the QP ill-conditioned; "
                    "solves may end unconverged and fall back. Shorten the horizon or pre-stabilise "
                    "the model (see the hybrid.mpc docstring).",
                    ConditioningWarning,
                    stacklevel=2,
                )
        self._qp: proxqp.dense.QP | None = None
        self._qp_solution = self._qp_duals = np.empty(0)
        """Views of the kept QP's ``results.x`` and ``results.z``."""
        self._qp_condensation: Condensation | None = None
        """The condensation whose ``H`` (and constraint rows) the kept QP holds."""
        self._qp_rows = 0
        """Its number of general constraint rows."""
        self._seconds_per_iteration = 0.0
        self._factorisation_seconds: tuple[int, float] | None = None
        """``(size, seconds)`` of one timed factorisation of the condensed Hessian (with a budget)."""
        self._previous_u: np.ndarray | None = None
        self._warm_ready = False

    def _checked_weights(self, Q: object) -> np.ndarray:
        """``Q`` as ``(ny, ny)`` or ``(N, ny, ny)``, PSD, else :class:`ConfigError`."""
        ny, N = self.model.ny, self.horizon
        Q = as_matrix("Q", Q)
        if Q.shape not in ((ny, ny), (N, ny, ny)):
            raise ConfigError(f"Q must have shape ({ny}, {ny}) or ({N}, {ny}, {ny}), got {Q.shape}")
        check_psd("Q", Q)
        return Q

    def reset(self) -> None:
        """Forget the previous solution (warm start and fallback), e.g. at an episode start."""
        self._previous_u = None
        self._warm_ready = False

    def condense(
        self,
        x: np.ndarray,
        reference: object,
        u_prev: np.ndarray,
        *,
        model: LinearModel | None = None,
        Q: np.ndarray | None = None,
    ) -> CondensedQP:
        """The condensed QP at state ``x (nx,)`` with ``reference`` and previous control ``u_prev (nu,)``.

        ``reference`` is a scalar, ``(ny,)`` or ``(N, ny)``. ``model`` and ``Q`` replace the
        stored model and output weight for this call (same dimensions; e.g. a fresh
        time-varying linearisation and its local cost, as in sequential QP).
        """
        x, reference_vector, u_prev = self._validated(x, reference, u_prev)
        reference_vector = np.resize(reference_vector, self.horizon * self.model.ny)
        condensation = self._condensation(model, Q)
        free_outputs = condensation.Lambda @ x + condensation.affine  # Y at U = 0
        lower, upper = condensation.constraint_bounds(free_outputs, u_prev)
        b = np.zeros(self.horizon * self.model.nu)
        b[: self.model.nu] = u_prev
        inputs = np.concatenate([x, reference_vector, u_prev, _ONE])
        return CondensedQP(
            Lambda=condensation.Lambda,
            Phi=condensation.Phi,
            affine=condensation.affine,
            M=self.M,
            b=b,
            a=free_outputs - reference_vector,
            Qbar=condensation.Qbar,
            Sbar=self.Sbar,
            Rbar=self.Rbar,
            H=condensation.H,
            f=condensation.linear_term(inputs),
            u_lower=self.u_lower,
            u_upper=self.u_upper,
            constraint_matrix=condensation.constraint_matrix,
            constraint_lower=lower,
            constraint_upper=upper,
        )

    def control(self, x: np.ndarray, reference: object, u_prev: np.ndarray) -> np.ndarray:
        """The first control ``(nu,)`` of :meth:`solve`: what to apply now."""
        return self.solve(x, reference, u_prev).u[0]

    def solve(
        self,
        x: np.ndarray,
        reference: object,
        u_prev: np.ndarray,
        *,
        model: LinearModel | None = None,
        Q: np.ndarray | None = None,
        advance: bool = True,
    ) -> MPCSolution:
        """Solve the MPC problem at state ``x (nx,)``; arguments as in :meth:`condense`.

        ``advance``: this call is one step after the previous one (receding horizon: the warm
        start and the fallback are the previous solution shifted by one step), or, when
        ``False``, the same step solved again with a new ``model`` or ``Q`` (sequential QP: the
        previous solution unshifted). The ProxSuite QP is built once and kept: a later call
        updates it in place (``H`` only when ``model`` or ``Q`` is given) and warm-starts it from
        its own previous result; it is rebuilt after a failure or a :meth:`reset`.

        Raises :class:`~hybrid.errors.InputError` for a wrong shape or NaN/inf in ``x``,
        ``reference`` or ``u_prev`` (before ProxSuite is called), and
        :class:`~hybrid.errors.ConfigError` for a ``Q`` of the wrong shape or not PSD. Every
        other failure returns ``ok=False`` with the fallback sequence: the previous solution
        (shifted by one step when ``advance``), else ``u_prev`` held, clipped to the box.
        """
        start = time.perf_counter()
        inputs = self._inputs(x, reference, u_prev)  # a copy: the caller's arrays may change
        if model is None and Q is None and self._fixed is not None:
            condensation = self._fixed
        else:
            condensation = self._condensation(model, Q)
        f = condensation.linear_term(inputs)
        nx, nu = self._state_shape[0], self._control_shape[0]
        # a finite sum has finite terms (one reduction); an overflowing one asks entry-wise
        f_finite = math.isfinite(_total(f)) or bool(np.isfinite(f).all())
        if not f_finite:
            # NaN or inf in an input makes every entry of f so (IEEE: 0 * inf is NaN), so the
            # one check of f stands for the inputs' own: this names the entry, or passes
            self._validated(x, reference, u_prev)
        if condensation.H_finite and f_finite:
            U, status, reason, iterations = self._run_proxsuite(condensation, f, inputs, advance)
        else:
            U, status, reason, iterations = None, SolveStatus.NONFINITE, "H or f is not finite", 0
        ok = U is not None
        if U is None:
            self._warm_ready = False
            U = self._fallback(inputs[-nu - 1 : -1], advance)
            np.minimum(np.maximum(U, self.u_lower, out=U), self.u_upper, out=U)
        U.setflags(write=False)
        self._previous_u = U

        def evaluate() -> tuple[np.ndarray, float]:
            ny = self.model.ny
            outputs = condensation.Lambda @ inputs[:nx] + condensation.affine + condensation.Phi @ U
            reference_vector = inputs[nx : -nu - 1]
            error = (outputs.reshape(-1, ny) - reference_vector.reshape(-1, ny)).reshape(-1)
            change = self.M @ U
            change[:nu] -= inputs[-nu - 1 : -1]
            cost = error @ (condensation.Qbar @ error) + change @ (self.Sbar @ change)
            if self._weights_u:
                cost += U @ (self.Rbar @ U)
            return outputs.reshape(self.horizon, ny), float(cost)

        solve_ms = (time.perf_counter() - start) * 1e3
        return MPCSolution(U.reshape(self.horizon, nu), ok, status, reason, iterations, solve_ms, evaluate)

    def _inputs(self, x: object, reference: object, u_prev: object) -> np.ndarray:
        """``[x, reference, u_prev, 1]`` as one new float64 vector (what
        :meth:`Condensation.linear_term` takes), ``reference`` flattened (``(ny,)`` for a scalar
        or one held over the horizon); :class:`InputError` for a wrong shape. Finiteness is
        checked on ``f`` (:meth:`solve`)."""
        if (
            type(x) is np.ndarray
            and type(reference) is np.ndarray
            and type(u_prev) is np.ndarray
            and x.dtype is _FLOAT64
            and reference.dtype is _FLOAT64
            and u_prev.dtype is _FLOAT64
            and x.shape == self._state_shape
            and u_prev.shape == self._control_shape
            and reference.shape in self._array_references
        ):  # the closed loop's case, checked at the cost of one numpy call
            return np.concatenate((x, reference.ravel(), u_prev, _ONE))
        ny, N = self.model.ny, self.horizon
        x = _vector("x", x, self._state_shape)
        u_prev = _vector("u_prev", u_prev, self._control_shape)
        if type(reference) is not np.ndarray or reference.dtype != np.float64:
            reference = _vector("reference", reference, None)
        if reference.shape != () and reference.shape not in self._array_references:
            raise InputError(
                f"reference must be a scalar, ({ny},) or ({N}, {ny}), got shape {reference.shape}"
            )
        reference_vector = reference.reshape(-1) if reference.ndim else np.full(ny, reference)
        return np.concatenate((x, reference_vector, u_prev, _ONE))

    def _validated(
        self, x: object, reference: object, u_prev: object
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, reference vector, u_prev)`` as :meth:`_inputs` makes them (new arrays), or
        :class:`InputError` for a wrong shape or for NaN/inf, naming the entry."""
        inputs = self._inputs(x, reference, u_prev)
        for name, value in (("x", x), ("reference", reference), ("u_prev", u_prev)):
            _check_finite(name, _vector(name, value, None))
        nx, nu = self.model.nx, self.model.nu
        return inputs[:nx], inputs[nx : -nu - 1], inputs[-nu - 1 : -1]

    def _condensation(self, model: LinearModel | None, Q: np.ndarray | None) -> Condensation:
        if model is None and Q is None and self._fixed is not None:
            return self._fixed
        if model is not None and (model.nx, model.nu, model.ny) != (
            self.model.nx,
            self.model.nu,
            self.model.ny,
        ):
            raise InputError(
                f"model must keep (nx, nu, ny) = {(self.model.nx, self.model.nu, self.model.ny)}, "
                f"got {(model.nx, model.nu, model.ny)}"
            )
        Qbar = self.Qbar
        if Q is not None:
            weights = np.broadcast_to(self._checked_weights(Q), (self.horizon, self.model.ny, self.model.ny))
            Qbar = block_diagonal(weights)
        return Condensation(self, self.model if model is None else model, Qbar)

    def _run_proxsuite(
        self,
        condensation: Condensation,
        f: np.ndarray,
        inputs: np.ndarray,
        advance: bool,
    ) -> tuple[np.ndarray | None, SolveStatus, str, int]:
        """Solve and verify at ``inputs`` (:meth:`_inputs`); returns ``(U or None, status,
        reason, iterations)``, ``U`` a new array clipped to the box."""
        G = condensation.constraint_matrix
        rows = len(G)
        lower: np.ndarray | None = None
        upper: np.ndarray | None = None
        lower_finite: np.ndarray | None = None
        upper_finite: np.ndarray | None = None
        if rows:
            free_outputs = condensation.Lambda @ inputs[: self.model.nx] + condensation.affine
            lower, upper = condensation.constraint_bounds(free_outputs, inputs[-self.model.nu - 1 : -1])
            lower_finite, upper_finite = np.maximum(lower, -_UNBOUNDED), np.minimum(upper, _UNBOUNDED)
        qp = self._qp
        if (
            qp is not None
            and self._warm_ready
            and condensation is self._qp_condensation
            and self._qp_rows == rows
        ):  # the receding horizon's lean path: the kept QP, a new g (and bounds), its own result
            if rows:
                qp.update(g=f, l=lower_finite, u=upper_finite)
            else:
                qp.update(g=f)
            guess = self._set_initial_guess(qp, condensation, advance, x_only=False)
        else:
            builds = qp is None or not self._warm_ready or self._qp_rows != rows
            refusal = self._build_refusal(condensation) if builds else ""
            if refusal:
                return None, SolveStatus.TIME_LIMIT, refusal, 0
            qp = self._prepared_qp(condensation, f, lower_finite, upper_finite, builds)
            guess = self._set_initial_guess(qp, condensation, advance, x_only=True)
        budgeted = self.settings.time_budget_ms is not None
        budget_limited = budgeted and self._apply_iteration_caps(qp)
        started = time.perf_counter() if budgeted else 0.0
        if guess is _X_WARM_START:
            previous = self._previous_u
            assert previous is not None
            qp.solve(_shifted(previous, self.model.nu) if advance else previous, None, None)
        else:
            qp.solve()
        results = qp.results
        info = results.info
        iterations = int(info.iter)
        if budgeted:
            self._record_iteration_cost(time.perf_counter() - started, iterations)
        raw_status = info.status
        status = SolveStatus.SOLVED if raw_status is _SOLVED else _STATUS_FROM_PROXSUITE[raw_status]
        if status is SolveStatus.MAX_ITER and budget_limited:
            status = SolveStatus.TIME_LIMIT
        if status not in (SolveStatus.SOLVED, SolveStatus.MAX_ITER, SolveStatus.TIME_LIMIT):
            return None, status, f"ProxSuite returned {raw_status.name}", iterations
        U = self._qp_solution.copy()
        # inside every entry's box at the cost of two reductions (False for NaN), else the
        # entry-wise check and the clip
        floor, ceiling = self._box_inner
        inside_box = _smallest(U) >= floor and _largest(U) <= ceiling
        if not inside_box or lower is not None:
            violation = self._bound_violation(U, G, lower, upper)
            if violation is not None:
                if status is SolveStatus.SOLVED:
                    status = SolveStatus.INACCURATE
                return None, status, f"{raw_status.name} but {violation}", iterations
        if status is not SolveStatus.SOLVED:
            stationarity = self._stationarity(condensation.H, f, G, U, self._qp_duals)
            if not stationarity <= self.settings.dual_tolerance:
                return None, status, f"{status.value}: stationarity residual {stationarity:.2e}", iterations
        if not inside_box:
            np.minimum(np.maximum(U, self.u_lower, out=U), self.u_upper, out=U)
        self._warm_ready = True  # the kept QP now holds the previous solution
        if status is SolveStatus.SOLVED:
            return U, status, "solved, bounds verified", iterations
        return U, status, f"{status.value}, but residuals within tolerance", iterations

    def _prepared_qp(
        self,
        condensation: Condensation,
        f: np.ndarray,
        lower: np.ndarray | None,
        upper: np.ndarray | None,
        builds: bool,
    ) -> proxqp.dense.QP:
        """The kept QP with a new ``H`` (a new model or weights), or, when ``builds``, a new QP:
        where the kept one's result is stale (a failure, a reset) or its constraint rows changed,
        an updated ProxSuite QP ran into MAX_ITER far outside its box from a cold or an x-only
        warm start, where a new one solved (tested)."""
        G = condensation.constraint_matrix
        qp = self._qp
        if builds or qp is None:
            qp = self._qp = self._new_qp(condensation, f, lower, upper)
            self._qp_rows = len(G)
        else:
            constraints = {"C": G, "l": lower, "u": upper} if len(G) else {}
            qp.update(H=condensation.H, g=f, update_preconditioner=True, **constraints)
        self._qp_condensation = condensation
        return qp

    def _set_initial_guess(
        self, qp: proxqp.dense.QP, condensation: Condensation, advance: bool, x_only: bool
    ) -> proxqp.InitialGuess:
        """Warm start from the previous solution, shifted by one step when ``advance``.

        On the kept QP that produced the previous verified solution with the same ``H``, its
        stored ``x`` and ``z`` are reused (``WARM_START_WITH_PREVIOUS_RESULT``), shifted in place
        when ``advance``. On a newly built QP, or one whose ``H`` was just updated (``x_only``),
        only ``x`` is passed: ProxSuite 0.8 with box constraints corrupts memory when a warm
        start passes duals, segfaults on ``WARM_START_WITH_PREVIOUS_RESULT`` before a first
        solve, and after an ``H`` update that warm start ran into MAX_ITER (20,200 iterations,
        50 ms instead of 0.4) on 64 of 200 drone SQP plans, where an ``x`` warm start solved
        them all. Without a previous solution (or after ``reset``): cold start.
        """
        if not self.settings.warm_start or self._previous_u is None:
            guess = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        elif x_only:
            guess = _X_WARM_START
        else:
            if advance:
                _shift_in_place(self._qp_solution, self._control_shape[0])
                for block, step in condensation.dual_blocks:
                    _shift_in_place(self._qp_duals[block], step)
            guess = _RESULT_WARM_START
        settings = qp.settings
        if settings.initial_guess is not guess:
            settings.initial_guess = guess
        return guess

    def _new_qp(
        self,
        condensation: Condensation,
        f: np.ndarray,
        lower: np.ndarray | None,
        upper: np.ndarray | None,
    ) -> proxqp.dense.QP:
        G = condensation.constraint_matrix
        qp = proxqp.dense.QP(self.horizon * self.model.nu, 0, len(G), self.boxed)
        self.settings.configure(qp)
        box = {"l_box": self._box_lower, "u_box": self._box_upper} if self.boxed else {}
        qp.init(H=condensation.H, g=f, A=None, b=None, C=G if len(G) else None, l=lower, u=upper, **box)
        # views of ProxSuite's result vectors: they keep their memory through update and solve
        self._qp_solution, self._qp_duals = qp.results.x, qp.results.z
        return qp

    def _apply_iteration_caps(self, qp: proxqp.dense.QP) -> bool:
        """Set both caps, cut to the time budget if one is set; returns whether it cut them.

        With a budget, the caps are scaled down (keeping their ratio) until their product of
        inner iterations times the slowest recently measured seconds per iteration fits.
        """
        max_iter, max_iter_in = self.settings.max_iter, self.settings.max_iter_in
        budget_ms = self.settings.time_budget_ms
        if budget_ms is None:
            return False
        limited = False
        if self._seconds_per_iteration > 0:
            affordable = budget_ms * 1e-3 / self._seconds_per_iteration
            scale = np.sqrt(affordable / (max_iter * (max_iter_in + 1)))
            if scale < 1.0:
                max_iter = max(1, int(max_iter * scale))
                max_iter_in = max(1, int(max_iter_in * scale))
                limited = True
        if (qp.settings.max_iter, qp.settings.max_iter_in) != (max_iter, max_iter_in):
            qp.settings.max_iter, qp.settings.max_iter_in = max_iter, max_iter_in
        return limited

    def _build_refusal(self, condensation: Condensation) -> str:
        """Under a time budget, before a QP is built: ProxSuite factorises a matrix of the
        condensed Hessian's size when it builds the QP and again as it iterates, so one timed
        Cholesky factorisation of it (once per problem size) is the estimate of an iteration's
        cost until solves are measured; the caps then bound the first solve too. The estimate is
        kept for the problem's size, so it is the fastest of :data:`FACTORISATION_TIMINGS`
        timings: one timing the OS preempted made every later solve refuse (a 30-variable QP
        measured at 8.3 ms under a 2 ms budget on a loaded machine). Returns why the solve is
        skipped when building and one iteration would overrun the budget, else ``""``."""
        budget_ms = self.settings.time_budget_ms
        if budget_ms is None:
            return ""
        H = condensation.H
        if self._factorisation_seconds is None or self._factorisation_seconds[0] != len(H):
            shifted = H + (1.0 + float(np.abs(H).max())) * np.eye(len(H))  # definite, same cost
            timings = []
            for _ in range(FACTORISATION_TIMINGS):
                started = time.perf_counter()
                np.linalg.cholesky(shifted)
                timings.append(time.perf_counter() - started)
            self._factorisation_seconds = (len(H), min(timings))
            self._seconds_per_iteration = max(self._seconds_per_iteration, self._factorisation_seconds[1])
        estimate_ms = 2e3 * self._factorisation_seconds[1]
        if estimate_ms <= budget_ms:
            return ""
        return (
            f"time budget {budget_ms:g} ms: building the {len(H)}-variable QP and one iteration "
            f"take about {estimate_ms:.1f} ms (two factorisations of its Hessian)"
        )

    def _record_iteration_cost(self, elapsed: float, iterations: int) -> None:
        """Decaying maximum of the seconds per inner iteration: reacts at once to slow ones."""
        if self.settings.time_budget_ms is not None:
            per_iteration = elapsed / max(iterations, 1)
            self._seconds_per_iteration = max(per_iteration, 0.9 * self._seconds_per_iteration)

    def _bound_violation(
        self, U: np.ndarray, G: np.ndarray, lower: np.ndarray | None, upper: np.ndarray | None
    ) -> str | None:
        """``None`` if ``U`` is finite and within all bounds up to the tolerance, else why not.

        The comparisons are written so that NaN or inf in ``U`` fails them.
        """
        tolerance = self.settings.feasibility_tolerance
        box_excess = np.maximum(self.u_lower - U, U - self.u_upper).max()
        if not box_excess <= tolerance * self._box_scale:
            return f"u leaves its box by {box_excess:.2e}"
        if lower is not None:
            rows = G @ U
            excess = np.maximum(lower - rows, rows - upper).max()
            if not excess <= tolerance * (1.0 + np.abs(rows).max()):
                return f"a du/y bound is broken by {excess:.2e}"
        return None

    def _stationarity(
        self, H: np.ndarray, f: np.ndarray, G: np.ndarray, U: np.ndarray, z: np.ndarray
    ) -> float:
        """``|H U + f + G^T z_G + z_box|_inf``: ProxSuite's duals, our own residual."""
        residual = H @ U + f
        if len(G):
            residual += G.T @ z[: len(G)]
        if self.boxed:
            residual += z[len(G) :]
        return float(np.abs(residual).max())

    def _fallback(self, u_prev: np.ndarray, advance: bool) -> np.ndarray:
        if self._previous_u is not None:
            return _shifted(self._previous_u, self.model.nu) if advance else self._previous_u.copy()
        return np.tile(u_prev, self.horizon)


def _shifted(U: np.ndarray, nu: int) -> np.ndarray:
    """``[u_1, ..., u_{N-1}, u_{N-1}]`` from ``U = [u_0, ..., u_{N-1}]`` flattened ``(N nu,)``."""
    return np.concatenate([U[nu:], U[-nu:]])


def _shift_in_place(values: np.ndarray, step: int) -> None:
    """Move blocks of ``step`` entries one block earlier, repeating the last block."""
    if 0 < step < len(values):
        values[:-step] = values[step:]  # numpy buffers overlapping copies


def _vector(name: str, value: object, shape: tuple[int, ...] | None) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (any shape for ``None``), else :class:`InputError`."""
    if type(value) is np.ndarray and value.dtype == np.float64 and shape in (None, value.shape):
        return value  # the closed loop's case: no conversion
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be numeric with shape {shape}, got {value!r:.80}") from error
    if shape is not None and array.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {array.shape}")
    return array


def _check_finite(name: str, array: np.ndarray) -> None:
    """:class:`InputError` naming the first NaN/inf entry of ``array``, if it has one."""
    if not np.isfinite(array).all():
        index = np.unravel_index(int(np.argmin(np.isfinite(array))), array.shape)
        raise InputError(f"{name} must be finite, got {array[index]} at index {tuple(map(int, index))}")
