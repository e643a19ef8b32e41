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

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from hybrid.checkpoint import check_compatible, read_checkpoint
from hybrid.configs import from_dict
from hybrid.core import Actor, DynamicsModel, Gate, Plan, Planner, Proposal, ValueFunction
from hybrid.errors import CheckpointCorruptError, ConfigError, NoValidActionError
from hybrid.gates import PolicyDisagreementGate, ValueDisagreementGate, calibrate, make_gate
from hybrid.imagination import ProposalPolicy, imagine
from hybrid.planners import QPPlannerConfig, SamplingConfig, make_planner
from hybrid.spaces import box_bounds, observation_array
from hybrid.tasks import task_for
from models.dynamics import EnsembleConfig, EnsembleDynamics
from models.limits import MAX_HORIZON, check_count
from models.policy import Policy, PolicyConfig
from models.value import ValueConfig, ValueEnsemble

Source = Literal["policy", "planner", "fallback"]

_SURPRISE_FLOOR = 1e-6
"""Added to the predictive std in :attr:`Proposal.surprise` (an exact model predicts std 0)."""


@dataclass(frozen=True)
class AgentConfig:
    """Settings of :class:`HybridAgent`."""

    imagination_horizon: int = 15
    """``k``: steps of the policy's imagined trajectory the gate looks at."""

    def __post_init__(self) -> None:
        check_count("AgentConfig", "imagination_horizon", self.imagination_horizon, MAX_HORIZON)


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


def proposal_policy(policy: Policy | Actor, model: DynamicsModel) -> ProposalPolicy:
    """What :func:`imagine` needs from a :class:`Policy` (heads -> spread) or any :class:`Actor`."""
    if isinstance(policy, Policy):

        def act_with_heads(state: Tensor) -> tuple[Tensor, Tensor | None]:
            action, spread = policy(state.to(policy.device, torch.float32)[None])
            return action[0].to(model.device), spread[0].to(model.device)

        return act_with_heads
    if isinstance(policy, Actor):

        def act(state: Tensor) -> tuple[Tensor, Tensor | None]:
            action = np.asarray(policy.act(state.detach().cpu().numpy()), dtype=np.float64)
            return torch.as_tensor(action, device=model.device).reshape(-1), None

        return act
    raise ConfigError(
        f"policy must be a models.Policy or have act(obs) and reset(), got {type(policy).__name__}"
    )


