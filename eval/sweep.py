"""Sweeping the gate of a trained run: return against the share of thinking, with the control.

For every gate signal and every target planner share (or explicit threshold), and every seed,
the run's agent is evaluated with that gate; then a :class:`~hybrid.gates.RandomGate` planning
at the *same realised share* is evaluated on the same episodes. If the signal picks the right
states to think on, the gate beats its random control; if only the amount of thinking matters,
they tie. Planner-never and planner-always bound the curve.

Thresholds for target shares are calibrated on held-out rollouts: ``calibration_episodes``
policy-only episodes whose seeds differ from every evaluation seed. Evaluation seed ``s`` runs
episodes with reset seeds ``EVAL_SEED_BASE + 1000 s + j``; the agent's planner is seeded by ``s``.
Cells are independent and run on a process pool (``workers``, one per core by default) or on
Ray (``backend="ray"``, ``address`` to join a cluster), each on
one torch thread: a matmul's rounding depends on its thread count, and over hundreds of planning
steps that changes returns, so one thread per cell is what makes the same seeds give the same
rows whatever the number of workers.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from hybrid.adaptation import KINDS, AdaptationConfig
from hybrid.agent import HybridAgent
from hybrid.checkpoint import read_checkpoint
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import ConfigError
from hybrid.eval.stats import PairedDifference, mean_interval, paired_difference
from hybrid.gates import (
    CALIBRATION_TOLERANCE,
    Budget,
    calibrate,
    calibrate_fixed_point,
    calibration_episodes,
    episode_steps,
    make_gate,
    signal_names,
)
from hybrid.models.limits import shown_number
from hybrid.outputs import write_atomic
from hybrid.record import read_record, stored_env

EVAL_SEED_BASE = 20_000
"""Evaluation episodes reset with seeds from here (training and calibration use others)."""
MAX_EVAL_SEED = 2**40
"""Evaluation seeds lie in ``[0, 2^40)``: the reset seeds they make stay far inside int64."""
CALIBRATION_SEED_BASE = 900_000
"""Calibration episodes reset with seeds from here."""
COLUMNS = (
    "gate",
    "target",
    "threshold",
    "seed",
    "return_mean",
    "return_std",
    "planner_share",
    "fallback_share",
    "ms_per_step",
    "ms_p95",
    "model_rows_per_step",
    "episodes",
    "faults",
    "steps",
)
"""The columns of ``sweep.csv`` (and the keys of each row of ``sweep.json``)."""


@dataclass(frozen=True)
class SweepConfig:
    """One sweep of a trained run's gate."""

    rates: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5)
    """Target planner shares, each calibrated to a threshold on held-out rollouts (the shares 0
    and 1 are the never and always rows every sweep has)."""
    thresholds: tuple[float, ...] = ()
    """Explicit thresholds instead of ``rates`` (when given)."""
    gates: tuple[str, ...] = ()
    """Gate signals to sweep, by their names in the signal registry
    (``hybrid.gates.signal_names()``: ``disagreement``, ``policy_disagreement``, ``surprise``,
    ``value_disagreement``, ``combined``, ``learned``, or one you registered); none given: the
    run's own gate (:func:`run_gates`)."""
    planner: str | None = None
    """A registered planner's name (``cem``, ``qp``, ...); ``None``: the planner the run was
    trained with."""
    episodes: int = 5
    """Episodes per cell."""
    seeds: tuple[int, ...] = tuple(range(10))
    """Evaluation seeds (each a different set of start states and planner samples); ten by
    default, the fewest whose 95% interval is more than the seeds' [min, max]."""
    calibration_episodes: int | None = None
    """Policy-only episodes whose gate scores calibrate the thresholds; ``None``: the binomial
    rule's count for the hardest of ``rates`` at a tolerance of 2 points on the run's env
    (:func:`hybrid.gates.calibration_episodes`; 13 of 200-step episodes for a share of 50%)."""
    calibration: Literal["policy", "fixed_point"] = "policy"
    """``policy``: each threshold is a quantile of the policy-only episodes' scores.
    ``fixed_point``: from there, :func:`~hybrid.gates.calibrate_fixed_point` on the gated
    agent's own ``calibration_episodes`` (at most 8 plays per gate and rate), whose states are
    the ones the hybrid will visit."""
    budgeted: bool = False
    """Also sweep each signal inside a :class:`~hybrid.gates.BudgetedGate` held to each target
    rate online (rows ``budgeted:<signal>``, no calibration), each with its matched random
    control."""
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    """Processes evaluating cells in parallel (default: one per core)."""
    backend: Literal["local", "ray"] = "local"
    """``local``: a process pool on this machine; ``ray``: Ray tasks (``pip install -e ".[ray]"``)."""
    address: str | None = None
    """With ``ray``: the address of a running cluster to join; ``None`` starts a local instance
    with ``workers`` CPUs."""
    trust_env_module: bool = False
    """Allow a run whose env id names a module (``module:EnvId``), which gymnasium imports:
    only for a run folder whose code you trust (a checkpoint is untrusted input)."""
    adapt: Literal["bias", "linear", "gradient"] | None = None
    """Every cell (gates, bounds, controls) plays on a model that adapts within each episode
    (``hybrid.adaptation``, this kind with its defaults); the thresholds are still calibrated
    on the trained model. With ``--perturb`` the change-point study adds adapted agents too."""
    compensate: bool = True
    """With ``adapt``: the policy's action is corrected by the adapted model too
    (``AdaptationConfig.compensate``: System 1 adapts, not only the planner); without ``adapt``
    there is nothing to correct it with, and the policy acts as trained."""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.gates) - set(signal_names()))
        if unknown:
            raise ConfigError(f"gates must be signals of {signal_names()}, got {self.gates}")
        if not self.thresholds and not self.rates:
            raise ConfigError("give target rates or thresholds")
        if self.budgeted and not self.rates:
            raise ConfigError("budgeted gates need target rates (--rates)")
        if any(not 0.0 <= r <= 1.0 for r in self.rates):
            raise ConfigError(f"rates must lie in [0, 1], got {self.rates}")
        for name in ("episodes", "calibration_episodes", "workers"):
            value = getattr(self, name)
            if not (value is None and name == "calibration_episodes") and not 1 <= value <= 10_000:
                raise ConfigError(f"{name} must be in [1, 10000], got {value}")
        if not self.seeds:
            raise ConfigError("give at least one seed")
        if any(isinstance(s, bool) or not 0 <= s < MAX_EVAL_SEED for s in self.seeds):
            raise ConfigError(
                f"seeds must be integers in [0, 2^40) (each seeds a planner and a block of 1000 start "
                f"states), got {[shown_number(s) for s in self.seeds if not 0 <= s < MAX_EVAL_SEED][:3]}"
            )
        repeated = sorted({seed for seed in self.seeds if self.seeds.count(seed) > 1})
        if repeated:
            raise ConfigError(
                f"seeds {repeated} are repeated: a repeated seed replays the same episodes and "
                "fakes statistical power; give distinct seeds"
            )
        if self.calibration not in ("policy", "fixed_point"):
            raise ConfigError(f"calibration must be 'policy' or 'fixed_point', got {self.calibration!r}")
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"backend must be 'local' or 'ray', got {self.backend!r}")
        if self.adapt is not None and self.adapt not in KINDS:
            raise ConfigError(f"adapt must be one of {KINDS} or None, got {self.adapt!r}")

    @property
    def adaptation(self) -> AdaptationConfig | None:
        """The adaptation every cell uses (``None``: the trained model)."""
        if self.adapt is None:
            return None
        return AdaptationConfig(self.adapt, compensate=self.compensate)


