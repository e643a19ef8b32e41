"""The planner's return / cost front on trained runs: which sampling setting to make the default.

    python -m hybrid.eval.benchmarks.pareto --run DIR [--episodes 20] [--settings NAME ...]
        [--out docs/results/pareto_ENV.json]
    python -m hybrid.eval.benchmarks.pareto --render docs/results/pareto_ENV.json

For each named setting of :data:`SETTINGS` (CEM as it was the default, a cheaper CEM, and iCEM
at several sizes, with and without the policy's sequences) or of :data:`QP_SETTINGS` (the QP
planner's horizon and SQP iterations, with the run's discount), the run's own policy, model and
value act with the planner on every step of ``--episodes`` episodes, the same start states
(seeds ``--seed + j``, never used in training) for every setting, in lockstep. Printed and
written: the mean return with its 95% t-interval over the episodes (n printed), the paired
difference to the first setting (the same start states), the model rows per plan (counted by
the planner: machine-independent) and the ms per plan, each as a ratio to the first setting
measured in the same run. The setting's fields replace those of the run's own sampling
settings; the horizon and the rest stay the run's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.agent import HybridAgent
from hybrid.core import Plan, Proposal
from hybrid.episodes import evaluate
from hybrid.eval.benchmarks import write_results
from hybrid.eval.stats import mean_interval, paired_difference
from hybrid.gates import AlwaysPlan
from hybrid.models.device import set_threads
from hybrid.planners import PLAIN_CEM, CEMPlanner, QPPlanner, QPPlannerConfig
from hybrid.record import stored_env
from hybrid.tasks import task_for

_ICEM = {"noise_exponent": 2.0, "population_decay": 1.25, "keep_elites": 0.3, "shift_elites": True}

SETTINGS: dict[str, dict[str, Any]] = {
    "cem-400x5": {"population": 400, "elites": 40, "iterations": 5, **PLAIN_CEM},
    "cem-200x3": {"population": 200, "elites": 20, "iterations": 3, **PLAIN_CEM},
    "icem-64x4+pi8": {"population": 64, "elites": 8, "iterations": 4, "policy_sequences": 8, **_ICEM},
    "icem-48x4+pi8": {"population": 48, "elites": 6, "iterations": 4, "policy_sequences": 8, **_ICEM},
    "icem-32x3+pi8": {"population": 32, "elites": 4, "iterations": 3, "policy_sequences": 8, **_ICEM},
    "icem-64x4": {"population": 64, "elites": 8, "iterations": 4, "policy_sequences": 0, **_ICEM},
    "icem-64x4+pi8-white": {
        "population": 64,
        "elites": 8,
        "iterations": 4,
        "policy_sequences": 8,
        **_ICEM,
        "noise_exponent": 0.0,
    },
}
"""Setting name -> the :class:`~hybrid.planners.SamplingConfig` fields it sets (``icem-48x4+pi8``
is the default since it was measured here; ``cem-400x5`` was the default before)."""

QP_SETTINGS: dict[str, dict[str, Any]] = {
    "qp-h10-k1": {"horizon": 10, "sqp_iterations": 1},
    "qp-h10-k2": {"horizon": 10, "sqp_iterations": 2},
    "qp-h10-k3": {"horizon": 10, "sqp_iterations": 3},
    "qp-h15-k1": {"horizon": 15, "sqp_iterations": 1},
    "qp-h15-k2": {"horizon": 15, "sqp_iterations": 2},
    "qp-h15-k3": {"horizon": 15, "sqp_iterations": 3},
}
"""Setting name -> the :class:`~hybrid.planners.QPPlannerConfig` fields of a QP planner on the
run's model and value (``qp-h15-k3`` is ``QPPlannerConfig()``'s horizon and iterations)."""


class CountingPlanner:
    """Delegates to a planner and adds up its plans' model rows and wall time."""

    def __init__(self, planner: CEMPlanner | QPPlanner) -> None:
        self.planner = planner
        self.plans, self.model_rows, self.seconds = 0, 0, 0.0

    def attach_policy(self, policy: Any) -> None:
        """The CEM planner's policy sequences (a QP planner has none)."""
        if isinstance(self.planner, CEMPlanner):
            self.planner.attach_policy(policy)

    def plan(self, obs: Tensor, proposal: Proposal | None = None) -> Plan:
        return self.plan_batch(obs[None], [proposal])[0]

    def plan_batch(
        self,
        obs: Tensor,
        proposals: Sequence[Proposal | None] | None = None,
        rows: Sequence[int] | None = None,
    ) -> list[Plan]:
        start = time.perf_counter()
        plans = self.planner.plan_batch(obs, proposals, rows)
        self.seconds += time.perf_counter() - start
        self.plans += len(plans)
        self.model_rows += sum(plan.model_rows for plan in plans)
        return plans

    def reset(self, rows: Sequence[int] | None = None) -> None:
        self.planner.reset(rows)

    def per_plan(self) -> dict[str, float]:
        """The results file's cost fields: model rows and ms per plan so far."""
        plans = max(self.plans, 1)
        return {"model_rows_per_plan": self.model_rows / plans, "ms_per_plan": self.seconds * 1e3 / plans}


