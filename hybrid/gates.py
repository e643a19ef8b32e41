"""When to think: gates that look at the policy's :class:`~hybrid.core.Proposal`.

Every thresholded gate plans when its score is *strictly above* the threshold; a score equal to
the threshold keeps the policy's action. Thresholds must be finite and >= 0.
:func:`calibrate` turns a target share of planned steps into a threshold (on the policy's
states), :func:`calibrate_fixed_point` on the gated agent's own states; a
:class:`BudgetedGate` holds any signal to a share online instead, whatever its scale does.
"""

from __future__ import annotations

import inspect
import itertools
import math
import typing
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import gymnasium as gym
import numpy as np
import torch

from hybrid.core import Gate, GateDecision, Proposal, check_registration
from hybrid.errors import ConfigError, InputError
from hybrid.models.benefit import BenefitModel
from hybrid.models.limits import check_seed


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


FEATURE_SIGNALS = ("disagreement", "policy_disagreement", "value_disagreement")
"""The signals a :class:`LearnedGate` may read (those of the imagined trajectory; surprise is
left out: training worlds do not change, so its labels say nothing of it)."""

_LOG_FLOOR = 1e-8
"""Added to a signal's score before its log in :func:`signal_features`."""


def signal_features(proposal: Proposal, signals: Sequence[str]) -> torch.Tensor:
    """A :class:`LearnedGate`'s input: ``log(score + 1e-8)`` of each of ``signals`` (names of
    :data:`FEATURE_SIGNALS`), then the state ``states[0] (S,)`` and the policy's action
    ``actions[0] (A,)`` -> ``(len(signals) + S + A,)`` float64 on the proposal's device."""
    scores = [signal_scorer(name)(proposal) for name in signals]
    logs = torch.log(torch.tensor(scores, dtype=torch.float64).clamp_min(0.0) + _LOG_FLOOR)
    state, action = proposal.states[0].double().cpu(), proposal.actions[0].double().cpu()
    return torch.cat([logs, state, action]).to(proposal.states.device)


@dataclass(frozen=True, eq=False)
class GateFit:
    """What a run fitted for its combined and learned gates (saved with its checkpoints)."""

    scales: dict[str, float] = field(default_factory=dict)
    """Signal name -> its score at the :data:`COMBINED_QUANTILE` of a training round: what the
    combined gate divides that signal's score by."""
    benefit: BenefitModel | None = None
    """The learned gate's network, ``None`` when the run could not fit one."""
    benefit_signals: tuple[str, ...] = ()
    """The signals the learned gate reads, in its feature order."""

    def __post_init__(self) -> None:
        for name, scale in self.scales.items():
            if name not in SIGNALS or not (math.isfinite(scale) and scale > 0.0):
                raise ConfigError(
                    "a combined gate's scale needs a signal's name and a finite value > 0, "
                    f"got {name!r}: {scale!r}"
                )
        unknown = [name for name in self.benefit_signals if name not in FEATURE_SIGNALS]
        if unknown:
            raise ConfigError(f"a learned gate reads only {FEATURE_SIGNALS}, got {unknown}")


COMBINED_QUANTILE = 0.9
"""Each signal in a :class:`CombinedGate` is divided by its score at this quantile of a
training round, so that 1 means "as high as on the top tenth of the steps" for every signal."""


@dataclass(frozen=True)
class CombinedGate:
    """Plans when any signal is unusually high for itself: score = the largest over the signals
    of ``score_i / scale_i`` (each scale the signal's :data:`COMBINED_QUANTILE` in training,
    :attr:`GateFit.scales`). Surprise notices a changed world at once, disagreement where the
    model is unsure: each signal at its own scale, either can make the agent think."""

    threshold: float
    scales: dict[str, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))
        if not self.scales:
            raise ConfigError("a combined gate needs the scales of at least one signal (GateFit.scales)")
        GateFit(scales=self.scales)  # the same checks

    def decide(self, proposal: Proposal) -> GateDecision:
        scores = {name: np.float64(signal_scorer(name)(proposal)) for name in self.scales}
        score = float(combined_scores(scores, self.scales))
        return GateDecision(not score <= self.threshold, score)  # a NaN score plans