@dataclass(frozen=True)
class Cell:
    """One evaluation: a gate at a threshold (or a rate) on one seed's episodes."""

    run: str
    env_id: str
    gate: str
    target: float
    """The target share (or the explicit threshold) the cell was asked for; NaN for the bounds."""
    threshold: float | None
    rate: float | None
    seed: int
    episodes: int
    planner: str | None
    trust_env_module: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """``gym.make`` keyword arguments of the run (its record's ``env_kwargs``)."""
    adaptation: AdaptationConfig | None = None
    """The agent's model adapts within each episode with this (``None``: the trained model)."""


BUDGETED = "budgeted:"
"""The prefix of a budgeted gate's rows (``budgeted:disagreement``)."""


def run_cell(cell: Cell) -> dict[str, Any]:
    """Evaluate one cell in this process; returns its row (see :data:`COLUMNS`)."""
    name = cell.gate.split("@")[0]
    agent = HybridAgent.from_checkpoint(
        cell.run,
        planner=cell.planner,
        gate="never",
        trust_env_module=cell.trust_env_module,
        adaptation=cell.adaptation,
    )
    if name.startswith(BUDGETED):
        assert cell.rate is not None
        budget = Budget(cell.rate, seed=cell.seed)
        agent.set_gate(make_gate(name.removeprefix(BUDGETED), budget=budget, fit=agent.gate_fit))
    else:
        agent.set_gate(make_gate(name, cell.threshold, cell.rate, cell.seed, fit=agent.gate_fit))
    _reseed_planner(agent, cell.seed)
    report = evaluate(agent, cell.env_id, cell.episodes, EVAL_SEED_BASE + 1000 * cell.seed, cell.env_kwargs)
    return _row(cell, report)


