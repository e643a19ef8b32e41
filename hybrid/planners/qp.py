"""The mission's "ProxSuite QP on a linearisation": sequential QP on the learned model, in
multiple shooting.

Each iteration, around a nominal action sequence ``U_bar (H, A)`` and states ``x_bar (H, S)``
where it is linearised (not necessarily a rollout of ``U_bar``: multiple shooting lets each
stage's linearisation point be its own):

1. **Linearise** the ensemble-mean dynamics ``f(x, u) = mean_e f_e(x, u)`` at every
   ``(x_bar_t, u_bar_t)`` in one batched call: in forward mode where the model has
   ``mean_jacobian`` (:meth:`~hybrid.models.dynamics.EnsembleDynamics.mean_jacobian`: the
   ``S + A`` tangents as extra rows of one pass), else one reverse pass over ``S`` copies of
   the rows (:func:`row_jacobians`): ``x_{t+1} ~ A_t x_t + B_t u_t + c_t`` with
   ``c_t = f(x_bar_t, u_bar_t) - A_t x_bar_t - B_t u_bar_t``, so a defect between
   ``f(x_bar_t, u_bar_t)`` and ``x_bar_{t+1}`` enters the QP through ``c_t``.
2. **Quadratise** the stage cost ``l_t(z) = -discount^t r(x, u, f(x, u))`` in ``z = (x, u)``
   (one call on ``S + A`` copies and two reverse passes, :func:`row_hessians`): gradient
   ``g_t`` and Hessian ``W_t``, projected onto the positive semi-definite cone (negative
   eigenvalues set to zero) plus ``regularization * I``, a proximal term that keeps the step
   near the nominal where the model is trusted.
3. **Solve** the time-varying condensed QP of :class:`~hybrid.mpc.LinearMPC` from the observed
   ``x_0`` with outputs ``y_t = z_t`` (``C = [I; 0]``, ``D = [0; I]``), ``Q_t = W_t / 2`` and
   reference ``r_t = z_bar_t - W_t^{-1} g_t`` (so ``(y - r)^T Q (y - r)`` is the quadratic
   model up to a constant), action bounds in ProxSuite's box. Its solution ``U_k`` and the
   states the linearisation predicts for it are the next iteration's nominal: no model call
   between iterations (Gauss-Newton SQP with full steps; at a fixed point the states are a
   rollout of the actions on the ensemble mean and the plan is a KKT point of the model's
   problem).

The iterations stop after ``sqp_iterations`` or when a QP moves no action by more than
``relative_tolerance`` times ``1 + max |U|``. Then **one scoring on the model** (the
:class:`~hybrid.planners.rollout.TrajectoryScorer`, one call per horizon step for every
candidate) picks the plan among the known sequences (the proposal, the previous plan shifted
by one), every iterate ``U_k``, and the steps ``U_0 + alpha (U_K - U_0)`` from the first
nominal toward the last iterate: the plan is never predicted worse than the proposal or the
warm start, and a QP that overshoots on a rough model costs only its candidate. A single-shooting SQP that
rolled out and line-searched every iterate (hybrid <= 0.9) spent ``H`` sequential model calls
per iteration for the same returns (docs/results_speed.md).

The first nominal is the proposal, linearised along its imagined states, else the previous plan
shifted by one along its path shifted (the plan's linear prediction, kept with it), else the box
middle along a rollout on the ensemble mean.

With a value ``V`` (:class:`~hybrid.core.ValueFunction`), the terminal cost ``-gamma^H V(x_H)``
is quadratised at the nominal ``x_bar_H`` (its gradient and Hessian by autograd, the
Hessian projected onto the PSD cone) and carried onto the last stage's ``z_{H-1}`` through
``x_H ~ J_{H-1} z_{H-1} + c``: ``W_{H-1} += J^T W_V J``, ``g_{H-1} += J^T g_V``. The scoring
uses the same terminal value (``hybrid.planners.rollout``).

When the first QP fails (non-finite linearisation, solver status other than solved) the plan
falls back like ``LinearMPC``: previous plan shifted, else the proposal, else the box middle,
with ``ok=False`` and the reason.
"""

from __future__ import annotations

import math
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.constraints import Constraints, Objective
from hybrid.core import DynamicsModel, Plan, Proposal, Task, ValueFunction
from hybrid.errors import ConfigError
from hybrid.models.limits import (
    MAX_HORIZON,
    MAX_ITERATIONS,
    MAX_PLAN_ROWS,
    MAX_QP_WORK,
    MAX_STEP_SIZES,
    check_count,
    check_plan_flops,
    check_work,
)
from hybrid.mpc import LinearModel, LinearMPC, QPSettings
from hybrid.mpc.condensing import CondensedQP
from hybrid.planners.common import (
    SequenceMemory,
    batch_proposals,
    batch_rows,
    first_action_distance,
    policy_first_actions,
    previous_actions,
    validated_batch,
    validated_obs,
)
from hybrid.planners.qp_constraints import ConstraintRows, constraint_rows, rate_rows, solve_soft
from hybrid.planners.rollout import Propagation, TrajectoryScorer


