"""JSON from a file hybrid did not write, parsed within stated limits.

``json.loads`` builds the whole document before anything can be checked: a 60 MB record of one
20-million-element list peaked at 3.1 GB and took 109 s before the unknown key was refused, and
a 5,000-digit integer raised Python's raw digit-limit ``ValueError``. :func:`parse_bounded`
checks first, from the bytes alone, an upper bound of the values the document can hold (every
value but the first in a container follows a comma, so values <= commas + containers + 1:
counted by ``bytes.count``, at C speed, before a single object is built), then parses with
hooks that refuse a number literal longer than :attr:`JsonLimits.number_characters` and the
``NaN`` constant (``Infinity`` is read: a space's bounds may be infinite; each field that must
be finite says so itself, ``env_kwargs`` among them), and then walks the result once
(iteratively) for its depth and its longest string.

**Bounds** (measured by ``tests/reliability/test_work_budget.py``): a document within
``JsonLimits`` and its file's byte limit is refused or parsed in bounded memory (the elements
bound caps the objects built: about 100 bytes each at worst, so at most 25 MB of objects for the
250,000-element default, plus the bytes and their decoded text), and in one pass of the C
parser plus one hook call per number.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from hybrid.errors import ConfigError


@dataclass(frozen=True)
class JsonLimits:
    """The largest JSON document read from an untrusted file; over any, it is refused."""

    elements: int = 250_000
    """Values of every kind (numbers, strings, containers), bounded from the bytes before parsing."""
    depth: int = 32
    """Nesting of arrays and objects."""
    string_characters: int = 100_000
    """Characters of one string (a key included)."""
    number_characters: int = 40
    """Characters of one number literal (a float's full precision and exponent take 24)."""


def parse_bounded(data: bytes | str, where: str, limits: JsonLimits | None = None) -> object:
    """The JSON value of ``data``, or :class:`ConfigError` naming ``where`` and the limit it broke
    (or the parser's complaint); see the module docstring."""
    limits = limits or JsonLimits()
    raw = data.encode() if isinstance(data, str) else data
    bound = raw.count(b",") + raw.count(b"[") + raw.count(b"{") + 1
    if bound > limits.elements:
        raise ConfigError(
            f"{where}: up to {bound:,} JSON values (from its commas and brackets), over the limit "
            f"of {limits.elements:,} (hybrid.json_limits.JsonLimits): refused before parsing"
        )

    def number(literal: str) -> int | float:
        if len(literal) > limits.number_characters:
            raise ConfigError(
                f"{where}: a number of {len(literal)} characters ({literal[:20]}...), over the "
                f"limit of {limits.number_characters}"
            )
        return float(literal) if any(c in literal for c in ".eE") else int(literal)

    def constant(name: str) -> float:
        if name == "NaN":
            raise ConfigError(f"{where}: NaN is not a number hybrid reads (nothing it writes is NaN)")
        return math.inf if name == "Infinity" else -math.inf

    try:
        value = json.loads(raw, parse_int=number, parse_float=number, parse_constant=constant)
    except ConfigError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as error:
        raise ConfigError(f"{where}: not valid JSON ({type(error).__name__}: {error})") from error
    _check_shape(value, where, limits)
    return value


def _check_shape(value: object, where: str, limits: JsonLimits) -> None:
    """Depth and string lengths of parsed JSON, in one iterative walk (no recursion limit)."""
    stack: list[tuple[object, int]] = [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, str):
            if len(item) > limits.string_characters:
                raise ConfigError(
                    f"{where}: a string of {len(item):,} characters, over the limit of "
                    f"{limits.string_characters:,}"
                )
            continue
        if depth >= limits.depth:
            raise ConfigError(f"{where}: nested deeper than {limits.depth} levels")
        if isinstance(item, dict):
            stack.extend((key, depth + 1) for key in item)
            children: object = item.values()
        else:
            children = item
        stack.extend((child, depth + 1) for child in children if isinstance(child, dict | list | str))  # type: ignore[attr-defined]


def parse_object(data: bytes | str, where: str, limits: JsonLimits | None = None) -> dict[str, Any]:
    """:func:`parse_bounded`, which must give a JSON object (its values are JSON values)."""
    value = parse_bounded(data, where, limits)
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a JSON object, got {type(value).__name__}")
    return value
