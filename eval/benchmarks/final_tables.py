"""The final tables of several ``hybrid-train`` runs side by side, paired on their start states.

    python -m hybrid.eval.benchmarks.final_tables --collect OUT.json NAME=RUN[:WALL_S] ...
        [--baseline NAME]
    python -m hybrid.eval.benchmarks.final_tables --render OUT.json

``--collect`` reads each run's ``evaluation.json`` and ``config.json`` and the hybrid version of
its newest checkpoint (the runs themselves are not kept: they are rebuilt by the command in each
row's ``config``) and writes one results file; ``WALL_S`` is the run's measured wall time in
seconds, when one was taken. ``--render`` prints the markdown table: per run and agent (policy
alone, planner always, hybrid) the mean return over the evaluation episodes with its 95%
t-interval and ``n`` (the same start states for every run of an env: seeds ``eval_seed + j``),
the planner share, the model rows per step, and for each run that has a ``--baseline`` of the
same env and training seed, the paired difference of each agent's returns against the
baseline's on the same start states (mean, 95% t-interval, n).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hybrid.eval.stats import mean_interval, paired_difference
from hybrid.outputs import write_atomic

AGENTS = ("policy alone", "planner always", "hybrid")


def collect(entries: Sequence[str], baselines: Sequence[str]) -> dict[str, Any]:
    """The results file's content from ``NAME=RUN[:WALL_S]`` entries."""
    runs = []
    for entry in entries:
        name, _, where = entry.partition("=")
        folder, _, wall = where.partition(":")
        config = json.loads((Path(folder) / "config.json").read_text())
        evaluation = json.loads((Path(folder) / "evaluation.json").read_text())
        runs.append(
            {
                "name": name,
                "version": _trained_with(Path(folder)),
                "env": config["env"],
                "seed": config["seed"],
                "wall_s": float(wall) if wall else None,
                "config": {
                    key: config[key]
                    for key in (
                        "sampling",
                        "labels",
                        "label_share",
                        "label_stride",
                        "use_critic",
                        "critic_fit",
                    )
                    if key in config
                },
                "agents": {
                    agent: {
                        "returns": evaluation[agent]["returns"],
                        "planner_share": _metric(evaluation[agent], "planner_share"),
                        "model_rows_per_step": _metric(evaluation[agent], "model_rows_per_step"),
                    }
                    for agent in AGENTS
                    if agent in evaluation
                },
            }
        )
    return {"runs": runs, "baselines": list(baselines)}


def _trained_with(folder: Path) -> str | None:
    """The hybrid version that wrote the run's newest checkpoint (``None`` without one)."""
    records = sorted((folder / "checkpoints").glob("iteration_*/record.json"))
    if not records:
        return None
    return str(json.loads(records[-1].read_text())["versions"]["hybrid"])


def _metric(metrics: dict[str, Any], name: str) -> Any:
    """``name`` of one agent's entry in ``evaluation.json`` (hybrid < 0.7.0 wrote it ``/name``)."""
    return metrics.get(name, metrics.get(f"/{name}"))


def render(results: dict[str, Any]) -> str:
    """The markdown table of a results file (module docstring)."""
    baselines = {
        (run["env"], run["seed"]): run for run in results["runs"] if run["name"] in results["baselines"]
    }
    lines = [
        "| run | env | seed | wall | agent | return (95% t over episodes, n) | share | rows / step "
        "| vs baseline (paired, 95% t, n) |",
        "|---|---|---:|---:|---|---:|---:|---:|---|",
    ]
    for run in results["runs"]:
        wall = "" if run["wall_s"] is None else f"{run['wall_s'] / 60:.1f} min"
        name = run["name"] if run.get("version") is None else f"{run['name']} ({run['version']})"
        baseline = baselines.get((run["env"], run["seed"]))
        for agent, row in run["agents"].items():
            returns = np.asarray(row["returns"])
            paired = ""
            if baseline is not None and baseline is not run and agent in baseline["agents"]:
                difference = paired_difference(returns, np.asarray(baseline["agents"][agent]["returns"]))
                interval = f"[{difference.low:+.1f}, {difference.high:+.1f}]"
                paired = f"{difference.mean:+.1f} {interval}, n = {difference.n}"
            rows = row["model_rows_per_step"]
            spread = mean_interval(returns)
            interval = f"{spread.mean:.1f} [{spread.low:.1f}, {spread.high:.1f}] (n = {spread.n})"
            lines.append(
                f"| {name} | {run['env']} | {run['seed']} | {wall} | {agent} | {interval} | "
                f"{row['planner_share']:.0%} | {'' if rows is None else f'{rows:,.0f}'} | {paired} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", help="write the results file here from the runs named after it")
    parser.add_argument("runs", nargs="*", help="NAME=RUN_FOLDER[:WALL_SECONDS]")
    parser.add_argument(
        "--baseline", nargs="*", default=[], help="names of the runs the others are paired with"
    )
    parser.add_argument("--render", help="print the table of a results file")
    args = parser.parse_args(argv)
    if args.render:
        print(render(json.loads(Path(args.render).read_text())))
        return
    if not args.collect or not args.runs:
        parser.error("--collect OUT.json NAME=RUN ... or --render OUT.json")
    results = collect(args.runs, args.baseline)
    write_atomic(Path(args.collect), json.dumps(results, indent=1) + "\n")
    print(render(results))


if __name__ == "__main__":
    main()
