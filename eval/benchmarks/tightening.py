"""What the QP planner's tightening by the ensemble's spread buys under a constraint the policy
never saw: violations on the real env against return, for each ``kappa``, on a trained run.

    python -m hybrid.eval.benchmarks.tightening --run DIR --constraint NAME [--kappas 0 1 2]
        [--episodes 10] [--seed 20000] [--horizon 10] [--out docs/results/tightening_ENV.json]
    python -m hybrid.eval.benchmarks.tightening --render docs/results/tightening_ENV.json

The run's policy, model and value act with a QP planner on every step under the registered
constraint set ``NAME`` (``hybrid.constraint_sets``), once for each ``kappa`` of
:attr:`~hybrid.planners.QPPlannerConfig.constraint_tightening`, on the same start states
(episode ``j`` seeded ``--seed + j``); every real transition is checked against the set.
Printed and written per ``kappa``: the mean return with its 95% t-interval (n printed) and the
paired difference to the first ``kappa``, the violating steps per episode (mean, and the most in
one episode), the episodes without one, the fallback share, and the model rows and ms per plan
(ratios to the first ``kappa``, measured in the same run).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hybrid.agent import HybridAgent
from hybrid.constraint_sets import constraints_for
from hybrid.episodes import evaluate
from hybrid.eval.benchmarks import write_results
from hybrid.eval.benchmarks.pareto import CountingPlanner, cost_columns, return_columns
from hybrid.gates import AlwaysPlan
from hybrid.models.device import set_threads
from hybrid.planners import QPPlanner, QPPlannerConfig
from hybrid.record import stored_env
from hybrid.tasks import task_for


def measure(
    run: str, constraint: str, kappas: Sequence[float], episodes: int, seed: int, horizon: int
) -> dict[str, Any]:
    """The study of ``run`` under the set ``constraint``: the results file's content."""
    base = HybridAgent.from_checkpoint(run)
    env_id, env_kwargs = stored_env(run)
    env = gym.make(env_id, **env_kwargs)
    constraints = constraints_for(constraint, env)
    discount = float(getattr(getattr(base.planner, "config", None), "discount", 1.0))  # the run's planner's
    rows: list[dict[str, Any]] = []
    for kappa in kappas:
        settings = QPPlannerConfig(horizon=horizon, discount=discount, constraint_tightening=kappa)
        qp = QPPlanner(base.model, task_for(env), env.action_space, settings, base.value)
        qp.constrain(constraints)
        planner = CountingPlanner(qp)
        agent = HybridAgent(
            base.policy, base.model, planner, AlwaysPlan(), base.action_space, base.config, base.value
        )
        report = evaluate(agent, env_id, episodes, seed, env_kwargs, constraints=constraints)
        assert report.violations is not None  # measured with constraints
        rows.append(
            {
                "kappa": kappa,
                "returns": report.returns.tolist(),
                "violating_steps": report.violations.tolist(),
                "fallback_share": report.fallback_share,
                **planner.per_plan(),
            }
        )
        print(render_row(rows[-1], rows[0]), flush=True)
    return {
        "run": run,
        "env": env_id,
        "constraint": constraint,
        "horizon": horizon,
        "episodes": episodes,
        "seed": seed,
        "torch_threads": torch.get_num_threads(),
        "rows": rows,
    }


def render_row(row: dict[str, Any], baseline: dict[str, Any]) -> str:
    """One line: return and interval, paired difference, violations, fallbacks, rows and ms."""
    violating = np.asarray(row["violating_steps"])
    return (
        f"{row['kappa']:>5g} {return_columns(row, baseline)} {violating.mean():>9.1f} "
        f"{int(violating.max()):>5} {int((violating == 0).sum()):>4}/{len(violating):<3}"
        f"{row['fallback_share']:>9.1%} {cost_columns(row, baseline)}"
    )


def render(results: dict[str, Any]) -> str:
    """The table of a results file, every ratio and difference against its first row."""
    rows = results["rows"]
    lines = [
        f"{results['env']}, {results['run']}, constraint {results['constraint']}: the QP planner (H "
        f"{results['horizon']}) on every step, episodes seeded {results['seed']}.. "
        f"(n = {results['episodes']}, the same start states for every kappa; paired differences "
        f"against kappa = {rows[0]['kappa']:g})",
        f"{'kappa':>5} {'return':>9} {'95% t-interval':>20} {'vs first':>8} {'95% t-interval':>17} {'n':>3} "
        f"{'violating':>9} {'most':>5} {'none':>8} {'fallback':>9} {'rows/plan':>9} {'ratio':>7} "
        f"{'ms/plan':>8} {'ratio':>7}",
    ]
    lines += [render_row(row, rows[0]) for row in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a trained run folder (hybrid-train --out)")
    parser.add_argument("--constraint", help="a registered constraint set (hybrid.constraint_sets)")
    parser.add_argument("--render", help="print the table of a results file written by --out")
    parser.add_argument("--kappas", type=float, nargs="+", default=[0.0, 1.0, 2.0])
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per kappa")
    parser.add_argument("--seed", type=int, default=20_000, help="episode j resets with seed + j")
    parser.add_argument("--horizon", type=int, default=10, help="the QP planner's horizon")
    parser.add_argument("--out", help="write the results here (JSON)")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(Path(args.render).read_text())))
        return
    if not (args.run and args.constraint):
        parser.error("--run with --constraint, or --render, is needed")
    set_threads(1)
    with torch.no_grad():
        results = measure(args.run, args.constraint, args.kappas, args.episodes, args.seed, args.horizon)
    print(render(results))
    if args.out:
        write_results(args.out, results)


if __name__ == "__main__":
    main()
