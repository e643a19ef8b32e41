"""``HybridAgent``: imagine -> gate -> maybe plan -> act, with the fallback chain.

Each step: validate the observation; imagine the policy's ``k``-step trajectory through the
model (the :class:`~hybrid.core.Proposal`); ask the gate; if it says think, plan from the
proposal. The action is the plan's first action when the planner succeeded (``source =
"planner"``), the planner's fallback (its previous plan shifted, else the proposal) when it
failed or raised (``"fallback"``, with the reason), else the policy's (``"policy"``). Every
action returned is finite, of the action space's dtype and inside it
(``action_space.contains(action)``), or :class:`~hybrid.errors.NoValidActionError` is raised.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
import typing
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.adaptation import AdaptationConfig, AdaptiveDynamics
from hybrid.checkpoint import Checkpoint, check_weights_fit, read_checkpoint, write_checkpoint_folder
from hybrid.configs import AgentConfig
from hybrid.constraints import Constraints, Objective
from hybrid.core import (
    Actor,
    DynamicsModel,
    Gate,
    GateDecision,
    Plan,
    Planner,
    Proposal,
    StatefulGate,
    Task,
    ValueFunction,
)
from hybrid.errors import (
    CheckpointCorruptError,
    ConcurrentUseError,
    ConfigError,
    InputError,
    NoValidActionError,
)
from hybrid.gates import GateFit, PolicyDisagreementGate, ValueDisagreementGate, calibrate, make_gate
from hybrid.models.critic import PolicyValue, QEnsemble
from hybrid.models.device import resolve_device
from hybrid.models.dynamics import EnsembleDynamics
from hybrid.models.policy import Policy
from hybrid.models.value import ValueEnsemble
from hybrid.planners import make_planner
from hybrid.planners.common import batch_rows
from hybrid.record import (
    agent_checkpoint,
    benefit_builder,
    make_recorded_env,
    read_record,
    stored_constraints,
)
from hybrid.residual import PlanResidual, ResidualConfig
from hybrid.spaces import box_bounds, observation_array, observation_batch
from hybrid.tasks import checked_task, task_for
from hybrid.terminal_cost import TerminalCost, riccati_value

Source = Literal["policy", "planner", "fallback"]

_DEFAULT_RESIDUAL = ResidualConfig()
"""What :meth:`HybridAgent.learn_from_plans` fits with when given no config."""

_SURPRISE_FLOOR = 1e-6
"""Added to the predictive std in :attr:`Proposal.surprise` (an exact model predicts std 0)."""


@dataclass(frozen=True)
class Choice:
    """What the agent did at one step, and why."""

    action: np.ndarray
    """``(A,)`` in the action space's dtype, inside the space."""
    source: Source
    """``"policy"``, ``"planner"`` or ``"fallback"``."""
    score: float
    """The gate's score."""
    plan: Plan | None
    """The planner's result when it ran."""
    planner_ms: float
    """Wall time spent planning at this step (0 when the gate kept the policy)."""
    reason: str = ""
    """Why a fallback was used."""
    proposal: Proposal | None = None
    """The policy's imagined trajectory the gate decided on."""
    model_rows: int = 0
    """The dynamics model's row evaluations this step spent: the proposal's (imagination and
    surprise) plus the plan's (:attr:`hybrid.core.Plan.model_rows`)."""
    rate_limited: bool = False
    """Under constraints with rate bounds: the action chosen broke them against the row's
    previous action and :attr:`action` is it moved into them (the nearest action that keeps
    them, :meth:`~hybrid.constraints.Constraints.rate_limited`)."""


ProposalPolicy = Callable[[Tensor], tuple[Tensor, Tensor | None]]
"""``states (N, S) -> (actions (N, A), head spreads (N,) or None)``: what :func:`imagine` asks of
a policy."""


@torch.no_grad()
def imagine(
    policy: ProposalPolicy,
    model: DynamicsModel,
    obs: Tensor,
    horizon: int,
    value: ValueFunction | None = None,
    constraints: Constraints | None = None,
    task: Task | None = None,
) -> Proposal:
    """Roll the policy ``horizon`` steps through the ensemble mean from ``obs (S,)``.

    At each imagined state ``s_t`` the policy acts, every member predicts the next state from
    ``(s_t, a_t)``; their std (mean over state dimensions) is the step's disagreement and their
    mean is ``s_{t+1}``. Costs ``horizon`` policy calls and ``horizon`` one-row model calls
    (``horizon x E`` model rows, :attr:`Proposal.model_rows`), plus one value call on all
    ``horizon + 1`` states when a ``value`` is given. With ``constraints``, each step's worst
    member margin (:attr:`Proposal.constraint_margin`), and with a ``task`` whose reward is
    known, its reward of each step (:attr:`Proposal.task_rewards`), from the same model calls.
    """
    return imagine_batch(policy, model, obs[None], horizon, value, constraints, task)[0]


@torch.no_grad()
def imagine_batch(
    policy: ProposalPolicy,
    model: DynamicsModel,
    obs: Tensor,
    horizon: int,
    value: ValueFunction | None = None,
    constraints: Constraints | None = None,
    task: Task | None = None,
) -> list[Proposal]:
    """:func:`imagine` from each row of ``obs (N, S)``, all rows in one policy call and one model
    call per imagined step (and one value call): ``N`` proposals."""
    state = obs.to(model.dtype)
    states, actions, disagreement, spreads, margins, rewards = [state], [], [], [], [], []
    model_rows = 0  # per observation
    for _ in range(horizon):
        action, spread = policy(state)
        action = action.to(model.dtype)
        members = model.predict(state, action).mean  # (E, N, S)
        model_rows += members.shape[0]
        if len(members) > 1:
            disagreement.append(members.std(dim=0).mean(dim=-1))
        else:
            disagreement.append(members.new_zeros(members.shape[1]))
        spreads.append(spread)
        actions.append(action)
        if constraints is not None:
            margin = constraints.margin(members, action.expand(members.shape[0], -1, -1)).amin(dim=0)
            margins.append(torch.where(torch.isnan(margin), -math.inf, margin))  # NaN: no margin
        if task is not None and task.reward is not None:
            rewards.append(task.reward(state, action, members.mean(dim=0)).to(model.dtype))
        state = members.mean(dim=0)
        states.append(state)
    imagined = torch.stack(states, dim=1)  # (N, H + 1, S)
    known = [s for s in spreads if s is not None]
    action_spread = torch.stack(known, dim=1).to(model.dtype) if len(known) == len(spreads) else None
    values = None if value is None else value.values(imagined).permute(1, 2, 0).to(model.dtype)
    planned_actions, steps_disagreement = torch.stack(actions, dim=1), torch.stack(disagreement, dim=1)
    steps_margin = torch.stack(margins, dim=1) if margins else None
    steps_reward = torch.stack(rewards, dim=1) if rewards else None
    return [
        Proposal(
            planned_actions[n],
            imagined[n],
            steps_disagreement[n],
            None if action_spread is None else action_spread[n],
            values=None if values is None else values[n],
            model_rows=model_rows,
            constraint_margin=None if steps_margin is None else steps_margin[n],
            task_rewards=None if steps_reward is None else steps_reward[n],
        )
        for n in range(len(obs))
    ]


