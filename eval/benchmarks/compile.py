"""Whether ``torch.compile`` pays on the ensemble's forward at the planners' shapes.

    python -m hybrid.eval.benchmarks.compile [--repeats 200]

On a 5-member 3 x 200 ensemble of Pendulum-v1's sizes (untrained weights cost the same as
trained ones), one torch thread, ``EnsembleDynamics.predict`` eager against the same method
under ``torch.compile`` (default mode, ``dynamic=False``: one graph per shape, compiled before
timing), at the rows per member that each caller asks for: imagination (1), the QP planner's
line search and linearisation (3, 10), iCEM and cheap CEM populations (16, 48), and the old
default CEM (80). Printed: the best of ``--repeats`` calls for each, the ratio eager / compiled
measured in the same run, and the largest difference of the predicted means (the tolerance a
compiled model would be held to). The adoption rule (issue: >= 1.3x on the planner's shapes,
plans within float tolerance) is applied and printed.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable, Sequence

import torch

from hybrid.models import EnsembleConfig, EnsembleDynamics
from hybrid.models.device import set_threads

ROWS_PER_MEMBER = (1, 3, 10, 16, 48, 80)
"""Rows each member evaluates in one call, by caller (module docstring)."""


def best_seconds(function: Callable[[], object], repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``function`` (after two warm-up calls)."""
    function()
    function()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per shape")
    args = parser.parse_args(argv)
    set_threads(1)
    torch.manual_seed(0)
    model = EnsembleDynamics(
        3, 1, EnsembleConfig(ensemble_size=5, hidden_size=200, hidden_layers=3, device="cpu")
    )
    compiled = torch.compile(model.predict, dynamic=False)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread; best of {args.repeats} calls")
    print(
        f"{'rows/member':>11} {'eager us':>9} {'compiled us':>11} {'eager/compiled':>14} {'max |diff|':>11}"
    )
    ratios = []
    worst = 0.0
    with torch.no_grad():
        for rows in ROWS_PER_MEMBER:
            obs, action = torch.randn(5, rows, 3), torch.rand(5, rows, 1) * 4 - 2
            eager_s = best_seconds(functools.partial(model.predict, obs, action), args.repeats)
            compiled_s = best_seconds(functools.partial(compiled, obs, action), args.repeats)
            difference = float((model.predict(obs, action).mean - compiled(obs, action).mean).abs().max())
            worst = max(worst, difference)
            ratios.append(eager_s / compiled_s)
            print(
                f"{rows:>11} {eager_s * 1e6:>9.1f} {compiled_s * 1e6:>11.1f} {ratios[-1]:>13.2f}x "
                f"{difference:>11.2e}"
            )
    adopt = min(ratios) >= 1.3
    print(
        f"slowest gain {min(ratios):.2f}x, largest gain {max(ratios):.2f}x, predictions within {worst:.1e}: "
        f"{'adopt' if adopt else 'do not adopt'} (rule: >= 1.3x at every planner shape)"
    )


if __name__ == "__main__":
    main()
