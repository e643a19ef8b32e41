"""hybrid-eval's sweep: matched random controls, the files it writes, and worker-count invariance."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

from hybrid.adaptation import AdaptationConfig
from hybrid.agent import HybridAgent
from hybrid.episodes import evaluate
from hybrid.errors import ConfigError
from hybrid.eval.cli import main
from hybrid.eval.plots import format_table, pareto_figure
from hybrid.eval.sweep import (
    CALIBRATION_SEED_BASE,
    COLUMNS,
    EVAL_SEED_BASE,
    TIMING_COLUMNS,
    SweepConfig,
    run_gates,
    same_rows,
    summarise,
    sweep,
)
from hybrid.gates import make_gate
from hybrid.training import TrainConfig

pytestmark = pytest.mark.timeout(300)

SMALL_FLAGS = (
    "--gates",
    "disagreement",
    "--rates",
    "0.3",
    "--seeds",
    "0",
    "--episodes",
    "1",
    "--calibration-episodes",
    "1",
    "--no-progress",
)
"""A one-cell sweep on the command line."""
SMALL = SweepConfig(
    gates=("disagreement",), rates=(0.3,), seeds=(0, 1), episodes=1, calibration_episodes=1, workers=1
)


ROWS = pytest.mark.xdist_group("sweep_rows")
"""The tests that read :func:`rows`, kept on one worker (``--dist loadgroup``): a module fixture
is built once per worker that runs a test of it, and this one plays a whole sweep (about 18 s)."""


@pytest.fixture(scope="module")
def rows(trained) -> list[dict[str, object]]:
    return sweep(trained.run, SMALL, show_progress=False)


@ROWS
def test_every_cell_and_its_random_control_is_there(rows) -> None:
    gates = [(row["gate"], row["seed"]) for row in rows]
    for seed in (0, 1):
        for gate in ("disagreement", "random@disagreement", "never", "always"):
            assert gates.count((gate, seed)) == 1
    by_cell = {(row["gate"], row["seed"]): row for row in rows}
    for seed in (0, 1):
        assert by_cell[("never", seed)]["planner_share"] == 0.0
        assert by_cell[("always", seed)]["planner_share"] == 1.0
        # the control plans at the gate's realised share, up to binomial noise over its steps
        share = by_cell[("disagreement", seed)]["planner_share"]
        control = by_cell[("random@disagreement", seed)]
        noise = 4 * math.sqrt(share * (1 - share) / control["steps"]) + 1 / control["steps"]
        assert abs(control["planner_share"] - share) <= noise


@ROWS
def test_same_seeds_give_the_same_rows_on_two_workers(trained, rows) -> None:
    parallel = sweep(trained.run, SweepConfig(**{**SMALL.__dict__, "workers": 2}), show_progress=False)
    assert len(parallel) == len(rows)
    for one, two in zip(rows, parallel, strict=True):
        assert same_rows(one, two, TIMING_COLUMNS), (one, two)


def test_cli_writes_the_documented_files(trained, tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    main(["--run", str(trained.run), "--out", str(out), *SMALL_FLAGS])
    with open(out / "sweep.csv") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == COLUMNS
        assert len(list(reader)) == 4  # gate, never, always, random control
    document = json.loads((out / "sweep.json").read_text())
    assert document["columns"] == list(COLUMNS) and all(set(row) == set(COLUMNS) for row in document["rows"])
    assert (out / "pareto.png").stat().st_size > 10_000
    assert "random@disagreement" in capsys.readouterr().out
    # TensorBoard: one hyperparameter run per line, its metrics named as the CSV's columns and
    # equal to the summary's, none NaN (a sweep has no env-step axis)
    events = EventMultiplexer().AddRunsFromDirectory(str(out / "tensorboard"))
    events.Reload()
    written = {run: tags["scalars"] for run, tags in events.Runs().items() if tags["scalars"]}
    assert set(written) == {"disagreement_0.3", "never_0", "always_1", "random_vs_disagreement_0.3"}
    summary = {line["gate"]: line for line in summarise(document["rows"])}
    for run, gate in (("disagreement_0.3", "disagreement"), ("never_0", "never")):
        values = {tag: events.Scalars(run, tag)[0].value for tag in written[run]}
        assert {"sweep/return_mean", "sweep/planner_share"} <= set(values)
        assert all(math.isfinite(value) for value in values.values())
        assert values["sweep/return_mean"] == pytest.approx(summary[gate]["return"], rel=1e-6)


def test_summary_pairs_each_gate_with_its_control_seed_by_seed() -> None:
    def row(gate: str, target: float, seed: int, value: float) -> dict[str, object]:
        return {
            "gate": gate,
            "target": target,
            "seed": seed,
            "return_mean": value,
            "planner_share": 0.2,
            "ms_per_step": 1.0,
        }

    never, gate, control = summarise(
        [
            row("never", math.nan, 0, -1.0),
            row("never", math.nan, 1, -3.0),
            row("g", 0.2, 0, -1.0),
            row("g", 0.2, 1, -2.0),
            row("random@g", 0.2, 0, -2.0),
            row("random@g", 0.2, 1, -2.0),
        ]
    )
    assert never["return"] == -2.0 and never["seeds"] == 2 and math.isnan(never["vs_random"])
    assert gate["vs_random"] == 0.5 and gate["vs_random_positive"] == 1  # per seed: +1.0, 0.0
    assert math.isnan(control["vs_random"])
    header, *lines = format_table([never, gate, control]).splitlines()
    n_column = slice(header.index(" n ") + 1, header.index(" n ") + 2)  # the seeds beside each interval
    assert [line[n_column] for line in lines] == ["2", "2", "2"]
    with pytest.raises(ConfigError):
        SweepConfig(gates=("sometimes",))
    assert SweepConfig().gates == ()  # the run's own gate (test_the_default_sweep_studies_the_runs_gate)
    with pytest.raises(ConfigError):
        SweepConfig(rates=(1.5,))


@ROWS
def test_ray_and_the_local_pool_give_identical_rows(trained, rows) -> None:
    """Seed 0's cells on two Ray workers are the local sweep's rows of seed 0."""
    pytest.importorskip("ray")
    config = dataclasses.replace(SMALL, seeds=(0,), workers=2, backend="ray")
    on_ray = sweep(trained.run, config, show_progress=False)
    local = [row for row in rows if row["seed"] == 0]
    assert len(on_ray) == len(local) == 4
    for one, two in zip(local, on_ray, strict=True):
        assert same_rows(one, two, TIMING_COLUMNS), (one, two)


def test_controls_at_share_one_reuse_the_always_row(trained) -> None:
    rows = sweep(
        trained.run,
        dataclasses.replace(SMALL, rates=(1.0,), seeds=(0,)),
        show_progress=False,
    )
    by_gate = {row["gate"]: row for row in rows}
    assert by_gate["disagreement"]["planner_share"] == 1.0
    control, always = by_gate["random@disagreement"], by_gate["always"]
    assert control["target"] == 1.0
    assert same_rows({**control, "gate": "always", "target": always["target"]}, always, set())


def test_a_budgeted_sweep_holds_each_share_and_has_its_matched_controls(trained) -> None:
    config = dataclasses.replace(SMALL, episodes=2, budgeted=True)
    by_cell = {(row["gate"], row["seed"]): row for row in sweep(trained.run, config, show_progress=False)}
    for seed in (0, 1):
        budgeted = by_cell[("budgeted:disagreement", seed)]
        assert math.isnan(float(budgeted["threshold"])) and budgeted["target"] == 0.3
        # the ceiling: at most 0.3 + 0.05 of any 200 decisions, and of each (short) episode
        assert 0.0 < float(budgeted["planner_share"]) <= 0.35
        assert ("random@budgeted:disagreement", seed) in by_cell
    lines = {line["gate"]: line for line in summarise(list(by_cell.values()))}
    assert lines["budgeted:disagreement"]["seeds"] == 2 and not math.isnan(
        lines["budgeted:disagreement"]["vs_random"]
    )
    with pytest.raises(ConfigError, match="budgeted gates need target rates"):
        SweepConfig(rates=(), thresholds=(0.1,), budgeted=True)


def test_the_report_gathers_the_studies_of_a_run(trained, tmp_path, capsys) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained.run, run)
    with pytest.raises(SystemExit, match="holds no hybrid-eval study"):
        main(["--run", str(run), "--report"])
    main(["--run", str(run), *SMALL_FLAGS])
    oracle = [
        "--oracle-config.episodes",
        "1",
        "--oracle-config.states-per-episode",
        "4",
        "--oracle-config.horizon",
        "5",
    ]
    main(["--run", str(run), "--oracle", *oracle, "--no-progress"])
    main(["--run", str(run), "--report"])
    page = (run / "report.md").read_text()
    assert "![gate sweep](sweep/pareto.png)" in page and (run / "sweep" / "pareto.png").is_file()
    assert "random@disagreement" in page and "| disagreement |" in page and "n = " in page


@ROWS
def test_fixed_point_calibration_comes_at_least_as_close_to_the_target_on_its_own_episodes(
    trained, rows
) -> None:
    config = SweepConfig(**{**SMALL.__dict__, "calibration": "fixed_point", "seeds": (0,)})
    fixed = {r["gate"]: r for r in sweep(trained.run, config, show_progress=False)}["disagreement"]
    policy = next(r for r in rows if r["gate"] == "disagreement")

    def share_at(threshold: float) -> float:
        agent = HybridAgent.from_checkpoint(trained.run, gate=make_gate("disagreement", threshold=threshold))
        return evaluate(agent, "hybrid/DroneAltitude-v0", 1, CALIBRATION_SEED_BASE).planner_share

    assert abs(share_at(fixed["threshold"]) - 0.3) <= abs(share_at(policy["threshold"]) - 0.3)
    with pytest.raises(ConfigError, match="calibration"):
        SweepConfig(calibration="guess")  # type: ignore[arg-type]


def test_an_adapted_sweep_plays_every_cell_on_the_adaptive_model(trained, short_wind) -> None:
    """``adapt`` reaches every cell: its always row is the adaptive agent's own evaluation on the
    same episodes (played here directly), and differs from the stale sweep's always row."""
    config = dataclasses.replace(SMALL, seeds=(0,), adapt="bias")
    world = short_wind
    adapted, stale = (
        {row["gate"]: row for row in sweep(trained.run, c, show_progress=False, env_id=world)}
        for c in (config, dataclasses.replace(config, adapt=None))
    )
    agent = HybridAgent.from_checkpoint(trained.run, gate="always", adaptation=AdaptationConfig("bias"))
    agent.planner.reseed(0)
    direct = evaluate(agent, world, 1, EVAL_SEED_BASE)
    assert adapted["always"]["return_mean"] == pytest.approx(float(direct.returns.mean()))
    assert adapted["always"]["return_mean"] != stale["always"]["return_mean"]
    assert adapted["never"]["return_mean"] != stale["never"]["return_mean"]  # the policy is corrected
    assert {"disagreement", "random@disagreement", "never"} <= set(adapted)
    with pytest.raises(ConfigError, match="adapt must be one of"):
        SweepConfig(adapt="kalman")  # type: ignore[arg-type]
    assert SweepConfig(adapt="linear").adaptation == AdaptationConfig("linear", compensate=True)
    uncorrected = SweepConfig(adapt="bias", compensate=False).adaptation
    assert uncorrected == AdaptationConfig("bias", compensate=False)
    assert SweepConfig().adaptation is None