def _reseed_planner(agent: HybridAgent, seed: int) -> None:
    reseed = getattr(agent.planner, "reseed", None)  # CEM's random streams; the QP has none
    if reseed is not None:
        reseed(seed)


def _row(cell: Cell, report: EvalReport) -> dict[str, Any]:
    return {
        "gate": cell.gate,
        "target": cell.target,
        "threshold": cell.threshold if cell.threshold is not None else float("nan"),
        "seed": cell.seed,
        "return_mean": float(report.returns.mean()),
        "return_std": float(report.returns.std()),
        "planner_share": report.planner_share,
        "fallback_share": report.fallback_share,
        "ms_per_step": report.ms_per_step,
        "ms_p95": report.ms_p95,
        "model_rows_per_step": report.model_rows_per_step,
        "episodes": len(report.returns),
        "faults": report.faults,
        "steps": report.steps,
    }


def calibration_scores(
    run: str | Path,
    env_id: str,
    gates: Sequence[str],
    episodes: int,
    trust_env_module: bool = False,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Each gate signal's scores along ``episodes`` policy-only episodes (held-out seeds,
    played in lockstep by :func:`~hybrid.episodes.evaluate` under its env-fault rule)."""
    agent = HybridAgent.from_checkpoint(run, gate="never", trust_env_module=trust_env_module)
    report = evaluate(agent, env_id, episodes, CALIBRATION_SEED_BASE, env_kwargs, trace=True, signals=gates)
    assert report.trace is not None
    return {name: report.trace[f"score_{name}"] for name in gates}


FIXED_POINT_PLAYS = 8
"""Plays of the gated agent's calibration episodes per gate and rate at most, with
``calibration="fixed_point"``."""


def self_calibrated(
    run: str,
    env_id: str,
    gate: str,
    rate: float,
    start: float,
    config: SweepConfig,
    env_kwargs: dict[str, Any] | None = None,
    on_play: Callable[[], object] = lambda: None,
) -> float:
    """The threshold of ``gate`` for share ``rate`` calibrated on the gated agent's own
    ``calibration_episodes`` (held-out seeds; resolved by :func:`sweep`), from the
    policy-calibrated ``start``; ``on_play`` is called after each play (at most
    :data:`FIXED_POINT_PLAYS`)."""
    episodes = config.calibration_episodes
    assert episodes is not None  # sweep() resolved the rule's count

    def play(threshold: float) -> tuple[np.ndarray, np.ndarray]:
        agent = HybridAgent.from_checkpoint(
            run,
            planner=config.planner,
            gate=gate,
            threshold=threshold,
            trust_env_module=config.trust_env_module,
        )
        report = evaluate(
            agent,
            env_id,
            episodes,
            CALIBRATION_SEED_BASE,
            env_kwargs,
            trace=True,
            signals=(gate,),
        )
        assert report.trace is not None
        on_play()
        return report.trace[f"score_{gate}"], report.trace["system2"]

    return calibrate_fixed_point(play, rate, start, iterations=FIXED_POINT_PLAYS).threshold


def run_cell_on_one_thread(cell: Cell) -> dict[str, Any]:
    """:func:`run_cell` on one torch thread (what pool and Ray workers run)."""
    torch.set_num_threads(1)
    return run_cell(cell)


Row = dict[str, Any]


def _map(cells: list[Cell], config: SweepConfig, progress: Callable[[Row], None]) -> list[Row]:
    """Rows of ``cells`` in order, each evaluated on one torch thread: in this process when
    ``workers == 1``, else on a pool of ``workers`` processes or on Ray. ``progress`` gets
    each row as it finishes."""
    if config.backend == "ray":
        return _map_on_ray(cells, config, progress)
    if config.workers == 1:
        threads = torch.get_num_threads()
        try:
            rows = []
            for cell in cells:
                rows.append(run_cell_on_one_thread(cell))
                progress(rows[-1])
            return rows
        finally:
            torch.set_num_threads(threads)
    with ProcessPoolExecutor(config.workers) as pool:
        rows = []
        for row in pool.map(run_cell_on_one_thread, cells):
            rows.append(row)
            progress(row)
        return rows


def _map_on_ray(cells: list[Cell], config: SweepConfig, progress: Callable[[Row], None]) -> list[Row]:
    try:
        import ray
    except ImportError as error:
        raise ConfigError('the ray backend needs Ray: pip install -e ".[ray]"') from error
    started = not ray.is_initialized()
    if started:
        resources: dict[str, Any] = {} if config.address else {"num_cpus": config.workers}
        ray.init(address=config.address, include_dashboard=False, log_to_driver=False, **resources)
    try:
        task = ray.remote(num_cpus=1)(run_cell_on_one_thread)
        refs = [task.remote(cell) for cell in cells]
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            progress(ray.get(done[0]))
        return ray.get(refs)
    finally:
        if started:
            ray.shutdown()


DEFAULT_SIGNAL = "disagreement"
"""What a sweep studies when neither ``--gates`` nor the run names a signal (a run whose gate
is random, or that never calibrated one)."""


def run_gates(run: str | Path, gates: tuple[str, ...] = ()) -> tuple[str, ...]:
    """``gates`` when given, else the gate the run was trained with (its newest checkpoint's
    record), else :data:`DEFAULT_SIGNAL`: so the default sweep studies the gate the run uses."""
    if gates:
        return gates
    trained = read_record(read_checkpoint(run, parts=())).gate.name
    return (trained,) if trained in signal_names() else (DEFAULT_SIGNAL,)


def sweep(
    run: str | Path,
    config: SweepConfig,
    show_progress: bool = True,
    env_id: str | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> list[dict[str, Any]]:
    """All rows of the sweep: gate cells, never and always, then the gate cells' matched random
    controls (a control at share 0 or 1 is the never or always row of its seed, reused).
    ``on_row`` gets each row as it finishes (``hybrid-eval`` appends it to a file at once, so
    a crash keeps the finished cells).

    ``env_id`` evaluates in another world with the same spaces (a changed world of
    :mod:`hybrid.envs.perturb`); the thresholds are still calibrated in the run's own env, the
    only world the agent knows."""
    run = str(run)
    trained_on, trained_kwargs = stored_env(run, config.trust_env_module)
    config = dataclasses.replace(config, gates=run_gates(run, config.gates))
    calibrating = config.calibration_episodes
    if calibrating is None:
        with contextlib.closing(gym.make(trained_on, **trained_kwargs)) as made:
            steps = episode_steps(made)
        calibrating = max(
            calibration_episodes(r, CALIBRATION_TOLERANCE, steps) for r in config.rates or (0.5,)
        )
        config = dataclasses.replace(config, calibration_episodes=calibrating)
    kwargs = trained_kwargs if env_id is None else {}  # a changed world keeps its own settings
    env_id = env_id or trained_on
    trust, adapted = config.trust_env_module, config.adaptation
    targets: list[tuple[str, float, float]] = []  # (gate, target, threshold)
    if config.thresholds:
        targets = [(g, t, t) for g in config.gates for t in config.thresholds]
    else:
        scores = calibration_scores(run, trained_on, config.gates, calibrating, trust, trained_kwargs)
        targets = [(g, r, calibrate(scores[g], r)) for g in config.gates for r in config.rates]
        if config.calibration == "fixed_point":
            plays = tqdm(
                total=len(targets) * FIXED_POINT_PLAYS,
                desc="hybrid-eval: calibrating (plays, at most)",
                disable=not show_progress,
            )
            with contextlib.closing(plays):
                targets = [
                    (g, r, self_calibrated(run, trained_on, g, r, t, config, trained_kwargs, plays.update))
                    for g, r, t in targets
                ]

    def cell(gate: str, target: float, threshold: float | None, rate: float | None, seed: int) -> Cell:
        return Cell(
            run,
            env_id,
            gate,
            target,
            threshold,
            rate,
            seed,
            config.episodes,
            config.planner,
            trust,
            kwargs,
            adapted,
        )

    gate_cells = [
        cell(g, target, threshold, None, seed) for g, target, threshold in targets for seed in config.seeds
    ]
    if config.budgeted:
        gate_cells += [
            cell(BUDGETED + g, r, None, r, seed)
            for g in config.gates
            for r in config.rates
            for seed in config.seeds
        ]
    bounds = [
        cell(name, float("nan"), None, None, seed) for name in ("never", "always") for seed in config.seeds
    ]
    total = 2 * len(gate_cells) + len(bounds)
    bar = tqdm(total=total, desc="hybrid-eval", disable=not show_progress)

    def finished(row: Row) -> None:
        bar.update(1)
        if on_row is not None:
            on_row(row)

    rows = _map(gate_cells + bounds, config, finished)
    bound_rows = {(str(row["gate"]), int(row["seed"])): row for row in rows[len(gate_cells) :]}
    controls, reused = [], {}
    for index, (gate_cell, row) in enumerate(zip(gate_cells, rows, strict=False)):
        share = float(row["planner_share"])
        control = dataclasses.replace(gate_cell, gate=f"random@{gate_cell.gate}", threshold=None, rate=share)
        if share in (0.0, 1.0):  # RandomGate(0) is exactly never, RandomGate(1) exactly always
            bound = bound_rows[("never" if share == 0.0 else "always", gate_cell.seed)]
            reused[index] = {**bound, "gate": control.gate, "target": gate_cell.target}
            finished(reused[index])
        else:
            controls.append((index, control))
    computed = dict(
        zip(
            (i for i, _ in controls),
            _map([c for _, c in controls], config, finished),
            strict=True,
        )
    )
    rows += [reused[i] if i in reused else computed[i] for i in range(len(gate_cells))]
    bar.close()
    return rows


def same_rows(first: dict[str, Any], second: dict[str, Any], ignore: set[str]) -> bool:
    """Whether two rows agree on every column but ``ignore`` (NaN equals NaN)."""

    def same(a: object, b: object) -> bool:
        return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))

    return all(same(first[k], second[k]) for k in first if k not in ignore) and first.keys() == second.keys()


TIMING_COLUMNS = {"ms_per_step", "ms_p95"}
"""Columns that depend on the machine, not on the seeds."""


def write_rows(rows: list[dict[str, Any]], directory: Path) -> None:
    """``sweep.csv`` and ``sweep.json`` with the :data:`COLUMNS`, each written atomically."""
    directory.mkdir(parents=True, exist_ok=True)
    table = io.StringIO(newline="")
    writer = csv.DictWriter(table, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(directory / "sweep.csv", table.getvalue())
    write_atomic(directory / "sweep.json", json.dumps({"columns": list(COLUMNS), "rows": rows}, indent=1))


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One line per (gate, target) over seeds: mean return and its 95% t-interval over the
    seeds (:func:`~hybrid.eval.stats.mean_interval`), mean share and ms, and for a gate its
    paired advantage over its matched random control: the per-seed return difference on the
    same episodes, its mean, 95% t-interval and how many seeds were positive
    (:func:`~hybrid.eval.stats.paired_difference`; NaN and 0 otherwise)."""
    groups: dict[tuple[str, float | None], list[dict[str, Any]]] = {}
    for row in rows:
        target = float(row["target"])  # NaN for never / always: grouped under None
        groups.setdefault((str(row["gate"]), None if math.isnan(target) else target), []).append(row)
    by_seed = {(str(r["gate"]), float(r["target"]), int(r["seed"])): float(r["return_mean"]) for r in rows}
    lines = []
    for (gate, grouped_target), group in groups.items():
        returns = np.array([float(r["return_mean"]) for r in group])
        interval = mean_interval(returns)
        advantage = PairedDifference(math.nan, math.nan, math.nan, 0, 0)
        controls = [by_seed.get((f"random@{gate}", float(r["target"]), int(r["seed"]))) for r in group]
        if grouped_target is not None and all(c is not None for c in controls):
            advantage = paired_difference(returns, np.array(controls, dtype=np.float64))
        lines.append(
            {
                "gate": gate,
                "target": float("nan") if grouped_target is None else grouped_target,
                "return": interval.mean,
                "ci_low": interval.low,
                "ci_high": interval.high,
                "planner_share": float(np.mean([float(r["planner_share"]) for r in group])),
                "ms_per_step": float(np.mean([float(r["ms_per_step"]) for r in group])),
                "model_rows_per_step": float(
                    np.mean([float(r.get("model_rows_per_step", "nan")) for r in group])
                ),
                "seeds": len(group),
                "vs_random": advantage.mean,
                "vs_random_low": advantage.low,
                "vs_random_high": advantage.high,
                "vs_random_positive": advantage.positive,
            }
        )
    return lines
