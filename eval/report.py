"""``hybrid-eval --report``: one self-contained page per run from the studies already in it.

It reads what ``hybrid-eval`` wrote under the run (``RUN/sweep/`` and ``RUN/perturb/<world>/``:
``sweep.json``, ``pareto.png``, ``oracle.json``, ``perturb.json``, ``perturb.png``) and writes
``RUN/report.md``: per world, the Pareto plot, the paired table (intervals with their ``n``
seeds), the oracle's AUROC and regret per signal, and the change-point plot. It runs nothing.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from hybrid.errors import ConfigError
from hybrid.eval.plots import format_table
from hybrid.eval.stats import rank_correlation
from hybrid.eval.sweep import summarise
from hybrid.outputs import write_atomic


def study_folders(run: Path) -> list[Path]:
    """The folders of ``run`` that hold a study: ``sweep/``, then each ``perturb/<world>/``."""
    candidates = [run / "sweep", *sorted((run / "perturb").glob("*"))]
    names = ("sweep.json", "oracle.json", "perturb.json")
    return [folder for folder in candidates if any((folder / name).is_file() for name in names)]


def write_report(run: str | Path) -> Path:
    """Write ``RUN/report.md`` (module docstring); :class:`ConfigError` when ``run`` holds no
    study yet."""
    run = Path(run)
    folders = study_folders(run)
    if not folders:
        raise ConfigError(
            f"{run} holds no hybrid-eval study (RUN/sweep/ or RUN/perturb/<world>/): run "
            f"hybrid-eval --run {run} (and --oracle, --perturb ID) first"
        )
    lines = [f"# Report of {run.name}", "", f"Studies found under `{run}` by `hybrid-eval --report`.", ""]
    for folder in folders:
        lines += _section(run, folder)
    path = run / "report.md"
    write_atomic(path, "\n".join(lines) + "\n")
    return path


def _section(run: Path, folder: Path) -> list[str]:
    """The part of the page about one world's folder."""
    title = "The run's own world" if folder.name == "sweep" else f"Changed world `{folder.name}`"
    lines = [f"## {title}", ""]
    relative = folder.relative_to(run)
    if (folder / "pareto.png").is_file():
        lines += [f"![gate sweep]({relative.as_posix()}/pareto.png)", ""]
    if (folder / "sweep.json").is_file():
        rows = json.loads((folder / "sweep.json").read_text())["rows"]
        lines += [
            "Gate sweep: return over seeds (95% t-interval, `n` seeds), planner share, and the paired",
            "difference to the random gate at the same share on the same episodes (k of n seeds > 0):",
            "",
            "```",
            format_table(summarise(rows)),
            "```",
            "",
        ]
    if (folder / "oracle.json").is_file():
        lines += oracle_lines(json.loads((folder / "oracle.json").read_text()))
    if (folder / "perturb.png").is_file():
        lines += ["Change point (signals, planner use and reward per step):", ""]
        lines += [f"![change point]({relative.as_posix()}/perturb.png)", ""]
    return lines


def _margin(document: dict) -> str:
    """How "helped" was counted, for an oracle file that says (files before 0.9.1 do not: any gain)."""
    margin = document.get("helped_margin")
    return f", by more than {float(margin):g} of the policy's mean |return|" if margin else ""


def oracle_lines(document: dict) -> list[str]:
    """The oracle's AUROC, Spearman correlation (from the file's, or from its benefits and
    scores) and regret per signal as a Markdown table."""
    rates = sorted({rate for values in document["regret"].values() for rate in values}, key=float)
    correlations = dict(document.get("rank_correlation") or {})
    if not correlations and "benefit" in document and isinstance(document.get("scores"), dict):
        benefit = document["benefit"]
        correlations = {
            name: rank_correlation(values, benefit) for name, values in document["scores"].items()
        }
    lines = [
        f"Oracle: n = {document['states']} sampled states, thinking helped at "
        f"{document['helped_share']:.0%} of them{_margin(document)} (AUROC of each signal against "
        "that; NaN when no state, or every state, was helped; Spearman: its rank correlation with "
        "the benefit at every state).",
        "",
        "| signal | AUROC | Spearman | " + " | ".join(f"regret @ {float(rate):g}" for rate in rates) + " |",
        "|---|---:|---:|" + "---:|" * len(rates),
    ]
    for name, value in document["auroc"].items():
        regrets = " | ".join(f"{float(document['regret'][name][rate]):.4f}" for rate in rates)
        lines.append(f"| {name} | {_shown(value)} | {_shown(correlations.get(name))} | {regrets} |")
    return [*lines, ""]


def _shown(value: object) -> str:
    """A statistic to 3 decimals, ``NaN`` for a missing or NaN one."""
    number = float(value) if isinstance(value, int | float) else math.nan
    return "NaN" if math.isnan(number) else f"{number:.3f}"
