"""The tables of ``hybrid-eval``'s gate studies, printed again from their files: a gate sweep
(``RUN/sweep/sweep.json``), an oracle (``RUN/sweep/oracle.json``) or a change-point study in a
changed world (``RUN/perturb/<id>/perturb.json``), as ``hybrid-eval`` printed them. The docs
publish a study by committing its file under ``docs/results/`` and quoting:

    python -m hybrid.eval.benchmarks.gate_studies --render docs/results/FILE.json [--shares GATE]

A sweep's render also redraws its return / share / ms front beside the file (``FILE.png``, the
``pareto.png`` of ``hybrid-eval``).

A sweep's table: per gate and target, the return over the evaluation seeds (95% t-interval,
``n`` seeds), the realised planner share and the paired difference to the matched random
control (k of n seeds > 0). ``--shares GATE`` adds, per target of that gate, the realised share
on each seed and their standard deviation over seeds (how much a share varies between start
states). An oracle's: each signal's AUROC against "thinking helped" at the sampled states, and its
regret at each planning share. A change-point study's: each agent's return before and after the
change, each signal's move and, with ``--adapt``, what adapting won back (paired on episodes).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hybrid.errors import ConfigError
from hybrid.eval.perturbation import format_study
from hybrid.eval.plots import format_table, pareto_plot
from hybrid.eval.report import oracle_lines
from hybrid.eval.sweep import summarise


def render(document: dict[str, Any], name: str, figure: Path | None = None) -> str:
    """A caption naming ``name``, then the study's table (a sweep's or an oracle's); a sweep's
    front is drawn to ``figure`` when given."""
    if isinstance(document.get("rows"), list):
        rows = document["rows"]
        seeds = len({row["seed"] for row in rows})
        summary = summarise(rows)
        if figure is not None:
            pareto_plot(summary, figure, f"gate sweep {name}")
        return f"gate sweep {name} ({len(rows)} cells, {seeds} seeds)\n" + format_table(summary)
    if isinstance(document.get("auroc"), dict) and isinstance(document.get("regret"), dict):
        return f"oracle {name}\n" + "\n".join(oracle_lines(document)).rstrip("\n")
    if isinstance(document.get("agents"), dict) and isinstance(document.get("notice"), dict):
        return f"change-point study {name}\n" + format_study(document)
    raise ConfigError(
        f"{name}: neither a sweep (rows), an oracle (auroc, regret) nor a change-point study (agents, "
        "notice) of hybrid-eval"
    )


def share_lines(rows: list[dict[str, Any]], gate: str) -> list[str]:
    """Per target of ``gate`` in a sweep's ``rows``: its realised share on each seed (in seed
    order, percent) and their standard deviation over seeds (points)."""
    targets = sorted({row["target"] for row in rows if row["gate"] == gate})
    if not targets:
        raise ConfigError(f"the sweep has no rows of the gate {gate!r}")
    lines = [f"{gate}: the realised share on each seed, in seed order; sd over seeds"]
    for target in targets:
        cells = sorted(
            (row["seed"], row["planner_share"])
            for row in rows
            if row["gate"] == gate and row["target"] == target
        )
        shares = np.array([share for _, share in cells])
        listed = ", ".join(f"{100 * share:.0f}" for share in shares)
        lines.append(
            f"  {target:.0%}: {listed}% (sd {100 * shares.std(ddof=1):.1f} points, n = {len(shares)})"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--render", required=True, help="a sweep.json, oracle.json or perturb.json of hybrid-eval"
    )
    parser.add_argument("--shares", default=None, help="also each seed's realised share of this gate")
    args = parser.parse_args(argv)
    path = Path(args.render)
    document = json.loads(path.read_text())  # sweep.json keeps NaN targets (never / always rows)
    if not isinstance(document, dict):
        raise ConfigError(f"{args.render}: expected a JSON object, got {type(document).__name__}")
    try:
        print(render(document, path.name, path.with_suffix(".png")))
        if args.shares is not None:
            print("\n".join(share_lines(document["rows"], args.shares)))
    except (KeyError, TypeError, ValueError) as error:  # a file hybrid-eval did not write
        raise ConfigError(
            f"{args.render}: not a study file of hybrid-eval ({type(error).__name__}: {error})"
        ) from error


if __name__ == "__main__":
    main()
