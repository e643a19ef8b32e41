"""LinearMPC against closed forms, step-by-step simulation and an independent solver."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from hybrid.errors import ConfigError, InputError
from hybrid.mpc import (
    ConditioningWarning,
    LinearModel,
    LinearMPC,
    QPSettings,
    SolveStatus,
    difference_matrix,
    prediction_matrices,
)
from tests.explicit_mpc import solve_explicit

pytestmark = pytest.mark.timeout(60)


def random_model(
    rng: np.random.Generator,
    nx: int,
    nu: int,
    ny: int,
    *,
    rho: float = 0.95,
    with_d: bool = False,
    time_varying: int | None = None,
) -> LinearModel:
    def scaled_a() -> np.ndarray:
        A = rng.standard_normal((nx, nx))
        return A * rho / max(abs(np.linalg.eigvals(A)))

    if time_varying is None:
        A, B, c = scaled_a(), rng.standard_normal((nx, nu)), rng.standard_normal(nx) * 0.1
    else:
        A = np.stack([scaled_a() for _ in range(time_varying)])
        B = rng.standard_normal((time_varying, nx, nu))
        c = rng.standard_normal((time_varying, nx)) * 0.1
    D = rng.standard_normal((ny, nu)) if with_d else None
    return LinearModel(A, B, rng.standard_normal((ny, nx)), D=D, c=c)


def simulate_outputs(model: LinearModel, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``(N, ny)`` outputs by stepping the model one step at a time."""
    x, outputs = x0, []
    for k, u in enumerate(U):
        outputs.append(model.output(x, u))
        x = model.step(x, u, k)
    return np.array(outputs)


@pytest.mark.parametrize("with_d", [False, True])
@pytest.mark.parametrize("time_varying", [False, True])
def test_prediction_equals_step_by_step_simulation(with_d: bool, time_varying: bool) -> None:
    rng = np.random.default_rng(0)
    for nx, nu, ny, N in [(1, 1, 1, 1), (2, 1, 1, 7), (4, 2, 3, 12), (6, 3, 2, 20)]:
        model = random_model(rng, nx, nu, ny, with_d=with_d, time_varying=N if time_varying else None)
        Lambda, Phi, affine = prediction_matrices(model, N)
        x0, U = rng.standard_normal(nx), rng.standard_normal((N, nu))
        expected = simulate_outputs(model, x0, U).ravel()
        np.testing.assert_allclose(Lambda @ x0 + Phi @ U.ravel() + affine, expected, atol=1e-10)


def test_lti_blocks_are_the_primers_powers_of_a() -> None:
    rng = np.random.default_rng(1)
    model = random_model(rng, 3, 2, 2, with_d=True)
    model = LinearModel(model.A, model.B, model.C, D=model.D)
    N, ny, nu = 5, 2, 2
    Lambda, Phi, affine = prediction_matrices(model, N)
    power = np.linalg.matrix_power
    for k in range(N):
        np.testing.assert_allclose(Lambda[k * ny : (k + 1) * ny], model.C @ power(model.A, k), atol=1e-12)
        for j in range(N):
            block = Phi[k * ny : (k + 1) * ny, j * nu : (j + 1) * nu]
            if j < k:
                expected = model.C @ power(model.A, k - j - 1) @ model.B
            else:
                expected = model.D if j == k else np.zeros((ny, nu))
            np.testing.assert_allclose(block, expected, atol=1e-12)
    np.testing.assert_array_equal(affine, 0.0)
    M = difference_matrix(3, 1)
    np.testing.assert_array_equal(M, [[1, 0, 0], [-1, 1, 0], [0, -1, 1]])


