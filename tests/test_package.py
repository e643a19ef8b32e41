"""The package as a user meets it: its version, ``python -m hybrid``, exports, env specs."""

from __future__ import annotations

import ast
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import gymnasium as gym
import pytest

import hybrid

pytestmark = pytest.mark.timeout(60)

FIXTURE = Path(__file__).parent / "fixtures" / "run_v1"


def test_one_version_everywhere() -> None:
    assert hybrid.__version__ == version("hybrid")
    shown = subprocess.run([sys.executable, "-m", "hybrid"], capture_output=True, text=True, check=True)
    assert shown.stdout.startswith(f"hybrid {hybrid.__version__} ")
    assert "hybrid-train" in shown.stdout and "hybrid-eval" in shown.stdout


def test_every_export_exists_and_the_errors_are_there() -> None:
    missing = [name for name in hybrid.__all__ if not hasattr(hybrid, name)]
    assert missing == []
    for name in ("SurpriseGate", "ConcurrentUseError", "RunFolderError", "OutputError", "EnvFailureError"):
        assert name in hybrid.__all__


@pytest.mark.parametrize(
    "env_id",
    [
        "hybrid/DroneAltitude-v0",
        "hybrid/DroneAltitudePayload-v0",
        "hybrid/DroneAltitudeWind-v0",
        "hybrid/PendulumHeavy-v1",
        "hybrid/InvertedPendulumHeavyPole-v5",
        "hybrid/InvertedPendulumPushedPole-v5",
        "hybrid/InvertedPendulumHardPush-v5",
    ],
)
def test_the_registered_envs_have_serialisable_specs(env_id: str) -> None:
    spec = gym.spec(env_id)
    assert gym.envs.registration.EnvSpec.from_json(spec.to_json()).id == env_id


def modules_after(statement: str, prefixes: tuple[str, ...]) -> list[str]:
    """The modules starting with one of ``prefixes`` that a fresh interpreter holds after
    ``statement``."""
    script = (
        f"import sys\n{statement}\n"
        f"print(','.join(sorted(m for m in sys.modules if m.startswith({prefixes!r}))))"
    )
    shown = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return [name for name in shown.stdout.strip().split(",") if name]


def test_import_hybrid_registers_the_envs_and_imports_nothing_heavy() -> None:
    """``import hybrid`` is cheap (its names import their modules when first used) and still
    registers the env ids, without importing their code."""
    heavy = ("torch", "proxsuite", "hybrid.agent", "hybrid.envs.drone", "hybrid.envs.perturb")
    assert modules_after("import hybrid, gymnasium; gymnasium.spec('hybrid/DroneAltitude-v0')", heavy) == []
    assert modules_after("from hybrid import HybridAgent", ("hybrid.agent",)) == ["hybrid.agent"]


def test_importing_a_planner_imports_neither_the_envs_nor_proxsuite() -> None:
    unwanted = ("proxsuite", "hybrid.envs.drone", "hybrid.envs.perturb", "hybrid.mpc", "hybrid.tasks")
    assert modules_after("from hybrid.planners.cem import CEMPlanner", unwanted) == []
    assert modules_after("from hybrid.planners import make_planner, PLANNERS", unwanted) == []
    assert "proxsuite" in modules_after("from hybrid.planners import QPPlanner", ("proxsuite",))


def test_the_lazy_exports_the_type_checked_imports_and_all_agree() -> None:
    """``hybrid/__init__.py`` names each export three times (the lazy table, the imports type
    checkers read, ``__all__``): they must be the same names, each from the same module."""
    tree = ast.parse(Path(hybrid.__file__).read_text())
    checked = {
        alias.name: node.module
        for block in tree.body
        if isinstance(block, ast.If) and ast.unparse(block.test) == "TYPE_CHECKING"
        for node in block.body
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }
    assert checked == hybrid._EXPORTS
    assert set(hybrid.__all__) == {*hybrid._EXPORTS, "__version__"}


def test_training_does_not_import_eval() -> None:
    """The layers: ``training`` runs episodes through ``hybrid.episodes``, never ``eval``."""
    assert modules_after("import hybrid.training.loop, hybrid.training.cli", ("hybrid.eval",)) == []


