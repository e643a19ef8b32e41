"""The change-point study: an agent trained in the nominal world meets a changed one mid-episode.

Three agents rebuilt from one run (policy alone, the hybrid as trained, planner always) play the
same seeded episodes in the changed world of a :class:`~hybrid.envs.perturb.Variant`, and the
hybrid also in the nominal world. Before the change step both worlds are the same, so the
nominal episodes are the baseline the changed ones are read against:

- the return of each agent before and after the change (the after part over the steps the
  episode lasted), and the share of episodes that terminated after it;
- per step, aligned on the change (offset 0 is the first step in the changed world): the mean
  gate score and the hybrid's planner use in both worlds, and each agent's mean reward. How fast
  and how far the score rises after offset 0 is how fast the gate notices.

With an :class:`~hybrid.adaptation.AdaptationConfig`, all three also play the changed world on
an adaptive model (``policy alone, adapted``, ``hybrid, adapted`` and ``planner always,
adapted``, one episode at a time: an adaptive model learns one env's transitions; the policy
alone differs from its stale row only through ``AdaptationConfig.compensate``, on by default),
and the curves add their surprise: how it falls once the model has caught up.

Where the changed world has an exact model (:data:`hybrid.eval.ceiling.WORLDS`) and the run plans
with CEM, the study with an adaptation also plays the ceiling: the run's own agent planning on
every step with the changed world's exact physics in place of its model, from the same start
states (``ceiling``), and reports what each adapted agent wins back as a share of what that
exact planner wins back (:func:`recovery`'s ``of_ceiling``): a perfectly adapted model plans as
the exact one does.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hybrid.adaptation import AdaptationConfig
from hybrid.agent import HybridAgent
from hybrid.configs import to_dict
from hybrid.envs.perturb import Variant
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import ConfigError
from hybrid.eval import ceiling
from hybrid.eval.stats import paired_difference
from hybrid.record import stored_env

AGENTS = ("policy alone", "hybrid", "planner always")
ADAPTED = ("policy alone, adapted", "hybrid, adapted", "planner always, adapted")
"""The agents that also play on an adaptive model when the study is given an adaptation."""
RECOVERING = ("hybrid, adapted", "planner always, adapted")
"""The adapted agents whose ``recovered`` share :func:`recovery` reports."""
NOMINAL_PLANNER, NOMINAL_ADAPTED = "planner always, nominal world", "planner always, adapted, nominal world"
"""Planner always in the nominal world, on the trained and (with an adaptation) the adaptive model."""
GATES = {"policy alone": "never", "hybrid": None, "planner always": "always"}
"""Each agent's gate override of the checkpoint (``None``: the trained gate and threshold)."""


def check_variant(run: str | Path, variant: Variant) -> None:
    """Refuse a changed world of another env than the run's."""
    trained_on = stored_env(run, trust_env_module=True)[0]  # compared only, never made
    if trained_on != variant.nominal:
        raise ConfigError(
            f"{variant.env_id} changes {variant.nominal}, but the run in {run} was trained on {trained_on}"
        )


SIGNALS = ("disagreement", "surprise")
"""The gate signals the study records on every step (whatever gate acts)."""


