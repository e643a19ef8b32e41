"""The README's quick start and the docs' Python examples run as written."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sysconfig
from pathlib import Path

import pytest

from hybrid.training.cli import main as train

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
EXAMPLES = [ROOT / "docs" / "mpc.md", ROOT / "docs" / "planners.md"]


def blocks_of(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.DOTALL)


def blocks(path: Path, language: str) -> list[str]:
    found = blocks_of(path.read_text(), language)
    assert found, f"{path.name} shows a {language} block"
    return found


@pytest.mark.timeout(180)
def test_the_quick_start_loads_a_smoke_run_and_acts(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    train(["--preset", "smoke", "--out", "runs/smoke", "--no-progress"])  # the quick start's first line
    namespace: dict[str, object] = {}
    for block in blocks(README, "python"):
        exec(compile(block, str(README), "exec"), namespace)
    choice, env = namespace["choice"], namespace["env"]
    assert choice.source in ("policy", "planner") and env.action_space.contains(choice.action)
    assert namespace["done"]  # the loop ran the episode to its end (termination or time limit)


@pytest.mark.timeout(120)
def test_the_docs_python_examples_run() -> None:
    namespace: dict[str, object] = {}
    for path in EXAMPLES:
        for block in blocks(path, "python"):
            exec(compile(block, str(path), "exec"), namespace)
    solution = namespace["solution"]
    assert solution.ok and namespace["env"].unwrapped.state[0] == pytest.approx(namespace["obs"][2], abs=1e-3)
    metrics = namespace["metrics"]
    assert metrics["dynamics/val_mse"] < 0.01 * metrics["dynamics/val_mse_no_change"]
    for plan in (namespace["plan"], namespace["qp_plan"]):
        assert plan.ok and plan.actions.shape == (15, 1)
        assert float(plan.actions.abs().max()) <= 2.0
    value_plan = namespace["value_plan"]
    assert value_plan.ok and value_plan.actions.shape == (5, 1) and value_plan.expected_return < 0
    choice = namespace["choice"]
    assert choice.source in ("policy", "planner") and namespace["pendulum"].action_space.contains(
        choice.action
    )


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_quick_start_commands_run_as_written(tmp_path) -> None:
    """The README's shell quick start, line by line (``.venv/bin/`` is this install's scripts folder)."""
    quick_start = README.read_text().split("## Quick start", 1)[1]
    commands = [line.split("#")[0] for line in blocks_of(quick_start, "bash")[0].splitlines() if line.strip()]
    assert [shlex.split(command)[0] for command in commands] == [
        ".venv/bin/hybrid-train",
        ".venv/bin/hybrid-eval",
    ]
    bin_dir = sysconfig.get_path("scripts")  # where this install put hybrid-train and hybrid-eval
    for command in commands:
        program, *arguments = shlex.split(command)
        argv = [os.path.join(bin_dir, program.removeprefix(".venv/bin/")), *arguments, "--no-progress"]
        done = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, stdin=subprocess.DEVNULL)
        assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "runs" / "smoke" / "sweep" / "sweep.csv").exists()


def heading_anchors(path: Path) -> set[str]:
    """GitHub's anchors of ``path``'s headings (lower case, punctuation dropped, spaces to ``-``)."""
    headings = re.findall(r"^#+ (.*)$", path.read_text(), flags=re.MULTILINE)
    return {re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-") for heading in headings}


@pytest.mark.timeout(30)
def test_every_link_of_the_readme_and_docs_stays_in_the_repository_and_resolves() -> None:
    broken = []
    for page in [README, *sorted((ROOT / "docs").glob("*.md"))]:
        for link in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            target, _, anchor = link.partition("#")
            resolved = (page.parent / target).resolve() if target else page
            inside = resolved.is_relative_to(ROOT) and "://" not in link
            if not inside or not resolved.exists() or (anchor and anchor not in heading_anchors(resolved)):
                broken.append(f"{page.name}: {link}")
    assert broken == []


@pytest.mark.timeout(30)
def test_the_readme_and_every_page_of_the_docs_stay_short() -> None:
    """The README within 10 KB, each page of docs/ within 15 KB (decimal kilobytes): a guide a
    newcomer reads, not a notebook; a longer topic splits into pages linked from its index."""
    sizes = {page.name: len(page.read_bytes()) for page in (ROOT / "docs").glob("*.md")}
    assert len(README.read_bytes()) <= 10_000
    assert {name: size for name, size in sizes.items() if size > 15_000} == {}