def users_folder(tmp_path: Path) -> Path:
    """A researcher's project folder with modules named like the repository's top-level ones."""
    folder = tmp_path / "project"
    folder.mkdir()
    for name in ("models", "eval", "training"):
        (folder / f"{name}.py").write_text(f"OWNER = 'the user ({name})'\n")
    return folder


def test_a_users_own_models_eval_and_training_modules_do_not_clash(tmp_path) -> None:
    """hybrid installs its parts as ``hybrid.models``, ``hybrid.training`` and ``hybrid.eval``:
    a project with its own ``models.py`` (and ``eval.py``, ``training.py``) imports both."""
    script = (
        "import models, eval, training, hybrid\n"
        "from hybrid.training.loop import TrainConfig\n"
        f"agent = hybrid.HybridAgent.load({str(FIXTURE)!r})\n"
        "print(models.OWNER, eval.OWNER, training.OWNER, type(agent).__name__, sep='|')"
    )
    shown = subprocess.run(
        [sys.executable, "-c", script], cwd=users_folder(tmp_path), capture_output=True, text=True
    )
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert shown.stdout.strip() == "the user (models)|the user (eval)|the user (training)|HybridAgent"


ROOT = Path(__file__).resolve().parents[1]
PARTS = {"hybrid": "hybrid", "models": "hybrid/models", "training": "hybrid/training", "eval": "hybrid/eval"}
"""Each source folder of the repository and where its modules install (pyproject.toml's package-dir)."""


def build(kind: str, source: Path, out: Path) -> Path:
    """Build an sdist or a wheel of ``source`` into ``out`` with setuptools' PEP 517 backend."""
    script = (
        f"import os; os.chdir({str(source)!r}); from setuptools import build_meta; "
        f"print(build_meta.build_{kind}({str(out)!r}))"
    )
    built = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return out / built.stdout.strip().splitlines()[-1]


@pytest.mark.timeout(180)
def test_the_sdist_carries_the_docs_and_tests_and_its_wheel_every_module(tmp_path) -> None:
    """What the README links (docs/) and what the tests import (conftest, runs, fixtures, the
    reliability suite) travel in the sdist, with the LICENSE; the wheel built from that sdist
    installs every module of hybrid/, models/, training/ and eval/ under ``hybrid`` (each a
    regular package, no namespace one), and nothing else."""
    import tarfile
    import zipfile

    sdist = build("sdist", ROOT, tmp_path)
    with tarfile.open(sdist) as archive:
        members = {member.split("/", 1)[1] for member in archive.getnames() if "/" in member}
        archive.extractall(tmp_path / "unpacked", filter="data")
    for needed in (
        "LICENSE",
        "docs/guarantees.md",
        "tests/conftest.py",
        "tests/runs.py",
        "tests/builders.py",
        "tests/reliability/test_guarantees.py",
        "tests/fixtures/run_v1",
        "eval/__init__.py",
        "eval/benchmarks/__init__.py",
    ):
        assert needed in members, f"the sdist lacks {needed}"
    assert not any("__pycache__" in member for member in members)
    (unpacked,) = (tmp_path / "unpacked").iterdir()
    wheel = build("wheel", unpacked, tmp_path)
    with zipfile.ZipFile(wheel) as archive:
        installed = {name for name in archive.namelist() if name.endswith(".py")}
    expected = {
        f"{target}/{path.relative_to(ROOT / folder).as_posix()}"
        for folder, target in PARTS.items()
        for path in (ROOT / folder).rglob("*.py")
    }
    assert installed == expected
    packages = {str(Path(name).parent) for name in expected}
    assert all(f"{package}/__init__.py" in installed for package in packages)


def test_the_repository_holds_no_symlink() -> None:
    """Symlinks break on Windows checkouts and in some archive tools (git's mode 120000)."""
    listed = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout (an unpacked sdist)")
    assert [line for line in listed.stdout.splitlines() if line.startswith("120000")] == []
    assert [path for path in ROOT.rglob("*") if path.is_symlink() and ".venv" not in path.parts] == []