def _mean(values: np.ndarray) -> float:
    """Mean of the finite entries; NaN (quietly) when there are none."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if len(finite) else float("nan")


def _per_step(report: EvalReport, column: str, steps: int) -> np.ndarray:
    """``(steps,)`` mean of a trace column at each step of the episodes (NaN where none lasted)."""
    assert report.trace is not None
    step, values = report.trace["step"], report.trace[column].astype(np.float64)
    counts = np.bincount(step, minlength=steps)[:steps]
    sums = np.bincount(step, weights=np.nan_to_num(values), minlength=steps)[:steps]
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _split(report: EvalReport, change_step: int) -> dict[str, Any]:
    """Returns before and after the change, and what happened after it."""
    assert report.trace is not None
    trace = report.trace
    episodes = len(report.returns)
    after = trace["step"] >= change_step
    before_returns = np.bincount(trace["episode"], weights=trace["reward"] * ~after, minlength=episodes)
    after_returns = np.bincount(trace["episode"], weights=trace["reward"] * after, minlength=episodes)
    reached = np.unique(trace["episode"][after])
    return {
        "returns_after": [float(after_returns[e]) if e in reached else None for e in range(episodes)],
        "return_before": float(before_returns.mean()),
        "return_after": float(after_returns[reached].mean()) if len(reached) else float("nan"),
        "return": float(report.returns.mean()),
        "episodes_reaching_change": len(reached),
        "longest_episode": int(trace["step"].max()) + 1 if len(trace["step"]) else 0,
        "terminated_after": (
            float(trace["terminated"][after].sum() / len(reached)) if len(reached) else float("nan")
        ),
        "planner_share_before": _mean(trace["system2"][~after].astype(np.float64)),
        "planner_share_after": _mean(trace["system2"][after].astype(np.float64)),
    }


def change_point_study(
    run: str | Path,
    variant: Variant,
    episodes: int = 10,
    seed: int = 20_000,
    planner: str | None = None,
    trust_env_module: bool = False,
    adaptation: AdaptationConfig | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Play the study's episodes (see the module docstring), with a tqdm bar over its agent rows
    when ``progress``; returns a JSON-safe dict:
    ``agents`` (per agent: returns before / after, each episode's after the change in
    ``returns_after``, the same start states for every agent, terminations, planner shares, the
    longest episode's steps; the nominal world is played for the changed world's
    ``max_episode_steps``), ``curves``
    (per-step lists, ``offset`` relative to the change step; ``score <signal> changed`` and
    ``... nominal`` along the hybrid's episodes) and ``notice`` (per signal, see :func:`notice`)."""
    check_variant(run, variant)
    steps = variant.max_episode_steps
    nominal_models = {NOMINAL_PLANNER: None} | ({NOMINAL_ADAPTED: adaptation} if adaptation else {})
    rows = len(AGENTS) + 1 + len(nominal_models) + (len(ADAPTED) + 1 if adaptation is not None else 0)
    bar = tqdm(total=rows, desc="change-point study", unit="row", disable=not progress)
    reports: dict[str, EvalReport] = {}
    for name in AGENTS:
        agent = HybridAgent.from_checkpoint(
            run, planner=planner, gate=GATES[name], trust_env_module=trust_env_module
        )
        reports[name] = evaluate(agent, variant.env_id, episodes, seed, trace=True, signals=SIGNALS)
        bar.update()
    for name in ADAPTED if adaptation is not None else ():
        agent = HybridAgent.from_checkpoint(
            run,
            planner=planner,
            gate=GATES[name.removesuffix(", adapted")],
            trust_env_module=trust_env_module,
            adaptation=adaptation,
        )
        reports[name] = evaluate(agent, variant.env_id, episodes, seed, trace=True, signals=SIGNALS)
        bar.update()
    nominal_agent = HybridAgent.from_checkpoint(run, planner=planner, trust_env_module=trust_env_module)
    # the nominal world as long as the changed one (a changed world may be registered shorter)
    nominal = evaluate(
        nominal_agent, variant.nominal, episodes, seed, trace=True, signals=SIGNALS, max_steps=steps
    )
    bar.update()
    nominal_reports = {}
    for name, adapts in nominal_models.items():
        agent = HybridAgent.from_checkpoint(
            run, planner=planner, gate="always", trust_env_module=trust_env_module, adaptation=adapts
        )
        nominal_reports[name] = evaluate(agent, variant.nominal, episodes, seed, trace=True, max_steps=steps)
        bar.update()
    curves: dict[str, np.ndarray] = {"offset": np.arange(steps) - variant.change_step}
    for signal in SIGNALS:
        curves[f"score {signal} changed"] = _per_step(reports["hybrid"], f"score_{signal}", steps)
        curves[f"score {signal} nominal"] = _per_step(nominal, f"score_{signal}", steps)
    if adaptation is not None:
        for signal in SIGNALS:
            curves[f"score {signal} adapted"] = _per_step(
                reports["hybrid, adapted"], f"score_{signal}", steps
            )
        curves["planned adapted"] = _per_step(reports["hybrid, adapted"], "system2", steps)
    curves["planned changed"] = _per_step(reports["hybrid"], "system2", steps)
    curves["planned nominal"] = _per_step(nominal, "system2", steps)
    for name in reports:
        curves[f"reward {name}"] = _per_step(reports[name], "reward", steps)
    curves["reward hybrid, nominal world"] = _per_step(nominal, "reward", steps)
    for name, report in nominal_reports.items():
        curves[f"reward {name}"] = _per_step(report, "reward", steps)
    agents = {name: _split(report, variant.change_step) for name, report in reports.items()}
    agents["hybrid, nominal world"] = _split(nominal, variant.change_step)
    agents.update({name: _split(report, variant.change_step) for name, report in nominal_reports.items()})
    exact = exact_planner(run, variant, episodes, seed, planner) if adaptation is not None else None
    bar.update(rows - bar.n)
    bar.close()
    return {
        "variant": variant.env_id,
        "nominal": variant.nominal,
        "change_step": variant.change_step,
        "description": variant.description,
        "episodes": episodes,
        "seed": seed,
        "adaptation": to_dict(adaptation) if adaptation is not None else None,
        "agents": agents,
        "curves": {
            name: [None if np.isnan(v) else float(v) for v in curve] for name, curve in curves.items()
        },
        "notice": {signal: notice(curves, signal, variant.change_step) for signal in SIGNALS},
        "ceiling": exact,
        "recovery": recovery(agents, exact) if adaptation is not None else {},
    }


