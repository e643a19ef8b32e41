"""Frozen dataclass configs to and from JSON-safe dicts (checkpoints store their configs as JSON)."""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

from hybrid.errors import ConfigError
from hybrid.models.limits import MAX_HORIZON, check_count, shown_number

MAX_MAPPING = 4096
"""Most entries a ``dict`` field read from a record may hold."""
MAX_SEQUENCE = 4096
"""Most entries a ``tuple[X, ...]`` field read from a record may hold, unless the field's
metadata says otherwise (``field(metadata={"max_length": N})``)."""
INT64 = 2**63
"""Every integer read from a record lies in ``[-INT64, INT64)``: what torch and numpy can hold."""


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Settings of :class:`~hybrid.agent.HybridAgent`."""

    imagination_horizon: int = 15
    """``k``: steps of the policy's imagined trajectory the gate looks at."""

    def __post_init__(self) -> None:
        check_count("AgentConfig", "imagination_horizon", self.imagination_horizon, MAX_HORIZON)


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


def flatten_fields(config: object, prefix: str = "") -> dict[str, object]:
    """A config's fields by their dotted flag names (``{"sampling.horizon": 15, ...}``), valued
    as :func:`to_dict` values them: a nested config's fields are named under its own, every
    other value is one field, a dict among them (``env_kwargs``: data, not a config)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ConfigError(f"expected a dataclass instance, got {type(config).__name__}")
    flat: dict[str, object] = {}
    for entry in dataclasses.fields(config):
        value = getattr(config, entry.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            flat.update(flatten_fields(value, f"{prefix}{entry.name}."))
        else:
            flat[f"{prefix}{entry.name}"] = _plain(value)
    return flat


def from_dict(cls: type[T], data: object, where: str | None = None, **overrides: object) -> T:
    """Rebuild ``cls`` from :func:`to_dict`'s output; missing fields take their defaults.

    ``data`` may come from a file hybrid did not write, so it is checked against the field
    types before ``cls`` is built: unknown fields, a field of the wrong type (an int where a
    bool is expected, a string where a number is), a value outside a ``Literal`` all raise
    :class:`ConfigError` naming the field by its dotted path from ``where`` (default: the class
    name). A ``dict[str, X]`` field holds at most :data:`MAX_MAPPING` entries; an ``object``
    field takes any JSON value, for its owner to check. ``overrides`` replace top-level fields.
    """
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {field.name for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(str(name) for name in set(data) - names)
    if unknown:
        raise ConfigError(f"{where} ({cls.__name__}) has no field(s) {', '.join(unknown)}")
    missing = sorted(
        field.name
        for field in dataclasses.fields(cls)  # type: ignore[arg-type]
        if field.name not in data
        and field.name not in overrides
        and field.init
        and field.default is dataclasses.MISSING
        and field.default_factory is dataclasses.MISSING
    )
    if missing:
        raise ConfigError(f"{where} ({cls.__name__}) lacks field(s) {', '.join(missing)}")
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    lengths = {field.name: field.metadata.get("max_length", MAX_SEQUENCE) for field in fields}
    values = {
        name: _typed(hints[name], value, f"{where}.{name}", lengths[name]) for name, value in data.items()
    }
    values.update(overrides)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError, OverflowError) as error:  # a config's own checks on odd values
        raise ConfigError(f"{where}: {error}") from error


def _typed(hint: object, value: object, where: str, max_length: int = MAX_SEQUENCE) -> object:
    """``value`` read as ``hint`` (nested dataclasses and tuples rebuilt), else ConfigError;
    a ``tuple[X, ...]`` holds at most ``max_length`` entries."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        candidates = typing.get_args(hint)
        if value is None and type(None) in candidates:
            return None
        errors = []
        for candidate in (arg for arg in candidates if arg is not type(None)):
            try:
                return _typed(candidate, value, where, max_length)
            except ConfigError as error:
                errors.append(str(error))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} fits none of {hint}")
    if origin is typing.Literal:
        if value not in typing.get_args(hint) or isinstance(value, bool) != any(
            isinstance(arg, bool) for arg in typing.get_args(hint)
        ):
            raise ConfigError(f"{where} must be one of {typing.get_args(hint)}, got {value!r}")
        return value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where)
    if origin is dict:
        key_hint, value_hint = typing.get_args(hint)
        if not isinstance(value, dict) or len(value) > MAX_MAPPING:
            raise ConfigError(
                f"{where} must be a JSON object of at most {MAX_MAPPING} entries, got {value!r:.200}"
            )
        return {
            _typed(key_hint, key, f"{where} (a key)"): _typed(value_hint, item, f"{where}.{key}")
            for key, item in value.items()
        }
    if hint is object:  # any JSON value: the field's owner checks it
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {type(value).__name__}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            if len(value) > max_length:
                raise ConfigError(f"{where} holds {len(value):,} entries, at most {max_length:,}")
            return tuple(_typed(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where} must have {len(args)} entries, got {len(value)}")
        return tuple(_typed(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int) or not -INT64 <= value < INT64:
            raise ConfigError(f"{where} must be an integer in [-2^63, 2^63), got {shown_number(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: hybrid cannot read a field of type {hint} from a record")
