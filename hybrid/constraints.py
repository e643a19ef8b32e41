"""Constraints given at run time, which the policy never saw and System 2 enforces.

A :class:`Constraints` is the primer's output box ``y_min <= C s' + D a <= y_max`` on each
transition ``(s, a) -> s'`` (``C (p, S)``, ``D (p, A)``: a row with ``D = 0`` bounds the state
the action leads to, a row with ``C = 0`` the action), plus optional nonlinear state functions
``g(s') <= 0`` written in torch, plus the primer's rate bounds ``du_min <= a_t - a_{t-1} <=
du_max`` between consecutive actions of an episode (``(A,)``, the action's units per step; an
episode's first action has no predecessor and is not rate-bounded). A bound of ``None`` (``inf``
in code) leaves that side open.

**Rates.** ``du_min <= 0 <= du_max`` is required, so holding the previous action is always
rate-feasible: a rate bound alone can always be kept, and :meth:`Constraints.rate_limited`
keeps it (each action clipped into its predecessor's rate box and the action box, step by
step). Every function on rates takes ``previous (..., A)``, the action applied before the
sequence, with NaN (or ``None``) where there was none.

**Which states it covers.** The transition's *next* state: the current one cannot be changed
by the action taken now, so a violation there is not one the agent could have kept; the env
runner counts a step as violating when its ``(next_obs, action)`` breaks a bound.

Every function takes ``next_obs (..., S)`` and ``action (..., A)`` with any leading batch dims
and returns ``(...)``:

- :meth:`Constraints.violation`: the summed amounts by which the bounds are broken (0 exactly
  when every bound holds), in the outputs' units; a transition is *feasible* when it is at most
  :attr:`Constraints.tolerance` (a plan that rides a bound exactly is not broken by the float32
  rounding of its action), and the episode runner counts the steps above it;
- :meth:`Constraints.margin`: the smallest distance to a bound (negative when one is broken),
  what the safety gate (:class:`hybrid.gates.ConstraintGate`) thresholds.

Named sets for the suite's envs are in :data:`hybrid.constraint_sets.CONSTRAINT_SETS`
(``hybrid-eval --constraint NAME``); ``register_constraints`` there adds yours.
:meth:`Constraints.to_record` and :func:`constraints_from_record` store a set as JSON and read
one back as untrusted input (a saved agent's set, and a run's trained under one:
``hybrid-train --constraint NAME``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from hybrid.errors import ConfigError

Objective = Literal["planner", "filter"]
"""What a planner under constraints ranks the feasible sequences by: ``"planner"`` the return,
``"filter"`` the closeness of the first action to the policy's (``CEMPlanner.constrain``)."""

StateFunction = Callable[[Tensor], Tensor]
"""``next_obs (..., S) -> (...)``: a constraint ``g(s') <= 0``."""

MAX_OUTPUTS = 1_000
"""The most constrained outputs ``p`` a set may have (a record with more is refused)."""