@dataclass(frozen=True)
class QPPlannerConfig:
    """Settings of :class:`QPPlanner`."""

    horizon: int = 15
    """Planned steps ``H``."""
    sqp_iterations: int = 2
    """Linearise-and-solve rounds per plan (before the one scoring). 2 since 0.13: on the front
    of ``hybrid.eval.benchmarks.pareto`` (Pendulum-v1 and the drone at ``H = 15``, 10 episodes
    each, docs/results_qp_rounds.md) 1, 2 and 3 rounds return the same within 0.2, so the third
    round, 27% of the plan's model rows, bought nothing; two rather than one, so that a plan
    under constraints or a value is linearised again at the QP's own solution."""
    step_sizes: tuple[float, ...] = (1.0, 0.5, 0.25)
    """Steps ``alpha`` from the first nominal toward the last QP solution scored with the other
    candidates (``alpha = 1`` is that solution, always scored)."""
    regularization: float = 1e-6
    """``rho``: added to the projected stage Hessians (a proximal pull toward the nominal)."""
    relative_tolerance: float = 1e-7
    """Stop iterating when a QP moves no action by more than this times ``1 + max |U|``."""
    propagation: Propagation = "all"
    """How the final scoring rolls sequences out on the ensemble (see ``hybrid.planners.rollout``)."""
    discount: float = 1.0
    """Per-step reward discount (with a value: its ``gamma``, see ``hybrid.planners.rollout``)."""
    value_pessimism: float = 0.0
    """``kappa``: the terminal value is the value members' ``mean - kappa std`` (with a value)."""
    time_budget_ms: float | None = None
    """Wall-clock budget per plan, checked between iterations and inside every rollout."""
    settings: QPSettings = field(default_factory=QPSettings)
    """ProxSuite tolerances and iteration caps of each QP."""
    constraint_penalty: float = 1e4
    """Under constraints (:meth:`QPPlanner.constrain`): the exact l1 penalty per unit of
    violation of the linearised constraints (``hybrid.planners.qp_constraints``); it must
    exceed their multipliers for a feasible linearisation to be solved as the hard problem."""
    constraint_tightening: float = 0.0
    """``kappa``: under constraints, each output's bounds at step ``t`` move inward by ``kappa``
    times the members' standard deviation of that output at the stage's linearisation point, so
    that the mean model's QP keeps a margin where the members disagree (0: the bounds as given;
    an interval that closes holds the output at its middle). The final scoring still ranks by
    the bounds as given, on the worst member."""
    filter_weight: float = 1e3
    """Under constraints with the filter objective (``constrain(..., "filter")``): the weight
    of ``||(u_0 - u_policy) / half_range||^2`` added to each QP's cost, so that its iterate is
    the least change of the policy's first action the linearisation keeps feasible (the task's
    cost, far smaller, picks the rest of the sequence)."""

    def __post_init__(self) -> None:
        for name, maximum in (("horizon", MAX_HORIZON), ("sqp_iterations", MAX_ITERATIONS)):
            check_count("QPPlannerConfig", name, getattr(self, name), maximum)
        if not 0 < len(self.step_sizes) <= MAX_STEP_SIZES or not all(
            math.isfinite(a) and 0.0 < a <= 1.0 for a in self.step_sizes
        ):
            raise ConfigError(
                f"step_sizes must be 1 to {MAX_STEP_SIZES} values in (0, 1], got {self.step_sizes!r:.200}"
            )
        if not (math.isfinite(self.regularization) and self.regularization > 0.0):
            raise ConfigError(f"regularization must be finite and > 0, got {self.regularization}")
        if not (math.isfinite(self.relative_tolerance) and self.relative_tolerance >= 0.0):
            raise ConfigError(f"relative_tolerance must be finite and >= 0, got {self.relative_tolerance}")
        if not (math.isfinite(self.value_pessimism) and self.value_pessimism >= 0.0):
            raise ConfigError(f"value_pessimism must be finite and >= 0, got {self.value_pessimism}")
        if not (math.isfinite(self.constraint_penalty) and self.constraint_penalty > 0.0):
            raise ConfigError(f"constraint_penalty must be finite and > 0, got {self.constraint_penalty}")
        if not (math.isfinite(self.constraint_tightening) and self.constraint_tightening >= 0.0):
            raise ConfigError(
                f"constraint_tightening must be finite and >= 0, got {self.constraint_tightening}"
            )
        if not (math.isfinite(self.filter_weight) and self.filter_weight > 0.0):
            raise ConfigError(f"filter_weight must be finite and > 0, got {self.filter_weight}")
        if self.time_budget_ms is not None and not (
            math.isfinite(self.time_budget_ms) and self.time_budget_ms > 0
        ):
            raise ConfigError(f"time_budget_ms must be finite and > 0 or None, got {self.time_budget_ms}")


@dataclass(frozen=True)
class LocalModel:
    """The linear-quadratic model of one SQP iteration, over ``H`` steps."""

    states: np.ndarray
    """``(H, S)`` the nominal states ``x_bar_0 .. x_bar_{H-1}``."""
    A: np.ndarray
    """``(H, S, S)``"""
    B: np.ndarray
    """``(H, S, A)``"""
    c: np.ndarray
    """``(H, S)``"""
    hessian: np.ndarray
    """``(H, S + A, S + A)`` stage-cost Hessians, before the PSD projection."""
    gradient: np.ndarray
    """``(H, S + A)`` stage-cost gradients."""
    output_spread: np.ndarray | None = None
    """``(H, p)`` the members' standard deviation of each constrained output ``C x_{t+1} + D
    u_t`` at the stages (with constraints and :attr:`QPPlannerConfig.constraint_tightening`),
    else ``None``."""


