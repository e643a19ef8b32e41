"""The Guarantees table (docs/guarantees.md, continued in docs/guarantees_more.md) and the tests
agree: every row of RELIABILITY.md (1-54) and the
``act()`` invariant has a test marked ``@pytest.mark.reliability(row)``, and every test the
table names exists and carries that row's marker."""

from __future__ import annotations

import importlib
import re
from collections import defaultdict
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
PAGES = [HERE.parents[1] / "docs" / name for name in ("guarantees.md", "guarantees_more.md")]
ROWS: list[int | str] = ["invariant", *range(1, 55)]


def marked_tests() -> dict[int | str, set[str]]:
    """``{row: {"module.py::test_name", ...}}`` from the markers of the tests in this folder."""
    rows: dict[int | str, set[str]] = defaultdict(set)
    for path in sorted(HERE.glob("test_*.py")):
        module = importlib.import_module(f"tests.reliability.{path.stem}")
        for name, function in vars(module).items():
            if not name.startswith("test_"):
                continue
            for mark in getattr(function, "pytestmark", []):
                if mark.name == "reliability":
                    for row in mark.args:
                        rows[row].add(f"{path.name}::{name}")
    return rows


def readme_table() -> dict[int | str, set[str]]:
    """``{row: {"module.py::test_name", ...}}`` from the Guarantees table of both pages."""
    sections = [page.read_text().split("## Guarantees", 1)[1].split("\n## ", 1)[0] for page in PAGES]
    rows: dict[int | str, set[str]] = {}
    for line in "\n".join(sections).splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not re.fullmatch(r"\d+|invariant", cells[0]):
            continue
        row = int(cells[0]) if cells[0].isdigit() else cells[0]
        rows[row] = set(re.findall(r"`(test_\w+\.py::test_\w+)`", cells[-1]))
    return rows


@pytest.mark.timeout(60)
def test_every_row_has_a_marked_test_and_the_readme_names_them() -> None:
    marked, table = marked_tests(), readme_table()
    assert [row for row in ROWS if not marked.get(row)] == [], "rows without a test"
    assert sorted(table, key=str) == sorted(ROWS, key=str), "the README table lists each row once"
    for row in ROWS:
        assert table[row], f"README row {row} names no test"
        unmarked = table[row] - marked[row]
        assert not unmarked, f"README row {row} names tests without its marker: {sorted(unmarked)}"