def combined_scores(scores: Mapping[str, np.ndarray], scales: Mapping[str, float]) -> np.ndarray:
    """:class:`CombinedGate`'s score from each signal's scores (arrays of one shape, or
    scalars): the largest ``score / scale`` over the signals of ``scales``, NaN where any is."""
    return np.max(np.stack([np.asarray(scores[name]) / scale for name, scale in scales.items()]), axis=0)


@dataclass(frozen=True)
class LearnedGate:
    """Plans where the :class:`~hybrid.models.benefit.BenefitModel` predicts that thinking pays:
    score = ``softplus`` of its prediction in the labels' standard units (monotone in the
    predicted benefit, and >= 0 as a threshold is) on :func:`signal_features`."""

    threshold: float
    model: BenefitModel
    signals: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "threshold", checked_threshold(self.threshold))
        expected = len(self.signals)
        if self.model.feature_size <= expected:
            raise ConfigError(f"a learned gate over {self.signals} needs more than {expected} features")

    def decide(self, proposal: Proposal) -> GateDecision:
        features = signal_features(proposal, self.signals)
        if features.shape[0] != self.model.feature_size:
            raise InputError(
                f"the learned gate reads {self.model.feature_size} features, this proposal gives "
                f"{features.shape[0]} (another env's?)"
            )
        with torch.no_grad():
            score = float(self.model.gate_score(features))
        return GateDecision(not score <= self.threshold, score)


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

FITTED_SIGNALS = ("combined", "learned")
"""The gates that read what a run fitted (:class:`GateFit`): :class:`CombinedGate` and
:class:`LearnedGate`, thresholded like a signal's gate."""

FIXED_GATES = ("random", "always", "never")
"""The gates that read no signal."""


def register_signal(name: str, gate: type, *, replace: bool = False) -> None:
    """Make ``gate`` (a class: ``gate(threshold)`` has ``decide(proposal) -> GateDecision``, its
    score compared with ``threshold``) the signal ``name`` of every part of hybrid. A name already
    taken is refused unless ``replace`` (the fitted and fixed gates' names never are); a gate that
    is not a class, has no ``decide`` or cannot be made from a threshold alone is refused."""
    fixed = (*FITTED_SIGNALS, *FIXED_GATES)
    if name in fixed:
        raise ConfigError(f"the signal name {name!r} is one of hybrid's own gates ({', '.join(fixed)})")
    check_registration("signal", name, gate_names(), replace)
    if not isinstance(gate, type):
        raise ConfigError(f"register_signal({name!r}): pass the gate's class, not a {type(gate).__name__}")
    if not callable(getattr(gate, "decide", None)):
        raise ConfigError(f"a signal's gate needs decide(proposal), {gate!r} has none")
    try:
        inspect.signature(gate).bind(0.0)
    except (TypeError, ValueError) as error:
        raise ConfigError(
            f"register_signal({name!r}): {gate.__name__}(threshold) must work, as make_gate "
            f"calls it ({error})"
        ) from error
    SIGNALS[name] = gate


def signal_names() -> tuple[str, ...]:
    """Every thresholded gate's name: the registered signals, then ``combined`` and ``learned``."""
    return (*SIGNALS, *FITTED_SIGNALS)


def gate_names() -> tuple[str, ...]:
    """Every name :func:`make_gate` knows: :func:`signal_names`, then ``random``, ``always``,
    ``never``."""
    return (*signal_names(), *FIXED_GATES)


@dataclass
class RandomGate:
    """Plans on a random share ``rate`` of the steps, whatever the proposal (a matched baseline)."""

    rate: float
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0.0 <= self.rate <= 1.0):
            raise ConfigError(f"RandomGate.rate must be in [0, 1], got {self.rate!r}")
        check_seed("RandomGate", "seed", self.seed)
        self._rng = np.random.default_rng(self.seed)

    def decide(self, proposal: Proposal) -> GateDecision:
        draw = float(self._rng.random())
        return GateDecision(draw < self.rate, draw)


