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


MAX_PLAN_ROWS = 1_000_000
"""Model rows one plan may spend at most (sequences x steps x members evaluated, an upper bound
computed from the settings before a planner is built): 333x the default iCEM plan (3,000), 33x
the plain CEM it replaced (30,000). Each setting within its own limit can still multiply to
10^11 rows (horizon 1000 x population 100,000 x iterations 1000: hours a plan), so the product
is what is checked. A plan of this many rows of the default 3 x 200 ensemble is about 1.7e11
FLOP: seconds to a minute on one CPU core."""
MAX_PLAN_FLOP = 2 * 10**11
"""Model FLOP one plan may spend at most: its row bound times two FLOP per parameter of one
member (a model that is a ``torch.nn.Module``). 1.2 million rows of the default 3 x 200
ensemble, 125,000 of a 4 x 512 one: the row budget alone let the widest network the limits
allow (4,096 wide, 16 layers) plan for hours."""
MAX_SOLVER_ITERATIONS = 100_000
"""ProxSuite's outer and inner iteration caps (``max_iter``, ``max_iter_in``), each."""
MAX_QP_WORK = 10**10
"""``sqp_iterations x max_iter x max_iter_in x (H A)^2`` at most: a bound on the solver's work
in one plan (each inner iteration is at least quadratic in the ``H A`` condensed variables);
7,400x the default QP planner's (3 x 200 x 100 x 15^2)."""
MAX_STEP_SIZES = 16
"""The QP planner's ``step_sizes`` (each step toward the last QP solution is scored on the model)."""


def check_plan_flops(owner: str, rows: int, model: object) -> None:
    """Raise :class:`ConfigError` unless ``rows`` rows of ``model`` stay within
    :data:`MAX_PLAN_FLOP` (two FLOP per parameter of one member a row; a model that is not a
    ``torch.nn.Module`` is counted by its rows alone)."""
    parameters = getattr(model, "parameters", None)
    members = getattr(model, "ensemble_size", 1)
    if not callable(parameters) or not isinstance(members, int) or members < 1:
        return
    per_row = 2 * sum(p.numel() for p in parameters()) // members
    check_work(owner, f"model FLOP (rows x {per_row:,} FLOP a row)", rows * per_row, MAX_PLAN_FLOP)


def check_work(owner: str, what: str, value: int, maximum: int) -> None:
    """Raise :class:`ConfigError` unless the work ``value`` (a product of settings, described
    by ``what``) is at most ``maximum``."""
    if value > maximum:
        raise ConfigError(
            f"{owner}: {what} = {value:,} is over the work budget of {maximum:,} per plan "
            "(hybrid.models.limits): lower one of those settings"
        )


SEED_LIMIT = 2**63
"""Seeds lie in ``[0, 2^63)``: what a torch generator and numpy accept."""


def check_seed(owner: str, name: str, value: object) -> None:
    """Raise :class:`ConfigError` unless ``value`` is an int (not a bool) in ``[0, 2^63)``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < SEED_LIMIT:
        raise ConfigError(f"{owner}.{name} must be an integer in [0, 2^63), got {shown_number(value)}")


def offset_seed(seed: int, offset: int) -> int:
    """``seed + offset`` wrapped into ``[0, 2^63)`` (the per-round seeds of a run: identical to
    the sum for every seed short of the top of the range)."""
    return (seed + offset) % SEED_LIMIT


def shown_number(value: object) -> str:
    """``value`` for an error message: an integer of up to 40 digits as it is, a longer one by
    its size (Python refuses to print one of over 4,300 digits), anything else by its repr."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"an integer of {value.bit_length()} bits"
    return f"{value!r:.80}"
