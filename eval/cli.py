"""``hybrid-eval``: sweep the gate of a trained run against its matched random control.

    hybrid-eval --run DIR [--rates 0 0.05 0.1 0.2 0.3 0.5 1] [--thresholds ...] [--gates ...]
                [--planner cem|qp] [--episodes 5] [--seeds 0 1 2] [--workers 1] [--out DIR/sweep]

Writes ``sweep.csv``, ``sweep.json``, ``pareto.png`` and TensorBoard scalars into ``--out``
and prints the table. ``--oracle`` instead measures the true benefit of thinking at sampled
states and prints each signal's AUROC and regret (``oracle.json``). ``--perturb ENV_ID`` runs
the sweep in a changed world of :mod:`hybrid.envs.perturb` (thresholds calibrated in the
nominal one), then the change-point study (``perturb.json``, ``perturb.png``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import tyro
from torch.utils.tensorboard import SummaryWriter

from eval.oracle import OracleConfig, oracle
from eval.perturbation import change_point_study, check_variant, format_study
from eval.plots import change_point_plot, format_table, pareto_plot
from eval.sweep import SweepConfig, summarise, sweep, write_rows
from hybrid.agent import HybridAgent
from hybrid.checkpoint import read_checkpoint
from hybrid.envs.perturb import variant
from hybrid.errors import HybridError


@dataclass(frozen=True)
class EvalArgs:
    """Flags of ``hybrid-eval``."""

    run: str
    """Run directory of ``hybrid-train`` (its newest checkpoint is used)."""
    out: str | None = None
    """Where the sweep goes (default: ``RUN/sweep``)."""
    sweep: tyro.conf.OmitArgPrefixes[SweepConfig] = field(default_factory=SweepConfig)
    """What to sweep."""
    oracle: bool = False
    """Run the oracle analysis (true benefit of thinking at sampled states) instead of the sweep."""
    oracle_config: OracleConfig = field(default_factory=OracleConfig)
    """What the oracle samples."""
    perturb: str | None = None
    """Evaluate in this changed world instead of the run's (a registered id of
    ``hybrid.envs.perturb.VARIANTS``, e.g. ``hybrid/DroneAltitudePayload-v0``); default ``--out``:
    ``RUN/perturb/<id>``."""
    study_episodes: int = 10
    """With ``--perturb``: episodes of the change-point study (per agent and world)."""
    progress: bool = True
    """Show a tqdm bar."""


def main(argv: Sequence[str] | None = None) -> None:
    args = tyro.cli(EvalArgs, args=argv, description=__doc__.splitlines()[0])
    if args.perturb:
        default = Path(args.run) / "perturb" / args.perturb.replace("/", "_")
    else:
        default = Path(args.run) / "sweep"
    out = Path(args.out or default)
    if args.study_episodes < 1:
        sys.exit(f"hybrid-eval: --study-episodes must be >= 1, got {args.study_episodes}")
    if args.oracle:
        report_oracle(args, out)
        return
    try:
        world = variant(args.perturb) if args.perturb else None
        if world is not None:
            check_variant(args.run, world)
        rows = sweep(args.run, args.sweep, args.progress, world.env_id if world else None)
    except HybridError as error:
        sys.exit(f"hybrid-eval: {error}")
    write_rows(rows, out)
    summary = summarise(rows)
    where = f" in {world.env_id}" if world else ""
    pareto_plot(summary, out / "pareto.png", f"gate sweep of {args.run}{where}")
    writer = SummaryWriter(str(out / "tensorboard"))
    for line in summary:
        tag = f"eval/{line['gate']}".replace("@", "_vs_")
        writer.add_scalar(f"{tag}/return", float(line["return"]), round(1000 * float(line["planner_share"])))
    writer.add_text("sweep", "```\n" + format_table(summary) + "\n```")
    writer.close()
    print(format_table(summary))
    print(f"wrote {out / 'sweep.csv'}, {out / 'sweep.json'}, {out / 'pareto.png'}")
    if world is not None:
        study = change_point_study(args.run, world, args.study_episodes, planner=args.sweep.planner)
        (out / "perturb.json").write_text(json.dumps(study, indent=1))
        change_point_plot(study, out / "perturb.png")
        print(format_study(study))
        print(f"wrote {out / 'perturb.json'}, {out / 'perturb.png'}")


def report_oracle(args: EvalArgs, out: Path) -> None:
    """Run the oracle, write ``oracle.json`` and print AUROC and regret per signal."""
    try:
        agent = HybridAgent.from_checkpoint(args.run, planner=args.sweep.planner)
        env_id = read_checkpoint(args.run).record["env_id"]
        report = oracle(agent, env_id, args.oracle_config, args.sweep.gates)
    except HybridError as error:
        sys.exit(f"hybrid-eval: {error}")
    out.mkdir(parents=True, exist_ok=True)
    document = {
        "states": len(report.benefit),
        "helped_share": float((report.benefit > 0).mean()),
        "benefit_mean": float(report.benefit.mean()),
        "auroc": report.auroc,
        "regret": {
            name: {str(rate): value for rate, value in values.items()}
            for name, values in report.regret.items()
        },
        "benefit": report.benefit.tolist(),
        "scores": {name: values.tolist() for name, values in report.scores.items()},
    }
    (out / "oracle.json").write_text(json.dumps(document, indent=1))
    print(
        f"{len(report.benefit)} states; thinking helped at {document['helped_share']:.0%}, "
        f"mean benefit {document['benefit_mean']:.3f}"
    )
    rates = args.oracle_config.rates
    print(f"{'signal':<22} {'AUROC':>6} " + " ".join(f"{'regret@' + format(r, 'g'):>11}" for r in rates))
    for name in report.auroc:
        print(
            f"{name:<22} {report.auroc[name]:>6.3f} "
            + " ".join(f"{report.regret[name][r]:>11.4f}" for r in rates)
        )
    print(f"wrote {out / 'oracle.json'}")


if __name__ == "__main__":
    main()
