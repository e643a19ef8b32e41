"""Upper limits of every size and count a config may hold.

A checkpoint's record is untrusted input and sets these fields, so each config refuses a value
above its limit in ``__post_init__``, before any tensor is allocated or any module is built
(a tampered ``hidden_layers`` of 10^7 otherwise grows memory without bound, and an
``imagination_horizon`` of 10^8 makes the first ``act()`` run for hours). The limits sit far
above any setting a study of this field uses; raise one here if a real experiment needs it.
"""

from __future__ import annotations

from hybrid.errors import ConfigError

MAX_MEMBERS = 64
"""Ensemble members, value critics, policy heads."""
MAX_HIDDEN_SIZE = 4096
"""Width of a hidden layer."""
MAX_HIDDEN_LAYERS = 16
"""Hidden layers of one network."""
MAX_HORIZON = 1000
"""Planning, imagination and MPC horizons (steps)."""
MAX_POPULATION = 100_000
"""Samples of one CEM / MPPI iteration."""
MAX_ITERATIONS = 1000
"""Iterations of one plan (CEM iterations, SQP iterations)."""


def check_count(owner: str, name: str, value: object, maximum: int, minimum: int = 1) -> None:
    """Raise :class:`ConfigError` unless ``value`` is an int (not a bool) in ``[minimum, maximum]``."""
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        raise ConfigError(f"{owner}.{name} must be an integer in [{minimum}, {maximum}], got {value!r}")


def check_network(config: object, members_name: str) -> None:
    """The member count (field ``members_name``), ``hidden_size`` and ``hidden_layers`` of the
    config of one ensemble of MLPs, each against its limit."""
    owner = type(config).__name__
    check_count(owner, members_name, getattr(config, members_name), MAX_MEMBERS)
    check_count(owner, "hidden_size", getattr(config, "hidden_size"), MAX_HIDDEN_SIZE)  # noqa: B009
    check_count(owner, "hidden_layers", getattr(config, "hidden_layers"), MAX_HIDDEN_LAYERS)  # noqa: B009