def test_h_f_and_cost_equal_the_primers_expressions() -> None:
    rng = np.random.default_rng(2)
    model = random_model(rng, 3, 2, 2, with_d=True)
    N = 6
    Q = np.diag([2.0, 0.5])
    S, R = np.diag([0.3, 0.1]), np.diag([0.05, 0.02])
    mpc = LinearMPC(model, N, Q, S, R=R)
    x, u_prev = rng.standard_normal(3), rng.standard_normal(2)
    reference = rng.standard_normal((N, 2))
    qp = mpc.condense(x, reference, u_prev)
    Qbar, Sbar, Rbar = np.kron(np.eye(N), Q), np.kron(np.eye(N), S), np.kron(np.eye(N), R)
    b = np.concatenate([u_prev, np.zeros(2 * (N - 1))])
    a = qp.Lambda @ x + qp.affine - reference.ravel()
    np.testing.assert_allclose(qp.b, b)
    np.testing.assert_allclose(qp.a, a)
    np.testing.assert_allclose(qp.H, 2 * (qp.Phi.T @ Qbar @ qp.Phi + qp.M.T @ Sbar @ qp.M + Rbar))
    np.testing.assert_allclose(qp.f, 2 * (qp.Phi.T @ Qbar @ a - qp.M.T @ Sbar @ b))
    # J(U) by simulation equals the condensed cost, and 1/2 U'HU + U'f differs by a constant.
    U = rng.standard_normal((N, 2))
    outputs = simulate_outputs(model, x, U)
    changes = np.diff(np.vstack([u_prev, U]), axis=0)
    simulated = sum(
        (outputs[k] - reference[k]) @ Q @ (outputs[k] - reference[k])
        + changes[k] @ S @ changes[k]
        + U[k] @ R @ U[k]
        for k in range(N)
    )
    assert qp.cost(U.ravel()) == pytest.approx(simulated, rel=1e-10)
    constant = a @ Qbar @ a + b @ Sbar @ b
    quadratic = 0.5 * U.ravel() @ qp.H @ U.ravel() + U.ravel() @ qp.f
    assert quadratic + constant == pytest.approx(simulated, rel=1e-10)


def test_unconstrained_solution_is_minus_h_inverse_f() -> None:
    rng = np.random.default_rng(3)
    for nx, nu, ny in [(2, 1, 1), (4, 2, 2), (6, 3, 3)]:
        model = random_model(rng, nx, nu, ny)
        mpc = LinearMPC(model, 10, np.eye(ny), np.eye(nu) * 0.1)
        x, u_prev = rng.standard_normal(nx), rng.standard_normal(nu)
        solution = mpc.solve(x, 0.5, u_prev)
        qp = mpc.condense(x, 0.5, u_prev)
        assert solution.ok and solution.status is SolveStatus.SOLVED
        np.testing.assert_allclose(solution.u.ravel(), -np.linalg.solve(qp.H, qp.f), atol=1e-7)
        assert solution.cost == pytest.approx(qp.cost(solution.u.ravel()), rel=1e-12)
        np.testing.assert_allclose(solution.y, simulate_outputs(model, x, solution.u), atol=1e-10)


def kkt_residual(mpc: LinearMPC, x: np.ndarray, reference: np.ndarray, u_prev: np.ndarray) -> float:
    """Stationarity of the last solve with ProxSuite's duals, recomputed from the explicit QP."""
    qp = mpc.condense(x, reference, u_prev)
    z = mpc._qp.results.z
    m = len(qp.constraint_matrix)
    U = mpc._qp.results.x
    residual = qp.H @ U + qp.f + qp.constraint_matrix.T @ z[:m] + (z[m:] if mpc.boxed else 0)
    return float(np.abs(residual).max())


