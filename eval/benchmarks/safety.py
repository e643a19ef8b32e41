"""The run-time studies' published tables: the safety study (constraints the policy never saw)
and the new-task study, rendered from their committed results files.

    hybrid-eval --run RUN --constraint NAME [--task NAME]   # writes RUN/safety/NAME/safety.json
    python -m hybrid.eval.benchmarks.safety --render docs/results/safety_<...>.json

The results file is the ``safety.json`` that ``hybrid-eval`` wrote (:mod:`hybrid.eval.safety`),
copied into ``docs/results/``; the render prints its caption, then the table and the returns
paired with ``planner always`` (95% t over the start states, ``n`` beside each interval), and
redraws ``safety.png`` beside the file.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from hybrid.errors import ConfigError
from hybrid.eval.plots import safety_plot
from hybrid.eval.safety import format_safety


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--render", required=True, help="print the table of a results file")
    args = parser.parse_args(argv)
    path = Path(args.render)
    try:
        study = json.loads(path.read_text())
        print(format_safety(study))
    except (OSError, ValueError, KeyError, TypeError) as error:
        what = f"{type(error).__name__}: {error}"
        raise SystemExit(f"{path}: not a hybrid-eval safety.json ({what})") from error
    try:
        safety_plot(study, path.with_suffix(".png"))
    except (OSError, ConfigError) as error:
        figure = path.with_suffix(".png")
        raise SystemExit(f"the table above is the result; drawing {figure} failed: {error}") from error


if __name__ == "__main__":
    main()
