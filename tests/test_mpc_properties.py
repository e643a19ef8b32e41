"""Property tests: random box-constrained MPC problems, including broken bounds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybrid.errors import ConfigError
from hybrid.mpc import LinearMPC
from tests.explicit_mpc import solve_explicit
from tests.test_mpc import random_model

bound_values = st.one_of(st.floats(-2.0, 2.0), st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.none())


@pytest.mark.timeout(120)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    nx=st.integers(1, 4),
    nu=st.integers(1, 2),
    horizon=st.integers(1, 8),
    lower=bound_values,
    upper=bound_values,
)
def test_random_box_mpc_is_valid_or_a_config_error(
    seed: int, nx: int, nu: int, horizon: int, lower: float | None, upper: float | None
) -> None:
    """Inverted, NaN or impossible bounds are refused at construction; every other problem
    gives a finite ``u`` inside the box, at a cost no higher than the independent solver's."""
    rng = np.random.default_rng(seed)
    model = random_model(rng, nx, nu, 1)
    broken = (
        any(v is not None and np.isnan(v) for v in (lower, upper))
        or lower == np.inf
        or upper == -np.inf
        or (lower is not None and upper is not None and lower > upper)
    )
    if broken:
        with pytest.raises(ConfigError):
            LinearMPC(model, horizon, np.eye(1), np.eye(nu) * 0.1, u_min=lower, u_max=upper)
        return
    mpc = LinearMPC(model, horizon, np.eye(1), np.eye(nu) * 0.1, u_min=lower, u_max=upper)
    x, u_prev, reference = (
        rng.standard_normal(nx),
        rng.standard_normal(nu) * 0.1,
        rng.standard_normal((horizon, 1)),
    )
    solution = mpc.solve(x, reference, u_prev)
    assert np.isfinite(solution.u).all()
    assert (solution.u >= mpc.u_min).all() and (solution.u <= mpc.u_max).all()
    assert solution.ok, solution.reason  # a box-only QP with S > 0 is always feasible and convex
    # Compared by cost: random problems can be degenerate (a control exactly at its bound with a
    # zero gradient), where the interior-point reference stops ~1e-5 inside the bound.
    expected = solve_explicit(mpc, x, reference, u_prev).ravel()
    condensed = mpc.condense(x, reference, u_prev)
    assert solution.cost <= condensed.cost(expected) + 1e-9 * (1 + abs(solution.cost))
    np.testing.assert_allclose(solution.u.ravel(), expected, atol=1e-4)