def proposal_policy(policy: Policy | Actor, model: DynamicsModel) -> ProposalPolicy:
    """What :func:`imagine` needs from a :class:`Policy` (heads -> spread) or any :class:`Actor`
    (asked row by row: an ``Actor`` acts on one observation)."""
    if isinstance(policy, Policy):

        def act_with_heads(states: Tensor) -> tuple[Tensor, Tensor | None]:
            actions, spreads = policy(states.to(policy.device, torch.float32))
            return actions.to(model.device), spreads.to(model.device)

        return act_with_heads
    if isinstance(policy, Actor):

        def act(states: Tensor) -> tuple[Tensor, Tensor | None]:
            rows = states.detach().cpu().numpy()
            actions = [np.asarray(policy.act(row), dtype=np.float64).reshape(-1) for row in rows]
            return torch.as_tensor(np.stack(actions), device=model.device), None

        return act
    raise ConfigError(
        f"policy must be a models.Policy or have act(obs) and reset(), got {type(policy).__name__}"
    )


@dataclass(frozen=True)
class ActingPolicy:
    """The acting actions of a :data:`ProposalPolicy`: ``states (N, S) -> actions (N, A)``
    (what a planner's ``attach_policy`` takes; ``ActingPolicy(proposal_policy(policy, model))``)."""

    propose: ProposalPolicy

    def __call__(self, states: Tensor) -> Tensor:
        return self.propose(states)[0]


