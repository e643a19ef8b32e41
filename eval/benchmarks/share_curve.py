"""Whether an offline threshold can hold a planning share: the share the gated agent realises at
each threshold calibrated on the policy's own scores, on the very start states calibrated on.

    python -m hybrid.eval.benchmarks.share_curve --run DIR [--gate NAME] [--episodes N]
        [--rates 0.05 0.1 0.15 0.2 0.25 0.3 0.4 0.5] [--out docs/results/share_curve_ENV.json]
    python -m hybrid.eval.benchmarks.share_curve --render docs/results/share_curve_ENV.json

The run's policy plays ``--episodes`` policy-only episodes (``hybrid-eval``'s calibration start
states: episode ``j`` seeded ``CALIBRATION_SEED_BASE + j``) and each rate's threshold is
:func:`hybrid.gates.calibrate` of the gate signal's scores there (``hybrid-eval
--calibration policy``'s thresholds for that many episodes). The run's agent, gated at each
threshold, then plays the same start states. Printed and written per rate: the threshold, the
share of the policy-only steps above it (the rate, up to one step), the gated agent's share,
and its share in each episode (least, most, standard deviation over episodes, n).

Why: a threshold is calibrated where the policy alone goes, and planning moves the agent
elsewhere. Where the gated agent's share jumps between two nearby thresholds (the scores of a
task's rest state bunched in a narrow band), no threshold holds a share inside the jump, however
it is calibrated; the share is then a budget's to hold (:class:`~hybrid.gates.BudgetedGate`).
The render also draws the curve beside the file (``FILE.png``).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hybrid.agent import HybridAgent
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import ConfigError
from hybrid.eval.benchmarks import write_results
from hybrid.eval.plots import share_curve_plot
from hybrid.eval.sweep import CALIBRATION_SEED_BASE, calibration_scores, run_gates
from hybrid.gates import calibrate
from hybrid.json_limits import parse_object
from hybrid.models.device import set_threads
from hybrid.record import stored_env

DEFAULT_RATES = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)


def episode_shares(report: EvalReport) -> list[float]:
    """``(episodes,)`` the share of each episode's steps that System 2 acted on, in episode order."""
    assert report.trace is not None
    episode, planned = report.trace["episode"], report.trace["system2"]
    return [float(np.mean(planned[episode == j])) for j in np.unique(episode)]


def measure(run: str, gate: str, rates: Sequence[float], episodes: int) -> dict[str, Any]:
    """The curve of ``run``'s ``gate`` at ``rates``: the results file's content."""
    env_id, env_kwargs = stored_env(run)
    scores = np.asarray(calibration_scores(run, env_id, (gate,), episodes, env_kwargs=env_kwargs)[gate])
    points = []
    for rate in rates:
        threshold = calibrate(scores, rate)
        agent = HybridAgent.from_checkpoint(run, gate=gate, threshold=threshold)
        report = evaluate(agent, env_id, episodes, CALIBRATION_SEED_BASE, env_kwargs, trace=True)
        points.append(
            {
                "rate": rate,
                "threshold": threshold,
                "policy_share": float(np.mean(scores > threshold)),
                "share": report.planner_share,
                "episode_shares": episode_shares(report),
            }
        )
        print(render_point(points[-1]), flush=True)
    return {
        "run": run,
        "env": env_id,
        "gate": gate,
        "episodes": episodes,
        "seed": CALIBRATION_SEED_BASE,
        "policy_steps": len(scores),
        "points": points,
    }


def render_point(point: dict[str, Any]) -> str:
    """One line: rate, threshold, the policy-only and the gated share, the per-episode spread."""
    per_episode = np.asarray(point["episode_shares"])
    spread = float(per_episode.std(ddof=1)) if len(per_episode) > 1 else float("nan")
    return (
        f"{point['rate']:>5.0%} {point['threshold']:>10.4f} {point['policy_share']:>12.1%} "
        f"{point['share']:>12.1%} {per_episode.min():>7.0%} {per_episode.max():>7.0%} "
        f"{100 * spread:>6.1f} {len(per_episode):>3}"
    )


def render(results: dict[str, Any]) -> str:
    """The table of a results file."""
    lines = [
        f"{results['env']}, {results['run']}, gate {results['gate']}: thresholds calibrated on "
        f"{results['policy_steps']:,} policy-only steps of {results['episodes']} episodes seeded "
        f"{results['seed']}.., the gated agent on the same start states",
        f"{'rate':>5} {'threshold':>10} {'policy-only':>12} {'gated agent':>12} {'least':>7} "
        f"{'most':>7} {'sd':>6} {'n':>3}",
    ]
    lines += [render_point(point) for point in results["points"]]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="a trained run folder (hybrid-train --out)")
    parser.add_argument("--gate", default=None, help="a gate signal (default: the run's own gate)")
    parser.add_argument("--rates", type=float, nargs="+", default=list(DEFAULT_RATES))
    parser.add_argument("--episodes", type=int, default=10, help="calibration episodes (start states)")
    parser.add_argument("--out", help="write the results here (JSON)")
    parser.add_argument("--render", help="print the table of a results file and redraw its PNG")
    args = parser.parse_args(argv)
    if args.render:
        path = Path(args.render)
        results = parse_object(path.read_text(), args.render)
        try:
            print(render(results))
            share_curve_plot(results, path.with_suffix(".png"))
        except (KeyError, TypeError, ValueError) as error:  # a file this benchmark did not write
            problem = f"{type(error).__name__}: {error}"
            raise ConfigError(f"{args.render}: not a share curve ({problem})") from error
        return
    if not args.run:
        parser.error("--run, or --render, is needed")
    if args.episodes < 2 or not all(0.0 < rate < 1.0 for rate in args.rates):
        raise ConfigError(f"--episodes >= 2 and rates in (0, 1), got {args.episodes} and {args.rates}")
    gate = args.gate or run_gates(args.run)[0]
    set_threads(1)
    with torch.no_grad():
        results = measure(args.run, gate, args.rates, args.episodes)
    print(render(results))
    if args.out:
        write_results(args.out, results)
        share_curve_plot(results, Path(args.out).with_suffix(".png"))


if __name__ == "__main__":
    main()