def row_jacobians(
    function: Callable[[Tensor], Tensor], rows: Tensor, outputs: int = 1, create_graph: bool = False
) -> tuple[Tensor, Tensor]:
    """Jacobians ``(T, m, n)`` and values ``(T, m)`` of a row-wise ``function: (T, n) -> (T, m)``
    with ``m = outputs``.

    One call of ``function`` and one reverse pass for all ``T`` rows and ``m`` outputs:
    ``function`` runs on the rows repeated ``m`` times, ``(m T, n)``, and the reverse pass is
    of the sum of output ``j`` over the ``j``-th copy. Row ``t`` of the output depends only on
    row ``t`` of the input, so that copy's gradient holds every row's ``j``-th Jacobian row.
    (The numbers of ``torch.func.jacrev`` of each row, tested; a reverse pass per output, or
    ``torch.func``'s vmapped passes, cost a call each, and on the planner's small rows a call's
    dispatch is what costs.) With ``create_graph`` the result is differentiable again (for
    :func:`row_hessians`). Works inside ``torch.no_grad``.
    """
    T, m = rows.shape[0], outputs
    with torch.enable_grad():
        probe = rows if create_graph and rows.requires_grad else rows.detach().requires_grad_(True)
        copies = probe if m == 1 else probe.repeat(m, 1)  # copy j answers for output j
        every = function(copies)
        if every.shape != (m * T, m):
            raise ValueError(f"function gave {tuple(every.shape)} for {m * T} rows, not ({m * T}, {m})")
        values = every[:T]
        if not every.requires_grad:  # constant in the rows (e.g. the gradient of a linear cost)
            zeros = torch.zeros(T, m, rows.shape[1], dtype=values.dtype, device=values.device)
            return zeros, values.detach()
        diagonal = every.reshape(m, T, m).diagonal(dim1=0, dim2=2)  # (T, m): output j of copy j
        (gradient,) = torch.autograd.grad(
            diagonal.sum(), copies, create_graph=create_graph, materialize_grads=True
        )
        jacobians = gradient.reshape(m, T, -1).transpose(0, 1)  # (T, m, n)
    return jacobians, values if create_graph else values.detach()


def row_hessians(cost: Callable[[Tensor], Tensor], rows: Tensor) -> tuple[Tensor, Tensor]:
    """Hessians ``(T, n, n)`` and gradients ``(T, n)`` of a row-wise scalar ``cost: (T, n) -> (T, 1)``:
    :func:`row_jacobians` of the gradient, one call of ``cost`` on ``n T`` rows and two
    reverse passes."""

    def gradients(x: Tensor) -> Tensor:
        return row_jacobians(cost, x, create_graph=True)[0][:, 0, :]

    return row_jacobians(gradients, rows, outputs=rows.shape[1])