@dataclass(frozen=True, eq=False)
class Constraints:
    """``y_min <= C s' + D a <= y_max`` and ``g(s') <= 0`` on every transition (module docstring).

    Args:
        output_matrix: ``C (p, S)``.
        feedthrough: ``D (p, A)``; ``None`` is zeros (state constraints only).
        y_min, y_max: ``(p,)`` bounds, ``-inf`` / ``inf`` (or ``None`` in a record) for an open side.
            ``p = 0`` (``output_matrix`` of shape ``(0, S)``) for a set of rate bounds only.
        state_functions: ``g_i(s') <= 0`` in torch (a set with them cannot be stored in a record).
        name: what tables and records call the set.
        tolerance: the violation a feasible transition may have (the outputs' units, >= 0).
        termination_violation: what a planner counts for an episode end its model predicts
            within the horizon, on top of that transition's own violation: ``inf`` (the
            default) ranks every sequence that ends the episode after every one that does not
            (a fall is the worst violation: else ending the episode early would be the cheapest
            way to stop violating); ``0`` for an env whose episode ends in a goal.
        du_min, du_max: ``(A,)`` (or scalar) bounds on ``a_t - a_{t-1}``, ``du_min <= 0 <=
            du_max``; ``None`` (both): no rate bound.
    """

    output_matrix: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    feedthrough: np.ndarray | None = None
    state_functions: tuple[StateFunction, ...] = ()
    name: str = "custom"
    tolerance: float = 1e-6
    termination_violation: float = math.inf
    du_min: np.ndarray | None = None
    du_max: np.ndarray | None = None
    _tensors: dict[tuple[torch.device, torch.dtype], tuple[Tensor, Tensor | None, Tensor, Tensor]] = field(
        default_factory=dict, init=False, repr=False
    )

    def __post_init__(self) -> None:
        C = _matrix("output_matrix", self.output_matrix)
        p, _ = C.shape
        rated = self.du_min is not None or self.du_max is not None
        if not (0 if rated else 1) <= p <= MAX_OUTPUTS:
            raise ConfigError(
                f"output_matrix must have 1 to {MAX_OUTPUTS} rows (0 with rate bounds), got {p}"
            )
        D = np.zeros((p, 0)) if self.feedthrough is None else _matrix("feedthrough", self.feedthrough)
        if self.feedthrough is not None and D.shape[0] != p:
            raise ConfigError(f"feedthrough must have {p} rows (as output_matrix), got {D.shape[0]}")
        low, high = _bounds("y_min", self.y_min, p, -math.inf), _bounds("y_max", self.y_max, p, math.inf)
        crossed = np.flatnonzero(low > high)
        if crossed.size:
            i = int(crossed[0])
            raise ConfigError(f"y_min[{i}] = {low[i]} is above y_max[{i}] = {high[i]}")
        if not all(callable(function) for function in self.state_functions):
            raise ConfigError("state_functions must be functions of next_obs (..., S) -> (...)")
        if isinstance(self.tolerance, bool) or not (
            isinstance(self.tolerance, int | float) and math.isfinite(self.tolerance) and self.tolerance >= 0
        ):
            raise ConfigError(f"tolerance must be a finite number >= 0, got {self.tolerance!r:.50}")
        ended = self.termination_violation
        if isinstance(ended, bool) or not (isinstance(ended, int | float) and ended >= 0):
            raise ConfigError(f"termination_violation must be a number >= 0 (inf allowed), got {ended!r:.50}")
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name must be a non-empty string, got {self.name!r:.100}")
        object.__setattr__(self, "output_matrix", C)
        object.__setattr__(self, "feedthrough", None if self.feedthrough is None else D)
        object.__setattr__(self, "y_min", low)
        object.__setattr__(self, "y_max", high)
        object.__setattr__(self, "state_functions", tuple(self.state_functions))
        if rated:
            size = D.shape[1] if self.feedthrough is not None else None
            du_low, du_high = _rate_bounds(self.du_min, self.du_max, size)
            object.__setattr__(self, "du_min", du_low)
            object.__setattr__(self, "du_max", du_high)

    @property
    def rates(self) -> bool:
        """Whether the set bounds ``a_t - a_{t-1}``."""
        return self.du_min is not None

    @property
    def outputs(self) -> int:
        """``p``, the constrained outputs."""
        return int(self.output_matrix.shape[0])

    def check_sizes(self, observation_size: int, action_size: int) -> None:
        """:class:`ConfigError` unless ``C`` has ``observation_size`` columns and ``D`` (if
        any) ``action_size``."""
        if self.output_matrix.shape[1] != observation_size:
            raise ConfigError(
                f"constraints {self.name!r}: output_matrix has {self.output_matrix.shape[1]} columns, "
                f"the observation has {observation_size} entries"
            )
        if self.feedthrough is not None and self.feedthrough.shape[1] != action_size:
            raise ConfigError(
                f"constraints {self.name!r}: feedthrough has {self.feedthrough.shape[1]} columns, "
                f"the action has {action_size} entries"
            )
        if self.du_min is not None and self.du_min.shape[0] not in (1, action_size):
            raise ConfigError(
                f"constraints {self.name!r}: du_min and du_max have {self.du_min.shape[0]} entries, "
                f"the action has {action_size}"
            )

    def outputs_of(self, next_obs: Tensor, action: Tensor) -> Tensor:
        """``y = C s' + D a``: ``(..., p)``."""
        C, D, _, _ = self._on(next_obs)
        y = next_obs @ C.T
        return y if D is None else y + action.to(next_obs.dtype) @ D.T

    def violation(self, next_obs: Tensor, action: Tensor, previous: Tensor | None = None) -> Tensor:
        """``(...)`` the sum over outputs of how far ``y`` is outside ``[y_min, y_max]``, plus the
        positive parts of every ``g(s')``, plus (with ``previous (..., A)``, the action before
        ``action``) how far ``action - previous`` is outside the rate bounds; exactly 0 when all
        hold, NaN for a NaN state."""
        _, _, low, high = self._on(next_obs)
        y = self.outputs_of(next_obs, action)
        amount = (torch.relu(y - high) + torch.relu(low - y)).sum(dim=-1)
        for function in self.state_functions:
            amount = amount + torch.relu(function(next_obs).to(next_obs.dtype))
        if previous is not None and self.rates:
            step = self.rate_violation(action[..., None, :], previous)
            amount = amount + step.to(amount.dtype)
        return amount

    def rate_steps(self, actions: Tensor, previous: Tensor | None) -> Tensor:
        """``(..., H, A)`` the changes ``a_t - a_{t-1}`` of ``actions (..., H, A)``, the first
        from ``previous (..., A)`` (NaN where there is none, or for ``None``)."""
        first = actions[..., :1, :] - (
            torch.full_like(actions[..., :1, :], math.nan)
            if previous is None
            else previous[..., None, :].to(actions)
        )
        return torch.cat([first, actions[..., 1:, :] - actions[..., :-1, :]], dim=-2)

    def rate_violation(self, actions: Tensor, previous: Tensor | None) -> Tensor:
        """``(...)`` the summed amount by which the changes of ``actions (..., H, A)`` (the first
        from ``previous``, :meth:`rate_steps`) break ``[du_min, du_max]``, each step's within
        :attr:`tolerance` counted 0; zeros for a set without rates. A missing ``previous``
        leaves the first step unbounded."""
        if not self.rates:
            return actions.new_zeros(actions.shape[:-2])
        low, high = self._rate_tensors(actions)
        steps = self.rate_steps(actions, previous)
        amount = (torch.relu(steps - high) + torch.relu(low - steps)).nan_to_num(nan=0.0).sum(dim=-1)
        return torch.where(amount <= self.tolerance, torch.zeros_like(amount), amount).sum(dim=-1)

    def rate_margin(self, actions: Tensor, previous: Tensor | None) -> Tensor:
        """``(..., H)`` each step's smallest distance of ``a_t - a_{t-1}`` to a rate bound
        (negative when broken); ``inf`` for a set without rates and for a first step without
        ``previous``."""
        if not self.rates:
            return torch.full(actions.shape[:-1], math.inf, dtype=actions.dtype, device=actions.device)
        low, high = self._rate_tensors(actions)
        steps = self.rate_steps(actions, previous)
        return torch.minimum(steps - low, high - steps).nan_to_num(nan=math.inf).amin(dim=-1)

    def rate_limited(self, actions: Tensor, previous: Tensor | None, low: Tensor, high: Tensor) -> Tensor:
        """``actions (..., H, A)`` with each action clipped, step by step, into the rate box
        around its predecessor (the first around ``previous``, where known) and then into the
        action box ``[low, high] (A,)``: a sequence that keeps every rate bound (``du_min <= 0
        <= du_max`` and a predecessor inside the box make the two boxes meet). ``actions``
        itself for a set without rates."""
        if not self.rates:
            return actions
        du_low, du_high = self._rate_tensors(actions)
        low, high = low.to(actions), high.to(actions)
        limited, before = [], None if previous is None else previous.to(actions)
        for t in range(actions.shape[-2]):
            action = actions[..., t, :]
            if before is not None:
                known = torch.isfinite(before)
                clipped = torch.minimum(torch.maximum(action, before + du_low), before + du_high)
                action = torch.where(known, clipped, action)
            action = torch.minimum(torch.maximum(action, low), high)
            limited.append(action)
            before = action
        return torch.stack(limited, dim=-2)

    def _rate_tensors(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``(du_min, du_max)`` as tensors of ``like``'s device and dtype."""
        assert self.du_min is not None and self.du_max is not None
        return (
            torch.as_tensor(self.du_min, dtype=like.dtype, device=like.device),
            torch.as_tensor(self.du_max, dtype=like.dtype, device=like.device),
        )

    def feasible_violation(self, next_obs: Tensor, action: Tensor) -> Tensor:
        """:meth:`violation` with every amount within :attr:`tolerance` read as 0 (what planners
        rank: a feasible transition is exactly 0)."""
        amount = self.violation(next_obs, action)
        return torch.where(amount <= self.tolerance, torch.zeros_like(amount), amount)

    def infeasible(self, violation: float) -> str:
        """What a plan's reason says when its predicted ``violation`` is not 0."""
        if math.isinf(violation):
            return (
                f"no sequence kept {self.name!r} on every member without ending the episode: "
                "the best of those that end it"
            )
        return (
            f"no sequence kept {self.name!r} on every member: the least violating "
            f"(predicted violation {violation:.4g})"
        )

    def margin(self, next_obs: Tensor, action: Tensor) -> Tensor:
        """``(...)`` the smallest distance of ``y`` to a bound (``min(y - y_min, y_max - y)``)
        and of every ``g(s')`` to 0 (``-g``): negative when one is broken, ``inf`` for a set
        whose bounds are all open (the rates' is :meth:`rate_margin`)."""
        _, _, low, high = self._on(next_obs)
        y = self.outputs_of(next_obs, action)
        if self.outputs:
            nearest = torch.minimum(y - low, high - y).amin(dim=-1)
        else:  # rate bounds only: no output to be near
            nearest = torch.full(y.shape[:-1], math.inf, dtype=y.dtype, device=y.device)
        for function in self.state_functions:
            nearest = torch.minimum(nearest, -function(next_obs).to(next_obs.dtype))
        return nearest

    def _on(self, like: Tensor) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
        """``(C, D or None, y_min, y_max)`` as tensors of ``like``'s device and dtype (cached)."""
        key = (like.device, like.dtype)
        if key not in self._tensors:

            def tensor(array: np.ndarray) -> Tensor:
                return torch.as_tensor(array, dtype=like.dtype, device=like.device)

            D = None if self.feedthrough is None else tensor(self.feedthrough)
            self._tensors[key] = (tensor(self.output_matrix), D, tensor(self.y_min), tensor(self.y_max))
        return self._tensors[key]

    def to_record(self) -> dict[str, Any]:
        """The set as JSON-ready data (open bounds as ``None``); :class:`ConfigError` for a set
        with state functions, which no record can hold (register the set and store its name)."""
        if self.state_functions:
            raise ConfigError(
                f"constraints {self.name!r} have state functions, which a record cannot hold: "
                "register the set (register_constraints) and refer to it by name"
            )

        def bounds(values: np.ndarray) -> list[float | None]:
            return [float(v) if math.isfinite(v) else None for v in values]

        return {
            "name": self.name,
            "output_matrix": self.output_matrix.tolist(),
            "feedthrough": None if self.feedthrough is None else self.feedthrough.tolist(),
            "y_min": bounds(self.y_min),
            "y_max": bounds(self.y_max),
            "tolerance": float(self.tolerance),
            "termination_violation": None
            if math.isinf(self.termination_violation)
            else float(self.termination_violation),
            "du_min": None if self.du_min is None else bounds(self.du_min),
            "du_max": None if self.du_max is None else bounds(self.du_max),
        }


def constraints_from_record(data: object, observation_size: int, action_size: int) -> Constraints:
    """The :class:`Constraints` of ``data`` (what :meth:`Constraints.to_record` wrote), read as
    untrusted input: :class:`ConfigError` naming the field for a missing or unknown field, a
    matrix of the wrong shape, a NaN or inf entry, a finite bound given as text, or
    ``y_min > y_max``."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"constraints: expected an object, got {type(data).__name__}")
    optional = {"feedthrough", "tolerance", "termination_violation", "du_min", "du_max"}
    fields = {"name", "output_matrix", "y_min", "y_max"} | optional
    unknown, missing = sorted(set(data) - fields), sorted(fields - set(data) - optional)
    if unknown or missing:
        raise ConfigError(f"constraints: unknown fields {unknown}, missing fields {missing}")
    rated = data.get("du_min") is not None or data.get("du_max") is not None
    p = _row_count(data["output_matrix"], rated)
    constraints = Constraints(
        output_matrix=_record_matrix("output_matrix", data["output_matrix"], (p, observation_size)),
        feedthrough=None
        if data.get("feedthrough") is None
        else _record_matrix("feedthrough", data["feedthrough"], (p, action_size)),
        y_min=_record_bounds("y_min", data["y_min"], p, -math.inf),
        y_max=_record_bounds("y_max", data["y_max"], p, math.inf),
        name=str(data["name"])[:200] if isinstance(data["name"], str) else "",
        tolerance=_record_number("tolerance", data.get("tolerance", 1e-6)),
        termination_violation=math.inf
        if data.get("termination_violation") is None
        else _record_number("termination_violation", data["termination_violation"]),
        du_min=_record_rates("du_min", data.get("du_min"), action_size, -math.inf) if rated else None,
        du_max=_record_rates("du_max", data.get("du_max"), action_size, math.inf) if rated else None,
    )
    constraints.check_sizes(observation_size, action_size)
    return constraints


def _record_number(name: str, value: object) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value >= 0)
    ):
        raise ConfigError(f"constraints.{name} must be a finite number >= 0, got {value!r:.50}")
    return float(value)


def _matrix(name: str, value: object) -> np.ndarray:
    try:
        matrix = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{name} must be a matrix of real numbers: {error}") from error
    if matrix.ndim != 2:
        raise ConfigError(f"{name} must be a (rows, columns) matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise ConfigError(f"{name} must be finite")
    return matrix


def _bounds(name: str, value: object, size: int, open_side: float) -> np.ndarray:
    try:
        bounds = np.broadcast_to(np.array(value, dtype=np.float64), (size,)).copy()
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{name} must be a scalar or ({size},) real numbers: {error}") from error
    if np.isnan(bounds).any():
        raise ConfigError(f"{name}[{int(np.flatnonzero(np.isnan(bounds))[0])}] is NaN")
    wrong_side = bounds == -open_side
    if wrong_side.any():
        raise ConfigError(f"{name}[{int(np.flatnonzero(wrong_side)[0])}] = {-open_side}: bounds nothing")
    return bounds


def _row_count(value: object, rated: bool) -> int:
    least = 0 if rated else 1
    if not isinstance(value, list) or not least <= len(value) <= MAX_OUTPUTS:
        raise ConfigError(
            f"constraints.output_matrix must be a list of {least} to {MAX_OUTPUTS} rows"
            + (" (0 only with rate bounds)" if not rated else "")
        )
    return len(value)


def _rate_bounds(du_min: object, du_max: object, size: int | None) -> tuple[np.ndarray, np.ndarray]:
    """``(du_min, du_max)`` as ``(A,)`` float arrays (a scalar broadcast to ``size``, or kept as
    one entry when the size is not known yet), ``du_min <= 0 <= du_max``, a missing side open."""
    arrays = []
    for name, value, open_side in (("du_min", du_min, -math.inf), ("du_max", du_max, math.inf)):
        if value is None:
            value = open_side
        try:
            array = np.atleast_1d(np.array(value, dtype=np.float64))
        except (TypeError, ValueError) as error:
            raise ConfigError(f"{name} must be a scalar or (A,) real numbers: {error}") from error
        if array.ndim != 1 or not 1 <= array.shape[0] <= MAX_OUTPUTS:
            raise ConfigError(f"{name} must be a scalar or a 1-D array, got shape {array.shape}")
        if np.isnan(array).any():
            raise ConfigError(f"{name}[{int(np.flatnonzero(np.isnan(array))[0])}] is NaN")
        arrays.append(array)
    low, high = np.broadcast_arrays(*arrays)
    if size is not None and low.shape[0] == 1:
        low, high = np.full(size, low[0]), np.full(size, high[0])
    wrong = np.flatnonzero((low > 0) | (high < 0))
    if wrong.size:
        i = int(wrong[0])
        raise ConfigError(
            f"du_min[{i}] = {low[i]} and du_max[{i}] = {high[i]} must satisfy du_min <= 0 <= du_max "
            "(holding the previous action must keep the rate bounds)"
        )
    return low.copy(), high.copy()


def _record_matrix(name: str, value: object, shape: tuple[int, int]) -> np.ndarray:
    rows = value if isinstance(value, list) else None
    if (
        rows is None
        or len(rows) != shape[0]
        or any(not isinstance(row, list) or len(row) != shape[1] for row in rows)
    ):
        raise ConfigError(f"constraints.{name} must be {shape[0]} rows of {shape[1]} numbers")
    for i, row in enumerate(rows):
        for j, entry in enumerate(row):
            if isinstance(entry, bool) or not isinstance(entry, int | float) or not math.isfinite(entry):
                raise ConfigError(f"constraints.{name}[{i}][{j}] must be a finite number, got {entry!r:.50}")
    return np.array(rows, dtype=np.float64).reshape(shape)


def _record_rates(name: str, value: object, size: int, open_side: float) -> np.ndarray:
    """A record's rate bound: ``null`` (that side open), or a list of 1 or ``size`` entries."""
    if value is None:
        return np.full(size, open_side)
    entries = len(value) if isinstance(value, list) and len(value) == 1 else size
    return _record_bounds(name, value, entries, open_side)


def _record_bounds(name: str, value: object, size: int, open_side: float) -> np.ndarray:
    if not isinstance(value, list) or len(value) != size:
        raise ConfigError(f"constraints.{name} must be a list of {size} numbers or nulls")
    bounds = np.empty(size)
    for i, entry in enumerate(value):
        if entry is None:
            bounds[i] = open_side
        elif isinstance(entry, bool) or not isinstance(entry, int | float) or not math.isfinite(entry):
            raise ConfigError(f"constraints.{name}[{i}] must be a finite number or null, got {entry!r:.50}")
        else:
            bounds[i] = float(entry)
    return bounds
