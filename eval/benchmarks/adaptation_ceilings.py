"""Adapting against each changed world's ceiling, one line per world, from ``hybrid-eval
--perturb ID --adapt KIND`` studies.

    python -m hybrid.eval.benchmarks.adaptation_ceilings --collect OUT.json STUDY_DIR [STUDY_DIR ...]
    python -m hybrid.eval.benchmarks.adaptation_ceilings --render OUT.json

Each ``STUDY_DIR`` is the ``--out`` folder of one ``hybrid-eval --run RUN --perturb ID --adapt
KIND --budgeted --gates G --rates R`` (its ``perturb.json``, the change-point study with the
ceiling, and its ``sweep.json``, the gate sweep in the changed world on the adaptive model).
``--collect`` keeps of each the per-episode returns after the change of planner always on the
trained model (stale), on the adaptive one (adapted) and on the world's exact model (the
ceiling: :func:`hybrid.eval.perturbation.exact_planner`), of the hybrid on the adaptive model
and its planning share after the change (episodes that ended before the change in any of those
rows are left out of that row's comparisons), and the sweep's per-seed returns and shares of the
budgeted gate, its matched random control, never and always; the studies' files themselves are
not needed again. ``--render`` prints, per world:

- planner always after the change, stale / adapted / exact (means over the study's episodes);
- ``of ceiling``: what adapting wins back over the stale planner as a share of what the exact
  model wins back, ``(adapted - stale) / (exact - stale)``, for planner always and for the
  hybrid (with the hybrid's planning share after the change), and the paired difference
  ``adapted - exact`` (95% t-interval, episodes > 0 of n);
- the budgeted gate of the sweep (every cell adapting): its realised share and its paired
  difference to the matched random control at the same share, beside always - never, what any
  gate there could win (95% t-intervals over seeds, seeds > 0 of n).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hybrid.errors import ConfigError
from hybrid.eval.benchmarks import write_results
from hybrid.eval.perturbation import percent
from hybrid.eval.stats import paired_difference, where_all_present

STALE, ADAPTED, HYBRID = "planner always", "planner always, adapted", "hybrid, adapted"


def _returns(values: Any, what: str) -> list[float | None]:
    """A list of finite returns, ``None`` for an episode that ended before the change."""
    if not (
        isinstance(values, list) and values and all(v is None or isinstance(v, int | float) for v in values)
    ):
        raise ConfigError(f"{what}: expected a list of returns, got {values!s:.60}")
    if not all(v is None or math.isfinite(v) for v in values):
        raise ConfigError(f"{what}: a return is not finite")
    return [None if v is None else float(v) for v in values]


def _gate_cells(rows: Any, source: str) -> dict[str, dict[str, list[float]]]:
    """Per sweep gate (``budgeted:*`` and its ``random@`` control, never, always): returns and
    shares over seeds, in seed order."""
    if not isinstance(rows, list) or not all(isinstance(row, dict) for row in rows):
        raise ConfigError(f"{source}: 'rows' must be a list of objects")
    cells: dict[str, dict[int, tuple[float, float]]] = {}
    for row in rows:
        gate = str(row.get("gate"))
        if gate in ("never", "always") or gate.startswith(("budgeted:", "random@budgeted:")):
            seed, value, share = row.get("seed"), row.get("return_mean"), row.get("planner_share")
            if not (
                isinstance(seed, int) and isinstance(value, int | float) and isinstance(share, int | float)
            ):
                raise ConfigError(f"{source}: a row of {gate!r} lacks a seed, return_mean or planner_share")
            cells.setdefault(gate, {})[seed] = (float(value), float(share))
    budgeted = [gate for gate in cells if gate.startswith("budgeted:")]
    if len(budgeted) != 1 or f"random@{budgeted[0]}" not in cells:
        raise ConfigError(
            f"{source}: needs one budgeted gate and its random control (hybrid-eval --budgeted)"
        )
    if len({tuple(sorted(by_seed)) for by_seed in cells.values()}) != 1:
        raise ConfigError(f"{source}: the gates were not played on the same seeds")
    return {
        gate: {
            "returns": [by_seed[s][0] for s in sorted(by_seed)],
            "shares": [by_seed[s][1] for s in sorted(by_seed)],
        }
        for gate, by_seed in cells.items()
    }


def collect_world(folder: Path) -> dict[str, Any]:
    """One world's entry from a ``hybrid-eval --perturb --adapt --budgeted`` output folder."""
    try:
        study = json.loads((folder / "perturb.json").read_text())
        sweep = json.loads((folder / "sweep.json").read_text())
    except (OSError, ValueError) as error:
        raise ConfigError(f"{folder}: not a hybrid-eval --perturb folder ({error})") from error
    if not isinstance(study, dict) or not isinstance(study.get("agents"), dict):
        raise ConfigError(f"{folder}/perturb.json: not a change-point study")
    ceiling, adaptation = study.get("ceiling"), study.get("adaptation")
    if not isinstance(ceiling, dict) or not isinstance(adaptation, dict):
        raise ConfigError(f"{folder}/perturb.json: a study with --adapt and an exact model is needed")
    agents = study["agents"]
    rows = {
        name: _returns(agents.get(name, {}).get("returns_after"), name) for name in (STALE, ADAPTED, HYBRID)
    }
    rows["exact"] = _returns(ceiling.get("returns_after"), "ceiling")
    if len({len(returns) for returns in rows.values()}) != 1:
        raise ConfigError(f"{folder}/perturb.json: the rows do not pair on the same episodes")
    if not isinstance(sweep, dict):
        raise ConfigError(f"{folder}/sweep.json: not a sweep")
    return {
        "world": str(study.get("variant")),
        "adaptation": str(adaptation.get("kind")),
        "seed": study.get("seed"),
        "exact_planner": str(ceiling.get("planner")),
        "stale": rows[STALE],
        "adapted": rows[ADAPTED],
        "exact": rows["exact"],
        "hybrid_adapted": rows[HYBRID],
        "hybrid_share_after": float(agents[HYBRID].get("planner_share_after", math.nan)),
        "sweep": _gate_cells(sweep.get("rows"), f"{folder}/sweep.json"),
    }