@pytest.mark.parametrize("seed", range(8))
def test_constrained_solution_equals_explicit_problem(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    nx, nu, ny = int(rng.integers(1, 7)), int(rng.integers(1, 4)), int(rng.integers(1, 4))
    N = int(rng.integers(3, 12))
    model = random_model(rng, nx, nu, ny, with_d=seed % 2 == 1)
    x, u_prev = rng.standard_normal(nx) * 0.1, rng.standard_normal(nu) * 0.1
    reference = rng.standard_normal((N, ny)) * 3
    y_limit = 0.6 + np.abs(model.C @ x).max()  # feasible, and tight against the reference
    mpc = LinearMPC(
        model,
        N,
        np.eye(ny),
        np.eye(nu) * 0.05,
        R=np.eye(nu) * 0.01,
        u_min=-0.5,
        u_max=0.4,
        du_min=-0.3,
        du_max=0.3,
        y_min=-y_limit,
        y_max=y_limit,
    )
    solution = mpc.solve(x, reference, u_prev)
    assert solution.ok, solution.reason
    expected = solve_explicit(mpc, x, reference, u_prev)
    np.testing.assert_allclose(solution.u, expected, atol=1e-5)
    assert kkt_residual(mpc, x, reference, u_prev) < 1e-6
    changes = np.diff(np.vstack([u_prev, solution.u]), axis=0)
    binding = [
        np.isclose(solution.u, -0.5, atol=1e-6).any() or np.isclose(solution.u, 0.4, atol=1e-6).any(),
        np.isclose(np.abs(changes), 0.3, atol=1e-6).any(),
        np.isclose(np.abs(solution.y), y_limit, atol=1e-6).any(),
    ]
    assert sum(binding) >= 2, binding  # most bounds are active at the optimum


def test_active_bounds_on_u_du_and_y_each_bind_and_match() -> None:
    """One hand-made case where each kind of bound is active, against the explicit problem."""
    model = LinearModel(A=[[1.0, 0.1], [0.0, 1.0]], B=[[0.005], [0.1]], C=[[1.0, 0.0]])
    x, u_prev = np.array([0.0, 0.0]), np.array([0.0])
    base = {"Q": np.eye(1), "S": np.eye(1) * 1e-4}
    cases = {
        "u": {"u_min": -2.0, "u_max": 2.0},
        "du": {"du_min": -0.5, "du_max": 0.5},
        "y": {"y_max": 0.8},
    }
    for name, bounds in cases.items():
        mpc = LinearMPC(model, 20, **base, **bounds)
        solution = mpc.solve(x, 1.0, u_prev)
        assert solution.ok, name
        expected = solve_explicit(mpc, x, np.ones((20, 1)), u_prev)
        np.testing.assert_allclose(solution.u, expected, atol=1e-5, err_msg=name)
        if name == "u":
            assert np.isclose(solution.u.max(), 2.0, atol=1e-6)
        if name == "du":
            assert np.isclose(np.abs(np.diff(solution.u[:, 0], prepend=0.0)).max(), 0.5, atol=1e-6)
        if name == "y":
            assert np.isclose(solution.y.max(), 0.8, atol=1e-6)


def test_time_varying_model_solution_equals_explicit_problem() -> None:
    rng = np.random.default_rng(5)
    N = 8
    model = random_model(rng, 3, 2, 2, time_varying=N)
    mpc = LinearMPC(model, N, np.eye(2), np.eye(2) * 0.1, u_min=-0.3, u_max=0.3)
    x, u_prev, reference = rng.standard_normal(3), np.zeros(2), rng.standard_normal((N, 2))
    solution = mpc.solve(x, reference, u_prev)
    assert solution.ok
    np.testing.assert_allclose(solution.u, solve_explicit(mpc, x, reference, u_prev), atol=1e-5)
    # The same model passed per call to an LTI-built MPC gives the same answer.
    other = LinearMPC(random_model(rng, 3, 2, 2), N, np.eye(2), np.eye(2) * 0.1, u_min=-0.3, u_max=0.3)
    np.testing.assert_allclose(other.solve(x, reference, u_prev, model=model).u, solution.u, atol=1e-8)


def test_a_per_call_model_leaves_the_stored_model_untouched() -> None:
    """LTI solve, a solve with another model, LTI again: the stored QP is not overwritten."""
    rng = np.random.default_rng(15)
    stored, other = random_model(rng, 3, 1, 1), random_model(rng, 3, 1, 1)
    bounds = {"u_min": -0.5, "u_max": 0.5, "du_max": 0.3, "y_max": 2.0}
    mixed = LinearMPC(stored, 8, np.eye(1), np.eye(1) * 0.1, **bounds)
    plain = LinearMPC(stored, 8, np.eye(1), np.eye(1) * 0.1, **bounds)
    x, u = rng.standard_normal(3) * 0.1, np.zeros(1)
    for step in range(6):
        expected = plain.solve(x, 1.0, u)
        if step % 2:
            mixed.solve(x, 1.0, u, model=other)  # feasible or not, it must not leak
        got = mixed.solve(x, 1.0, u)
        assert got.ok and expected.ok
        np.testing.assert_allclose(got.u[0], expected.u[0], atol=1e-6)
        u = expected.u[0]
        x = stored.step(x, u)


def test_time_varying_q_matches_explicit_problem() -> None:
    rng = np.random.default_rng(6)
    N = 6
    model = random_model(rng, 2, 1, 2)
    weights = np.stack([np.diag(rng.uniform(0.1, 2.0, 2)) for _ in range(N)])
    mpc = LinearMPC(model, N, weights, np.eye(1) * 0.1, u_min=-1, u_max=1)
    x, u_prev, reference = rng.standard_normal(2), np.zeros(1), rng.standard_normal((N, 2))
    solution = mpc.solve(x, reference, u_prev)
    np.testing.assert_allclose(solution.u, solve_explicit(mpc, x, reference, u_prev), atol=1e-5)


def test_re_solving_a_step_with_new_models_and_weights_matches_fresh_problems() -> None:
    """Sequential QP's use: the same step solved again with a new linearisation and ``Q``
    (``advance=False``). The kept ProxSuite QP is updated, not rebuilt, and each answer is the
    explicit problem's with that model and weight; a bad ``Q`` is refused."""
    rng = np.random.default_rng(16)
    N = 7
    bounds = {"u_min": -0.5, "u_max": 0.5, "du_min": -0.3, "du_max": 0.3}
    kept = LinearMPC(random_model(rng, 3, 2, 2, time_varying=N), N, np.eye(2), np.eye(2) * 0.1, **bounds)
    x, u_prev, reference = rng.standard_normal(3), np.zeros(2), rng.standard_normal((N, 2))
    assert kept.solve(x, reference, u_prev).ok
    qp = kept._qp
    for _ in range(4):
        model = random_model(rng, 3, 2, 2, time_varying=N)
        weights = np.stack([np.diag(rng.uniform(0.1, 2.0, 2)) for _ in range(N)])
        solution = kept.solve(x, reference, u_prev, model=model, Q=weights, advance=False)
        fresh = LinearMPC(model, N, weights, np.eye(2) * 0.1, **bounds)
        assert solution.ok, solution.reason
        np.testing.assert_allclose(solution.u, solve_explicit(fresh, x, reference, u_prev), atol=1e-5)
        assert solution.cost == pytest.approx(fresh.condense(x, reference, u_prev).cost(solution.u.ravel()))
        assert kept._qp is qp  # updated in place
    with pytest.raises(ConfigError, match="Q must be"):
        kept.solve(x, reference, u_prev, Q=-np.eye(2), advance=False)


def test_reference_shapes_scalar_per_output_and_per_step_agree() -> None:
    rng = np.random.default_rng(7)
    model = random_model(rng, 3, 1, 2)
    mpc = LinearMPC(model, 5, np.eye(2), np.eye(1))
    x, u = rng.standard_normal(3), np.zeros(1)
    scalar = mpc.solve(x, 0.7, u)
    per_output = mpc.solve(x, [0.7, 0.7], u)
    per_step = mpc.solve(x, np.full((5, 2), 0.7), u)
    np.testing.assert_allclose(scalar.u, per_output.u, atol=1e-9)
    np.testing.assert_allclose(scalar.u, per_step.u, atol=1e-9)
    with pytest.raises(InputError, match="reference"):
        mpc.solve(x, np.zeros(5), u)


def test_warm_start_gives_the_same_answers_as_cold_start() -> None:
    rng = np.random.default_rng(8)
    model = random_model(rng, 4, 2, 2)
    bounds = {"u_min": -0.4, "u_max": 0.4, "du_min": -0.2, "du_max": 0.2, "y_min": -1.0, "y_max": 1.0}
    warm = LinearMPC(model, 15, np.eye(2), np.eye(2) * 0.1, **bounds)
    cold = LinearMPC(model, 15, np.eye(2), np.eye(2) * 0.1, **bounds, settings=QPSettings(warm_start=False))
    x, u = np.zeros(4), np.zeros(2)
    active = 0
    for step in range(30):
        reference = 3 * np.sin(0.2 * step) * np.ones(2)
        first, second = warm.solve(x, reference, u), cold.solve(x, reference, u)
        assert first.ok and second.ok
        # The applied control and the cost agree; late controls, which move few costed
        # outputs, are weakly determined and may differ at the solver tolerance.
        np.testing.assert_allclose(first.u[0], second.u[0], atol=1e-6)
        assert first.cost == pytest.approx(second.cost, rel=1e-9)
        active += bool(np.isclose(np.abs(first.u), 0.4).any() or np.isclose(np.abs(first.y), 1.0).any())
        u = first.u[0]
        x = model.step(x, u)
    assert active > 5  # the bounds bind on many of the steps


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"A": np.ones((2, 3))}, "A must be square"),
        ({"B": np.ones((3, 1))}, "B must have 2 rows"),
        ({"C": np.ones((1, 3))}, "C must have 2 columns"),
        ({"D": np.ones((2, 2))}, "D must have shape"),
        ({"A": np.full((2, 2), np.nan)}, "A must be finite"),
        ({"A": np.ones((4, 2, 2)), "B": np.ones((5, 2, 1))}, "share one length"),
    ],
)
def test_bad_model_raises(arguments: dict, message: str) -> None:
    full = {"A": np.eye(2), "B": np.ones((2, 1)), "C": np.ones((1, 2)), **arguments}
    with pytest.raises(ConfigError, match=message):
        LinearModel(**full)