MAX_BUDGET_STEPS = 1_000_000
"""The longest window, history or cap span a :class:`Budget` takes (a record is untrusted input)."""


BudgetController = Literal["integral", "proportional"]
"""How a :class:`Budget` steers the share (see :attr:`Budget.controller`)."""


@dataclass(frozen=True)
class Budget:
    """What a :class:`BudgetedGate` holds: plan on ``target`` of the steps.

    The realised share over the last ``window`` decisions is kept within ``target +-
    tolerance`` once the window is full (a hard ceiling at ``target + tolerance``, which holds
    on shorter stretches since a reset too, and a controller below it); ``cap = (k, w)`` also
    forbids more than ``k`` plans in any ``w`` consecutive steps, a compute guarantee whatever
    the scores do."""

    target: float
    window: int = 200
    """Decisions the realised share is measured over."""
    tolerance: float = 0.05
    """The ceiling's margin: more than ``target + tolerance`` of any ``window`` decisions never plan."""
    history: int = 100
    """Past scores a new score is ranked among (a short memory follows a shifted distribution)."""
    controller: BudgetController = "integral"
    """How the ranked share that plans follows the budget. ``"integral"``: a quantile ``q``
    (``target`` at the start) that every decision moves by ``step (target - planned)``, so each
    plan lowers it a little and each step without one raises it a little (adaptive conformal
    inference's update, Gibbs and Candes 2021: over ``T`` unblocked decisions the share is
    within ``(1 + step) / (step T)`` of ``target``). ``"proportional"``: the top ``target +
    gain (target - realised)`` of the ranked scores, the realised share over ``window`` (what
    records written before the integral controller hold: at gain 10 it stops planning 2
    points above the target and plans everything 8 below it)."""
    step: float = 0.07
    """The integral controller's step: measured on simulated streams (``python -m
    hybrid.eval.benchmarks.budget``, docs/gates_sweeps.md), 0.07 held every window of 200 within 5
    points of 10, 20 and 30% and picked the top scores more often than gain 10 did."""
    gain: float = 10.0
    """The proportional controller's gain."""
    cap: tuple[int, int] | None = None
    """``(k, w)``: at most ``k`` plans in any ``w`` consecutive decisions (``None``: no cap)."""
    seed: int = 0
    """Seeds the draws that break ties (and decide before :data:`WARMUP` scores are known)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.target) and 0.0 <= self.target <= 1.0):
            raise ConfigError(f"a budget's target share must be in [0, 1], got {self.target!r}")
        check_seed("Budget", "seed", self.seed)
        if not (isinstance(self.window, int) and self.window >= 1 and isinstance(self.history, int)):
            raise ConfigError(
                f"a budget's window and history must be integers >= 1, got {self.window}, {self.history}"
            )
        if not (1 <= self.history <= MAX_BUDGET_STEPS and self.window <= MAX_BUDGET_STEPS):
            raise ConfigError(f"a budget's window and history must be at most {MAX_BUDGET_STEPS}")
        if not (0.0 <= self.tolerance <= 1.0) or not (math.isfinite(self.gain) and self.gain >= 0.0):
            raise ConfigError("a budget needs a tolerance in [0, 1] and a finite gain >= 0")
        if self.controller not in typing.get_args(BudgetController):
            raise ConfigError(
                f"a budget's controller is 'integral' or 'proportional', got {self.controller!r:.40}"
            )
        if not (math.isfinite(self.step) and 0.0 < self.step <= 1.0):
            raise ConfigError(f"a budget's step must be in (0, 1], got {self.step!r}")
        if self.cap is not None:
            k, w = self.cap
            if not (isinstance(k, int) and isinstance(w, int) and 0 <= k <= w and 1 <= w <= MAX_BUDGET_STEPS):
                raise ConfigError(
                    f"a budget's cap (k, w) needs integers 0 <= k <= w, w >= 1, got {self.cap!r}"
                )


WARMUP = 10
"""Scores a :class:`BudgetedGate` must have seen before it ranks; until then it plans at random
on ``target`` of the steps."""

TIE_TOLERANCE = 1e-12
"""Relative difference below which two scores are a tie (rounding, and exact repeats such as a
surprise of 0 at every episode's first step). Scores that differ further are ranked: the drone's
hover scores differ only in the 6th significant digit, and a threshold on them must still rank
them (0.6's drone sweeps, retired for want of a results file: docs/gates_sweeps.md)."""


@dataclass
class BudgetedGate:
    """Any signal's gate held to a planning budget online: a score plans when it ranks in the
    top ``target`` share of the last ``history`` scores (ties broken at random), that share
    corrected by the realised share over the last ``window`` decisions; the :class:`Budget`'s
    ceiling and cap are never exceeded. Unlike a calibrated threshold it keeps its share when
    the scores' scale shifts (a changed world, a new region of the state space).

    It holds state (the recent scores and decisions): one gate per stream of decisions, its
    decisions in the order they are asked for; :meth:`reset` forgets them. A
    :class:`~hybrid.core.StatefulGate`: an agent on a vector env keeps one per env."""

    signal: Gate
    """The gate whose score is ranked (its own threshold is not used)."""
    budget: Budget
    _scores: deque[float] = field(init=False, repr=False)
    _decisions: deque[bool] = field(init=False, repr=False)
    _quantile: float = field(init=False, repr=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not callable(getattr(self.signal, "decide", None)):
            raise ConfigError(f"BudgetedGate needs a gate with decide(proposal), got {self.signal!r}")
        self._rng = np.random.default_rng(self.budget.seed)
        self.reset()

    def reset(self) -> None:
        """Forget the scores and decisions seen (an episode starts); the tie-breaking stream
        goes on, so that every episode does not repeat the last one's draws."""
        budget = self.budget
        self._scores = deque(maxlen=budget.history)
        self._decisions = deque(maxlen=max(budget.window, budget.cap[1] if budget.cap else 1))
        self._quantile = budget.target

    def fresh(self) -> BudgetedGate:
        """A gate of the same signal and budget that has seen nothing (another env's)."""
        return BudgetedGate(self.signal, self.budget)

    @property
    def realised_share(self) -> float:
        """Share of the last ``window`` decisions that planned (NaN before the first)."""
        seen = min(len(self._decisions), self.budget.window)
        return self._plans_in_last(seen) / seen if seen else math.nan

    def _plans_in_last(self, steps: int) -> int:
        """Plans among the last ``steps`` decisions."""
        return sum(itertools.islice(reversed(self._decisions), max(steps, 0)))

    def decide(self, proposal: Proposal) -> GateDecision:
        score = float(self.signal.decide(proposal).score)
        plan = self._wants(score) and self._allowed()
        if math.isfinite(score):
            self._scores.append(score)
        self._decisions.append(plan)
        budget = self.budget
        moved = self._quantile + budget.step * (budget.target - plan)
        # within [-step, 1 + step], where every rank already plans (or none does): a ceiling or
        # cap that blocks a wanted plan must not wind the quantile up
        self._quantile = min(max(moved, -budget.step), 1.0 + budget.step)
        return GateDecision(plan, score)

    def _wants(self, score: float) -> bool:
        """Whether ``score`` ranks in the (corrected) top share of the recent scores."""
        budget, draw = self.budget, float(self._rng.random())
        if math.isnan(score):
            return True  # as every gate: a NaN score plans (if the budget allows)
        if len(self._scores) < WARMUP:
            return draw < budget.target
        recent = np.fromiter(self._scores, dtype=np.float64)
        tied = np.abs(recent - score) <= TIE_TOLERANCE * np.maximum(np.abs(recent), abs(score))
        above = float(np.mean((recent > score) & ~tied))
        rank = above + draw * float(np.mean(tied))  # a random place among the ties
        if budget.controller == "integral":
            return rank < self._quantile
        share = self.realised_share if self._decisions else budget.target
        return rank < budget.target + budget.gain * (budget.target - share)

    def _allowed(self) -> bool:
        """Whether one more plan keeps the ceiling and the cap (at most ``k`` of any ``w``
        steps), this step included. The ceiling: at most ``target + tolerance`` of the last
        ``window`` decisions, and of every stretch since :meth:`reset` while fewer have been
        made (an episode shorter than the window keeps the share too; its first decision may
        always plan when ``target > 0``)."""
        budget = self.budget
        span = min(len(self._decisions) + 1, budget.window)
        most = math.floor((budget.target + budget.tolerance) * span + 1e-9) or int(budget.target > 0)
        limits = [(span, most)]
        if budget.cap is not None:
            limits.append((budget.cap[1], budget.cap[0]))
        return all(self._plans_in_last(span - 1) + 1 <= most for span, most in limits)


def _needed(part: torch.Tensor | None, gate: str, name: str, fix: str) -> torch.Tensor:
    """``part`` of a proposal that ``gate`` reads, else :class:`InputError` naming the ``fix``."""
    if part is None:
        raise InputError(f"{gate} needs the proposal's {name}: give the agent what it needs, {fix}")
    return part


@dataclass
class ConstraintGate:
    """The safety gate: plans when the policy's imagined trajectory comes within ``margin`` of
    a constraint on its worst member (the smallest :attr:`Proposal.constraint_margin` along
    the horizon is below ``margin``, or not a number), and otherwise asks ``otherwise`` (an
    uncertainty gate, so that an unsure model plans too; ``None``: keep the policy). The score
    is that smallest margin (in the constraint outputs' units; a rate bound's in the action's).
    A stateful ``otherwise`` (a :class:`BudgetedGate`) sees only the steps this gate leaves to
    it, and resets with it.

    Needs an agent under constraints (:meth:`~hybrid.agent.HybridAgent.constrain`)."""

    margin: float
    otherwise: Gate | None = None

    def __post_init__(self) -> None:
        self.margin = checked_threshold(self.margin)

    def decide(self, proposal: Proposal) -> GateDecision:
        margins = _needed(
            proposal.constraint_margin, "ConstraintGate", "constraint_margin", "agent.constrain(...)"
        )
        nearest = float(margins.min()) if margins.numel() else math.inf
        if not nearest >= self.margin:  # NaN plans
            return GateDecision(True, nearest)
        if self.otherwise is not None and self.otherwise.decide(proposal).use_planner:
            return GateDecision(True, nearest)
        return GateDecision(False, nearest)

    def reset(self) -> None:
        """Reset ``otherwise`` where it keeps state (a budget)."""
        reset = getattr(self.otherwise, "reset", None)
        if callable(reset):
            reset()

    def fresh(self) -> ConstraintGate:
        """The same gate whose ``otherwise`` has seen nothing."""
        fresh = getattr(self.otherwise, "fresh", None)
        return ConstraintGate(self.margin, fresh() if callable(fresh) else self.otherwise)


@dataclass(frozen=True)
class TaskRewardGate:
    """Plans when the policy's imagined trajectory earns too little under a task given at run
    time: the score is the mean of :attr:`Proposal.task_rewards`, and the gate plans when it is
    below ``floor`` (or not a number). Needs an agent given a task
    (:meth:`~hybrid.agent.HybridAgent.set_task`) whose reward is known."""

    floor: float

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.floor)):
            raise ConfigError(f"TaskRewardGate.floor must be finite, got {self.floor!r}")

    def decide(self, proposal: Proposal) -> GateDecision:
        rewards = _needed(proposal.task_rewards, "TaskRewardGate", "task_rewards", "agent.set_task(...)")
        score = float(rewards.mean())
        return GateDecision(not score >= self.floor, score)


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


@dataclass(frozen=True)
class FixedPoint:
    """The result of :func:`calibrate_fixed_point`."""

    threshold: float
    """The threshold whose realised share came closest to the target."""
    share: float
    """The gated agent's realised planner share at :attr:`threshold`."""
    thresholds: tuple[float, ...]
    """Every threshold tried, in order (the first is the one given)."""
    shares: tuple[float, ...]
    """The realised share at each."""
    converged: bool
    """Whether a share came within the tolerance of the target."""


Play = Callable[[float], tuple[np.ndarray, np.ndarray]]
"""``threshold -> (scores (n,), planned (n,))``: the gated agent's own steps at that threshold
(its gate signal's score and whether it planned, per step)."""


def calibrate_fixed_point(
    play: Play, target_rate: float, threshold: float, *, iterations: int = 8, tolerance: float = 0.02
) -> FixedPoint:
    """A threshold calibrated on the states the *gated* agent visits, not the policy's alone.

    Planning moves an env to states the policy never reaches (a balanced pole, a pendulum that
    swung up sooner), so a threshold calibrated on policy-only scores plans on another share
    than its target. Starting from ``threshold``, each iteration plays the gated agent and
    calibrates the next threshold on its own scores (:func:`calibrate`), until the realised
    share is within ``tolerance`` of ``target_rate`` (moving at least a factor 2 each time, so
    that a target far away is bracketed in a few plays); once two thresholds bracket the target,
    the next is their geometric mean (a bisection that cannot oscillate). At most
    ``iterations`` plays."""
    if not (math.isfinite(target_rate) and 0.0 <= target_rate <= 1.0):
        raise ConfigError(f"target_rate must be in [0, 1], got {target_rate!r}")
    if iterations < 1 or not 0.0 <= tolerance <= 1.0:
        raise ConfigError(f"iterations >= 1 and a tolerance in [0, 1], got {iterations}, {tolerance}")
    thresholds: list[float] = []
    shares: list[float] = []
    current = checked_threshold(threshold)
    below: float | None = None  # the highest threshold seen planning more than the target
    above: float | None = None  # the lowest threshold seen planning less
    for _ in range(iterations):
        scores, planned = play(current)
        share = float(np.mean(planned)) if len(planned) else 0.0
        thresholds.append(current)
        shares.append(share)
        if abs(share - target_rate) <= tolerance:
            break
        if share > target_rate:
            below = current if below is None else max(below, current)
        else:
            above = current if above is None else min(above, current)
        if below is not None and above is not None and below < above:
            current = math.sqrt(max(below, 1e-300) * above) if below > 0.0 else above / 2.0
        else:  # the gated agent's own quantile, at least a factor 2 on: bracket the target fast
            quantile = calibrate(scores, target_rate)
            current = max(quantile, 2.0 * current) if share > target_rate else min(quantile, current / 2.0)
    best = int(np.argmin([abs(share - target_rate) for share in shares]))
    return FixedPoint(
        thresholds[best],
        shares[best],
        tuple(thresholds),
        tuple(shares),
        abs(shares[best] - target_rate) <= tolerance,
    )


CALIBRATION_TOLERANCE = 0.02
"""How close to its target a default calibration places the share: ``hybrid-train`` and
``hybrid-eval`` calibrate on :func:`calibration_episodes` of the target at this tolerance."""

UNKNOWN_EPISODE_STEPS = 1000
"""The episode length :func:`episode_steps` assumes for an env without a time limit."""


def episode_steps(env: gym.Env) -> int:
    """The length of ``env``'s episodes: its time limit (the spec's ``max_episode_steps``), else
    :data:`UNKNOWN_EPISODE_STEPS`."""
    spec = env.spec
    limit = spec.max_episode_steps if spec is not None else None
    return int(limit) if limit else UNKNOWN_EPISODE_STEPS


def calibration_episodes(target_rate: float, tolerance: float, episode_steps: int, least: int = 5) -> int:
    """Episodes to calibrate a share on: enough steps that the binomial standard error of a
    share at ``target_rate`` is at most ``tolerance / 2`` (``n >= 4 p (1 - p) / tolerance^2``;
    steps within an episode are correlated, so this is a floor), in episodes of
    ``episode_steps``, and never fewer than ``least`` start states."""
    if not (0.0 < tolerance <= 1.0 and episode_steps >= 1):
        raise ConfigError(f"a tolerance in (0, 1] and episode_steps >= 1, got {tolerance}, {episode_steps}")
    steps = 4.0 * target_rate * (1.0 - target_rate) / tolerance**2
    return max(least, math.ceil(steps / episode_steps - 1e-9))


def signal_scorer(name: str, fit: GateFit | None = None) -> Callable[[Proposal], float]:
    """``proposal -> score`` of the signal ``name`` (a registered signal, or ``combined`` /
    ``learned`` with the run's ``fit``): what its gate compares with its threshold. The
    registry's contract is a gate class, so the score is its gate's at threshold 0 (a
    registered signal's class is called directly: the combined and learned gates call this on
    every decision)."""
    gate = SIGNALS[name](0.0) if name in SIGNALS else make_gate(name, threshold=0.0, fit=fit)
    return lambda proposal: gate.decide(proposal).score


def scorable_signals(policy_heads: bool, has_value: bool, fit: GateFit | None = None) -> tuple[str, ...]:
    """The names of :func:`signal_names` an agent can score: the policy heads' spread needs
    several heads, the value's spread a value, ``combined`` and ``learned`` what ``fit`` holds."""
    present = {
        "policy_disagreement": policy_heads,
        "value_disagreement": has_value,
        "combined": fit is not None and bool(fit.scales),
        "learned": fit is not None and fit.benefit is not None,
    }
    return tuple(name for name in signal_names() if present.get(name, True))


def make_gate(
    name: str,
    threshold: float | None = None,
    rate: float | None = None,
    seed: int = 0,
    budget: Budget | None = None,
    fit: GateFit | None = None,
) -> Gate:
    """A gate by name (:func:`gate_names`); a signal's gate needs ``threshold``, ``random``
    needs ``rate``, ``combined`` and ``learned`` also the run's ``fit``; with a ``budget``, the
    signal's gate inside a :class:`BudgetedGate` (which needs no threshold)."""
    if budget is not None:
        if name not in signal_names():
            raise ConfigError(f"a budget holds a signal's gate ({', '.join(signal_names())}), not {name!r}")
        return BudgetedGate(make_gate(name, threshold if threshold is not None else 0.0, fit=fit), budget)
    if name in signal_names():
        if threshold is None:
            raise ConfigError(f"the {name!r} gate needs a threshold (or calibrate one with a target rate)")
        if name in SIGNALS:
            return SIGNALS[name](threshold)
        return _fitted_gate(name, threshold, fit)
    if name == "random":
        if rate is None:
            raise ConfigError("the 'random' gate needs a rate")
        return RandomGate(rate, seed)
    if name == "always":
        return AlwaysPlan()
    if name == "never":
        return NeverPlan()
    raise ConfigError(f"unknown gate {name!r}; choose one of {', '.join(gate_names())}")


def _fitted_gate(name: str, threshold: float, fit: GateFit | None) -> Gate:
    """The ``combined`` or ``learned`` gate from a run's :class:`GateFit`."""
    advice = "train the run with hybrid >= 0.5 (hybrid-train fits both every round)"
    if name == "combined":
        if fit is None or not fit.scales:
            raise ConfigError(f"the combined gate needs the run's signal scales (GateFit.scales): {advice}")
        return CombinedGate(threshold, fit.scales)
    if fit is None or fit.benefit is None:
        raise ConfigError(
            f"the learned gate needs the run's benefit model (GateFit.benefit): {advice}, with at "
            "least BenefitFitConfig.least_states labelled states"
        )
    return LearnedGate(threshold, fit.benefit, fit.benefit_signals)
