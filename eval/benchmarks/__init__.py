"""Benchmarks that print ratios against a baseline measured in the same run, or machine-
independent counts (model rows); each module is ``python -m hybrid.eval.benchmarks.NAME``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hybrid.outputs import write_atomic


def write_results(path: str, results: dict[str, Any]) -> None:
    """A benchmark's ``results`` as indented JSON at ``path`` (what its ``--render`` reads; the
    folder made, the file replaced atomically)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(path), json.dumps(results, indent=1) + "\n")