class HybridAgent:
    """System 1 / System 2 control: a policy that asks a planner when the gate says so.

    Args:
        policy: a :class:`~hybrid.models.policy.Policy`, or any :class:`~hybrid.core.Actor`.
        model: the dynamics model the proposal is imagined on (and the planner plans on).
        planner: the planner, or ``None`` for a policy-only agent (the gate must never plan). A
            planner with ``attach_policy`` (``CEMPlanner``: its policy sequences) is given this
            agent's policy.
        gate: decides from the proposal whether to plan.
        action_space: the env's action space (a finite 1-D Box).
        config: the imagination horizon.
        value: a learned value; the proposal then carries its members' estimates along the
            imagined trajectory (:attr:`Proposal.values`, what ``ValueDisagreementGate`` reads).
            The planner gets its own (``make_planner(..., value=...)``).
        gate_fit: what the run fitted for the combined and learned gates
            (:class:`~hybrid.gates.GateFit`; a loaded run's, saved with the agent), so that
            ``make_gate("learned", ..., fit=agent.gate_fit)`` works on it.

    Threads: an agent holds one episode's state (the planner's warm start, the previous step
    for ``surprise``), so it is not shared between threads. A call while another thread is
    inside one, or a :meth:`choose` from another thread during an episode (before it calls
    :meth:`reset`), raises :class:`~hybrid.errors.ConcurrentUseError`; make one agent per thread.
    """

    def __init__(
        self,
        policy: Policy | Actor,
        model: DynamicsModel,
        planner: Planner | None,
        gate: Gate,
        action_space: gym.spaces.Box,
        config: AgentConfig | None = None,
        value: ValueFunction | None = None,
        gate_fit: GateFit | None = None,
    ) -> None:
        self.config = config if config is not None else AgentConfig()
        self.low, self.high = box_bounds(action_space, model.action_size)
        if value is not None and not isinstance(value, ValueFunction):
            raise ConfigError(f"value must be a hybrid.core.ValueFunction, got {type(value).__name__}")
        self.policy, self.model, self.planner = policy, model, planner
        self.value, self.gate_fit = value, gate_fit
        self.constraints: Constraints | None = None
        """What :meth:`constrain` gave: the proposals' margins and the planner's constraints."""
        self.constraint_objective: Objective = "planner"
        """The planner's objective under :attr:`constraints` (what :meth:`save` stores with them)."""
        self.task: Task | None = None
        """What :meth:`set_task` gave (``None``: the planner's task as built)."""
        self._built_task: Task | None = None
        """The planner's task before the first :meth:`set_task` (what ``set_task(None)`` restores)."""
        self.terminal_cost: TerminalCost | None = None
        """What :meth:`set_terminal_cost` gave (``None``: the planner's terminal value as built)."""
        self._built_value: ValueFunction | None = getattr(getattr(planner, "scorer", None), "value", None)
        """The planner's terminal value as built (what ``set_terminal_cost(None)`` restores)."""
        self.residual: PlanResidual | None = None
        """What :meth:`learn_from_plans` set: System 1's run-time correction from the plans."""
        self.set_gate(gate)
        self.action_space = action_space
        self._propose = proposal_policy(policy, model)
        attach = getattr(planner, "attach_policy", None)
        if callable(attach):  # CEM's policy sequences roll this agent's policy out
            attach(ActingPolicy(self._propose))
        self._planned_last_step: set[int] = set()
        """The rows whose previous step was planned (their warm start is current)."""
        self._previous_step: dict[int, tuple[Tensor, Tensor]] = {}
        """Per row, the previous step's ``(state (S,), action (A,))`` (for ``surprise``)."""
        self._width: int | None = None
        """The envs this agent acts for: one more than the highest row its calls have had."""
        self._resetting_next_step: np.ndarray | None = None
        """``NEXT_STEP`` autoreset: the rows whose episode ended at the last step (:meth:`after_step`)."""
        self._calls = threading.Lock()
        self._episode_thread: int | None = None
        """The thread whose episode is in progress (``None`` after :meth:`reset`)."""

    @property
    def gate(self) -> Gate:
        """The gate (setting it is :meth:`set_gate`)."""
        return self._gate

    @gate.setter
    def gate(self, gate: Gate) -> None:
        self.set_gate(gate)

    def set_gate(self, gate: Gate) -> None:
        """Make ``gate`` the agent's gate (e.g. one built with ``make_gate(..., fit=agent.gate_fit)``
        for a loaded agent); :class:`ConfigError` for a gate that needs what the agent lacks.

        A :class:`~hybrid.core.StatefulGate` (a :class:`~hybrid.gates.BudgetedGate`) decides for
        the first env row the agent sees; every other row gets its ``fresh()`` copy, and
        :meth:`reset` resets the rows' gates with their episodes."""
        signal = getattr(gate, "signal", gate)  # a BudgetedGate's
        if isinstance(signal, PolicyDisagreementGate) and not isinstance(self.policy, Policy):
            raise ConfigError("PolicyDisagreementGate needs a models.Policy with heads, got an Actor")
        if isinstance(signal, ValueDisagreementGate) and self.value is None:
            raise ConfigError("ValueDisagreementGate needs the agent's value: HybridAgent(..., value=...)")
        self._gate = gate
        self._stateful_gate = isinstance(gate, StatefulGate)
        """Whether each env row decides with its own copy (checked once: a protocol check is
        no cheap thing on every decision)."""
        self._row_gates: dict[int, StatefulGate] = {}
        """Per env row, its own :class:`~hybrid.core.StatefulGate` (empty for a stateless gate)."""

    def constrain(self, constraints: Constraints | None, objective: Objective = "filter") -> None:
        """Act under ``constraints`` given now, which the policy never saw (``None`` lifts them):
        every proposal carries its imagined trajectory's worst-member margin
        (:attr:`~hybrid.core.Proposal.constraint_margin`, what :class:`~hybrid.gates.ConstraintGate`
        plans on), and the planner enforces them (``planner.constrain(constraints, objective)``:
        ``"filter"`` the action nearest the policy's that keeps every member feasible,
        ``"planner"`` the best return that does; lifting them restores the return). The gate
        is not changed: set a ``ConstraintGate`` to plan where the margin runs out.
        :class:`ConfigError` for sets of the wrong sizes, or a planner that takes none."""
        if constraints is not None:
            if not isinstance(constraints, Constraints):
                raise ConfigError(
                    f"constraints must be hybrid.constraints.Constraints, got {type(constraints).__name__}"
                )
            constraints.check_sizes(self.model.observation_size, self.model.action_size)
        if self.planner is not None:
            constrain = getattr(self.planner, "constrain", None)
            if not callable(constrain):
                raise ConfigError(
                    f"{type(self.planner).__name__} takes no constraints (no constrain(constraints, "
                    "objective)): use the CEM planner"
                )
            constrain(constraints, objective if constraints is not None else "planner")
        self.constraints = constraints
        self.constraint_objective = objective if constraints is not None else "planner"
        self._reset_planner(None)  # a warm start planned without them is no start under them

    def set_task(self, task: Task | None) -> None:
        """Give System 2 another objective at run time (``None``: the planner's own again): the
        planner's reward and termination become ``task``'s (``planner.set_task``; its terminal
        value, if any, stays the trained task's), every proposal carries the task's reward of
        each imagined step (:attr:`~hybrid.core.Proposal.task_rewards`, what
        :class:`~hybrid.gates.TaskRewardGate` plans on), and the policy is unchanged: it acts
        where the gate keeps it. :class:`ConfigError` for a task whose functions do not take
        this agent's observation and action sizes (probed once on zeros), or a planner without
        ``set_task``."""
        if task is not None:
            checked_task(task, self.model)
        if self.planner is not None:
            set_task = getattr(self.planner, "set_task", None)
            scorer = getattr(self.planner, "scorer", None)
            if not callable(set_task) or scorer is None:
                raise ConfigError(f"{type(self.planner).__name__} has no set_task(task)")
            if self._built_task is None:
                self._built_task = scorer.task
            set_task(task if task is not None else self._built_task)
        self.task = task
        self._reset_planner(None)

    def set_terminal_cost(self, cost: TerminalCost | None) -> None:
        """Add a Riccati terminal cost to the planner's terminal value from now on (``None``:
        the value as built): ``weight (s - s*)' P (s - s*)`` subtracted at the horizon, ``P`` of
        the model's own linearisation at ``cost``'s equilibrium (:mod:`hybrid.terminal_cost`),
        what keeps a short plan under a constraint from leaning where no later plan recovers.
        :class:`ConfigError` for a cost of other sizes, an equilibrium where the model's prediction
        is not finite or whose linearisation cannot be stabilised, or a planner without
        ``set_value``; the planner's value is then unchanged."""
        set_value = getattr(self.planner, "set_value", None)
        scorer = getattr(self.planner, "scorer", None)
        if not callable(set_value) or scorer is None:
            raise ConfigError(f"{type(self.planner).__name__} has no set_value(value): use cem or qp")
        if cost is None:
            set_value(self._built_value)
        else:
            set_value(riccati_value(self.model, cost, self._built_value, scorer.discount))
        self.terminal_cost = cost
        self._reset_planner(None)  # a warm start planned for the other value

    def learn_from_plans(self, config: ResidualConfig | None = _DEFAULT_RESIDUAL) -> None:
        """From now on, System 1 learns from the plans as it acts (``None``: stop, and forget):
        each env row's policy action is corrected by a linear fit to that row's successful plans
        (:mod:`hybrid.residual`), in acting and in the proposal the gate decides on (which also
        seeds the planner); the planner's own policy sequences roll out the uncorrected policy.
        Every row starts with no correction; :meth:`reset` forgets its rows'. The
        features are standardised by the policy's input normaliser (else the model's, else not).
        The fits are run-time state: :meth:`save` does not store them."""
        if config is None:
            self.residual = None
            return
        if not isinstance(config, ResidualConfig):
            raise ConfigError(f"learn_from_plans takes a ResidualConfig or None, got {type(config).__name__}")
        S = self.model.observation_size
        mean, std = torch.zeros(S), torch.ones(S)
        normalizer = getattr(
            self.policy if isinstance(self.policy, Policy) else self.model, "input_normalizer", None
        )
        if normalizer is not None and bool(normalizer.fitted):
            mean, std = normalizer.mean[:S], normalizer.std[:S]
        self.residual = PlanResidual(config, mean, std, self.model.action_size)

    def _corrected_proposal(self, slots: list[int]) -> ProposalPolicy:
        """The proposal policy with :attr:`residual`'s correction of env rows ``slots`` (its
        row ``n`` the state of ``slots[n]``), in the action box."""
        residual, propose = self.residual, self._propose
        assert residual is not None
        low, high = torch.as_tensor(self.low), torch.as_tensor(self.high)

        def corrected(states: Tensor) -> tuple[Tensor, Tensor | None]:
            actions, spreads = propose(states)
            delta = residual.correction(states, slots).to(actions)
            return torch.clamp(actions + delta, low.to(actions), high.to(actions)), spreads

        return corrected

    def _learn_from(self, states: Tensor, slots: list[int], planned: dict[int, Choice]) -> None:
        """Give :attr:`residual` the rows of ``planned`` whose plan succeeded: the plan's first
        action against the uncorrected policy's at ``states[n]``."""
        if self.residual is None:
            return
        rows = [n for n, choice in planned.items() if choice.source == "planner"]
        if not rows:
            return
        base = self._propose(states[rows])[0].to(torch.float64)
        for index, n in enumerate(rows):
            planned_action = torch.as_tensor(planned[n].action, dtype=torch.float64)
            if torch.isfinite(base[index]).all():  # a policy that failed here gives no label
                self.residual.observe(slots[n], states[n], base[index], planned_action)

    def gate_of(self, row: int) -> Gate:
        """The gate that decides for env row ``row``: :attr:`gate`, or for a
        :class:`~hybrid.core.StatefulGate` that row's own (its budget's realised share, say)."""
        gate = self._gate
        if not self._stateful_gate:
            return gate
        if row not in self._row_gates:
            stateful = typing.cast(StatefulGate, gate)
            self._row_gates[row] = stateful.fresh() if self._row_gates else stateful
        return self._row_gates[row]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_calls"] = None  # a lock cannot be copied; a copy gets its own
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        legacy_gate = state.pop("gate", None)  # pickled before the gate was a property
        self.__dict__.update(
            {
                "_width": None,
                "constraints": None,
                "task": None,
                "_built_task": None,
                "terminal_cost": None,
                "residual": None,
                **state,
            }
        )
        if "_built_value" not in state:  # pickled before terminal costs
            self._built_value = getattr(getattr(self.planner, "scorer", None), "value", None)
        self._calls = threading.Lock()
        if legacy_gate is not None:
            self.set_gate(legacy_gate)

    @contextlib.contextmanager
    def _one_thread(self, starts_episode: bool = False) -> Iterator[None]:
        """Refuse a call from a second thread: during another call, or during an episode that
        another thread is playing (the agent holds one episode's warm start and last step)."""
        caller = threading.get_ident()
        if not self._calls.acquire(blocking=False):
            raise ConcurrentUseError(
                "HybridAgent called from two threads at once: it holds one episode's state, so "
                "make one agent per thread (HybridAgent.from_checkpoint, or copy.deepcopy)"
            )
        try:
            if starts_episode:
                self._episode_thread = None
            elif self._episode_thread not in (None, caller):
                raise ConcurrentUseError(
                    "HybridAgent called from a second thread during an episode another thread is "
                    "playing; make one agent per thread, or call reset() in the new thread first"
                )
            yield
            if not starts_episode:
                self._episode_thread = caller
        finally:
            self._calls.release()

    def reset(self, mask: object = None) -> None:
        """Start an episode: forget the planner's warm start and the previous step (and the
        policy's state, and the gate's where it holds any: a :class:`~hybrid.core.StatefulGate`).
        ``mask``, a boolean ``(N,)`` array, resets only the rows where it is true (a vector
        env's autoreset); ``None`` resets every row. The thread that calls
        :meth:`choose` next owns the episode (see the class docstring)."""
        rows = None if mask is None else _masked_rows(mask, self._width)
        with self._one_thread(starts_episode=rows is None):
            if rows is None:
                self._planned_last_step.clear()
                self._previous_step.clear()
                self._resetting_next_step = None
                if isinstance(self.model, AdaptiveDynamics):
                    self.model.reset()
                if not isinstance(self.policy, Policy):
                    self.policy.reset()
            if self.residual is not None:
                self.residual.reset(rows)
            for row in rows or ():
                self._planned_last_step.discard(row)
                self._previous_step.pop(row, None)
            for row, gate in self._row_gates.items():
                if rows is None or row in rows:
                    gate.reset()
            if rows is None or rows:
                self._reset_planner(rows)

    def after_step(
        self,
        terminated: object,
        truncated: object,
        autoreset_mode: gym.vector.AutoresetMode | str = gym.vector.AutoresetMode.NEXT_STEP,
    ) -> None:
        """Tell the agent the ``(N,)`` flags of the vector env's step just taken, so that it
        resets each row when that row's new episode starts and never compares a new episode's
        first observation with the old one's last (a false surprise, which plans).

        ``NEXT_STEP`` (gymnasium's default): a row that ended is reset by the *next* step (its
        action ignored, the reset observation returned), so the agent resets it after that
        step. ``SAME_STEP``: the observation returned is already the new episode's, so the row
        is reset now. ``DISABLED`` is refused: you reset those envs yourself, so call
        :meth:`reset` with their mask when you do."""
        try:
            mode = gym.vector.AutoresetMode(autoreset_mode)
        except ValueError as error:
            modes = ", ".join(m.name for m in gym.vector.AutoresetMode)
            raise ConfigError(
                f"after_step: an autoreset mode is one of {modes}, got {autoreset_mode!r}"
            ) from error
        if mode == gym.vector.AutoresetMode.DISABLED:
            raise ConfigError(
                "after_step with autoreset disabled: you reset the envs yourself, so call reset(mask) then"
            )
        ended = np.logical_or(np.asarray(terminated, dtype=bool), np.asarray(truncated, dtype=bool))
        if mode == gym.vector.AutoresetMode.SAME_STEP:
            self.reset(ended)
            return
        if self._resetting_next_step is not None:
            self.reset(self._resetting_next_step)
        self._resetting_next_step = ended

    def _reset_planner(self, rows: list[int] | None) -> None:
        """Clear the warm start of ``rows`` (all when ``None``); a planner without ``plan_batch``
        has one slot, so any reset clears it."""
        if self.planner is None:
            return
        if rows is None or not hasattr(self.planner, "plan_batch"):
            self.planner.reset()
        else:
            self.planner.reset(rows)

    def act(self, obs: object) -> np.ndarray:
        """The action for ``obs``: :meth:`choose` ``(obs).action`` for one observation ``(S,)``;
        for a batch ``(N, S)`` the ``(N, A)`` actions of :meth:`choose_batch`."""
        if _is_batch(obs):
            return np.stack([choice.action for choice in self.choose_batch(obs)])
        return self.choose(obs).action

    def propose(self, obs: object) -> Proposal:
        """The policy's imagined trajectory from ``obs`` (what the gate decides on)."""
        return imagine(
            self._propose,
            self.model,
            self._state(obs),
            self.config.imagination_horizon,
            self.value,
            self.constraints,
            self.task,
        )

    def _state(self, obs: object) -> Tensor:
        """The validated observation ``(S,)`` on the model's device (errors: :func:`observation_array`)."""
        return torch.as_tensor(observation_array(obs, self.model.observation_size), device=self.model.device)

    def choose(self, obs: object, *, label: bool = False) -> Choice:
        """One step of imagine -> gate -> plan for one observation ``(S,)`` (row 0 of the
        agent's rows); see the module docstring.

        ``label=True`` (training, DAgger) runs the planner even when the gate keeps the policy's
        action: the action is still the policy's, ``Choice.plan`` holds the planner's label.
        Consecutive calls are taken to be consecutive env steps (the proposal's ``surprise``
        compares this observation with the model's prediction from the previous call's);
        :meth:`reset` starts a new episode.
        """
        with self._one_thread():
            states = self._state(obs)[None]
            return self._choose_rows(states, label, [0])[0]

    def choose_batch(
        self, obs: object, *, label: bool = False, rows: Sequence[int] | None = None
    ) -> list[Choice]:
        """:meth:`choose` for ``N`` envs at once: ``obs (N, S)``, row ``n`` is env ``rows[n]``
        (default ``n``), which has its own warm start, previous step and surprise (:meth:`reset`
        with a mask resets single envs). ``rows`` lets a runner pass only the envs still playing.

        The policy, the model and the value see all rows in one call per imagined step; the gate
        decides per row; the rows that think are planned together in one ``plan_batch`` call.
        Each row's choice is the one :meth:`choose` would make for it alone (with the planner's
        random stream of that row's slot). A bad row (NaN, wrong shape) raises
        :class:`~hybrid.errors.ObservationError` naming it before any row's state changes; a
        row whose plan fails falls back alone. A planner that raises falls back every row it
        was planning, each saying why.
        """
        with self._one_thread():
            states = torch.as_tensor(
                observation_batch(obs, self.model.observation_size), device=self.model.device
            )
            slots = batch_rows(len(states), rows)
            if slots != [0] and isinstance(self.model, AdaptiveDynamics):
                raise ConfigError(
                    "an AdaptiveDynamics model adapts to one env's transitions: call choose() per env, "
                    "one agent (and one adaptive model) each"
                )
            if slots != [0] and self.planner is not None and not hasattr(self.planner, "plan_batch"):
                raise ConfigError(
                    f"{type(self.planner).__name__} has no plan_batch(obs, proposals, rows): it cannot "
                    "plan for several envs (call choose() per env, one agent each)"
                )
            return self._choose_rows(states, label, slots)

    def _surprise(self, states: Tensor, slots: list[int]) -> tuple[list[Tensor | None], int]:
        """:attr:`Proposal.surprise` of each row of ``states (N, S)`` after its env's previous
        step (``None`` for a row without one), one model call for all rows that have one; and
        the model rows each of those rows cost (``E``)."""
        known = [n for n, slot in enumerate(slots) if slot in self._previous_step]
        surprises: list[Tensor | None] = [None] * len(states)
        if not known:
            return surprises, 0
        dtype = self.model.dtype
        previous_states = torch.stack([self._previous_step[slots[n]][0] for n in known]).to(dtype)
        previous_actions = torch.stack([self._previous_step[slots[n]][1] for n in known]).to(dtype)
        with torch.no_grad():
            prediction = self.model.predict(previous_states, previous_actions)
            means, stds = prediction.mean, prediction.std  # (E, R, S)
            spread = means.var(dim=0, unbiased=False) + (stds**2).mean(dim=0)
            error = (states[known].to(dtype) - means.mean(dim=0)).abs()
            values = (error / (spread.sqrt() + _SURPRISE_FLOOR)).mean(dim=-1)
        for index, n in enumerate(known):
            surprises[n] = values[index]
        return surprises, int(means.shape[0])

    def _choose_rows(self, states: Tensor, label: bool, slots: list[int]) -> list[Choice]:
        """Imagine, gate and plan for ``states (N, S)``, row ``n`` the env ``slots[n]``; an
        adaptive model first learns the transition that led here (after its surprise is taken)."""
        self._width = max(self._width or 0, max(slots) + 1)
        surprises, surprise_rows = self._surprise(states, slots)
        if isinstance(self.model, AdaptiveDynamics) and slots[0] in self._previous_step:
            previous_state, previous_action = self._previous_step[slots[0]]
            surprise = surprises[0]
            self.model.observe(
                previous_state, previous_action.to(previous_state.dtype), states[0],
                math.inf if surprise is None else float(surprise),
            )  # fmt: skip
        proposals = imagine_batch(
            self._propose if self.residual is None else self._corrected_proposal(slots),
            self.model,
            states,
            self.config.imagination_horizon,
            self.value,
            self.constraints,
            self.task,
        )
        proposals = [
            self._with_previous_step(proposal, surprise, surprise_rows, slot)
            for proposal, surprise, slot in zip(proposals, surprises, slots, strict=True)
        ]
        decided = [self._decide(proposal, slot) for proposal, slot in zip(proposals, slots, strict=True)]
        decisions = [decision for decision, _ in decided]
        policy_actions = [proposal.actions[0].detach().cpu().numpy() for proposal in proposals]
        choices: list[Choice | None] = [None] * len(states)
        planning: dict[int, tuple[Proposal | None, str]] = {}
        for n, (proposal, decision, action) in enumerate(
            zip(proposals, decisions, policy_actions, strict=True)
        ):
            if not np.isfinite(action).all():
                if self.planner is None:
                    raise NoValidActionError(
                        f"the policy's action {action} for row {n} is not finite and there is no planner"
                    )
                planning[n] = (None, "the policy's action is not finite")
            elif self.planner is not None and (decision.use_planner or label):
                planning[n] = (proposal, "")
            else:
                if slots[n] in self._planned_last_step:
                    self._reset_planner([slots[n]])  # its warm start assumes consecutive planning steps
                self._planned_last_step.discard(slots[n])
                failure = decided[n][1]
                choices[n] = Choice(
                    self._valid(self._compensated(states[n], action)), "fallback" if failure else "policy",
                    decision.score, None, 0.0, failure, proposal,
                )  # fmt: skip
        if planning:
            planned = self._think(states, slots, planning, [decisions[n].score for n in planning])
            self._learn_from(states, slots, planned)
            for n, choice in planned.items():
                if not decisions[n].use_planner and planning[n][0] is not None:  # a DAgger label only
                    action = self._compensated(states[n], policy_actions[n])
                    choice = dataclasses.replace(choice, action=self._valid(action), source="policy")
                choices[n] = choice
        done = [
            self._rate_kept(_with_model_rows(choice), slot)
            for choice, slot in zip(choices, slots, strict=True)
            if choice is not None
        ]
        for n, choice in enumerate(done):
            self._previous_step[slots[n]] = (states[n], torch.as_tensor(choice.action, device=states.device))
        return done

    def _with_previous_step(
        self, proposal: Proposal, surprise: Tensor | None, surprise_rows: int, slot: int
    ) -> Proposal:
        """``proposal`` with what env row ``slot``'s previous step tells: the surprise of its
        transition (and the ``surprise_rows`` it cost, where there is one), its action, and under
        rate bounds the rate part of the margin (:meth:`~hybrid.constraints.Constraints.rate_margin`
        of the policy's imagined actions, the first from that action)."""
        previous = self._previous_step.get(slot)
        action = None if previous is None else previous[1].to(proposal.actions)
        margin, constraints = proposal.constraint_margin, self.constraints
        if constraints is not None and constraints.rates and margin is not None:
            margin = torch.minimum(margin, constraints.rate_margin(proposal.actions, action).to(margin))
        return dataclasses.replace(
            proposal,
            surprise=surprise,
            model_rows=proposal.model_rows + (0 if surprise is None else surprise_rows),
            previous_action=action,
            constraint_margin=margin,
        )

    def _rate_kept(self, choice: Choice, slot: int) -> Choice:
        """``choice`` with its action moved into the constraints' rate bounds around env row
        ``slot``'s previous action where it breaks them (:attr:`Choice.rate_limited`): whatever
        chose it (the policy, a plan, a fallback), every action keeps the rate bounds."""
        constraints, previous = self.constraints, self._previous_step.get(slot)
        if constraints is None or not constraints.rates or previous is None:
            return choice
        action = torch.as_tensor(choice.action, dtype=torch.float64)
        before = previous[1].to(torch.float64)
        if float(constraints.rate_violation(action[None], before)) <= 0.0:
            return choice
        low, high = torch.as_tensor(self.low), torch.as_tensor(self.high)
        limited = constraints.rate_limited(action[None], before, low, high)[0].numpy()
        return dataclasses.replace(choice, action=self._valid(limited), rate_limited=True)

    def _compensated(self, state: Tensor, action: np.ndarray) -> np.ndarray:
        """The policy's finite ``action`` corrected by an adaptive model with
        ``AdaptationConfig.compensate`` (forward differences of 1e-3 of the action range, or of
        1e-3 where an entry's range is a single value); ``action`` itself otherwise. Only for an
        action the agent takes from the policy."""
        model = self.model
        if not (
            isinstance(model, AdaptiveDynamics)
            and model.config.compensate
            and model.adapted
            and np.isfinite(action).all()
        ):
            return action
        span = self.high - self.low  # finite: box_bounds checked the space
        step = torch.as_tensor(1e-3 * np.where(span > 0.0, span, 1.0), dtype=model.dtype)
        corrected = model.compensate(state, torch.as_tensor(action), step)
        return corrected.cpu().numpy().astype(action.dtype)

    def _think(
        self,
        states: Tensor,
        slots: list[int],
        planning: dict[int, tuple[Proposal | None, str]],
        scores: list[float],
    ) -> dict[int, Choice]:
        """Plan the rows of ``planning`` (row -> (proposal, why it plans without one)) in one
        call, row ``n`` in the planner's slot ``slots[n]``; each row's choice with the fallback
        chain. ``Choice.planner_ms`` is the call's time shared equally among its rows."""
        assert self.planner is not None
        rows = list(planning)
        start = time.perf_counter()
        try:
            if slots == [0]:
                plans = [self.planner.plan(states[0], planning[0][0])]
            else:
                plans = self.planner.plan_batch(
                    states[rows], [planning[n][0] for n in rows], [slots[n] for n in rows]
                )
        except Exception as error:  # a planner bug must not take the agent down: fall back, say why
            reason = f"the planner raised {type(error).__name__}: {error}"
            milliseconds = (time.perf_counter() - start) * 1e3 / len(rows)
            return {
                n: self._policy_fallback(
                    slots[n], planning[n][0], score, None, milliseconds, planning[n][1], reason, error
                )
                for n, score in zip(rows, scores, strict=True)
            }
        planner_ms = (time.perf_counter() - start) * 1e3 / len(rows)
        if not isinstance(plans, list | tuple) or len(plans) != len(rows):
            count = len(plans) if isinstance(plans, list | tuple) else type(plans).__name__
            reason = f"the planner returned {count} plans for {len(rows)} rows"
            return {
                n: self._policy_fallback(
                    slots[n], planning[n][0], score, None, planner_ms, planning[n][1], reason
                )
                for n, score in zip(rows, scores, strict=True)
            }
        choices = {}
        for n, plan, score in zip(rows, plans, scores, strict=True):
            proposal, why = planning[n]
            self._planned_last_step.add(slots[n])
            malformed = self._malformed(plan)
            if malformed:
                choices[n] = self._policy_fallback(
                    slots[n], proposal, score, None, planner_ms, why, malformed
                )
                continue
            action = plan.actions[0].detach().cpu().numpy()
            if not np.isfinite(action).all():
                reason = f"the planner returned a non-finite action ({plan.reason})"
                choices[n] = self._policy_fallback(slots[n], proposal, score, plan, planner_ms, why, reason)
                continue
            source: Source = "planner" if plan.ok and not why else "fallback"
            reasons = "; ".join(r for r in (why, plan.reason) if r)
            choices[n] = Choice(self._valid(action), source, score, plan, planner_ms, reasons, proposal)
        return choices

    def _decide(self, proposal: Proposal, row: int) -> tuple[GateDecision, str]:
        """Env row ``row``'s gate's decision on ``proposal`` and ``""``; for a gate that raises or
        returns anything but a :class:`~hybrid.core.GateDecision` of a bool and a real score,
        keep the policy's action (``GateDecision(False, nan)``) and the reason."""
        try:
            decision = self.gate_of(row).decide(proposal)
        except Exception as error:  # a user's gate must not take the agent down either
            return GateDecision(False, math.nan), f"the gate raised {type(error).__name__}: {error}"
        if not (
            isinstance(decision, GateDecision)
            and isinstance(decision.use_planner, bool | np.bool_)
            and isinstance(decision.score, int | float | np.floating | np.integer)
            and not isinstance(decision.score, bool)
        ):
            reason = f"the gate returned a {type(decision).__name__}, not a GateDecision(bool, float)"
            return GateDecision(False, math.nan), reason
        return GateDecision(bool(decision.use_planner), float(decision.score)), ""

    def _malformed(self, plan: object) -> str:
        """Why ``plan`` (a planner's result for one row) cannot be acted on, ``""`` when it can:
        a :class:`~hybrid.core.Plan` whose ``actions`` is a real ``(H, A)`` tensor, ``H >= 1``."""
        if not isinstance(plan, Plan):
            return f"the planner returned a {type(plan).__name__}, not a Plan"
        actions, size = plan.actions, self.low.shape[0]
        if not isinstance(actions, Tensor):
            return f"the planner's Plan.actions is a {type(actions).__name__}, not a torch tensor"
        if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != size or actions.is_complex():
            return f"the planner's Plan.actions has shape {tuple(actions.shape)}, not (H >= 1, {size})"
        if not (actions.is_floating_point() and actions.device.type != "meta"):
            return f"the planner's Plan.actions is {actions.dtype} on {actions.device}, not real numbers"
        if not isinstance(plan.reason, str):
            return f"the planner's Plan.reason is a {type(plan.reason).__name__}, not a str"
        return ""

    def _policy_fallback(
        self,
        row: int,
        proposal: Proposal | None,
        score: float,
        plan: Plan | None,
        planner_ms: float,
        why: str,
        reason: str,
        error: Exception | None = None,
    ) -> Choice:
        """The last link of the chain: the policy's action, the row's planner state cleared; with
        no finite policy action either, :class:`NoValidActionError`."""
        self._reset_planner([row])
        self._planned_last_step.discard(row)
        if proposal is None:
            raise NoValidActionError(f"{why}; {reason}") from error
        action = self._valid(proposal.actions[0].cpu().numpy())
        return Choice(action, "fallback", score, plan, planner_ms, reason, proposal)

    def _valid(self, action: np.ndarray) -> np.ndarray:
        """Clip to the box, cast to the space's dtype, clip again in that dtype, and check."""
        dtype = self.action_space.dtype
        clipped = np.clip(np.asarray(action, dtype=np.float64).reshape(self.low.shape), self.low, self.high)
        typed = np.clip(clipped.astype(dtype), self.action_space.low, self.action_space.high).astype(dtype)
        if not self.action_space.contains(typed):
            raise NoValidActionError(f"action {typed} is outside {self.action_space} after clipping")
        return typed

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        *,
        planner: str | None = None,
        gate: str | Gate | None = None,
        threshold: float | None = None,
        target_rate: float | None = None,
        device: str = "auto",
        trust_env_module: bool = False,
        adaptation: AdaptationConfig | None = None,
    ) -> HybridAgent:
        """Rebuild the agent saved in ``path``: a run directory (its newest checkpoint), one
        checkpoint of a run, or a folder written by :meth:`save`.

        With no other argument it is the agent exactly as trained and evaluated (planner, gate
        and calibrated threshold from the checkpoint's record). ``planner`` (``"cem"`` or
        ``"qp"``), ``gate`` (a name of :func:`hybrid.gates.gate_names`, or a gate object),
        ``threshold``, or ``target_rate`` (recalibrated on the gate scores stored with the
        checkpoint) override it.

        A checkpoint is untrusted input: the record is checked field by field (types, limits,
        :func:`~hybrid.record.read_record`) before anything is built, each network is built on
        the ``meta`` device and its shapes compared with the stored weights before memory is
        allocated, and only the weights are read (never the replay buffer). An env id with a
        module part (``module:EnvId``, which gymnasium would import) is refused unless
        ``trust_env_module=True``. Raises :class:`~hybrid.errors.CheckpointCorruptError` for a
        corrupt or malformed checkpoint, :class:`~hybrid.errors.CheckpointIncompatibleError`
        for one whose architecture or env does not match, :class:`~hybrid.errors.ConfigError`
        for an unavailable ``device``.

        ``adaptation``: wrap the model in :class:`~hybrid.adaptation.AdaptiveDynamics` (the
        planner and the imagination plan on it), so that it adapts within each episode.
        """
        resolve_device(device)  # an unavailable device fails before anything is read
        checkpoint = read_checkpoint(path, parts=("dynamics", "policy", "value", "critic", "gate"))
        where = f"checkpoint {checkpoint.directory}"
        record = read_record(checkpoint)
        env = make_recorded_env(record, where, trust_env_module)
        record.check_gate_inputs(where)
        action_space = typing.cast(gym.spaces.Box, env.action_space)  # Box spaces: checked
        S, A = math.prod(record.spaces.observation.shape), action_space.shape[0]
        low, high = torch.as_tensor(action_space.low), torch.as_tensor(action_space.high)
        builders: dict[str, Callable[[str], torch.nn.Module]] = {
            "dynamics": lambda on: EnsembleDynamics(S, A, dataclasses.replace(record.dynamics, device=on)),
            "policy": lambda on: Policy(S, low, high, dataclasses.replace(record.policy, device=on)),
        }
        if record.value is not None:
            value_config = record.value
            builders["value"] = lambda on: ValueEnsemble(S, dataclasses.replace(value_config, device=on))
        if record.critic is not None:
            critic_config = record.critic
            builders["critic"] = lambda on: QEnsemble(
                S, low, high, dataclasses.replace(critic_config, device=on)
            )
        benefit = benefit_builder(record.gate)
        if benefit is not None:
            builders["gate"] = benefit
        modules = {key: _load_module(build, checkpoint, key, device) for key, build in builders.items()}
        model, policy, value = modules["dynamics"], modules["policy"], modules.get("value")
        if "critic" in modules:
            value = PolicyValue(typing.cast(QEnsemble, modules["critic"]), typing.cast(Policy, policy))
        if adaptation is not None:
            model = AdaptiveDynamics(model, adaptation, nominal_surprise=record.gate.scales.get("surprise"))
        gate_fit = GateFit(
            record.gate.scales,
            modules.get("gate"),
            record.gate.benefit.signals if record.gate.benefit else (),
        )
        overridden = (
            planner is not None or gate is not None or threshold is not None or target_rate is not None
        )
        try:
            chosen = make_planner(
                planner or record.planner.name,
                model,
                task_for(env),
                env.action_space,
                record.planner.sampling,
                record.planner.qp,
                value,
            )
            if target_rate is not None and threshold is None:
                if isinstance(gate, str) and gate != record.gate.name:
                    raise ConfigError(
                        f"target_rate recalibrates on the stored scores of the run's {record.gate.name!r} "
                        f"gate, not of {gate!r}: pass a threshold for {gate!r} (or calibrate it, e.g. "
                        "hybrid.eval.sweep.calibration_scores)"
                    )
                threshold = calibrate(np.asarray(record.calibration_scores), target_rate)
            if gate is None or isinstance(gate, str):
                gate = make_gate(
                    gate or record.gate.name,
                    threshold if threshold is not None else record.gate.threshold,
                    record.gate.rate,
                    record.gate.seed,
                    record.gate.budget
                    if gate is None and threshold is None and target_rate is None
                    else None,
                    gate_fit,
                )
            agent = cls(policy, model, chosen, gate, action_space, record.agent, value, gate_fit)
            if record.constraints is not None:
                agent.constrain(*stored_constraints(record.constraints, S, A))
            return agent
        except ConfigError as error:
            if overridden:  # the caller's argument, not the record, may be what is wrong
                raise
            raise CheckpointCorruptError(f"{where}/record.json: {error}") from error

    @classmethod
    def load(cls, path: str | Path, *, device: str = "auto", trust_env_module: bool = False) -> HybridAgent:
        """The agent :meth:`save` wrote to ``path`` (or a training run's, as
        :meth:`from_checkpoint` reads it with no overrides)."""
        return cls.from_checkpoint(path, device=device, trust_env_module=trust_env_module)

    def save(
        self, path: str | Path, *, env_id: str | None = None, env_kwargs: dict[str, Any] | None = None
    ) -> Path:
        """Write this agent to the folder ``path`` (one checkpoint: record, weights, manifest;
        atomic, replacing an agent saved there before) for :meth:`load`.

        Works for any agent of hybrid's parts, trained or built by hand: an
        :class:`~hybrid.models.dynamics.EnsembleDynamics` model, a :class:`~hybrid.models.policy.Policy`, a
        :class:`~hybrid.planners.CEMPlanner` or :class:`~hybrid.planners.QPPlanner` (or none)
        and a gate of :mod:`hybrid.gates`, with its value if it has one (the planner must
        plan with that value). ``env_id`` defaults to the planner's task's; ``env_kwargs``
        (default none) are reapplied by :meth:`load`, which remakes the env and checks its
        spaces. Loaded, the planner's random streams restart from their seeds and the known
        reward is rebuilt from :func:`hybrid.tasks.task_for` (:func:`hybrid.tasks.register_task`
        for an env of your own). Raises :class:`~hybrid.errors.ConfigError` for a part that
        cannot be saved, :class:`~hybrid.errors.CheckpointWriteError` when writing fails.
        """
        record, tensors = agent_checkpoint(self, env_id, dict(env_kwargs or {}))
        return write_checkpoint_folder(path, record.to_json(), tensors)


