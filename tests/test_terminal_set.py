"""The terminal set (``hybrid.terminal_set``): on an exact double integrator, the ellipsoid lies
inside the bounds and touches the binding one (checked on sampled boundary points), the LQR keeps
every state of it inside it and the bounds (simulated step by step), its state function is
``<= 0`` exactly on it; and the safety study's ``--terminal-set`` path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid.constraints import Constraints
from hybrid.errors import ConfigError
from hybrid.eval.safety import SafetyConfig, format_safety, safety_study
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import LinearModel
from hybrid.terminal_cost import TERMINAL_COSTS, TerminalCost
from hybrid.terminal_set import terminal_set

pytestmark = pytest.mark.timeout(60)

DT = 0.1
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[0.0], [DT]])
CART = Constraints(np.array([[1.0, 0.0]]), np.array([-1.0]), np.array([1.0]), name="position")
"""``|position| <= 1`` on the state the action leads to."""
COST = TerminalCost((0.0, 0.0), (0.0,), (1.0, 1.0), (1.0,))


def integrator() -> LinearDynamics:
    return LinearDynamics(LinearModel(A, B, np.eye(2)), device="cpu")


def boundary(ellipsoid, count: int = 20_000) -> np.ndarray:
    """``(count, 2)`` points on the ellipsoid's boundary, evenly spread in angle."""
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    root = np.linalg.cholesky(ellipsoid.P / ellipsoid.level)  # d' P d = c  <=>  |L' d| = 1
    return ellipsoid.state + np.linalg.solve(root.T, unit.T).T


@pytest.mark.parametrize(("bound", "binds"), [(100.0, "output 0"), (0.3, "action 0")])
def test_the_ellipsoid_is_the_largest_inside_the_bounds(bound: float, binds: str) -> None:
    """With a wide action box the position bound sets the level, with a narrow one the LQR
    action's box does: on the boundary every point keeps both, and one touches the binding one."""
    ellipsoid = terminal_set(integrator(), COST, CART, np.array([-bound]), np.array([bound]))
    assert ellipsoid.binding == binds
    points = boundary(ellipsoid)
    position = np.abs(points[:, 0])
    action = np.abs(points @ ellipsoid.gain.T)[:, 0]  # the LQR action a* - K d, a* = 0
    assert position.max() <= 1.0 + 1e-9 and action.max() <= bound + 1e-9
    touched = position.max() if binds == "output 0" else action.max() / bound
    assert touched == pytest.approx(1.0, abs=1e-6)
    if binds == "output 0":
        assert ellipsoid.radius == pytest.approx(1.0, abs=1e-6)  # its reach along the bound: all of it
    else:
        assert ellipsoid.radius == pytest.approx(position.max(), rel=1e-4)


def test_the_lqr_keeps_every_state_of_the_set_in_it_and_inside_the_bounds() -> None:
    """Simulated step by step: 500 states inside (and on) the ellipsoid, 300 closed-loop steps
    each; ``(s - s*)' P (s - s*)`` never rises, the position bound and the action box always hold."""
    bound = 0.3
    ellipsoid = terminal_set(integrator(), COST, CART, np.array([-bound]), np.array([bound]))
    rng = np.random.default_rng(0)
    states = boundary(ellipsoid, 500) * rng.uniform(0.0, 1.0, (500, 1)) ** 0.5
    states[:50] = boundary(ellipsoid, 50)
    levels = np.einsum("ni,ij,nj->n", states, ellipsoid.P, states)
    for _ in range(300):
        actions = -states @ ellipsoid.gain.T
        assert np.abs(actions).max() <= bound + 1e-9
        states = states @ A.T + actions @ B.T
        following = np.einsum("ni,ij,nj->n", states, ellipsoid.P, states)
        assert (following <= levels + 1e-12).all() and np.abs(states[:, 0]).max() <= 1.0 + 1e-9
        levels = following