def exact_planner(
    run: str | Path, variant: Variant, episodes: int, seed: int, planner: str | None
) -> dict[str, Any] | None:
    """The ceiling's row (:func:`hybrid.eval.ceiling.after_change_returns`): the run's agent
    planning on every step on the changed world's exact model (:func:`hybrid.eval.ceiling.run_agent`),
    each episode's return from the change step on (``returns_after``) and their mean; ``None``
    for a world without an exact model or a run (or ``planner``) that does not plan with CEM."""
    if variant.env_id not in ceiling.WORLDS or planner not in (None, "cem"):
        return None
    try:
        exact = ceiling.run_agent(run, variant.env_id)
    except ConfigError:  # a run that plans with the QP: the ceiling plans with CEM only
        return None
    returns = ceiling.after_change_returns(variant.env_id, True, episodes, seed, exact)
    reached = [r for r in returns if r is not None]
    mean = float(np.mean(reached)) if reached else float("nan")
    return {"planner": exact.description, "returns_after": returns, "return_after": mean}


def recovery(
    agents: dict[str, dict[str, Any]], exact: dict[str, Any] | None = None
) -> dict[str, dict[str, Any]]:
    """Per adapted agent (:data:`ADAPTED`): the paired difference of its after-change returns
    against the same agent on the stale model (the same episodes), and, for the hybrid and
    planner always, ``recovered``: the share of what the change cost planner always that
    adaptation won back, ``(adapted - stale) / (nominal - stale)`` with ``nominal`` planner
    always in the nominal world (1: all of it; NaN when the change cost nothing, and for the
    policy alone, which has no nominal-world row to be measured against). The nominal world's
    own cost of adapting is the paired difference of the two nominal planner-always rows.

    With the ceiling's row ``exact`` (:func:`exact_planner`), the hybrid and planner always
    also get ``of_ceiling``, ``(adapted - stale) / (exact - stale)`` with ``stale`` planner
    always on the trained model for both (how far from the stale planner towards the exact one
    the adapted agent gets; NaN where the exact model gains nothing over it), and
    ``versus_ceiling``, the paired difference ``adapted - exact`` over the episodes."""

    def after(name: str) -> np.ndarray:
        return np.array([np.nan if r is None else r for r in agents[name]["returns_after"]], dtype=np.float64)

    stale_planner = agents["planner always"]["return_after"]
    lost = agents[NOMINAL_PLANNER]["return_after"] - stale_planner
    pairs = [(name, name.removesuffix(", adapted")) for name in ADAPTED]
    pairs.append((NOMINAL_ADAPTED, NOMINAL_PLANNER))
    result = {}
    for adapted, stale in pairs:
        treated, control = after(adapted), after(stale)
        both = np.isfinite(treated) & np.isfinite(control)
        gain = agents[adapted]["return_after"] - agents[stale]["return_after"]
        result[adapted] = {
            "difference": dataclasses.asdict(paired_difference(treated[both], control[both])),
            "recovered": float(gain / lost) if adapted in RECOVERING and abs(lost) > 1e-12 else float("nan"),
        }
        if exact is not None and adapted in RECOVERING:
            ceiling_gain = exact["return_after"] - stale_planner
            best = np.array([np.nan if r is None else r for r in exact["returns_after"]], dtype=np.float64)
            played = np.isfinite(treated) & np.isfinite(best)
            won = agents[adapted]["return_after"] - stale_planner
            share = float(won / ceiling_gain) if ceiling_gain > 1e-12 else float("nan")
            result[adapted]["of_ceiling"] = share
            result[adapted]["versus_ceiling"] = dataclasses.asdict(
                paired_difference(treated[played], best[played])
            )
    return result


