"""The budgeted gate's controllers on simulated score streams: how well each holds its share,
how long it plans (or does not) without a break, and how well it still picks the high scores.

    python -m hybrid.eval.benchmarks.budget [--out docs/results/budget_controllers.json]
    python -m hybrid.eval.benchmarks.budget --render docs/results/budget_controllers.json

Streams (4,000 decisions each, ``--seeds`` draws of each):

- ``iid``: lognormal scores (mu 0, sigma 1), one distribution throughout;
- ``jump up`` / ``jump down``: the same with every score from step 2,000 on multiplied by 100
  or 0.01 (a changed world moving the signal's scale);
- ``constant``: every score the same (the ties go to random).

Per controller and target (10 / 20 / 30%), over the seeds: the worst windowed share error
(``max |share - target|`` over every window of the budget's 200 decisions after the first
200), the longest stretch of consecutive plans and of consecutive non-plans after those 200,
and the precision (the share of the plans whose score is in the top ``target`` of its own
stationary segment; ``target`` for a random gate). Machine-independent: counts only.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hybrid.core import GateDecision
from hybrid.gates import Budget, BudgetedGate
from hybrid.outputs import write_atomic

TARGETS = (0.1, 0.2, 0.3)
STEPS = 4000
CHANGE = 2000
"""Where the jump streams change scale."""

CONTROLLERS: dict[str, dict[str, Any]] = {
    "proportional, gain 10 (before 0.9)": {"controller": "proportional", "gain": 10.0},
    "integral, step 0.02": {"controller": "integral", "step": 0.02},
    "integral, step 0.05": {"controller": "integral", "step": 0.05},
    "integral, step 0.07": {"controller": "integral", "step": 0.07},
    "integral, step 0.1": {"controller": "integral", "step": 0.1},
}


class Scripted:
    """A signal gate whose scores are a given stream."""

    def __init__(self, scores: np.ndarray) -> None:
        self.scores = iter(scores.tolist())

    def decide(self, proposal: object) -> GateDecision:
        return GateDecision(False, next(self.scores))


def stream(kind: str, seed: int) -> np.ndarray:
    """The ``(STEPS,)`` scores of one stream kind."""
    scores = np.random.default_rng(seed).lognormal(0.0, 1.0, STEPS)
    if kind == "jump up":
        scores[CHANGE:] *= 100.0
    elif kind == "jump down":
        scores[CHANGE:] *= 0.01
    elif kind == "constant":
        scores[:] = 1.0
    return scores


def longest_run(flags: np.ndarray) -> int:
    """The longest stretch of consecutive true entries of ``flags``."""
    best = current = 0
    for flag in flags:
        current = current + 1 if flag else 0
        best = max(best, current)
    return best


def measure(scores: np.ndarray, budget: Budget) -> dict[str, float]:
    """One stream through one budgeted gate: the four figures of the module docstring."""
    gate = BudgetedGate(Scripted(scores), budget)
    planned = np.array([gate.decide(None).use_planner for _ in scores])  # type: ignore[arg-type]
    window = budget.window
    settled = planned[window:]
    shares = np.convolve(settled.astype(float), np.ones(window), "valid") / window
    top = np.zeros(len(scores), dtype=bool)
    for segment in (slice(0, CHANGE), slice(CHANGE, None)):
        part = scores[segment]
        top[segment] = part > np.quantile(part, 1.0 - budget.target)
    constant = bool(np.all(scores == scores[0]))
    return {
        "share_error": float(np.abs(shares - budget.target).max()),
        "longest_plans": float(longest_run(settled)),
        "longest_without": float(longest_run(~settled)),
        "precision": float(budget.target if constant else top[planned].mean()),
    }


def run(seeds: int) -> dict[str, Any]:
    rows = []
    for name, settings in CONTROLLERS.items():
        for target in TARGETS:
            for kind in ("iid", "jump up", "jump down", "constant"):
                figures = [measure(stream(kind, seed), Budget(target, **settings)) for seed in range(seeds)]
                rows.append(
                    {
                        "controller": name,
                        "target": target,
                        "stream": kind,
                        "share_error": max(f["share_error"] for f in figures),
                        "longest_plans": max(f["longest_plans"] for f in figures),
                        "longest_without": max(f["longest_without"] for f in figures),
                        "precision": float(np.mean([f["precision"] for f in figures])),
                        "seeds": seeds,
                    }
                )
    command = f"python -m hybrid.eval.benchmarks.budget --seeds {seeds}"
    return {"command": command, "steps": STEPS, "window": Budget(0.2).window, "rows": rows}


def render(results: dict[str, Any]) -> str:
    """The markdown table: per controller and target, the worst case over the streams and seeds
    (the precision: the mean over the seeds of the non-constant streams, worst stream)."""
    lines = [
        f"`{results['command']}`: the worst over the iid, jump-up, jump-down and constant "
        f"streams ({results['steps']} decisions, n = {results['rows'][0]['seeds']} seeds each)",
        "",
        "| controller | target | worst windowed share error | longest plan run | longest run without "
        "| precision (worst stream) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name in dict.fromkeys(row["controller"] for row in results["rows"]):
        for target in TARGETS:
            rows = [r for r in results["rows"] if r["controller"] == name and r["target"] == target]
            precision = min(r["precision"] for r in rows if r["stream"] != "constant")
            lines.append(
                f"| {name} | {target:.0%} | {max(r['share_error'] for r in rows):.3f} "
                f"| {max(r['longest_plans'] for r in rows):.0f} "
                f"| {max(r['longest_without'] for r in rows):.0f} | {precision:.2f} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--out", default=None, help="write the results file here")
    parser.add_argument("--render", default=None, help="print the table of a results file")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(Path(args.render).read_text())))
        return
    results = run(args.seeds)
    if args.out:
        write_atomic(Path(args.out), json.dumps(results, indent=1))
    print(render(results))


if __name__ == "__main__":
    main()