def test_the_default_sweep_studies_the_runs_own_gate(trained) -> None:
    """Without ``--gates`` hybrid-eval sweeps the gate the run was trained with (the drone's
    TINY run: ``combined``, hybrid-train's default; the stored run of 0.1: ``disagreement``),
    not a signal the run does not use."""
    assert TrainConfig().gate == "combined"
    assert run_gates(trained.run) == ("combined",)
    assert run_gates(trained.run, ("surprise",)) == ("surprise",)
    assert run_gates(Path(__file__).parent / "fixtures" / "run_v1") == ("disagreement",)


@ROWS
def test_the_pareto_figure_tells_each_gate_from_its_control_on_every_panel(rows) -> None:
    """Each gate and its matched random control share a colour, the gate filled and solid, the
    control hollow and dashed; every panel has a legend."""
    figure = pareto_figure(summarise(rows), "sweep")
    for axis in figure.axes:
        assert axis.get_legend() is not None
    share = figure.axes[0]
    by_label = {container.get_label(): container.lines[0] for container in share.containers}
    by_label.update(
        {line.get_label(): line for line in share.get_lines() if line.get_label().startswith("planner")}
    )
    gate, control = by_label["disagreement"], by_label["random@disagreement"]
    assert gate.get_color() == control.get_color()
    assert (gate.get_linestyle(), control.get_linestyle()) == ("-", "--")
    assert gate.get_markerfacecolor() != control.get_markerfacecolor() == "white"
    assert {"planner never", "planner always"} <= set(by_label)