class HybridAgent:
    """System 1 / System 2 control: a policy that asks a planner when the gate says so.

    Args:
        policy: a :class:`~models.policy.Policy`, or any :class:`~hybrid.core.Actor`.
        model: the dynamics model the proposal is imagined on (and the planner plans on).
        planner: the planner, or ``None`` for a policy-only agent (the gate must never plan).
        gate: decides from the proposal whether to plan.
        action_space: the env's action space (a finite 1-D Box).
        config: the imagination horizon.
        value: a learned value; the proposal then carries its members' estimates along the
            imagined trajectory (:attr:`Proposal.values`, what ``ValueDisagreementGate`` reads).
            The planner gets its own (``make_planner(..., value=...)``).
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
    ) -> None:
        self.config = config if config is not None else AgentConfig()
        self.low, self.high = box_bounds(action_space, model.action_size)
        if isinstance(gate, PolicyDisagreementGate) and not isinstance(policy, Policy):
            raise ConfigError("PolicyDisagreementGate needs a models.Policy with heads, got an Actor")
        if isinstance(gate, ValueDisagreementGate) and value is None:
            raise ConfigError("ValueDisagreementGate needs the agent's value: HybridAgent(..., value=...)")
        if value is not None and not isinstance(value, ValueFunction):
            raise ConfigError(f"value must be a hybrid.core.ValueFunction, got {type(value).__name__}")
        self.policy, self.model, self.planner, self.gate = policy, model, planner, gate
        self.value = value
        self.action_space = action_space
        self._propose = proposal_policy(policy, model)
        self._planned_last_step = False
        self._previous_step: tuple[Tensor, Tensor] | None = None

    def reset(self) -> None:
        """Start an episode: forget the planner's warm start and the policy's state."""
        if self.planner is not None:
            self.planner.reset()
        if not isinstance(self.policy, Policy):
            self.policy.reset()
        self._planned_last_step = False
        self._previous_step = None

    def act(self, obs: object) -> np.ndarray:
        """The action for ``obs``: :meth:`choose` ``(obs).action``."""
        return self.choose(obs).action

    def propose(self, obs: object) -> Proposal:
        """The policy's imagined trajectory from ``obs`` (what the gate decides on)."""
        return imagine(
            self._propose, self.model, self._state(obs), self.config.imagination_horizon, self.value
        )

    def _state(self, obs: object) -> Tensor:
        """The validated observation ``(S,)`` on the model's device (errors: :func:`observation_array`)."""
        return torch.as_tensor(observation_array(obs, self.model.observation_size), device=self.model.device)

    def choose(self, obs: object, *, label: bool = False) -> Choice:
        """One step of imagine -> gate -> plan; see the module docstring.

        ``label=True`` (training, DAgger) runs the planner even when the gate keeps the policy's
        action: the action is still the policy's, ``Choice.plan`` holds the planner's label.
        Consecutive calls are taken to be consecutive env steps (the proposal's ``surprise``
        compares this observation with the model's prediction from the previous call's);
        :meth:`reset` starts a new episode.
        """
        state = self._state(obs)
        choice = self._choose(state, label)
        self._previous_step = (state, torch.as_tensor(choice.action, device=state.device))
        return choice

    def _surprise(self, state: Tensor) -> Tensor | None:
        """:attr:`Proposal.surprise` of ``state (S,)`` after the previous step (``None`` if none)."""
        if self._previous_step is None:
            return None
        previous_state, previous_action = self._previous_step
        with torch.no_grad():
            dtype = self.model.dtype
            prediction = self.model.predict(previous_state.to(dtype)[None], previous_action.to(dtype)[None])
            means, stds = prediction.mean[:, 0], prediction.std[:, 0]  # (E, S)
            spread = means.var(dim=0, unbiased=False) + (stds**2).mean(dim=0)
            error = (state.to(self.model.dtype) - means.mean(dim=0)).abs()
            return (error / (spread.sqrt() + _SURPRISE_FLOOR)).mean()

    def _choose(self, state: Tensor, label: bool) -> Choice:
        proposal = imagine(self._propose, self.model, state, self.config.imagination_horizon, self.value)
        proposal = dataclasses.replace(proposal, surprise=self._surprise(state))
        policy_action = proposal.actions[0].detach().cpu().numpy()
        decision = self.gate.decide(proposal)
        if not np.isfinite(policy_action).all():
            if self.planner is None:
                raise NoValidActionError(
                    f"the policy's action {policy_action} is not finite and there is no planner"
                )
            return self._think(state, None, decision.score, "the policy's action is not finite")
        if decision.use_planner and self.planner is not None:
            return self._think(state, proposal, decision.score, "")
        if label and self.planner is not None:
            labelled = self._think(state, proposal, decision.score, "")
            policy_choice = self._valid(policy_action)
            return dataclasses.replace(labelled, action=policy_choice, source="policy")
        if self._planned_last_step and self.planner is not None:
            self.planner.reset()  # its shifted warm start assumes consecutive planning steps
        self._planned_last_step = False
        return Choice(self._valid(policy_action), "policy", decision.score, None, 0.0, proposal=proposal)

    def _think(self, state: Tensor, proposal: Proposal | None, score: float, why: str) -> Choice:
        assert self.planner is not None
        start = time.perf_counter()
        try:
            plan = self.planner.plan(state, proposal)
        except Exception as error:  # a planner bug must not take the agent down: fall back, say why
            reason = f"the planner raised {type(error).__name__}: {error}"
            return self._policy_fallback(proposal, score, None, start, why, reason, error)
        planner_ms = (time.perf_counter() - start) * 1e3
        self._planned_last_step = True
        action = plan.actions[0].detach().cpu().numpy()
        if not np.isfinite(action).all():
            reason = f"the planner returned a non-finite action ({plan.reason})"
            return self._policy_fallback(proposal, score, plan, start, why, reason)
        source: Source = "planner" if plan.ok and not why else "fallback"
        return Choice(
            self._valid(action),
            source,
            score,
            plan,
            planner_ms,
            "; ".join(r for r in (why, plan.reason) if r),
            proposal,
        )

    def _policy_fallback(
        self,
        proposal: Proposal | None,
        score: float,
        plan: Plan | None,
        start: float,
        why: str,
        reason: str,
        error: Exception | None = None,
    ) -> Choice:
        """The last link of the chain: the policy's action, the planner's state cleared; with no
        finite policy action either, :class:`NoValidActionError`."""
        assert self.planner is not None
        planner_ms = (time.perf_counter() - start) * 1e3
        self.planner.reset()
        self._planned_last_step = False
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
    ) -> HybridAgent:
        """Rebuild the agent saved in ``path`` (a run directory, or one checkpoint in it).

        With no other argument it is the agent exactly as trained and evaluated (planner, gate
        and calibrated threshold from the checkpoint's record). ``planner`` (``"cem"`` or
        ``"qp"``), ``gate`` (a name of :data:`hybrid.gates.GATE_NAMES`, or a gate object),
        ``threshold``, or ``target_rate`` (recalibrated on the gate scores stored with the
        checkpoint) override it. Raises the
        :mod:`hybrid.checkpoint` errors for a corrupt or incompatible checkpoint.
        """
        checkpoint = read_checkpoint(path)
        record = checkpoint.record
        env = gym.make(record["env_id"], **record.get("env_kwargs", {}))
        check_compatible(record, {"spaces": space_record(env)}, f"checkpoint {checkpoint.directory}")
        S, A = env.observation_space.shape[0], env.action_space.shape[0]
        model = EnsembleDynamics(S, A, from_dict(EnsembleConfig, record["dynamics"], device=device))
        policy = Policy(
            S,
            torch.as_tensor(env.action_space.low),
            torch.as_tensor(env.action_space.high),
            from_dict(PolicyConfig, record["policy"], device=device),
        )
        value = (
            ValueEnsemble(S, from_dict(ValueConfig, record["value"], device=device))
            if record.get("value") is not None
            else None
        )
        modules = [(model, "dynamics"), (policy, "policy")] + (
            [(value, "value")] if value is not None else []
        )
        for module, key in modules:
            if key not in checkpoint.tensors:
                raise CheckpointCorruptError(f"{checkpoint.directory}: no {key}.safetensors")
            module.load_state_dict(checkpoint.tensors[key])
            module.eval()
        planner_record = record["planner"]
        chosen = make_planner(
            planner or planner_record["name"],
            model,
            task_for(env),
            env.action_space,
            from_dict(SamplingConfig, planner_record["sampling"]),
            from_dict(QPPlannerConfig, planner_record["qp"]),
            value,
        )
        gate_record = record["gate"]
        if target_rate is not None and threshold is None:
            threshold = calibrate(record.get("calibration_scores", []), target_rate)
        if gate is None or isinstance(gate, str):
            gate = make_gate(
                gate or gate_record["name"],
                threshold if threshold is not None else gate_record.get("threshold"),
                gate_record.get("rate"),
                int(gate_record.get("seed", 0)),
            )
        return cls(
            policy, model, chosen, gate, env.action_space, from_dict(AgentConfig, record["agent"]), value
        )


def space_record(env: gym.Env) -> dict[str, Any]:
    """The observation and action spaces of ``env`` as JSON-safe values (shape, bounds, dtype)."""

    def box(space: gym.Space) -> dict[str, Any]:
        if not isinstance(space, gym.spaces.Box):
            raise ConfigError(f"hybrid needs Box spaces, got {type(space).__name__}")
        return {
            "shape": list(space.shape),
            "low": [float(v) for v in np.asarray(space.low).reshape(-1)],
            "high": [float(v) for v in np.asarray(space.high).reshape(-1)],
            "dtype": str(space.dtype),
        }

    return {"observation": box(env.observation_space), "action": box(env.action_space)}
