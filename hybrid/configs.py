"""Frozen dataclass configs to and from JSON-safe dicts (checkpoints store their configs as JSON)."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

from hybrid.errors import ConfigError

T = TypeVar("T")


def to_dict(config: object) -> dict[str, Any]:
    """A dataclass instance as nested dicts, lists and scalars."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ConfigError(f"expected a dataclass instance, got {type(config).__name__}")
    return typing.cast(dict[str, Any], _plain(dataclasses.asdict(config)))


def _plain(value: object) -> object:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def from_dict(cls: type[T], data: dict[str, Any], **overrides: object) -> T:
    """Rebuild ``cls`` from :func:`to_dict`'s output; missing fields take their defaults,
    unknown ones raise :class:`ConfigError`. ``overrides`` replace top-level fields."""
    hints = typing.get_type_hints(cls)
    names = {field.name for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    values = {name: _typed(hints[name], value) for name, value in data.items()}
    values.update(overrides)
    return cls(**values)


def _typed(hint: object, value: object) -> object:
    """``value`` read as ``hint``: nested dataclasses and tuples rebuilt, everything else as is."""
    if value is None:
        return None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        candidates = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        return _typed(candidates[0], value) if len(candidates) == 1 else value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value)
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(hint)
        inner = args[0] if len(args) == 2 and args[1] is Ellipsis else None
        if inner is not None:
            return tuple(_typed(inner, v) for v in value)
        return tuple(_typed(a, v) for a, v in zip(args, value, strict=False)) if args else tuple(value)
    return value
