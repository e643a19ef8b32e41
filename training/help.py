"""``hybrid-train --help``: the flags a user sets, in groups, with the defaults that apply (the
``--env``'s preset under them); ``--help-advanced`` is the full list of every field of
:class:`~hybrid.training.config.TrainConfig` and the configs nested in it."""

from __future__ import annotations

import ast
import inspect
import itertools
import re
import textwrap

from hybrid.configs import flatten_fields
from hybrid.training.config import TrainConfig

GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("the run", ("env", "env_kwargs", "preset", "out", "resume", "overwrite", "seed")),
    ("how long", ("seed_steps", "iterations", "steps_per_iteration", "eval_episodes")),
    (
        "the agent",
        ("planner", "gate", "target_plan_rate", "budget", "constraint", "use_critic", "use_value", "labels"),
    ),
    ("the machine", ("threads", "progress", "keep_checkpoints")),
)
"""The flags ``--help`` shows, by group: what a user of the command sets."""

ADVANCED = "--help-advanced"


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the string literal under it in ``cls``'s source (its attribute docstring)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = next(node for node in tree.body if isinstance(node, ast.ClassDef)).body
    docs = {}
    for node, following in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = following.value.value
    return docs


def first_sentence(doc: str) -> str:
    """The docstring's first sentence, its reST roles and literals as plain text."""
    text = " ".join(doc.split())
    text = re.sub(r":\w+:`~?([^`]+)`", lambda match: match.group(1).rsplit(".", 1)[-1], text)
    text = text.replace("``", "`")
    end = re.search(r"(?<!e\.g)(?<!i\.e)\.(\s|$)", text)
    return text[: end.start() + 1] if end else text


def flag_names(name: str, value: object) -> str:
    """How the flag of field ``name`` is written: a boolean as the flag that changes it."""
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--no-{flag}" if value else f"--{flag}"
    return f"--{flag} VALUE"


def short_help(config: TrainConfig, description: str) -> str:
    """The text of ``hybrid-train --help``; ``config`` holds the defaults that apply."""
    docs = field_docs(TrainConfig)
    lines = ["usage: hybrid-train [--FLAG VALUE ...]", "", *textwrap.wrap(description, 100), ""]
    shown = 0
    for title, names in GROUPS:
        lines.append(f"{title}:")
        for name in names:
            value = getattr(config, name)
            sentence = first_sentence(docs[name])
            if value is True:  # shown as --no-NAME, whose doc would read as its opposite
                sentence = f"{sentence.removesuffix('.')}; this flag turns it off."
            text = f"{sentence} (default: {value!r})"
            wrapped = textwrap.wrap(text, 100 - 30)
            lines.append(f"  {flag_names(name, value):<28}{wrapped[0]}")
            lines.extend(f"{'':30}{more}" for more in wrapped[1:])
            shown += 1
        lines.append("")
    hidden = len(flatten_fields(config)) - shown
    lines.append(
        f"{hidden} more flags (--dynamics.*, --policy.*, --critic.*, --sampling.*, --qp.*, fitting "
        f"schedules, calibration, labelling): hybrid-train {ADVANCED}"
    )
    return "\n".join(lines)