def share_of_ceiling(adapted: np.ndarray, stale: np.ndarray, exact: np.ndarray) -> float:
    """``(mean adapted - mean stale) / (mean exact - mean stale)`` over the same episodes; NaN
    where the exact model gains nothing over the stale one (or no episode is left)."""
    if not len(stale):
        return math.nan
    gain = float(np.mean(exact) - np.mean(stale))
    return float(np.mean(adapted) - np.mean(stale)) / gain if gain > 1e-12 else math.nan


def _difference(
    treated: Sequence[float] | np.ndarray, control: Sequence[float] | np.ndarray, digits: int
) -> str:
    if len(treated) < 2:
        return f"- ({len(treated)} pair)"
    d = paired_difference(list(treated), list(control))
    return f"{d.mean:+.{digits}f} [{d.low:+.{digits}f}, {d.high:+.{digits}f}] {d.positive}/{d.n}"


def render(document: dict[str, Any]) -> str:
    """The table (module docstring) from a ``--collect`` file."""
    worlds = document.get("worlds")
    if not isinstance(worlds, list) or not worlds:
        raise ConfigError("an adaptation-ceilings file needs 'worlds', a list of collected studies")
    lines = [
        "after the change: planner always stale / adapted / exact model (n episodes that reached the change "
        "in all three); of ceiling = (adapted - stale) / (exact - stale); paired 95% t-intervals, k/n > 0",
        f"{'world':<38} {'adapting':<9} {'n':>3} {'stale':>8} {'adapted':>8} {'exact':>8} {'of ceiling':>10} "
        f"{'adapted - exact':>30} {'hybrid':>7} {'plans':>6}",
    ]
    gates = [
        f"{'world':<38} {'adapting':<9} {'budgeted gate':<22} {'share':>6} {'- random at its share':>32} "
        f"{'always - never':>30}"
    ]
    for world in worlds:
        stale, adapted, exact = where_all_present(world["stale"], world["adapted"], world["exact"])
        if not len(stale):
            raise ConfigError(f"{world['world']}: no episode reached the change in every planner row")
        digits = 3 if max(abs(float(np.mean(exact))), abs(float(np.mean(stale)))) < 10.0 else 1
        hybrid = share_of_ceiling(*where_all_present(world["hybrid_adapted"], world["stale"], world["exact"]))
        lines.append(
            f"{world['world']:<38} {world['adaptation']:<9} {len(stale):>3} {np.mean(stale):>8.{digits}f} "
            f"{np.mean(adapted):>8.{digits}f} {np.mean(exact):>8.{digits}f} "
            f"{percent(share_of_ceiling(adapted, stale, exact)):>10} "
            f"{_difference(adapted, exact, digits):>30} {percent(hybrid):>7} "
            f"{percent(world['hybrid_share_after']):>6}"
        )
        sweep = world["sweep"]
        (gate,) = (name for name in sweep if name.startswith("budgeted:"))
        ran = sweep[gate]
        gates.append(
            f"{world['world']:<38} {world['adaptation']:<9} {gate:<22} "
            f"{percent(float(np.mean(ran['shares']))):>6} "
            f"{_difference(ran['returns'], sweep[f'random@{gate}']['returns'], 2):>32} "
            f"{_difference(sweep['always']['returns'], sweep['never']['returns'], 2):>30}"
        )
    return "\n".join([*lines, "", "the sweep in the changed world, every cell adapting (n = seeds):", *gates])


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collect", default=None, help="write this results file from the study folders")
    parser.add_argument("studies", nargs="*", help="hybrid-eval --perturb --adapt --budgeted output folders")
    parser.add_argument("--render", default=None, help="print the table of a --collect file, run nothing")
    args = parser.parse_args(argv)
    try:
        if args.render:
            document = json.loads(Path(args.render).read_text())
            if not isinstance(document, dict):
                raise ConfigError(f"expected a JSON object, got {type(document).__name__}")
        elif args.collect and args.studies:
            command = " ".join(
                ["python -m hybrid.eval.benchmarks.adaptation_ceilings", *(argv or sys.argv[1:])]
            )
            document = {"command": command, "worlds": [collect_world(Path(s)) for s in args.studies]}
            write_results(args.collect, document)
        else:
            parser.error("give --render FILE, or --collect FILE and the study folders")
        print(render(document))
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as error:
        parser.exit(2, f"hybrid.eval.benchmarks.adaptation_ceilings: {error}\n")


if __name__ == "__main__":
    main()