def notice(
    curves: dict[str, np.ndarray], signal: str, change_step: int, window: int = 20
) -> dict[str, float]:
    """How ``signal`` moves at the change along the hybrid's episodes: its mean over the
    ``window`` steps before and after the change in the changed world and after it in the
    nominal one, and the first offset at which the changed world's score exceeds every score
    of the nominal world (NaN: never)."""
    changed = np.asarray(curves[f"score {signal} changed"], dtype=np.float64)
    nominal = np.asarray(curves[f"score {signal} nominal"], dtype=np.float64)
    before = slice(max(change_step - window, 0), change_step)
    after = slice(change_step, change_step + window)
    finite = nominal[np.isfinite(nominal)]
    above = np.flatnonzero(changed[change_step:] > finite.max()) if len(finite) else np.array([])
    return {
        "before": _mean(changed[before]),
        "after": _mean(changed[after]),
        "nominal_after": _mean(nominal[after]),
        "first_offset_above_nominal_max": float(above[0]) if len(above) else float("nan"),
    }


def percent(value: float) -> str:
    """``value`` as a whole percentage, ``-`` for NaN (the study tables' shares)."""
    return "-" if np.isnan(value) else f"{value:.0%}"


def format_study(study: dict[str, Any]) -> str:
    """The study's table: each agent's return before and after the change, and each signal's move."""
    lines = [
        f"{study['variant']} (change at step {study['change_step']}, {study['episodes']} episodes)",
        f"{'agent':<40} {'before':>9} {'after':>9} {'return':>9} {'ended after':>12} "
        f"{'plan before':>12} {'plan after':>11}",
    ]
    for name, row in study["agents"].items():
        lines.append(
            f"{name:<40} {row['return_before']:>9.1f} {row['return_after']:>9.1f} {row['return']:>9.1f} "
            f"{percent(row['terminated_after']):>12} {percent(row['planner_share_before']):>12} "
            f"{percent(row['planner_share_after']):>11}"
        )
    lines.append(
        f"{'signal (hybrid episodes)':<40} {'before':>9} {'after':>9} {'nominal':>9} {'first above':>12}"
    )
    for signal, seen in study["notice"].items():
        lines.append(
            f"{signal:<40} {seen['before']:>9.3g} {seen['after']:>9.3g} {seen['nominal_after']:>9.3g} "
            f"{seen['first_offset_above_nominal_max']:>12g}"
        )
    if study.get("recovery"):
        lines.append(
            f"{'adapted - stale, after':<40} {'paired mean [95% CI]':>28} {'seeds > 0':>10} {'recovered':>10}"
        )
    for name, row in study.get("recovery", {}).items():
        d = row["difference"]
        lines.append(
            f"{name:<40} {d['mean']:>+10.3f} [{d['low']:+.3f}, {d['high']:+.3f}] "
            f"{d['positive']:>4}/{d['n']:<5} {percent(row['recovered']):>10}"
        )
    exact = study.get("ceiling")
    if exact:
        lines += [
            f"ceiling: planner always on the exact model ({exact['planner']}), after the change "
            f"{exact['return_after']:.3f} (n = {len(exact['returns_after'])} episodes)",
            f"{'adapted - exact, after':<40} {'paired mean [95% CI]':>28} {'seeds > 0':>10} "
            f"{'of ceiling':>11}",
        ]
        for name, row in study["recovery"].items():
            if "versus_ceiling" in row:
                d = row["versus_ceiling"]
                lines.append(
                    f"{name:<40} {d['mean']:>+10.3f} [{d['low']:+.3f}, {d['high']:+.3f}] "
                    f"{d['positive']:>4}/{d['n']:<5} {percent(row['of_ceiling']):>11}"
                )
    return "\n".join(lines)