def _load_module(
    build: Callable[[str], torch.nn.Module], checkpoint: Checkpoint, key: str, device: str
) -> Any:
    """``build(device)`` with the checkpoint's ``key`` weights, after ``build("meta")`` (no
    memory) showed that the record's architecture has exactly the stored tensors' shapes."""
    where = f"{checkpoint.directory / key}.safetensors"
    if key not in checkpoint.tensors:
        raise CheckpointCorruptError(f"{checkpoint.directory}: no {key}.safetensors")
    stored = checkpoint.tensors[key]
    with torch.device("meta"):
        check_weights_fit(build("meta").state_dict(), stored, f"{where} (the record's {key})")
    module = build(device)
    module.load_state_dict(stored)
    module.eval()
    return module


def _with_model_rows(choice: Choice) -> Choice:
    """``choice`` with :attr:`Choice.model_rows` counted from its proposal and its plan (a
    user's planner may return a plan that is not a :class:`Plan`: it counts none)."""
    proposal_rows = 0 if choice.proposal is None else choice.proposal.model_rows
    plan_rows = getattr(choice.plan, "model_rows", 0)
    if isinstance(plan_rows, bool) or not isinstance(plan_rows, int) or plan_rows < 0:
        plan_rows = 0
    return dataclasses.replace(choice, model_rows=proposal_rows + plan_rows)


