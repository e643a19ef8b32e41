"""``hybrid-eval``: sweep the gate of a trained run against its matched random control.

    hybrid-eval --run DIR [--rates 0.05 0.1 0.2 0.3 0.5] [--thresholds ...] [--gates ...]
                [--budgeted] [--planner cem|qp] [--episodes 5] [--seeds 0 1 ... 9] [--workers 2]
                [--out DIR/sweep] [--oracle] [--perturb ENV_ID] [--report]
                [--constraint NAME [--constraint-margin M]] [--task NAME [--task-floor F]]
                [--constraint-episodes N] [--terminal-cost NAME] [--learn-from-plans]

Writes ``sweep.csv``, ``sweep.json``, ``pareto.png`` and TensorBoard scalars into ``--out``
and prints the table. ``--oracle`` instead measures the true benefit of thinking at sampled
states and prints each signal's AUROC and regret (``oracle.json``). ``--perturb ENV_ID`` runs
the sweep (or the oracle) in a changed world of :mod:`hybrid.envs.perturb` (thresholds
calibrated in the nominal one), then the change-point study (``perturb.json``,
``perturb.png``). ``--constraint NAME`` instead plays the safety study under a registered
constraint set the policy never saw, ``--task NAME`` the new-task study (:mod:`hybrid.eval.safety`:
``safety.json``, ``safety.png``). ``--report`` writes ``RUN/report.md`` from the studies already run.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro
from torch.utils.tensorboard import SummaryWriter

from hybrid.agent import HybridAgent
from hybrid.envs import importable_from_working_directory
from hybrid.envs.perturb import variant
from hybrid.errors import ConfigError, HybridError, OutputError
from hybrid.eval.oracle import OracleConfig, oracle
from hybrid.eval.perturbation import change_point_study, check_variant, format_study
from hybrid.eval.plots import change_point_plot, format_table, pareto_plot
from hybrid.eval.report import write_report
from hybrid.eval.safety import SafetyConfig, format_safety, safety_study, write_study
from hybrid.eval.sweep import SweepConfig, summarise, sweep, write_rows
from hybrid.flags import parse_flags
from hybrid.gates import signal_names
from hybrid.models.device import set_threads
from hybrid.outputs import append_line, output_folder, write_atomic
from hybrid.planners import planner_names
from hybrid.record import stored_env

PARTIAL_ROWS = "sweep.rows.jsonl"
"""Finished sweep rows, one JSON object per line, appended as each cell finishes; removed once
``sweep.csv`` and ``sweep.json`` are written."""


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
    report: bool = False
    """Write ``RUN/report.md`` from the studies already in the run (its sweeps, oracles and
    change points, with their plots) instead of running anything."""
    oracle_config: OracleConfig = field(default_factory=OracleConfig)
    """What the oracle samples."""
    perturb: str | None = None
    """Evaluate in this changed world instead of the run's (a registered id of
    ``hybrid.envs.perturb.VARIANTS``, e.g. ``hybrid/DroneAltitudePayload-v0``); default ``--out``:
    ``RUN/perturb/<id>``."""
    study_episodes: int = 10
    """With ``--perturb``: episodes of the change-point study (per agent and world)."""
    constraint: str | None = None
    """Play the safety study under this registered constraint set instead of the sweep
    (``hybrid.constraint_sets.CONSTRAINT_SETS``: ``cart_position`` for InvertedPendulum-v5,
    ``vertical_speed`` for the drone, ``angular_speed`` for Pendulum-v1); default ``--out``:
    ``RUN/safety/<NAME>``."""
    constraint_margin: float = 0.0
    """With ``--constraint``: the safety gate plans when the imagined margin falls below this."""
    task: str | None = None
    """Play the new-task study on this task the policy never trained on
    (``hybrid.tasks.NEW_TASKS``: ``cart_target`` for InvertedPendulum-v5); with ``--constraint``,
    the safety study on it. Default ``--out``: ``RUN/safety/<NAME>``."""
    task_floor: float = 0.8
    """With ``--task``: the task gate plans when the imagined mean reward falls below this."""
    constraint_episodes: int = 20
    """With ``--constraint`` or ``--task``: start states per agent row."""
    terminal_cost: str | None = None
    """With ``--constraint`` or ``--task``: every planner adds this registered terminal cost at
    its horizon (``hybrid.terminal_cost.TERMINAL_COSTS``: ``upright_lqr``, the Riccati value of
    the model's linearisation at InvertedPendulum-v5's upright; ``cart_target_lqr``, the same
    with the cart at the new task ``cart_target``'s 0.2 m)."""
    terminal_set: bool = False
    """With ``--terminal-cost`` and ``--constraint``: the constrained planners also keep every
    predicted state in the cost's terminal set, the largest ellipsoid of its Riccati value inside
    the state bounds with the LQR action in its box (``hybrid.terminal_set``)."""
    learn_from_plans: bool = False
    """With ``--constraint`` or ``--task``: two rows more, the gated row and its random control
    with System 1 learning from their plans as it acts (``HybridAgent.learn_from_plans``)."""
    progress: bool = True
    """Show a tqdm bar."""
    threads: int = 1
    """torch threads of this process (cells on workers always use one each)."""

    def __post_init__(self) -> None:
        if isinstance(self.study_episodes, bool) or not 1 <= self.study_episodes <= 10_000:
            raise ConfigError(f"--study-episodes must be an integer in [1, 10000], got {self.study_episodes}")


def main(argv: Sequence[str] | None = None) -> None:
    importable_from_working_directory()  # --env your_module:YourEnv-v0 from this folder
    registered = f" Gate signals: {', '.join(signal_names())}. Planners: {', '.join(planner_names())}."
    try:
        args = parse_flags(
            EvalArgs, sys.argv[1:] if argv is None else argv, description=__doc__.splitlines()[0] + registered
        )
        if args.report:
            print(f"wrote {write_report(args.run)}")
            return
        set_threads(args.threads)
        stored_env(args.run, args.sweep.trust_env_module)  # a run hybrid can load, before any folder
        if args.constraint is not None or args.task is not None:
            safety = SafetyConfig(
                args.constraint,
                args.task,
                task_floor=args.task_floor,
                episodes=args.constraint_episodes,
                margin=args.constraint_margin,
                trust_env_module=args.sweep.trust_env_module,
                planner=args.sweep.planner or "cem",
                terminal_cost=args.terminal_cost,
                terminal_set=args.terminal_set,
                learn_from_plans=args.learn_from_plans,
            )
            name = "+".join(part for part in (args.constraint, args.task) if part)
            with output_folder(args.out or Path(args.run) / "safety" / name) as out:
                study = safety_study(args.run, safety)
                print(format_safety(study))
                print("wrote " + ", ".join(str(path) for path in write_study(study, out)))
            return
        if args.perturb:
            check_variant(args.run, variant(args.perturb))
            default = Path(args.run) / "perturb" / args.perturb.replace("/", "_")
        else:
            default = Path(args.run) / "sweep"
        # before the work: a sweep that cannot be saved is not started; a failed start leaves no folder
        with output_folder(args.out or default) as out:
            if args.oracle:
                report_oracle(args, out)
            else:
                report_sweep(args, out)
    except HybridError as error:
        sys.exit(f"hybrid-eval: {error}")


def write_tensorboard(summary: list[dict[str, Any]], directory: Path) -> None:
    """The sweep's lines as TensorBoard hyperparameter runs (the HPARAMS tab: one sub-run per
    gate and target, no x-axis, since a sweep has no env steps), their metrics named as
    ``sweep.csv``'s columns (``sweep/return_mean``, ``sweep/planner_share``, ...; a NaN one
    left out) plus the paired advantage over the matched random control (``sweep/vs_random``),
    and the table as text. The never and always lines have targets 0 and 1 (their shares)."""
    writer = SummaryWriter(str(directory))
    for line in summary:
        target = line["target"] if math.isfinite(line["target"]) else float(line["gate"] == "always")
        metrics = {
            "sweep/return_mean": line["return"],
            "sweep/planner_share": line["planner_share"],
            "sweep/ms_per_step": line["ms_per_step"],
            "sweep/model_rows_per_step": line["model_rows_per_step"],
            "sweep/vs_random": line["vs_random"],
        }
        finite = {name: float(value) for name, value in metrics.items() if math.isfinite(value)}
        run = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{line['gate']}_{target:g}".replace("@", "_vs_"))
        writer.add_hparams({"gate": line["gate"], "target": float(target)}, finite, run_name=run)
    writer.add_text("sweep", "```\n" + format_table(summary) + "\n```")
    writer.close()


def report_sweep(args: EvalArgs, out: Path) -> None:
    """Run the sweep, appending each finished row to ``sweep.rows.jsonl``; print the table,
    then write ``sweep.csv``, ``sweep.json``, ``pareto.png`` and TensorBoard's hyperparameter
    table (:func:`write_tensorboard`)."""
    world = variant(args.perturb) if args.perturb else None
    if world is not None:
        check_variant(args.run, world)
    partial = out / PARTIAL_ROWS
    partial.unlink(missing_ok=True)

    def keep(row: dict[str, Any]) -> None:
        append_line(partial, json.dumps(row))

    rows = sweep(args.run, args.sweep, args.progress, world.env_id if world else None, keep)
    summary = summarise(rows)
    print(format_table(summary))
    where = f" in {world.env_id}" if world else ""
    try:
        write_rows(rows, out)
        pareto_plot(summary, out / "pareto.png", f"gate sweep of {args.run}{where}")
        write_tensorboard(summary, out / "tensorboard")
    except OSError as error:
        raise OutputError(
            f"the table above is the sweep's result, but writing {out} failed ({error}); every "
            f"finished row is in {partial}"
        ) from error
    partial.unlink(missing_ok=True)
    print(f"wrote {out / 'sweep.csv'}, {out / 'sweep.json'}, {out / 'pareto.png'}")
    if world is not None:
        study = change_point_study(
            args.run,
            world,
            args.study_episodes,
            planner=args.sweep.planner,
            trust_env_module=args.sweep.trust_env_module,
            adaptation=args.sweep.adaptation,
            progress=args.progress,
        )
        print(format_study(study))
        write_atomic(out / "perturb.json", json.dumps(study, indent=1))
        change_point_plot(study, out / "perturb.png")
        print(f"wrote {out / 'perturb.json'}, {out / 'perturb.png'}")


def report_oracle(args: EvalArgs, out: Path) -> None:
    """Run the oracle (in the ``--perturb`` world when given), print AUROC and regret per signal,
    then write ``oracle.json``."""
    trust = args.sweep.trust_env_module
    agent = HybridAgent.from_checkpoint(args.run, planner=args.sweep.planner, trust_env_module=trust)
    env_id, env_kwargs = stored_env(args.run, trust)
    if args.perturb:
        world = variant(args.perturb)
        check_variant(args.run, world)
        env_id, env_kwargs = world.env_id, {}
    report = oracle(agent, env_id, args.oracle_config, args.sweep.gates or None, env_kwargs)
    document = {
        "states": len(report.benefit),
        "helped_share": float(report.helped.mean()),
        "helped_margin": args.oracle_config.helped_margin,
        "benefit_mean": float(report.benefit.mean()),
        "auroc": report.auroc,
        "rank_correlation": report.rank_correlation,
        "regret": {
            name: {str(rate): value for rate, value in values.items()}
            for name, values in report.regret.items()
        },
        "benefit": report.benefit.tolist(),
        "policy_return": report.policy_return.tolist(),
        "scores": {name: values.tolist() for name, values in report.scores.items()},
    }
    print(
        f"{env_id}: n = {len(report.benefit)} states; thinking helped at {document['helped_share']:.0%}, "
        f"mean benefit {document['benefit_mean']:.3f}"
    )
    rates = args.oracle_config.rates
    header = f"{'signal':<22} {'AUROC':>6} {'Spearman':>8} "
    print(header + " ".join(f"{'regret@' + format(r, 'g'):>11}" for r in rates))
    for name in report.auroc:
        print(
            f"{name:<22} {report.auroc[name]:>6.3f} {report.rank_correlation[name]:>8.3f} "
            + " ".join(f"{report.regret[name][r]:>11.4f}" for r in rates)
        )
    try:
        write_atomic(out / "oracle.json", json.dumps(document, indent=1))
    except OSError as error:
        raise OutputError(
            f"the table above is the result; writing {out / 'oracle.json'} failed: {error}"
        ) from error
    print(f"wrote {out / 'oracle.json'}")


if __name__ == "__main__":
    main()
