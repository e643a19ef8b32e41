"""When to think: gates that look at the policy's :class:`~hybrid.core.Proposal`.

Every thresholded gate plans when its score is *strictly above* the threshold; a score equal to
the threshold keeps the policy's action. Thresholds must be finite and >= 0.
:func:`calibrate` turns a target share of planned steps into a threshold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hybrid.core import Gate, GateDecision, Proposal
from hybrid.errors import ConfigError, InputError


def checked_threshold(threshold: float) -> float:
    """``threshold`` as a float, else :class:`ConfigError` for NaN, inf or a negative value."""
    value = float(threshold)
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"a gate threshold must be finite and >= 0, got {threshold!r}")
    return value


@dataclass(frozen=True)
class DisagreementGate:
    """Plans when the dynamics ensemble disagrees along the imagined trajectory: score = the mean
    over the imagined steps of :attr:`Proposal.disagreement`."""

    threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))

    def decide(self, proposal: Proposal) -> GateDecision:
        score = float(proposal.disagreement.mean())
        return GateDecision(not score <= self.threshold, score)  # a NaN score plans


@dataclass(frozen=True)
class PolicyDisagreementGate:
    """Plans when the policy's heads disagree along the imagined trajectory: score = the mean of
    :attr:`Proposal.action_spread` (needs a policy with heads)."""

    threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))

    def decide(self, proposal: Proposal) -> GateDecision:
        if proposal.action_spread is None:
            raise InputError(
                "PolicyDisagreementGate needs a policy with heads (Proposal.action_spread is None)"
            )
        score = float(proposal.action_spread.mean())
        return GateDecision(not score <= self.threshold, score)


@dataclass(frozen=True)
class SurpriseGate:
    """Plans when the model mispredicted the last real transition: score =
    :attr:`Proposal.surprise` (0 at an episode's first step, where there is none)."""

    threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))

    def decide(self, proposal: Proposal) -> GateDecision:
        score = 0.0 if proposal.surprise is None else float(proposal.surprise)
        return GateDecision(not score <= self.threshold, score)


@dataclass(frozen=True)
class ValueDisagreementGate:
    """Plans when the value members disagree along the imagined trajectory (AOP's signal:
    where the value is unsure, the policy's long-term outcome is): score = the mean over the
    imagined states of the std over members of :attr:`Proposal.values` (needs a value)."""

    threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))

    def decide(self, proposal: Proposal) -> GateDecision:
        if proposal.values is None:
            raise InputError("ValueDisagreementGate needs an agent with a value (Proposal.values is None)")
        score = float(proposal.values.std(dim=1, unbiased=False).mean())
        return GateDecision(not score <= self.threshold, score)  # a NaN score plans


SIGNALS: dict[str, type] = {
    "disagreement": DisagreementGate,
    "policy_disagreement": PolicyDisagreementGate,
    "surprise": SurpriseGate,
    "value_disagreement": ValueDisagreementGate,
}
"""The gate-signal registry: name -> a gate class built as ``cls(threshold)`` that plans when
its score is above the threshold. Read by :func:`make_gate`, ``hybrid-train --gate``,
``hybrid-eval --gates``, the record, the sweep and the oracle; add to it with
:func:`register_signal`."""

FIXED_GATES = ("random", "always", "never")
"""The gates that read no signal."""


def register_signal(name: str, gate: type) -> None:
    """Make ``gate`` (a class: ``gate(threshold)`` has ``decide(proposal) -> GateDecision``, its
    score compared with ``threshold``) the signal ``name`` of every part of hybrid. A name already
    taken is refused."""
    if not name or not name.replace("_", "").isalnum() or name in SIGNALS or name in FIXED_GATES:
        raise ConfigError(f"signal name {name!r} must be a new identifier (taken: {', '.join(gate_names())})")
    if not callable(getattr(gate, "decide", None)):
        raise ConfigError(f"a signal's gate needs decide(proposal), {gate!r} has none")
    SIGNALS[name] = gate


def signal_names() -> tuple[str, ...]:
    """The registered gate signals' names."""
    return tuple(SIGNALS)


def gate_names() -> tuple[str, ...]:
    """Every name :func:`make_gate` knows: the signals, then ``random``, ``always``, ``never``."""
    return (*SIGNALS, *FIXED_GATES)


@dataclass
class RandomGate:
    """Plans on a random share ``rate`` of the steps, whatever the proposal (a matched baseline)."""

    rate: float
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0.0 <= self.rate <= 1.0):
            raise ConfigError(f"RandomGate.rate must be in [0, 1], got {self.rate!r}")
        self._rng = np.random.default_rng(self.seed)

    def decide(self, proposal: Proposal) -> GateDecision:
        draw = float(self._rng.random())
        return GateDecision(draw < self.rate, draw)


class AlwaysPlan:
    """Plans on every step (System 2 only)."""

    def decide(self, proposal: Proposal) -> GateDecision:
        return GateDecision(True, 1.0)


class NeverPlan:
    """Never plans (System 1 only)."""

    def decide(self, proposal: Proposal) -> GateDecision:
        return GateDecision(False, 0.0)


def calibrate(scores: Sequence[float] | np.ndarray, target_rate: float) -> float:
    """The threshold at which a share of at most ``target_rate`` of ``scores`` lies strictly above
    it (exactly that share, up to one score, when the scores are distinct): the
    ``floor(target_rate n) + 1``-th largest score. ``target_rate = 1`` gives 0 (every positive
    score plans)."""
    values = np.asarray(scores, dtype=np.float64).reshape(-1)
    if not (math.isfinite(target_rate) and 0.0 <= target_rate <= 1.0):
        raise ConfigError(f"target_rate must be in [0, 1], got {target_rate!r}")
    values = values[np.isfinite(values)]
    if len(values) == 0:
        raise InputError("calibrate needs at least one finite score")
    if target_rate >= 1.0:
        return 0.0
    descending = np.sort(values)[::-1]
    return checked_threshold(max(0.0, descending[math.floor(target_rate * len(descending))]))


def make_gate(name: str, threshold: float | None = None, rate: float | None = None, seed: int = 0) -> Gate:
    """A gate by name (:func:`gate_names`); a signal's gate needs ``threshold``, ``random``
    needs ``rate``."""
    if name in SIGNALS:
        if threshold is None:
            raise ConfigError(f"the {name!r} gate needs a threshold (or calibrate one with a target rate)")
        return SIGNALS[name](threshold)
    if name == "random":
        if rate is None:
            raise ConfigError("the 'random' gate needs a rate")
        return RandomGate(rate, seed)
    if name == "always":
        return AlwaysPlan()
    if name == "never":
        return NeverPlan()
    raise ConfigError(f"unknown gate {name!r}; choose one of {', '.join(gate_names())}")