def test_bad_settings_raise() -> None:
    for arguments in ({"max_iter": 0}, {"max_iter_in": 1.5}, {"eps_abs": np.nan}, {"time_budget_ms": -1.0}):
        with pytest.raises(ConfigError):
            QPSettings(**arguments)


def test_condensing_limit_for_unstable_systems() -> None:
    """Spectral radius 1.2: horizon 30 still matches the explicit problem; at 50 the QP is
    too ill-conditioned to converge, and the solve says so instead of returning a wrong answer."""
    rng = np.random.default_rng(1)
    for N, converges in [(30, True), (50, False)]:
        A = rng.standard_normal((2, 2))
        model = LinearModel(A * 1.2 / max(abs(np.linalg.eigvals(A))), rng.standard_normal((2, 1)), np.eye(2))
        x0, U = rng.standard_normal(2), rng.standard_normal((N, 1))
        Lambda, Phi, _ = prediction_matrices(model, N)
        simulated = simulate_outputs(model, x0, U).ravel()
        relative = np.abs(Lambda @ x0 + Phi @ U.ravel() - simulated).max() / np.abs(simulated).max()
        assert relative < 1e-12  # the predictions themselves stay accurate
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mpc = LinearMPC(model, N, np.eye(2), np.eye(1) * 0.1, u_min=-1, u_max=1)
        assert any(issubclass(w.category, ConditioningWarning) for w in caught) is not converges
        solution = mpc.solve(x0, 0.0, np.zeros(1))
        expected = solve_explicit(mpc, x0, np.zeros((N, 2)), np.zeros(1))
        if converges:
            assert solution.ok
            np.testing.assert_allclose(solution.u, expected, atol=1e-6)
        else:
            assert not solution.ok and solution.status is SolveStatus.MAX_ITER
