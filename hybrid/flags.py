"""Flags read into a frozen config by tyro, a value the config refuses ending in one line.

tyro renders a ``ValueError`` raised while it builds the config (our :class:`ConfigError` from a
``__post_init__``: ``--seed -1``, ``--threads 0``) as a multi-line box and exits 2. Where tyro
offers its parse-error hook (``tyro._errors.on_parse_error``, tyro >= 1.0.17; private, so used
only when present), :func:`parse_flags` turns that failure back into the :class:`ConfigError`
it was, for the CLI to print as one line (exit 1). A flag tyro itself cannot read (an unknown
flag, a word where a number goes) keeps tyro's usage message and exit status 2.
"""

from __future__ import annotations

import contextlib
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

import tyro

from hybrid.errors import ConfigError

T = TypeVar("T")


def parse_flags(cls: type[T], args: Sequence[str], *, default: T | None = None, description: str = "") -> T:
    """``tyro.cli(cls, args=args, default=default, description=description)``; a refusal by
    the config's own checks raises :class:`ConfigError` with its message (see the module)."""
    errors: Any = getattr(tyro, "_errors", None)
    hook = getattr(errors, "on_parse_error", None)
    failure = getattr(errors, "InstantiationFailure", None)

    def refuse(event: object) -> None:
        if failure is not None and isinstance(event, failure):
            raise ConfigError(str(getattr(event, "message", event)))

    with hook(refuse) if hook is not None else contextlib.nullcontext():
        parsed = tyro.cli(cls, args=list(args), default=default, description=description)
    return typing.cast(T, parsed)
