"""Plots a person would rather look at than read: the sweep's return-versus-thinking curves."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; never a window
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from hybrid.eval.stats import mean_interval


def pareto_plot(summary: list[dict[str, Any]], path: Path, title: str) -> Path:
    """Write :func:`pareto_figure` to ``path`` (``pareto.png``)."""
    figure = pareto_figure(summary, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def pareto_figure(summary: list[dict[str, Any]], title: str) -> Figure:
    """Mean return (95% CI over seeds) against planner share and against ms per step, one line
    per gate (filled markers, solid) with its matched random control in the same colour (hollow
    markers, dashed) and planner-never/-always as black markers; and each gate's paired
    advantage over its matched random control against planner share. A legend on every panel."""
    figure, (by_share, by_time, paired) = plt.subplots(1, 3, figsize=(16, 4.4))
    gates = sorted({str(line["gate"]) for line in summary} - {"never", "always"})
    colours = {g: f"C{i}" for i, g in enumerate(g for g in gates if not g.startswith("random@"))}
    for gate in gates:
        lines = sorted((x for x in summary if x["gate"] == gate), key=lambda x: float(x["planner_share"]))
        control = gate.startswith("random@")
        colour = colours.get(gate.split("@")[-1], "grey")
        style = {
            "color": colour,
            "linestyle": "--" if control else "-",
            "marker": "o",
            "markerfacecolor": "white" if control else colour,
            "capsize": 3,
            "label": gate,
        }
        for axis, key in ((by_share, "planner_share"), (by_time, "ms_per_step")):
            _errorbar(axis, lines, key, "return", "ci_low", "ci_high", style)
        if not gate.startswith("random@"):
            with_control = [x for x in lines if not math.isnan(float(x["vs_random"]))]
            _errorbar(
                paired, with_control, "planner_share", "vs_random", "vs_random_low", "vs_random_high", style
            )
    for name, marker in (("never", "s"), ("always", "^")):
        for line in (x for x in summary if x["gate"] == name):
            for axis, key in ((by_share, "planner_share"), (by_time, "ms_per_step")):
                axis.plot(
                    float(line[key]),
                    float(line["return"]),
                    marker,
                    color="black",
                    markersize=8,
                    label=f"planner {name}",
                )
    by_time.sharey(by_share)
    by_share.set_xlabel("planner share (realised)")
    by_time.set_xlabel("ms per step")
    by_share.set_ylabel("mean return (95% CI over seeds)")
    paired.axhline(0.0, color="black", linewidth=0.8)
    paired.set_xlabel("planner share (realised)")
    paired.set_ylabel("return minus matched random (paired, 95% CI)")
    for axis in (by_share, by_time, paired):
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def _errorbar(axis, lines: list[dict[str, Any]], x: str, y: str, low: str, high: str, style: dict) -> None:
    """``lines[x]`` against ``lines[y]`` with asymmetric error bars from ``low`` and ``high``."""
    ys = [float(line[y]) for line in lines]
    errors = [
        [value - float(line[low]) for value, line in zip(ys, lines, strict=True)],
        [float(line[high]) - value for value, line in zip(ys, lines, strict=True)],
    ]
    axis.errorbar([float(line[x]) for line in lines], ys, yerr=errors, **style)


def format_table(summary: list[dict[str, Any]]) -> str:
    """The sweep as a terminal table, one line per gate and target; ``n`` is the number of seeds
    each interval rests on (a t-interval over the seeds; the paired one over the per-seed
    differences on the same episodes, with how many of them were positive)."""
    width = max([22, *(len(str(line["gate"])) for line in summary)])
    header = (
        f"{'gate':<{width}} {'target':>6} {'n':>3} {'return':>8} {'95% CI':>18} {'share':>6} {'ms/step':>8} "
        f"{'rows/step':>9}"
    )
    lines = [f"{header}  vs matched random (paired, 95% t-CI, seeds > 0)"]
    for line in summary:
        target = float(line["target"])
        target_text = "" if math.isnan(target) else f"{target:.3g}"
        ci = f"[{float(line['ci_low']):.1f}, {float(line['ci_high']):.1f}]"
        advantage = float(line["vs_random"])
        low, high = float(line["vs_random_low"]), float(line["vs_random_high"])
        positive = f"{int(line['vs_random_positive'])}/{int(line['seeds'])}"
        rows = float(line.get("model_rows_per_step", "nan"))
        paired = "" if math.isnan(advantage) else f"{advantage:+.2f} [{low:+.2f}, {high:+.2f}] {positive}"
        lines.append(
            f"{line['gate']!s:<{width}} {target_text:>6} {int(line['seeds']):>3} "
            f"{float(line['return']):>8.1f} {ci:>18} {float(line['planner_share']):>5.0%} "
            f"{float(line['ms_per_step']):>8.1f} {rows:>9,.0f}  {paired}"
        )
    return "\n".join(lines)


def change_point_plot(study: dict[str, Any], path: Path) -> Path:
    """Gate signals, planner use and reward per step, aligned on the change (:mod:`hybrid.eval.perturbation`):
    ``path`` (PNG). Each signal is shown relative to its mean in the nominal world before the
    change, so that disagreement and surprise share one log axis."""
    curves = {name: np.array(values, dtype=np.float64) for name, values in study["curves"].items()}
    offset, change = curves["offset"], int(study["change_step"])
    figure, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for signal, color in zip(study["notice"], ("C0", "C3"), strict=False):
        nominal = curves[f"score {signal} nominal"]
        baseline = np.nanmean(nominal[:change]) if np.isfinite(nominal[:change]).any() else np.nan
        axes[0].plot(offset, nominal / baseline, color=color, alpha=0.35, label=f"{signal}, nominal world")
        axes[0].plot(
            offset, curves[f"score {signal} changed"] / baseline, color=color, label=f"{signal}, changed"
        )
        if f"score {signal} adapted" in curves:
            adapted = curves[f"score {signal} adapted"] / baseline
            axes[0].plot(offset, adapted, color=color, ls=":", label=f"{signal}, changed, adapted")
    axes[0].set_ylabel("signal / its nominal mean")
    axes[0].set_yscale("log")
    axes[1].plot(offset, curves["planned nominal"], color="0.6", label="nominal world")
    axes[1].plot(offset, curves["planned changed"], color="C3", label="changed world")
    if "planned adapted" in curves:
        axes[1].plot(offset, curves["planned adapted"], color="C3", ls=":", label="changed world, adapted")
    axes[1].set_ylabel("hybrid: planner use")
    axes[1].set_ylim(-0.05, 1.05)
    agents = [name for name in study["agents"] if not name.endswith("nominal world")]
    for name, color in zip(agents, ("C0", "C3", "C2", "C3", "C2"), strict=False):
        style = ":" if name.endswith("adapted") else "-"
        axes[2].plot(offset, curves[f"reward {name}"], color=color, ls=style, label=name)
    for name in study["agents"]:
        if name.endswith("nominal world") and f"reward {name}" in curves:
            style = "--" if name.startswith("hybrid") else "-."
            axes[2].plot(offset, curves[f"reward {name}"], color="0.6", ls=style, label=name)
    axes[2].set_ylabel("reward (mean)")
    axes[2].set_xlabel(f"steps after the change (step {change})")
    for axis in axes:
        axis.axvline(0, color="k", lw=0.8)
        axis.legend(fontsize=8)
    figure.suptitle(f"{study['variant']}: {study['episodes']} episodes per agent", fontsize=10)
    return _saved(figure, path)


def safety_plot(study: dict[str, Any], path: Path) -> Path:
    """The run-time study's rows (:mod:`hybrid.eval.safety`), one marker each with its 95% t
    interval over the episodes: with constraints, violating steps per episode against the
    planning share beside the return against it; else the return alone: ``path`` (PNG)."""
    constrained = study["constraint"] is not None
    panels = ("violating_steps", "returns") if constrained else ("returns",)
    figure, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.5), squeeze=False)
    for index, (name, row) in enumerate(study["rows"].items()):
        share = 100 * row["planner_share"]
        for axis, panel in zip(axes[0], panels, strict=True):
            interval = mean_interval(row[panel])
            spread = [[interval.mean - interval.low], [interval.high - interval.mean]]
            error = None if math.isnan(interval.low) else spread
            axis.errorbar(share, interval.mean, yerr=error, fmt="o", color=f"C{index}", capsize=3, label=name)
    for axis, panel in zip(axes[0], panels, strict=True):
        axis.set_ylabel("violating steps per episode" if panel == "violating_steps" else "return")
        axis.set_xlabel("planning share (% of steps)")
        axis.legend(fontsize=8)
    held = study["constraint"] if constrained else study["task"]
    figure.suptitle(f"{study['env']}, {held!r}: {study['episodes']} start states per agent", fontsize=10)
    return _saved(figure, path)


def reachability_plot(results: dict[str, Any], path: Path) -> Path:
    """The states that can reach the upright at the start states' bound, the start states on it
    (filled: can swing up): ``path`` (PNG)."""
    starts = results["starts"]
    reachable = np.array([[cell == "1" for cell in row] for row in starts["map"]], dtype=float)
    bound = starts["bound"]
    figure, axis = plt.subplots(figsize=(6.5, 4.5))
    axis.imshow(reachable.T, origin="lower", extent=(-math.pi, math.pi, -bound, bound), aspect="auto",
                cmap="Greens", vmin=0.0, vmax=1.5)  # fmt: skip
    for (angle, speed), steps in zip(starts["states"], starts["steps"], strict=True):
        axis.plot(angle, speed, "o", color="C3", mfc="C3" if steps is not None else "none")
    axis.set_xlabel("theta (rad, 0 upright)")
    axis.set_ylabel("theta_dot (rad/s)")
    axis.set_title(f"Pendulum-v1: where |theta_dot| <= {bound} still reaches the upright (green)", fontsize=9)
    return _saved(figure, path)


def share_curve_plot(results: dict[str, Any], path: Path) -> Path:
    """The gated agent's planning share against the rate each threshold was calibrated for on
    the policy's scores (``python -m hybrid.eval.benchmarks.share_curve``): all steps' share, each
    episode's as a dot, and the rate itself: ``path`` (PNG)."""
    points = results["points"]
    rates = [point["rate"] for point in points]
    figure, axis = plt.subplots(figsize=(5.5, 4.0))
    for point in points:
        shares = point["episode_shares"]
        axis.scatter([point["rate"]] * len(shares), shares, color="C0", alpha=0.3, s=12)
    axis.plot(rates, [point["share"] for point in points], "o-", color="C0", label="gated agent, all steps")
    axis.plot([0.0, max(rates)], [0.0, max(rates)], "--", color="grey", label="the rate itself")
    axis.set_xlabel("rate calibrated for (a quantile of the policy-only scores)")
    axis.set_ylabel("planning share (dots: each episode)")
    axis.set_ylim(-0.03, 1.03)
    axis.set_title(f"{results['env']}: {results['gate']}, n = {results['episodes']} episodes", fontsize=9)
    axis.legend(loc="upper left", fontsize=8)
    return _saved(figure, path)


def _saved(figure: Figure, path: Path) -> Path:
    """Lay ``figure`` out, write it to ``path`` (PNG, its folder made) and close it."""
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
