"""The exact-physics LQR of InvertedPendulum-v5 (``hybrid.eval.lqr_certificate``): its
linearisation against the env's own steps, its Riccati solution against the scalar closed form,
its closed loop on the env, and its results file."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from hybrid.eval import lqr_certificate as lqr
from hybrid.terminal_cost import riccati

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
TIGHT = ROOT / "docs/results/safety_InvertedPendulum-v5_cart_position_tight.json"


@pytest.fixture(scope="module")
def model() -> lqr.Linearisation:
    env = gym.make(lqr.ENV_ID)
    linearised = lqr.upright_linearisation(env)
    env.close()
    return linearised


def test_the_linearisation_predicts_the_envs_step_near_the_upright(model) -> None:
    """From 100 random states within 0.02 of rest and forces within 0.3 N, ``A x + B u + drift``
    is the env's next state to second order: within 2% of the distance the step moved."""
    env = gym.make(lqr.ENV_ID)
    env.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(100):
        state, force = rng.uniform(-0.02, 0.02, 4), float(rng.uniform(-0.3, 0.3))
        following = lqr.step_from(env, state, force)
        predicted = model.A @ state + model.B[:, 0] * force + model.drift
        assert np.abs(predicted - following).max() <= 0.02 * np.abs(following - state).max() + 1e-7
    assert np.abs(model.drift).max() < 1e-2  # rest is (nearly) an equilibrium


def test_the_riccati_gain_solves_its_equation_and_stabilises_the_linearisation(model) -> None:
    Q, R = np.diag([100.0, 10.0, 1.0, 1.0]), np.array([[0.1]])
    P, K = riccati(model.A, model.B, Q, R)
    residual = Q + model.A.T @ P @ (model.A - model.B @ K) - P
    assert np.abs(residual).max() <= 1e-8 * np.abs(P).max()
    assert np.abs(np.linalg.eigvals(model.A - model.B @ K)).max() < 1.0


def test_the_gain_keeps_the_pole_up_and_the_cart_inside_where_no_control_drops_the_pole(model) -> None:
    """On the env itself: the LQR keeps 3 episodes up for all 1,000 steps with ``|x| <= 0.05``
    m; the zero gain (no force) lets every pole fall, so the check can fail."""
    _, K = riccati(model.A, model.B, np.diag([100.0, 10.0, 1.0, 1.0]), np.array([[0.1]]))
    held = lqr.closed_loop(K, [0.05], 10_000, 3)
    assert [e["steps"] for e in held] == [1000] * 3
    assert all(e["violating_steps"] == [0] and e["largest_position"] <= 0.05 for e in held)
    assert all(e["largest_force"] <= lqr.MAX_FORCE for e in held)
    dropped = lqr.closed_loop(np.zeros((1, 4)), [0.05], 10_000, 3)
    assert all(e["steps"] < 1000 for e in dropped)


def test_the_results_file_renders_what_the_study_printed_and_joins_the_safety_rows(tmp_path: Path) -> None:
    out = tmp_path / "lqr.json"
    lqr.main(["--bounds", "0.3", "--episodes", "3", "--safety", str(TIGHT), "--out", str(out)])
    results = json.loads(out.read_text())
    assert results["bounds"] == [0.3, 0.15] and results["episodes"] == 20  # the study's replace them
    text = lqr.format_certificate(results)
    assert "planner always" in text and "cart_position_tight" in text
    assert len(results["episodes_played"]) == 20
    assert text == lqr.format_certificate(json.loads(json.dumps(results)))


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda s: s.update(env="Pendulum-v1"), "InvertedPendulum-v5"),
        (lambda s: s["constraints"].update(output_matrix=[[0.0, 1.0, 0.0, 0.0]]), "obs\\[0\\] alone"),
        (lambda s: s["constraints"].update(y_max=[2.0], y_min=[-2.0]), "bounds"),
        (lambda s: s["rows"]["planner always"].update(returns=[1.0] * 19), "'returns'"),
    ],
)
def test_a_tampered_safety_file_is_refused_naming_what_is_wrong(change, named: str, tmp_path: Path) -> None:
    study = json.loads(TIGHT.read_text())
    change(study)
    path = tmp_path / "safety.json"
    path.write_text(json.dumps(study))
    with pytest.raises(SystemExit, match=named):
        lqr.main(["--safety", str(path), "--episodes", "1"])


def test_bad_weights_and_bounds_are_refused() -> None:
    for argv, named in (
        (["--state-weights", "1", "1", "nan", "1"], "state-weights"),
        (["--control-weight", "0"], "control-weight"),
        (["--bounds", "1.5"], "bound"),
        (["--episodes", "0"], "episodes"),
    ):
        with pytest.raises(SystemExit, match=named):
            lqr.main(argv)
