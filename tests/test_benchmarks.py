"""The benchmark compares like with like: every variant computes the same control."""

from __future__ import annotations

import pytest

from eval.benchmarks.qp import closed_loop_problems, drone_mpc, floor, fresh, modelling_layer, ours

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("horizon", [10, 30])
def test_qp_benchmark_variants_agree_on_the_first_control(horizon: int) -> None:
    problems = closed_loop_problems(horizon, 40)
    _, mpc = drone_mpc(horizon)
    variants = [floor(mpc, problems[0]), fresh(mpc), modelling_layer(mpc)]
    for problem in problems[::4]:
        expected = ours(mpc)(problem).u[0, 0]
        for solve in variants:
            assert solve(problem) == pytest.approx(expected, abs=1e-4)
