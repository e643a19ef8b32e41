"""``hybrid-train --help``: the flags a user sets, grouped, each with the default that applies;
``--help-advanced``: every flag."""

from __future__ import annotations

import re

import pytest

from hybrid.configs import flatten_fields
from hybrid.training.cli import parse
from hybrid.training.config import TrainConfig
from hybrid.training.help import GROUPS, first_sentence

pytestmark = pytest.mark.timeout(60)


def shown_help(capsys, arguments: list[str]) -> str:
    with pytest.raises(SystemExit) as exited:
        parse(arguments)
    assert exited.value.code == 0
    return capsys.readouterr().out


def test_help_shows_the_grouped_flags_with_the_defaults_that_apply(capsys) -> None:
    for env in ("Pendulum-v1", "InvertedDoublePendulum-v5"):
        text = shown_help(capsys, ["--env", env, "--help"])
        applied = parse(["--env", env])  # what a run with no other flag trains with
        names = [name for _, group in GROUPS for name in group]
        assert 15 <= len(names) <= 25 and len(set(names)) == len(names)
        for name in names:
            value = getattr(applied, name)
            flag = (f"--no-{name}" if value is True else f"--{name}").replace("_", "-")
            line = next(line for line in text.splitlines() if line.split()[:1] == [flag])
            block = re.split(r"\n  --|\n\n", text[text.index(line) :], maxsplit=1)[0]
            shown = " ".join(block.split()).rsplit("(default: ", 1)[1].removesuffix(")")
            assert shown == repr(value if name != "preset" else "auto"), name
            assert value is not True or "this flag turns it off" in " ".join(block.split()), name
        hidden = len(flatten_fields(TrainConfig())) - len(names)
        assert f"{hidden} more flags" in text and "--help-advanced" in text
        assert text.count("\n  --") == len(names)


def test_help_advanced_lists_every_flag(capsys) -> None:
    text = shown_help(capsys, ["--help-advanced"])
    for name in ("--sampling.horizon", "--critic-fit.imitation-weight", "--dynamics.ensemble-size"):
        assert name in text


def test_the_first_sentence_reads_as_text() -> None:
    assert first_sentence("Uses :class:`~hybrid.gates.BudgetedGate` (e.g. ``a``). More.") == (
        "Uses BudgetedGate (e.g. `a`)."
    )