def test_its_state_function_is_nonpositive_exactly_on_the_set_and_joins_the_constraints() -> None:
    ellipsoid = terminal_set(integrator(), COST, CART, np.array([-100.0]), np.array([100.0]))
    edge = torch.as_tensor(boundary(ellipsoid, 8))
    inside, outside = torch.cat([edge * 0.99, torch.zeros(1, 2)]), edge * 1.01
    assert (ellipsoid.outside(inside) < 0).all() and (ellipsoid.outside(outside) > 0).all()
    assert ellipsoid.outside(torch.zeros(2)).item() == pytest.approx(-ellipsoid.radius)
    kept = ellipsoid.constraints_with(CART)
    assert kept.name == "position+terminal_set" and CART.state_functions == ()
    no_action = torch.zeros(len(outside), 1, dtype=outside.dtype)
    assert (kept.violation(outside, no_action) > 0).all() and (CART.violation(outside, no_action) == 0).all()
    assert (kept.violation(inside, torch.zeros(len(inside), 1, dtype=inside.dtype)) == 0).all()


def test_what_has_no_set_is_refused() -> None:
    wide = (np.array([-100.0]), np.array([100.0]))
    with pytest.raises(ConfigError, match="breaks a state bound"):
        terminal_set(integrator(), TerminalCost((2.0, 0.0), (0.0,), (1.0, 1.0), (1.0,)), CART, *wide)
    with pytest.raises(ConfigError, match="outside the action box"):
        terminal_set(integrator(), TerminalCost((0.0, 0.0), (200.0,), (1.0, 1.0), (1.0,)), CART, *wide)
    # a second state that decays by itself, unsteered and unweighted: P has no curvature along it
    decaying = LinearDynamics(
        LinearModel(np.diag([1.0, 0.5]), np.array([[DT], [0.0]]), np.eye(2)), device="cpu"
    )
    with pytest.raises(ConfigError, match="positive-definite P"):
        terminal_set(decaying, TerminalCost((0.0, 0.0), (0.0,), (1.0, 0.0), (1.0,)), CART, *wide)
    open_box = Constraints(np.array([[1.0, 0.0]]), np.array([-np.inf]), np.array([np.inf]))
    with pytest.raises(ConfigError, match="no set to bound"):
        terminal_set(integrator(), COST, open_box, np.array([-np.inf]), np.array([np.inf]))
    with pytest.raises(ConfigError, match="states of 1"):
        terminal_set(integrator(), TerminalCost((0.0,), (0.0,), (1.0,), (1.0,)), CART, *wide)


def test_the_safety_study_keeps_the_set_in_its_planners_and_counts_the_bounds_alone(
    trained, monkeypatch
) -> None:
    """``--terminal-set`` needs ``--terminal-cost`` and ``--constraint``; with both, the study
    records the set (its level and what binds it) and says so in the caption, while every
    row's violations are still those of the registered set alone."""
    with pytest.raises(ConfigError, match="needs a terminal cost and a constraint set"):
        SafetyConfig("vertical_speed", terminal_set=True)
    hover = TerminalCost((2.0, 0.0, 2.0), (9.81,), (1.0, 1.0, 0.0), (0.01,), 0.1, "hybrid/DroneAltitude-v0")
    monkeypatch.setitem(TERMINAL_COSTS, "hover", lambda env: hover)
    config = SafetyConfig(
        "vertical_speed", episodes=2, max_steps=10, terminal_cost="hover", terminal_set=True
    )
    study = safety_study(trained.run, config, lambda line: None)
    kept = study["terminal_set"]
    assert kept["level"] > 0 and kept["binding"] in ("output 0", "action 0")
    assert f"its terminal set (level {kept['level']:.3g}" in format_safety(study).splitlines()[0]
    assert study["constraints"]["name"] == "vertical_speed"  # the set counted, without the ellipsoid
    assert all(len(row["violating_steps"]) == 2 for row in study["rows"].values())