class QPPlanner:
    """Sequential QP on a dynamics model; each QP is ProxSuite through :class:`LinearMPC`.

    Args:
        model: the dynamics model; its ``predict`` must be differentiable by autograd.
        task: known reward and termination (termination only enters the scoring).
        action_space: a Box with finite bounds.
        config: the SQP settings.
        value: a terminal value (module docstring), or ``None``.
    """

    def __init__(
        self,
        model: DynamicsModel,
        task: Task,
        action_space: gym.Space,
        config: QPPlannerConfig | None = None,
        value: ValueFunction | None = None,
    ) -> None:
        self.config = config if config is not None else QPPlannerConfig()
        self.model, self.task = model, task
        config = self.config
        self.scorer = TrajectoryScorer(
            model,
            task,
            config.propagation,
            config.discount,
            value=value,
            value_pessimism=config.value_pessimism,
        )
        self.memory = SequenceMemory(self.config.horizon, action_space, model)
        S, A = model.observation_size, model.action_size
        self._check_work(S, A, model.ensemble_size)
        self._output_matrix = np.vstack([np.eye(S), np.zeros((A, S))])
        self._feedthrough = np.vstack([np.zeros((S, A)), np.eye(A)])
        self._discounts = self._discount_powers()
        """``(H + 1,)`` ``gamma^t``: the stages' weights, then the terminal value's."""
        self.rows_spent = 0
        """The model's row evaluations of the linearisations and the first rollouts (forward
        rows, and one per row of each reverse pass); the scorer counts the final scoring's."""
        self.constraints: Constraints | None = None
        self.objective: Objective = "planner"
        self._scoring_seconds = 0.0
        """How long the last final scoring took (one that ran out of time: at least as long as
        the one before): the iterations stop where the time budget left would not cover it."""
        self._paths: dict[int, Tensor] = {}
        """Per slot where the plan :attr:`memory` keeps is linearised, ``(H, S)``: its linear
        prediction (an iterate), interpolated (a step toward one), or its path (a known one)."""

    def constrain(self, constraints: Constraints | None, objective: Objective = "planner") -> None:
        """Plan under ``constraints`` from now on (``None``: none): each SQP iteration's QP
        takes them on its linearisation, soft with an exact penalty
        (``hybrid.planners.qp_constraints``), and the final scoring ranks the least violation
        on the worst member first, then ``objective``: ``"planner"`` the return, ``"filter"``
        the closeness of the first action to the policy's (the proposal's ``actions[0]``, in
        half-ranges; each QP's cost gains :attr:`QPPlannerConfig.filter_weight` times it), then
        the return. When no sequence is feasible the least violating is the plan, and its reason
        says so."""
        if objective not in ("planner", "filter"):
            raise ConfigError(f"objective must be 'planner' or 'filter', got {objective!r}")
        if objective == "filter" and constraints is None:
            raise ConfigError(
                "the filter objective needs constraints (without, it keeps the policy's action)"
            )
        self.scorer = self.scorer.rebuilt(self.task, self.config.propagation, constraints)
        self.constraints, self.objective = constraints, objective

    def set_task(self, task: Task) -> None:
        """Quadratise and score with ``task``'s reward and termination from now on (a ``None``
        reward: the model's learned head); the constraints and the terminal value stay."""
        self.scorer = self.scorer.rebuilt(task, self.config.propagation, self.constraints)
        self.task = task

    def set_value(self, value: ValueFunction | None) -> None:
        """Quadratise and add ``value`` at the horizon from now on (``None``: none), in place of
        the one built with; the stages' discounts follow the scorer's (a value's ``gamma``)."""
        self.scorer = self.scorer.with_value(value)
        self._discounts = self._discount_powers()

    def _discount_powers(self) -> Tensor:
        """``(H + 1,)`` ``gamma^t`` of the scorer's discount, on the model's device and dtype."""
        powers = torch.tensor(self.scorer.discount, dtype=self.model.dtype) ** torch.arange(
            self.config.horizon + 1
        )
        return powers.to(self.model.device)

    def _check_work(self, S: int, A: int, members: int) -> None:
        """Refuse settings whose plan would exceed the work budget (``hybrid.models.limits``): an
        upper bound of its model rows (on every member and step: the first rollout; per SQP
        iteration the linearisation's rows and passes and a learned reward's quadratisation;
        the final scoring's candidates) and of the solver's iterations times the condensed size
        squared."""
        config = self.config
        H, K, steps = config.horizon, config.sqp_iterations, len(config.step_sizes)
        per_iteration = max(1 + S + A, 2 * S) + 3 * (S + A) + 1  # (+ 1: the constraints' spread)
        rows = H * members * (1 + K * per_iteration + 2 + K + steps)
        check_work(
            "QPPlanner", "model rows (SQP iterations x horizon x members x passes)", rows, MAX_PLAN_ROWS
        )
        check_plan_flops("QPPlanner", rows, self.model)
        settings = config.settings
        work = config.sqp_iterations * settings.max_iter * settings.max_iter_in * (H * A) ** 2
        what = "sqp_iterations x max_iter x max_iter_in x (horizon x actions)^2"
        check_work("QPPlanner", what, work, MAX_QP_WORK)

    def _rows(self) -> int:
        """Every model row this planner has spent: its linearisations' and its scorer's."""
        return self.rows_spent + self.scorer.rows_spent

    def reset(self, rows: Sequence[int] | None = None) -> None:
        """Forget the previous plan (the warm start) of ``rows``, of every slot when ``None``."""
        self.memory.clear(rows)
        if rows is None:
            self._paths.clear()
        for row in rows or ():
            self._paths.pop(int(row), None)

    def plan(self, obs: Tensor, proposal: Proposal | None = None) -> Plan:
        """Plan ``H`` actions from ``obs (S,)`` with slot 0's warm start, linearising first
        around the proposal."""
        return self._plan_rows(validated_obs(obs, self.model)[None], [proposal], [0])[0]

    def plan_batch(
        self,
        obs: Tensor,
        proposals: Sequence[Proposal | None] | None = None,
        rows: Sequence[int] | None = None,
    ) -> list[Plan]:
        """Plan from each of ``obs (B, S)``, row ``b`` with warm-start slot ``rows[b]`` (default
        ``b``) and ``proposals[b]``: the plans :meth:`plan` gives row by row (up to the rounding
        of larger model calls). The rows' SQP iterations run in lockstep: one linearisation for
        all rows still iterating, one ProxSuite QP per row, then one scoring for all rows. A
        row stops on its own convergence or failure; the time budget is the batch's.
        """
        obs = validated_batch(obs, self.model)
        return self._plan_rows(obs, batch_proposals(len(obs), proposals), batch_rows(len(obs), rows))

    def _plan_rows(self, obs: Tensor, proposals: list[Proposal | None], slots: list[int]) -> list[Plan]:
        """:meth:`plan_batch` of validated ``obs (B, S)``, one proposal and one slot per row."""
        start = time.perf_counter()
        config = self.config
        deadline = None if config.time_budget_ms is None else start + config.time_budget_ms / 1e3
        B = obs.shape[0]
        priors = [self.memory.prior(proposal) for proposal in proposals]
        previous = previous_actions(proposals, self.memory.low)
        references = policy_first_actions(proposals, self.memory.low) if self.objective == "filter" else None
        rates = None  # per row, the rate bounds' rows: they depend on its previous action only
        if self.constraints is not None:
            constraints, horizon = self.constraints, config.horizon
            rates = [rate_rows(constraints, horizon, before.double().cpu().numpy()) for before in previous]
        stats = [
            {"planner/qp_solves": 0.0, "planner/qp_ms": 0.0, "planner/sqp_iterations": 0.0} for _ in range(B)
        ]
        out_of_time = f"time budget of {config.time_budget_ms} ms reached"
        spent = [0] * B
        """Per row, the model rows of the calls it took part in (each call's rows shared equally)."""

        def share(rows: list[int], before: int) -> None:
            each = (self._rows() - before) // len(rows)
            for b in rows:
                spent[b] += each

        before = self._rows()
        first = self._starts(obs, proposals, priors, slots, deadline)
        share(list(range(B)), before)
        if first is None:
            why = f"{out_of_time} before the first linearisation"
            return [self._fallback(priors[b], slots[b], why, stats[b], start, spent[b]) for b in range(B)]
        known, starts = first
        nominal = torch.stack([actions for actions, _ in starts])
        paths = torch.stack([path for _, path in starts])
        iterates: list[list[tuple[Tensor, Tensor]]] = [[] for _ in range(B)]
        """Per row each iteration's QP solution ``(H, A)`` and its linear prediction ``(H, S)``."""
        reasons, iterating = [""] * B, list(range(B))
        programs: dict[int, LinearMPC] = {}
        """Row ``b``'s QP: built at its first iteration, updated (new ``H``, warm start) after."""
        for iteration in range(config.sqp_iterations):
            if not iterating:
                break
            if deadline is not None and time.perf_counter() + self._scoring_seconds > deadline:
                for b in iterating:  # the time left would not cover the final scoring
                    reasons[b] = f"{out_of_time} after {iteration} iterations"
                break
            before = self._rows()
            local = self.local_models(obs[iterating], nominal[iterating], deadline, paths[iterating])
            share(iterating, before)
            if local is None:
                for b in iterating:
                    reasons[b] = f"{out_of_time} after {iteration} iterations"
                break
            still = []
            for b, row_model in zip(iterating, local, strict=True):
                stats[b]["planner/sqp_iterations"] += 1
                candidate, failure = self._solve(
                    obs[b], nominal[b], row_model, config.regularization, stats[b], programs, b,
                    None if rates is None else rates[b], None if references is None else references[b],
                )  # fmt: skip
                if candidate is None:
                    reasons[b] = failure if iteration == 0 else f"iteration {iteration + 1}: {failure}"
                    continue
                change = float((candidate - nominal[b]).abs().max())
                nominal[b] = candidate
                paths[b] = self._predicted_states(obs[b], row_model, candidate)
                iterates[b].append((candidate, paths[b].clone()))
                if change > config.relative_tolerance * (1.0 + float(candidate.abs().max())):
                    still.append(b)
            iterating = still
        before = self._rows()
        final = [self._final_candidates(*row) for row in zip(known, starts, iterates, strict=True)]
        width = max(len(row) for row in final)
        # a row with fewer candidates repeats its first: argmax keeps the first of equal returns
        padded = [row + row[:1] * (width - len(row)) for row in final]
        candidates = torch.stack([torch.stack([actions for actions, _ in row]) for row in padded])
        scoring = time.perf_counter()
        with torch.no_grad():
            scores = self.scorer.score_batch(obs, candidates, deadline, previous_actions=previous)
        elapsed = time.perf_counter() - scoring
        self._scoring_seconds = elapsed if scores is not None else max(elapsed, self._scoring_seconds)
        share(list(range(B)), before)
        plans = []
        if scores is None:
            best, violations = None, [0.0] * B
        else:
            closeness = (
                None
                if references is None
                else -first_action_distance(candidates, references, self.memory.half_range)
            )
            best, violations = self._best(scores.returns, scores.violation, closeness)
        for b in range(B):
            stats[b]["planner/ms"] = (time.perf_counter() - start) * 1e3
            stats[b]["planner/regularization"] = config.regularization
            stats[b]["planner/batch"] = float(B)
            # a fallback is the first known sequence (the memory's order): its path is kept
            if scores is None or best is None:
                why = f"{out_of_time} in the final scoring"
                plans.append(
                    self._fallback(priors[b], slots[b], why, stats[b], start, spent[b], known[b][0][1])
                )
                continue
            chosen = int(best[b])
            value = float(scores.returns[b, chosen])
            if not iterates[b] or value == -math.inf:
                why = reasons[b] or "no action sequence had a finite predicted return"
                plans.append(
                    self._fallback(priors[b], slots[b], why, stats[b], start, spent[b], known[b][0][1])
                )
                continue
            actions = candidates[b, chosen].clone()
            self.memory.remember(actions, slots[b])
            self._keep_path(slots[b], padded[b][chosen][1])
            why = reasons[b]
            if self.constraints is not None:
                stats[b]["planner/violation"] = violations[b]
                if violations[b] > 0.0:
                    infeasible = self.constraints.infeasible(violations[b])
                    why = f"{why}; {infeasible}" if why else infeasible
            plans.append(Plan(actions, value, True, why, stats[b], spent[b]))
        return plans

    def _starts(
        self,
        obs: Tensor,
        proposals: list[Proposal | None],
        priors: list[Tensor | None],
        slots: list[int],
        deadline: float | None,
    ) -> tuple[list[list[tuple[Tensor, Tensor | None]]], list[tuple[Tensor, Tensor]]] | None:
        """Per row of ``obs (B, S)``: the known sequences, each with the states ``(H, S)`` where
        it is linearised (``None``: not known), and the first nominal, the last of them, with its
        states; ``None`` when ``deadline`` passes.

        The known sequences are the previous plan shifted one step (its path shifted) and the
        proposal (its imagined states), each path padded with its last state and its first
        replaced by the observation; else the box middle. The first nominal is the proposal,
        made afresh from this state, else the shifted plan (the proposal measured better on
        Pendulum: docs/results_speed.md); the first of them is what a fallback returns
        (:meth:`SequenceMemory.fallback`). Where the first nominal's path is not known, the rows
        that lack one roll it out on the ensemble mean (one model call per step for them all).
        """
        known: list[list[tuple[Tensor, Tensor | None]]] = []
        for b, (proposal, prior, slot) in enumerate(zip(proposals, priors, slots, strict=True)):
            row: list[tuple[Tensor, Tensor | None]] = []
            shifted = self.memory.shifted(slot)
            if shifted is not None:
                previous = self._paths.get(slot)
                row.append((shifted, None if previous is None else self._fitted_path(obs[b], previous[1:])))
            if prior is not None and proposal is not None:
                row.append((prior, self._fitted_path(obs[b], torch.as_tensor(proposal.states))))
            known.append(row or [(self.memory.initial_mean(None, slot), None)])
        unknown = [b for b, row in enumerate(known) if row[-1][1] is None]
        if unknown:
            nominal = torch.stack([known[b][-1][0] for b in unknown])
            rolled = self._mean_paths(obs[unknown], nominal, deadline)
            if rolled is None:
                return None
            for b, path in zip(unknown, rolled, strict=True):
                known[b][-1] = (known[b][-1][0], path)
        return known, [(row[-1][0], typing.cast(Tensor, row[-1][1])) for row in known]

    def _fitted_path(self, obs: Tensor, path: Tensor) -> Tensor | None:
        """``path (h, S)`` of states from ``obs (S,)`` on: its first replaced by ``obs``, cut or
        padded (its last held) to ``(H, S)``; ``None`` when it is empty, misshapen or not finite."""
        H = self.config.horizon
        path = path.to(dtype=obs.dtype, device=obs.device)
        if path.ndim != 2 or len(path) == 0 or path.shape[1:] != obs.shape:
            return None
        if not bool(torch.isfinite(path).all()):
            return None
        return torch.cat([obs[None], path[1:H], path[-1:].expand(max(0, H - len(path)), -1)])

    @staticmethod
    def _predicted_states(obs: Tensor, local: LocalModel, actions: Tensor) -> Tensor:
        """``(H, S)`` the states ``x_0 = obs, x_{t+1} = A_t x_t + B_t u_t + c_t`` of ``actions (H,
        A)`` on the linearisation ``local``: where the next iteration linearises."""
        x = obs.double().cpu().numpy()
        u = actions.double().cpu().numpy()
        states = [x]
        for t in range(len(u) - 1):
            x = local.A[t] @ x + local.B[t] @ u[t] + local.c[t]
            states.append(x)
        return torch.as_tensor(np.stack(states), dtype=actions.dtype, device=actions.device)

    def _final_candidates(
        self,
        known: list[tuple[Tensor, Tensor | None]],
        start: tuple[Tensor, Tensor],
        iterates: list[tuple[Tensor, Tensor]],
    ) -> list[tuple[Tensor, Tensor | None]]:
        """One row's sequences ``(H, A)`` to score, each with where it is linearised ``(H, S)``
        when it is the next plan's warm start (``None``: rolled out then): the known sequences,
        every iterate ``U_k`` (its linear prediction), and the steps ``start + alpha (U_K -
        start)`` toward the last for each ``alpha < 1`` of :attr:`QPPlannerConfig.step_sizes`
        (clipped to the box; the path interpolated alike)."""
        if not iterates:
            return known
        (first, first_path), (last, last_path) = start, iterates[-1]
        steps = [
            (self.memory.clip(first + alpha * (last - first)), first_path + alpha * (last_path - first_path))
            for alpha in self.config.step_sizes
            if alpha < 1.0
        ]
        return [*known, *iterates, *steps]

    @staticmethod
    def _best(
        returns: Tensor, violation: Tensor | None, closeness: Tensor | None = None
    ) -> tuple[Tensor, list[float]]:
        """Per row of ``returns (L, K)`` the index of the best candidate, the first of the
        highest return (without constraints), or among the least ``violation (L, K)`` (a
        non-finite return counts as an infinite violation) the highest ``closeness (L, K)``
        (the filter's; NaN for a row without a reference: not used), then the highest return;
        and each pick's violation (zeros without constraints)."""
        if violation is None:
            return torch.argmax(returns, dim=1), [0.0] * len(returns)
        known = torch.where(torch.isnan(violation), math.inf, violation)
        amount = torch.where(torch.isfinite(returns), known, math.inf)
        chosen = amount == amount.min(dim=1, keepdim=True).values
        if closeness is not None:
            near = torch.where(chosen, closeness, torch.full_like(closeness, -math.inf))
            nearest = chosen & (near == near.max(dim=1, keepdim=True).values)
            chosen = torch.where(torch.isnan(closeness), chosen, nearest)
        best = torch.argmax(torch.where(chosen, returns, torch.full_like(returns, -math.inf)), dim=1)
        return best, [float(amount[row, int(i)]) for row, i in enumerate(best)]

    def _mean_step(self, z: Tensor) -> Tensor:
        """Ensemble-mean next observations ``(T, S)`` of rows ``z = (x, u)`` ``(T, S + A)``."""
        S = self.model.observation_size
        members = self.model.predict(z[:, :S], z[:, S:]).mean
        self.rows_spent += members.shape[0] * members.shape[1]
        return members.mean(dim=0)

    def _stage_costs(self, z: Tensor) -> Tensor:
        """Learned-reward stage costs ``-mean_e r_e(x, u)`` ``(T, 1)`` of rows ``z (T, S + A)``."""
        S = self.model.observation_size
        reward = self.model.predict(z[:, :S], z[:, S:]).reward
        assert reward is not None  # checked by the scorer at construction
        self.rows_spent += reward.shape[0] * reward.shape[1]
        return -reward.mean(dim=0)[:, None]

    def _known_stage_costs(self, w: Tensor) -> Tensor:
        """Known-reward stage costs ``-r(x, u, x')`` ``(T, 1)`` of rows ``w = (x, u, x')``."""
        S, A = self.model.observation_size, self.model.action_size
        assert self.task.reward is not None
        return -self.task.reward(w[:, :S], w[:, S : S + A], w[:, S + A :])[:, None]

    def local_model(self, obs: Tensor, nominal: Tensor, deadline: float | None = None) -> LocalModel | None:
        """Roll ``nominal (H, A)`` out from ``obs (S,)`` on the ensemble mean, then linearise the
        dynamics and quadratise the cost along it; ``None`` if ``deadline`` passes in the rollout.

        With a known reward ``r(x, u, x')`` the cost Hessian is Gauss-Newton through the
        dynamics (``[I; J]^T hess r [I; J]``, the model's own curvature left out); with a
        learned reward it is the exact Hessian of the reward head.
        """
        local = self.local_models(obs[None], nominal[None], deadline)
        return None if local is None else local[0]

    def local_models(
        self, obs: Tensor, nominal: Tensor, deadline: float | None = None, paths: Tensor | None = None
    ) -> list[LocalModel] | None:
        """:meth:`local_model` for each row of ``obs (L, S)`` and ``nominal (L, H, A)``: one
        model call per rollout step (none when the linearisation points ``paths (L, H, S)`` are
        given), one linearisation and one quadratisation for all ``L H`` stages."""
        S = self.model.observation_size
        L, H = nominal.shape[:2]
        if paths is None:
            paths = self._mean_paths(obs, nominal, deadline)
            if paths is None:
                return None
        z = torch.cat([paths.to(nominal.dtype), nominal], dim=2).reshape(L * H, -1)
        E = self.model.ensemble_size
        forward_mode = getattr(self.model, "mean_jacobian", None)
        if callable(forward_mode):  # EnsembleDynamics: the tangents ride along one forward pass
            next_states, jacobian = forward_mode(z[:, :S], z[:, S:])
            self.rows_spent += (1 + z.shape[1]) * z.shape[0] * E  # each row and its tangent rows
        else:
            jacobian, next_states = row_jacobians(self._mean_step, z, outputs=S)
            self.rows_spent += S * z.shape[0] * E  # one reverse pass over the S copies of the rows
        A, B = jacobian[..., :S], jacobian[..., S:]
        c = next_states - torch.einsum("tij,tj->ti", jacobian, z)
        if self.task.reward is not None:
            w = torch.cat([z, next_states], dim=1)
            W, g = row_hessians(self._known_stage_costs, w)
            T, n = z.shape
            identity = torch.eye(n, dtype=z.dtype, device=z.device).expand(T, n, n)
            chain = torch.cat([identity, jacobian], dim=1)  # d(x, u, x') / d(x, u): (T, 2S + A, S + A)
            W = chain.transpose(1, 2) @ W @ chain
            g = (chain.transpose(1, 2) @ g[..., None])[..., 0]
        else:
            W, g = row_hessians(self._stage_costs, z)
            self.rows_spent += 2 * z.shape[1] * z.shape[0] * E  # the two reverse passes over the n copies
        n = z.shape[1]
        W = W.reshape(L, H, n, n) * self._discounts[:H, None, None]
        g = g.reshape(L, H, n) * self._discounts[:H, None]
        jacobian = jacobian.reshape(L, H, S, n)
        if self.scorer.value is not None:
            W_V, g_V = self._terminal_costs(next_states.reshape(L, H, S)[:, -1].detach())
            last = jacobian[:, -1]  # d x_H / d z_{H-1}: (L, S, S + A)
            W[:, -1] = W[:, -1] + self._discounts[H] * last.transpose(1, 2) @ W_V @ last
            g[:, -1] = g[:, -1] + self._discounts[H] * (last.transpose(1, 2) @ g_V[..., None])[..., 0]
        parts = (
            z.reshape(L, H, n)[..., :S],
            A.reshape(L, H, S, S),
            B.reshape(L, H, S, n - S),
            c.reshape(L, H, S),
            W,
            g,
        )
        arrays = [v.detach().double().cpu().numpy() for v in parts]
        models = [LocalModel(*(array[row] for array in arrays)) for row in range(L)]
        constraints = self.constraints
        if constraints is None or self.config.constraint_tightening == 0.0 or not constraints.outputs:
            return models
        spread = self._output_spread(z, constraints).reshape(L, H, -1).double().cpu().numpy()
        return [replace(model, output_spread=spread[row]) for row, model in enumerate(models)]

    def _output_spread(self, z: Tensor, constraints: Constraints) -> Tensor:
        """``(T, p)`` the members' standard deviation of the constrained outputs ``C x' + D u``
        of rows ``z = (x, u)`` ``(T, S + A)`` (``D u`` is every member's: only ``C x'`` spreads)."""
        S = self.model.observation_size
        with torch.no_grad():
            members = self.model.predict(z[:, :S], z[:, S:]).mean  # (E, T, S)
        self.rows_spent += members.shape[0] * members.shape[1]
        C = torch.as_tensor(constraints.output_matrix, dtype=members.dtype, device=members.device)
        return (members @ C.T).std(dim=0, unbiased=False)

    def _mean_paths(self, obs: Tensor, nominal: Tensor, deadline: float | None) -> Tensor | None:
        """``(L, H, S)`` the states ``s_0 = obs, s_{t+1} = mean_e f_e(s_t, a_t)`` of ``nominal (L,
        H, A)`` from ``obs (L, S)``, one model call per step; ``None`` past ``deadline``."""
        states = [obs]
        for t in range(nominal.shape[1] - 1):
            if deadline is not None and time.perf_counter() > deadline:
                return None
            with torch.no_grad():
                states.append(self._mean_step(torch.cat([states[-1], nominal[:, t]], dim=1)))
        return torch.stack(states, dim=1)

    def _terminal_costs(self, terminal_states: Tensor) -> tuple[Tensor, Tensor]:
        """The terminal cost ``-V(x)`` at ``terminal_states (L, S)``: its Hessians ``(L, S, S)``
        projected onto the PSD cone (left as they are where not finite: ``_solve`` reports the
        non-finite QP) and its gradients ``(L, S)``."""

        def cost(x: Tensor) -> Tensor:
            return -self.scorer.terminal_value(x)[:, None]

        hessians, gradients = row_hessians(cost, terminal_states)
        symmetric = 0.5 * (hessians + hessians.transpose(1, 2))
        finite = torch.isfinite(symmetric).flatten(1).all(dim=1)
        if bool(finite.any()):
            eigenvalues, vectors = torch.linalg.eigh(symmetric[finite])
            projected = (vectors * eigenvalues.clamp_min(0.0)[:, None, :]) @ vectors.transpose(1, 2)
            symmetric = symmetric.clone()
            symmetric[finite] = projected
        return symmetric, gradients

    def _solve(
        self,
        obs: Tensor,
        nominal: Tensor,
        local: LocalModel,
        rho: float,
        stats: dict[str, float],
        programs: dict[int, LinearMPC],
        row: int,
        rates: ConstraintRows | None = None,
        policy_action: Tensor | None = None,
    ) -> tuple[Tensor | None, str]:
        """The QP's action sequence ``(H, A)``, or ``(None, reason)``; under constraints with the
        rate bounds' ``rates`` rows (:func:`~hybrid.planners.qp_constraints.rate_rows`), and with
        the filter objective the first action pulled toward ``policy_action (A,)`` (NaN: none).
        Row ``row``'s QP is
        ``programs[row]``: built on its first call, then re-solved at the same step with the
        new linearisation and weights (one ProxSuite QP per row and plan, warm-started from
        the previous iteration's solution, under one time budget)."""
        stats["planner/qp_solves"] += 1
        if not all(np.isfinite(v).all() for v in (local.A, local.B, local.c, local.hessian, local.gradient)):
            return None, "nonfinite_qp: the linearisation or the cost derivatives are not finite"
        eigenvalues, vectors = np.linalg.eigh(0.5 * (local.hessian + np.swapaxes(local.hessian, 1, 2)))
        eigenvalues = np.maximum(eigenvalues, 0.0) + rho
        weight = np.einsum("tij,tj,tkj->tik", vectors, eigenvalues, vectors)
        weight = 0.5 * (weight + np.swapaxes(weight, 1, 2))
        newton = np.einsum("tij,tj,tkj,tk->ti", vectors, 1.0 / eigenvalues, vectors, local.gradient)
        z_bar = np.concatenate([local.states, nominal.double().cpu().numpy()], axis=1)
        linearisation = LinearModel(local.A, local.B, self._output_matrix, self._feedthrough, local.c)
        reference, first = z_bar - newton, nominal[0].double().cpu().numpy()
        program = programs.get(row)
        x = obs.double().cpu().numpy()
        if program is None:
            program = programs[row] = LinearMPC(
                linearisation,
                self.config.horizon,
                Q=0.5 * weight,
                S=np.zeros((self.model.action_size, self.model.action_size)),
                u_min=self.memory.low_numpy,
                u_max=self.memory.high_numpy,
                settings=self.config.settings,
            )
            fresh = True
        else:
            fresh = False
        if self.constraints is not None:
            assert rates is not None  # built with the constraints, once a plan
            toward = None if policy_action is None else policy_action.double().cpu().numpy()
            return self._solve_constrained(
                program, x, reference, first, linearisation, weight, local, stats, rates, toward
            )
        if fresh:
            solution = program.solve(x, reference, first)
        else:
            solution = program.solve(x, reference, first, model=linearisation, Q=0.5 * weight, advance=False)
        stats["planner/qp_ms"] += solution.solve_ms
        if not solution.ok:
            return None, f"{solution.status.value}: {solution.reason}"
        return torch.tensor(solution.u, dtype=self.model.dtype, device=self.model.device), ""

    def _solve_constrained(
        self,
        program: LinearMPC,
        x: np.ndarray,
        reference: np.ndarray,
        first: np.ndarray,
        linearisation: LinearModel,
        weight: np.ndarray,
        local: LocalModel,
        stats: dict[str, float],
        rates: ConstraintRows,
        policy_action: np.ndarray | None,
    ) -> tuple[Tensor | None, str]:
        """:meth:`_solve` under :attr:`constraints`: the same condensed QP with the constraint
        rows of the linearisation and the ``rates`` rows, soft
        (``hybrid.planners.qp_constraints``)."""
        assert self.constraints is not None
        start = time.perf_counter()
        condensed = program.condense(x, reference, first, model=linearisation, Q=0.5 * weight)
        margins = None
        if local.output_spread is not None:
            margins = self.config.constraint_tightening * local.output_spread
        if policy_action is not None and np.isfinite(policy_action).all():
            condensed = self._toward(condensed, policy_action)
        rows = constraint_rows(self.constraints, local.A, local.B, local.c, condensed, x, margins)
        solution = solve_soft(condensed, rows, self.config.constraint_penalty, self.config.settings, rates)
        stats["planner/qp_ms"] += (time.perf_counter() - start) * 1e3
        if not solution.ok:
            return None, f"the constrained QP failed: {solution.reason}"
        U = solution.U.reshape(self.config.horizon, self.model.action_size)
        return torch.tensor(U, dtype=self.model.dtype, device=self.model.device), ""

    def _toward(self, condensed: CondensedQP, policy_action: np.ndarray) -> CondensedQP:
        """``condensed`` with ``filter_weight ||(u_0 - policy_action) / half_range||^2`` added to
        its cost ``1/2 U^T H U + f^T U`` (``policy_action (A,)``)."""
        A = policy_action.shape[0]
        scale = self.config.filter_weight / self.memory.half_range.double().cpu().numpy() ** 2
        H, f = condensed.H.copy(), condensed.f.copy()
        H[np.arange(A), np.arange(A)] += 2.0 * scale
        f[:A] -= 2.0 * scale * policy_action
        return replace(condensed, H=H, f=f)

    def _fallback(
        self,
        prior: Tensor | None,
        row: int,
        reason: str,
        stats: dict[str, float],
        start: float,
        model_rows: int,
        path: Tensor | None = None,
    ) -> Plan:
        """The fallback plan (:meth:`SequenceMemory.fallback`, remembered), with ``path (H,
        S)`` where it is linearised next if known."""
        stats["planner/ms"] = (time.perf_counter() - start) * 1e3
        self._keep_path(row, path)
        return Plan(self.memory.fallback(prior, row), -math.inf, False, reason, stats, model_rows)

    def _keep_path(self, slot: int, path: Tensor | None) -> None:
        """Keep ``path (H, S)`` as where slot ``slot``'s remembered plan is linearised next
        (``None``: not known, so the next plan rolls it out)."""
        if path is None:
            self._paths.pop(slot, None)
        else:
            self._paths[slot] = path