def measure(run: str, names: Sequence[str], episodes: int, seed: int) -> dict[str, Any]:
    """The front of ``run`` over the settings ``names``: the results file's content."""
    base = HybridAgent.from_checkpoint(run)
    if not isinstance(base.planner, CEMPlanner):
        raise SystemExit(f"{run} plans with {type(base.planner).__name__}: the front is of CEM's settings")
    env_id, env_kwargs = stored_env(run)
    env = gym.make(env_id, **env_kwargs)
    rows: list[dict[str, Any]] = []
    for name in names:
        chosen: CEMPlanner | QPPlanner
        if name in QP_SETTINGS:
            settings = QPPlannerConfig(discount=base.planner.config.discount, **QP_SETTINGS[name])
            chosen = QPPlanner(base.model, task_for(env), env.action_space, settings, base.value)
            fields = {k: v for k, v in dataclasses.asdict(settings).items() if k in QP_SETTINGS[name]}
        else:
            sampling = dataclasses.replace(base.planner.config, **SETTINGS[name])
            chosen = CEMPlanner(base.model, task_for(env), env.action_space, sampling, base.value)
            fields = {
                k: v for k, v in dataclasses.asdict(sampling).items() if k in SETTINGS[name] or k == "horizon"
            }
        planner = CountingPlanner(chosen)
        agent = HybridAgent(
            base.policy,
            base.model,
            planner,
            AlwaysPlan(),
            base.action_space,
            base.config,
            base.value,
        )
        report = evaluate(agent, env_id, episodes, seed, env_kwargs)
        rows.append(
            {
                "setting": name,
                "qp" if name in QP_SETTINGS else "sampling": fields,
                "returns": report.returns.tolist(),
                "model_rows_per_step": report.model_rows_per_step,
                **planner.per_plan(),
            }
        )
        print(render_row(rows[-1], rows[0]), flush=True)
    return {
        "run": run,
        "env": env_id,
        "episodes": episodes,
        "seed": seed,
        "torch_threads": torch.get_num_threads(),
        "rows": rows,
    }


def return_columns(row: dict[str, Any], baseline: dict[str, Any]) -> str:
    """A row's ``returns``: the mean and its 95% t-interval, the paired difference to the
    baseline's (the same start states) and its interval, and n."""
    returns = np.asarray(row["returns"])
    interval = mean_interval(returns)
    difference = paired_difference(returns, np.asarray(baseline["returns"]))
    return (
        f"{interval.mean:>9.1f} [{interval.low:>8.1f}, {interval.high:>8.1f}] "
        f"{difference.mean:>+8.1f} [{difference.low:>+7.1f}, {difference.high:>+7.1f}] {len(returns):>3}"
    )


def cost_columns(row: dict[str, Any], baseline: dict[str, Any]) -> str:
    """A row's model rows and ms per plan, each with its ratio to the baseline's."""
    rows_ratio = row["model_rows_per_plan"] / baseline["model_rows_per_plan"]
    return (
        f"{row['model_rows_per_plan']:>9,.0f} {rows_ratio:>6.3f}x "
        f"{row['ms_per_plan']:>8.2f} {row['ms_per_plan'] / baseline['ms_per_plan']:>6.3f}x"
    )


def render_row(row: dict[str, Any], baseline: dict[str, Any]) -> str:
    """One line of the table: return and interval, paired difference, rows and ms with ratios."""
    return f"{row['setting']:<22} {return_columns(row, baseline)} {cost_columns(row, baseline)}"


def render(results: dict[str, Any]) -> str:
    """The table of a results file, every ratio against its first row."""
    rows = results["rows"]
    header = (
        f"{'setting':<22} {'return':>9} {'95% t-interval':>20} {'vs first':>8} {'95% t-interval':>17} "
        f"{'n':>3} {'rows/plan':>9} {'ratio':>7} {'ms/plan':>8} {'ratio':>7}"
    )
    lines = [
        f"{results['env']}, {results['run']}: planner on every step, episodes seeded {results['seed']}.. "
        f"(n = {results['episodes']}, the same start states for every setting; paired differences against "
        f"{rows[0]['setting']})",
        header,
    ]
    lines += [render_row(row, rows[0]) for row in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a trained run folder (hybrid-train --out)")
    parser.add_argument("--render", help="print the table of a results file written by --out")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per setting")
    parser.add_argument("--seed", type=int, default=20_000, help="episode j resets with seed + j")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=[*SETTINGS, *QP_SETTINGS])
    parser.add_argument("--out", help="write the results here (JSON)")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(Path(args.render).read_text())))
        return
    if not args.run:
        parser.error("--run or --render is needed")
    set_threads(1)
    with torch.no_grad():
        results = measure(args.run, args.settings, args.episodes, args.seed)
    print(render(results))
    if args.out:
        write_results(args.out, results)


if __name__ == "__main__":
    main()