def _is_batch(obs: object) -> bool:
    """Whether ``obs`` is a 2-D batch (anything else, an ``(obs, info)`` tuple included, goes to
    the one-observation checks and their errors)."""
    if isinstance(obs, tuple):
        return False
    try:
        return np.ndim(obs) == 2  # type: ignore[arg-type]
    except (ValueError, TypeError):
        return False


def _masked_rows(mask: object, width: int | None) -> list[int]:
    """The rows where a boolean ``(N,)`` reset mask is true, else :class:`InputError`; ``N``
    must be ``width`` (the envs of the batches so far) once it is known."""
    if isinstance(mask, np.ma.MaskedArray) or (hasattr(mask, "detach") and getattr(mask, "is_meta", False)):
        raise InputError("reset(mask) needs a plain boolean (N,) array, not a masked array or a meta tensor")
    try:
        array = np.asarray(mask.detach().cpu() if hasattr(mask, "detach") else mask)
    except (TypeError, ValueError, RuntimeError) as error:
        raise InputError(
            f"reset(mask) needs a boolean (N,) array, got {type(mask).__name__}: {error}"
        ) from error
    if array.ndim != 1 or array.dtype != np.bool_:
        raise InputError(f"reset(mask) needs a boolean (N,) array, got {array.dtype} of shape {array.shape}")
    if width is not None and len(array) != width:
        raise InputError(
            f"reset(mask) has {len(array)} entries, but this agent acts for {width} envs (its batches so far)"
        )
    return [int(n) for n in np.flatnonzero(array)]
