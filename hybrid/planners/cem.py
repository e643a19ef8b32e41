"""Sampling-based MPC on the learned model: CEM, MPPI and random shooting as one planner.

Every iteration samples a population of action sequences from a Gaussian (clipped to the action
box), scores them with :class:`~hybrid.planners.rollout.TrajectoryScorer`, and updates the
Gaussian. The three methods differ only in that update (``SamplingConfig.update``):

- ``"cem"``: mean and std of the ``elites`` best sequences;
- ``"mppi"``: mean and std weighted by ``exp((R - max R) / temperature)`` over the population;
- ``"random_shooting"``: no update: every iteration samples around the initial mean again.

Mean and std are blended with the previous ones by ``momentum`` and the std kept in
``[min_std, max_std]`` (fractions of the action half-range). The plan returned (``choose``) is the
best-scored sequence seen in any iteration (``"best_sample"``), so its predicted return is known
and a time budget can stop after any iteration; or the final sampling mean (``"final_mean"``,
scored once more; the best sample where its return is not finite or time ran out): where many
sequences score alike (an alive bonus, a flat value), the best sample's first action is close
to random from seed to seed while the mean is steady, which is what a policy distilled from the
labels needs (TD-MPC2 and MPPI act on the mean too). The first iteration is seeded: its mean
is the previous plan shifted by one step (else the proposal, else the middle of the box), and
it contains the proposal itself and a ``prior_fraction`` of samples around it (the policy
prior, as in TD-MPC2).

iCEM (Pinneri et al. 2020) is the default: samples drawn with coloured noise along the horizon
(``noise_exponent``), a population that shrinks by ``population_decay`` each iteration, a
``keep_elites`` share of each iteration's elites scored again in the next one and, with
``shift_elites``, shifted one step into the slot's next plan; on top, ``policy_sequences``
closed-loop rollouts of the planner's policy through the model are candidates of every
iteration (TD-MPC2). Every plan counts its cost in model rows (:attr:`hybrid.core.Plan.model_rows`).

Under constraints given at run time (:meth:`CEMPlanner.constrain`, docs/safety.md) candidates
rank feasible first on every member, then by return or (the safety filter) by the closeness of
their first action to the policy's; with rate bounds every sampled sequence is clipped into
them, step by step from the row's previous action (``Proposal.previous_action``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import torch
from torch import Tensor

from hybrid.constraints import Constraints, Objective
from hybrid.core import DynamicsModel, Plan, Proposal, Task, ValueFunction
from hybrid.errors import ConfigError
from hybrid.models.limits import (
    MAX_HORIZON,
    MAX_ITERATIONS,
    MAX_PLAN_ROWS,
    MAX_POPULATION,
    check_count,
    check_plan_flops,
    check_seed,
    check_work,
)
from hybrid.planners.common import (
    RowGenerators,
    SequenceMemory,
    batch_proposals,
    batch_rows,
    first_action_distance,
    policy_first_actions,
    previous_actions,
    validated_batch,
    validated_obs,
)
from hybrid.planners.rollout import ClosedLoop, Propagation, TrajectoryScorer

MeanUpdate = Literal["cem", "mppi", "random_shooting"]
MAX_NOISE_EXPONENT = 6.0
"""The largest ``noise_exponent`` (beyond it the noise is a ramp along the horizon)."""
PlanChoice = Literal["best_sample", "final_mean"]
PolicyFunction = Callable[[Tensor], Tensor]
"""``states (R, S) -> actions (R, A)``: the policy whose rollouts are CEM's policy sequences."""


FILTER_BLENDS = 16
"""Points on the segment from the policy's first action to the filter's best feasible one that
the filter scores last (:meth:`CEMPlanner._toward_the_policy`): the least change it finds is
within 1/15 of that segment of the least change along it."""


PLAIN_CEM: dict[str, float | bool | int] = {
    "noise_exponent": 0.0,
    "population_decay": 1.0,
    "keep_elites": 0.0,
    "shift_elites": False,
    "policy_sequences": 0,
}
"""The iCEM fields of :class:`SamplingConfig` switched off: plain CEM (what every record
written before them planned with; :func:`hybrid.record.migrate` fills them in so)."""


@dataclass(frozen=True)
class SamplingConfig:
    """Settings of :class:`CEMPlanner`. The defaults are iCEM's (48 samples decaying by 1.25
    over 4 iterations, 8 policy sequences: 3,000 model rows a plan on a 5-member ensemble at
    ``H = 15``), chosen on the measured return / cost front (docs/results_system2.md, "System 2 at a
    tenth of the cost"); plain CEM as it was the default is ``SamplingConfig(population=400,
    elites=40, iterations=5, **PLAIN_CEM)``."""

    horizon: int = 15
    """Planned steps ``H``."""
    population: int = 48
    """Sequences sampled at the first iteration (later ones: ``population_decay``)."""
    elites: int = 6
    """Best sequences the CEM update uses."""
    iterations: int = 4
    """Sample-score-update rounds per plan."""
    update: MeanUpdate = "cem"
    """How a scored population moves the sampling distribution (module docstring)."""
    momentum: float = 0.1
    """Share of the previous mean and std kept at each update."""
    initial_std: float = 0.5
    """Initial std, as a fraction of the action half-range."""
    min_std: float = 0.05
    """Std floor, as a fraction of the action half-range."""
    max_std: float = 1.0
    """Std ceiling, as a fraction of the action half-range."""
    temperature: float = 1.0
    """MPPI's temperature, in units of return; > 0."""
    prior_fraction: float = 0.05
    """Share of the first population sampled around the proposal's actions."""
    prior_std: float = 0.1
    """Std of those samples and of the policy sequences' action noise, as a fraction of the
    action half-range."""
    noise_exponent: float = 2.0
    """iCEM's ``beta``: the sampling noise has a power spectrum ``~ f^-beta`` along the horizon
    (0: white, as plain CEM; 2-3: smooth sequences; iCEM used 0.25 for HalfCheetah)."""
    population_decay: float = 1.25
    """iCEM's ``gamma``: iteration ``i`` samples ``population / gamma^i`` sequences (never fewer
    than ``2 elites``); 1 keeps the population."""
    keep_elites: float = 0.3
    """iCEM's elite keeping: this share of an iteration's elites is scored again in the next
    one (and, with ``shift_elites``, in the next plan's first iteration); 0 keeps none."""
    shift_elites: bool = True
    """Carry the kept elites of the last iteration into the next plan of the same slot,
    shifted one step (the last action held), as iCEM does."""
    policy_sequences: int = 8
    """Candidates made by the planner's policy acting in closed loop through the model (the
    first without noise, the others with ``prior_std`` action noise), each on one member, in
    the first iteration's own model calls (no rollout of their own with ``"split"``), then
    scored in every iteration, as TD-MPC2 does; none for a planner without a policy."""
    propagation: Propagation = "split"
    """``"split"``: each sequence on one member; ``"all"``: on every member (E times the work)."""
    disagreement_penalty: float = 0.0
    """Return penalty per unit of summed ensemble disagreement (needs ``propagation="all"``)."""
    discount: float = 1.0
    """Per-step reward discount (with a value: its ``gamma``, see ``hybrid.planners.rollout``)."""
    value_pessimism: float = 0.0
    """``kappa``: the terminal value is the value members' ``mean - kappa std`` (with a value)."""
    choose: PlanChoice = "best_sample"
    """The plan: the best-scored sequence, or the final sampling mean (module docstring)."""
    time_budget_ms: float | None = None
    """Wall-clock budget per plan; the best sequence so far is returned when it runs out."""
    seed: int = 0
    """Seeds the sampling: the same seed, model and inputs give the same plan."""

    def __post_init__(self) -> None:
        limits = (
            ("horizon", MAX_HORIZON),
            ("population", MAX_POPULATION),
            ("elites", MAX_POPULATION),
            ("iterations", MAX_ITERATIONS),
        )
        for name, maximum in limits:
            check_count("SamplingConfig", name, getattr(self, name), maximum)
        check_count("SamplingConfig", "policy_sequences", self.policy_sequences, MAX_POPULATION, minimum=0)
        if self.elites > self.population:
            raise ConfigError(f"elites ({self.elites}) must not exceed population ({self.population})")
        if not (math.isfinite(self.noise_exponent) and 0.0 <= self.noise_exponent <= MAX_NOISE_EXPONENT):
            raise ConfigError(
                f"noise_exponent must be in [0, {MAX_NOISE_EXPONENT}], got {self.noise_exponent}"
            )
        if not (math.isfinite(self.population_decay) and 1.0 <= self.population_decay <= 100.0):
            raise ConfigError(f"population_decay must be in [1, 100], got {self.population_decay}")
        if not (math.isfinite(self.keep_elites) and 0.0 <= self.keep_elites <= 1.0):
            raise ConfigError(f"keep_elites must be in [0, 1], got {self.keep_elites}")
        if not isinstance(self.shift_elites, bool):
            raise ConfigError(f"shift_elites must be a bool, got {self.shift_elites!r}")
        if self.choose not in ("best_sample", "final_mean"):
            raise ConfigError(f"choose must be 'best_sample' or 'final_mean', got {self.choose!r}")
        if self.update not in ("cem", "mppi", "random_shooting"):
            raise ConfigError(f"update must be 'cem', 'mppi' or 'random_shooting', got {self.update!r}")
        if not (math.isfinite(self.momentum) and 0.0 <= self.momentum < 1.0):
            raise ConfigError(f"momentum must be in [0, 1), got {self.momentum}")
        if not (math.isfinite(self.temperature) and self.temperature > 0.0):
            raise ConfigError(f"temperature must be finite and > 0, got {self.temperature}")
        if not (math.isfinite(self.value_pessimism) and self.value_pessimism >= 0.0):
            raise ConfigError(f"value_pessimism must be finite and >= 0, got {self.value_pessimism}")
        stds = (self.min_std, self.initial_std, self.max_std)
        if not (all(math.isfinite(s) for s in stds) and 0.0 < self.min_std <= self.max_std):
            raise ConfigError(f"need finite 0 < min_std <= max_std, got {self.min_std}, {self.max_std}")
        if not self.min_std <= self.initial_std <= self.max_std:
            raise ConfigError(f"initial_std must lie in [min_std, max_std], got {self.initial_std}")
        if not (
            0.0 <= self.prior_fraction <= 1.0 and math.isfinite(self.prior_std) and self.prior_std >= 0.0
        ):
            raise ConfigError(
                "need prior_fraction in [0, 1] and finite prior_std >= 0, "
                f"got {self.prior_fraction}, {self.prior_std}"
            )
        if self.time_budget_ms is not None and not (
            math.isfinite(self.time_budget_ms) and self.time_budget_ms > 0
        ):
            raise ConfigError(f"time_budget_ms must be finite and > 0 or None, got {self.time_budget_ms}")
        check_seed("SamplingConfig", "seed", self.seed)
        check_work(
            "SamplingConfig", "sequence steps (horizon x candidates)", self.sequence_steps(), MAX_PLAN_ROWS
        )

    def populations(self) -> list[int]:
        """The Gaussian samples of each iteration: ``population / gamma^i``, at least ``2
        elites`` (and at most ``population``); the policy sequences and kept elites come on top."""
        floor = min(self.population, 2 * self.elites)
        decay = self.population_decay
        return [max(floor, round(self.population / decay**i)) for i in range(self.iterations)]

    def sequence_steps(self) -> int:
        """An upper bound of the sequence-steps a plan scores: every iteration's samples, kept
        elites and policy sequences, times the horizon (model rows with ``"split"``; times the
        members with ``"all"``)."""
        candidates = sum(self.populations()) + self.iterations * (self.elites + self.policy_sequences)
        return candidates * self.horizon


def colored_noise(
    shape: tuple[int, int, int], exponent: float, generator: torch.Generator, dtype: torch.dtype
) -> Tensor:
    """``shape = (P, H, A)`` standard Gaussian noise whose power spectrum along ``H`` falls as
    ``f^-exponent`` (iCEM's coloured noise; ``exponent = 0`` is white noise, drawn directly).

    Each of the ``rfft`` frequencies ``f_k = k / H`` gets complex Gaussian coefficients of
    amplitude ``max(f_k, 1/H)^(-exponent/2)`` (the zero and Nyquist frequencies real), the
    inverse transform gives the sequences, and their stationary variance (known in closed
    form from the amplitudes) is scaled to one at every step.
    """
    P, H, A = shape
    if exponent == 0.0:
        return torch.randn(shape, generator=generator, dtype=dtype, device=generator.device)
    frequencies = torch.fft.rfftfreq(H, dtype=torch.float64, device=generator.device)
    amplitude = frequencies.clamp_min(1.0 / H) ** (-exponent / 2)  # (F,)
    real = torch.randn(
        (P, A, len(frequencies)), generator=generator, dtype=torch.float64, device=generator.device
    )
    imaginary = torch.randn(real.shape, generator=generator, dtype=torch.float64, device=generator.device)
    real_only = torch.zeros(len(frequencies), dtype=torch.bool, device=generator.device)
    real_only[0] = True
    if H % 2 == 0:
        real_only[-1] = True
    # a real-only coefficient carries its power in one part: sqrt(2) keeps white noise white
    real = real * torch.where(real_only, math.sqrt(2.0), 1.0) * amplitude
    imaginary = torch.where(real_only, 0.0, imaginary * amplitude)
    sequences = torch.fft.irfft(torch.complex(real, imaginary), n=H)  # (P, A, H)
    # irfft: y_t = (X_0 + 2 sum_k Re(X_k e^{2 pi i k t / H}) + X_{H/2} (-1)^t) / H
    power = torch.where(real_only, 2.0, 4.0) * amplitude**2
    variance = power.sum() / H**2
    return (sequences / variance.sqrt()).transpose(1, 2).to(dtype)


class CEMPlanner:
    """CEM (or MPPI, or random shooting; iCEM with its settings) over action sequences on a
    dynamics model.

    Args:
        model: the dynamics model (``EnsembleDynamics`` or an exact one).
        task: known reward and termination (``hybrid.tasks.task_for(env)``).
        action_space: a Box with finite bounds.
        config: the sampling settings.
        value: a terminal value ``gamma^H V(s_H)`` for every candidate alive at the horizon, or
            ``None`` (the horizon's rewards alone, as without one).
        policy: ``states (R, S) -> actions (R, A)``, whose closed-loop rollouts through the
            model are ``config.policy_sequences`` of the candidates (:meth:`attach_policy`).
    """

    def __init__(
        self,
        model: DynamicsModel,
        task: Task,
        action_space: gym.Space,
        config: SamplingConfig | None = None,
        value: ValueFunction | None = None,
        policy: PolicyFunction | None = None,
    ) -> None:
        self.config = config if config is not None else SamplingConfig()
        self.model = model
        config = self.config
        rows = config.sequence_steps() * (model.ensemble_size if config.propagation == "all" else 1)
        if config.propagation == "all":
            check_work("CEMPlanner", "sequence steps x members (propagation 'all')", rows, MAX_PLAN_ROWS)
        check_plan_flops("CEMPlanner", rows, model)
        self.scorer = TrajectoryScorer(
            model,
            task,
            config.propagation,
            config.discount,
            config.disagreement_penalty,
            value,
            config.value_pessimism,
        )
        self.memory = SequenceMemory(self.config.horizon, action_space, model)
        self.half_range = self.memory.half_range
        self.generators = RowGenerators(self.config.seed, model.device)
        """Slot ``r``'s random stream, seeded ``row_seed(config.seed, r)`` (slot 0: ``config.seed``)."""
        self.policy = policy
        self.constraints: Constraints | None = None
        self.objective: Objective = "planner"
        self._elites: dict[int, Tensor] = {}
        """Per slot, the kept elites ``(k, H, A)`` of its last plan (``shift_elites``)."""

    def constrain(self, constraints: Constraints | None, objective: Objective = "planner") -> None:
        """Plan under ``constraints`` from now on (``None``: none, as built): every candidate is
        rolled out on every member (``"all"`` propagation, ``E`` times the model rows of
        ``"split"``) and ranked feasible first, on its worst member's violation, then by
        ``objective``: ``"planner"`` the predicted return, ``"filter"`` the closeness of its
        first action to the policy's (the proposal's ``actions[0]``; a row planned without a
        proposal ranks by return), the predictive safety filter's minimal change. When no
        candidate is feasible, the least violating one is the plan, and its
        :attr:`~hybrid.core.Plan.reason` says so."""
        if objective not in ("planner", "filter"):
            raise ConfigError(f"objective must be 'planner' or 'filter', got {objective!r}")
        if objective == "filter" and constraints is None:
            raise ConfigError(
                "the filter objective needs constraints (without, it keeps the policy's action)"
            )
        config = self.config
        propagation: Propagation = config.propagation if constraints is None else "all"
        if propagation == "all":
            rows = config.sequence_steps() * self.model.ensemble_size
            check_work(
                "CEMPlanner", "sequence steps x members (constraints: every member)", rows, MAX_PLAN_ROWS
            )
        self.scorer = self.scorer.rebuilt(self.scorer.task, propagation, constraints)
        self.constraints, self.objective = constraints, objective

    def set_task(self, task: Task) -> None:
        """Score sequences with ``task``'s reward and termination from now on (a ``None`` part:
        the model's learned head); the constraints and the terminal value stay. The caller
        checks the task fits (:meth:`hybrid.agent.HybridAgent.set_task` does)."""
        self.scorer = self.scorer.rebuilt(task, self.scorer.propagation, self.constraints)

    def set_value(self, value: ValueFunction | None) -> None:
        """Add ``value`` at the horizon from now on (``None``: no terminal value), in place of
        the one built with (:meth:`hybrid.agent.HybridAgent.set_terminal_cost` passes one)."""
        self.scorer = self.scorer.with_value(value)

    def attach_policy(self, policy: PolicyFunction | None) -> None:
        """Roll ``policy`` (``states (R, S) -> actions (R, A)``) out for the policy sequences."""
        self.policy = policy

    def reset(self, rows: Sequence[int] | None = None) -> None:
        """Forget the previous plan (the warm start) of ``rows``, of every slot when ``None``."""
        self.memory.clear(rows)
        if rows is None:
            self._elites.clear()
        for row in rows or ():
            self._elites.pop(int(row), None)

    def reseed(self, seed: int) -> None:
        """Restart every slot's random stream as if the planner had been made with ``seed``."""
        self.generators.reseed(seed)

    def populations(self) -> list[int]:
        """The Gaussian samples of each iteration (:meth:`SamplingConfig.populations`)."""
        return self.config.populations()

    @torch.no_grad()
    def plan(self, obs: Tensor, proposal: Proposal | None = None) -> Plan:
        """Plan ``H`` actions from ``obs (S,)`` with slot 0's warm start and random stream; see the
        module docstring for the seeding."""
        return self._plan_rows(validated_obs(obs, self.model)[None], [proposal], [0])[0]

    @torch.no_grad()
    def plan_batch(
        self,
        obs: Tensor,
        proposals: Sequence[Proposal | None] | None = None,
        rows: Sequence[int] | None = None,
    ) -> list[Plan]:
        """Plan from each of ``obs (B, S)`` in one model call per horizon step and iteration.

        Row ``b`` uses warm-start slot ``rows[b]`` (default ``b``), that slot's random stream and
        ``proposals[b]``: its plan is the one :meth:`plan` gives from ``obs[b]`` with a planner
        seeded ``row_seed(seed, rows[b])``, up to the float rounding of the larger model call.
        The time budget is for the whole batch.
        """
        obs = validated_batch(obs, self.model)
        return self._plan_rows(obs, batch_proposals(len(obs), proposals), batch_rows(len(obs), rows))

    def _plan_rows(self, obs: Tensor, proposals: list[Proposal | None], slots: list[int]) -> list[Plan]:
        """:meth:`plan_batch` of validated ``obs (B, S)``, one proposal and one slot per row."""
        start = time.perf_counter()
        rows_before = self.scorer.rows_spent
        config = self.config
        deadline = None if config.time_budget_ms is None else start + config.time_budget_ms / 1e3
        B = obs.shape[0]
        priors = [self.memory.prior(proposal) for proposal in proposals]
        mean = torch.stack(
            [self.memory.initial_mean(prior, row) for prior, row in zip(priors, slots, strict=True)]
        )
        std = (config.initial_std * self.half_range).expand_as(mean).clone()
        best_actions, best_return = mean.clone(), mean.new_full((B,), -math.inf)
        best_objective, best_violation = best_return.clone(), mean.new_full((B,), math.inf)
        references = self._filter_references(proposals, mean)
        previous = previous_actions(proposals, mean)
        completed, reason = 0, ""
        finite_share = torch.zeros(B)
        elite_history: list[Tensor] = []
        carried = self._shifted_elites(slots)
        policy_noise = self._policy_noise(obs, slots)
        policy_candidates = None  # (B, N, H, A) once rolled out
        if policy_noise is not None and self.scorer.propagation != "split":
            looped = ClosedLoop(self._policy(), policy_noise, self.memory.clip)
            policy_candidates = self.scorer.policy_sequences(obs, looped)
        kept_count = round(config.keep_elites * config.elites)
        for iteration, samples in enumerate(self.populations()):
            population = self._sample(mean, std, priors if iteration == 0 else [None] * B, slots, samples)
            extra = [part for part in (carried, policy_candidates) if part is not None]
            closed_loop = None
            if policy_noise is not None and policy_candidates is None:  # rolled out with the others
                closed_loop = ClosedLoop(self._policy(), policy_noise, self.memory.clip)
                extra.append(torch.zeros_like(policy_noise))
            if extra:
                population = torch.cat([population, *extra], dim=1)
            population = self._rate_limited(population, previous)
            scores = self.scorer.score_batch(
                obs, population, deadline, closed_loop=closed_loop, previous_actions=previous
            )
            if scores is None:
                reason = f"time budget of {config.time_budget_ms} ms: stopped after {completed} iterations"
                break
            if scores.closed_loop_actions is not None:
                policy_candidates = scores.closed_loop_actions
                population[:, population.shape[1] - policy_candidates.shape[1] :] = policy_candidates
            completed += 1
            returns = scores.returns
            finite = torch.isfinite(returns)
            finite_share = finite.float().mean(dim=1).cpu()
            objective = self._objective(returns, population, references)
            violation = self._violation(scores.violation, returns)
            top = self._ranked(returns, objective, violation)[:, : config.elites]  # -inf ranks last
            elite_history.append(self._elite_means(returns.gather(1, top)))
            first = top[:, :1]
            candidate_objective = objective.gather(1, first)[:, 0]
            candidate_violation = violation.gather(1, first)[:, 0]
            improved = ((candidate_violation < best_violation) & torch.isfinite(candidate_objective)) | (
                (candidate_violation == best_violation) & (candidate_objective > best_objective)
            )
            chosen = population[torch.arange(B), top[:, 0]]
            best_actions = torch.where(improved[:, None, None], chosen, best_actions)
            best_return = torch.where(improved, returns.gather(1, first)[:, 0], best_return)
            best_objective = torch.where(improved, candidate_objective, best_objective)
            best_violation = torch.where(improved, candidate_violation, best_violation)
            carried = population[torch.arange(B)[:, None], top[:, :kept_count]] if kept_count else None
            if config.update != "random_shooting":
                weighed = objective if self.constraints is None else self._weighed(objective, violation)
                mean, std = self._update(mean, std, population, weighed, top, finite.sum(dim=1))
        if config.choose == "final_mean" and not reason:
            final = self._rate_limited(self.memory.clip(mean)[:, None], previous)[:, 0]
            scored = self.scorer.score_batch(obs, final[:, None], deadline, previous_actions=previous)
            if scored is not None:
                final_violation = self._violation(scored.violation, scored.returns)[:, 0]
                better = (
                    torch.isfinite(scored.returns[:, 0])
                    & torch.isfinite(best_return)
                    & (final_violation <= best_violation)
                )
                best_violation = torch.where(better, final_violation, best_violation)
                best_actions = torch.where(better[:, None, None], final, best_actions)
                best_return = torch.where(better, scored.returns[:, 0], best_return)
        if references is not None and not reason:
            refined = self._toward_the_policy(
                obs, best_actions, best_return, best_violation, references, deadline, previous
            )
            if refined is not None:
                best_actions, best_return, best_violation = refined
        self._keep_elites(carried, slots)
        milliseconds = (time.perf_counter() - start) * 1e3
        model_rows = (self.scorer.rows_spent - rows_before) // B
        plans = []
        for b, (prior, row) in enumerate(zip(priors, slots, strict=True)):
            stats = {
                "planner/iterations": float(completed),
                "planner/ms": milliseconds,
                "planner/batch": float(B),
                "planner/finite_share": float(finite_share[b]),
                "planner/policy_sequences": float(
                    0 if policy_candidates is None else policy_candidates.shape[1]
                ),
            }
            if self.constraints is not None:
                stats["planner/violation"] = float(best_violation[b])
            firsts = [float(h[b]) for h in elite_history if math.isfinite(float(h[b]))]
            if firsts:
                stats["planner/elite_return_first"] = firsts[0]
                stats["planner/elite_return_last"] = firsts[-1]
            if not math.isfinite(float(best_return[b])):
                why = (
                    f"{reason}; no trajectory with a finite return"
                    if reason
                    else "every return was non-finite"
                )
                fallback = self.memory.fallback(prior, row)
                plans.append(Plan(fallback, -math.inf, False, why, stats, model_rows))
                continue
            self.memory.remember(best_actions[b], row)
            why = reason
            if self.constraints is not None and float(best_violation[b]) > 0.0:
                infeasible = self.constraints.infeasible(float(best_violation[b]))
                why = f"{reason}; {infeasible}" if reason else infeasible
            plans.append(Plan(best_actions[b].clone(), float(best_return[b]), True, why, stats, model_rows))
        return plans

    def _toward_the_policy(
        self,
        obs: Tensor,
        best: Tensor,
        best_return: Tensor,
        violation: Tensor,
        references: Tensor,
        deadline: float | None,
        previous: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor] | None:
        """The filter's last step: for each row whose best sequence ``best (B, H, A)`` is
        feasible (``violation (B,)`` 0), its first action moved back toward the policy's
        (``FILTER_BLENDS`` points on the segment from the policy's action to it, the rest of
        the sequence kept) and the feasible one nearest the policy's taken: ``(actions (B, H,
        A), returns (B,), violation (B,))``, ``best_return`` where none is; ``None`` if time
        ran out (then the sequences stay as they are)."""
        B = best.shape[0]
        blend = torch.linspace(0.0, 1.0, FILTER_BLENDS, dtype=best.dtype, device=best.device)
        known = torch.where(torch.isnan(references), best[:, 0], references)  # a row without: unchanged
        firsts = known[:, None] + blend[None, :, None] * (best[:, None, 0] - known[:, None])
        candidates = best[:, None].repeat(1, FILTER_BLENDS, 1, 1)
        candidates[:, :, 0] = firsts
        scores = self.scorer.score_batch(obs, candidates, deadline, previous_actions=previous)
        if scores is None:
            return None
        objective = self._objective(scores.returns, candidates, references)
        blended_violation = self._violation(scores.violation, scores.returns)
        # only feasible blends count; the last blend is the best sequence itself
        usable = (blended_violation <= 0.0) & torch.isfinite(objective) & (violation <= 0.0)[:, None]
        pick = torch.where(usable, objective, torch.full_like(objective, -math.inf)).argmax(dim=1)
        take = usable[torch.arange(B), pick]
        chosen = candidates[torch.arange(B), pick]
        return (
            torch.where(take[:, None, None], chosen, best),
            torch.where(take, scores.returns[torch.arange(B), pick], best_return),
            torch.where(take, blended_violation[torch.arange(B), pick], violation),
        )

    def _filter_references(self, proposals: list[Proposal | None], like: Tensor) -> Tensor | None:
        """``(B, A)`` the policy's first actions the filter stays near (NaN for a row without a
        proposal, which then ranks by return); ``None`` for the planner's objective."""
        return policy_first_actions(proposals, like) if self.objective == "filter" else None

    def _objective(self, returns: Tensor, population: Tensor, references: Tensor | None) -> Tensor:
        """``(B, P)`` what ranks candidates of equal violation, higher first: the return, or
        (the filter) minus the squared distance of the first action to the row's reference in
        half-ranges; ``-inf`` wherever the return is not finite (a broken rollout)."""
        if references is None:
            return returns
        distance = first_action_distance(population, references, self.half_range)
        objective = torch.where(torch.isnan(references[:, :1]), returns, -distance)
        return torch.where(torch.isfinite(returns), objective, torch.full_like(returns, -math.inf))

    @staticmethod
    def _violation(violation: Tensor | None, returns: Tensor) -> Tensor:
        """``(B, P)`` each candidate's violation, NaN read as ``inf``; zeros without constraints."""
        if violation is None:
            return torch.zeros_like(returns)
        return torch.where(torch.isnan(violation), math.inf, violation)

    def _ranked(self, returns: Tensor, objective: Tensor, violation: Tensor) -> Tensor:
        """``(B, P)`` candidate indices best first: the least violation (a non-finite objective
        last), then the highest objective, then the highest return. Without constraints and
        with the planner's objective, ``topk`` of the returns."""
        if self.constraints is None and self.objective == "planner":
            return torch.topk(returns, self.config.elites, dim=1).indices
        order = torch.argsort(returns, dim=1, descending=True, stable=True)
        order = order.gather(
            1, torch.argsort(objective.gather(1, order), dim=1, descending=True, stable=True)
        )
        primary = torch.where(torch.isfinite(objective), violation, torch.full_like(violation, math.inf))
        return order.gather(1, torch.argsort(primary.gather(1, order), dim=1, stable=True))

    @staticmethod
    def _weighed(objective: Tensor, violation: Tensor) -> Tensor:
        """``(B, P)`` what MPPI weighs: the objective of the feasible candidates (``-inf`` for
        the others) in a row that has one, minus the violation in a row that has none."""
        feasible = violation <= 0.0
        some = feasible.any(dim=1, keepdim=True)
        return torch.where(
            some, torch.where(feasible, objective, torch.full_like(objective, -math.inf)), -violation
        )

    def _shifted_elites(self, slots: list[int]) -> Tensor | None:
        """``(B, k, H, A)``: each slot's kept elites of its previous plan, advanced one step (the
        last action held), for the first iteration; ``None`` unless every slot has them."""
        if not self.config.shift_elites:
            return None
        kept = [self._elites.get(slot) for slot in slots]
        if any(elites is None for elites in kept):
            return None
        stacked = torch.stack([elites for elites in kept if elites is not None])
        return torch.cat([stacked[:, :, 1:], stacked[:, :, -1:]], dim=2)

    def _keep_elites(self, carried: Tensor | None, slots: list[int]) -> None:
        """Remember each slot's last kept elites ``carried (B, k, H, A)`` for its next plan."""
        if not self.config.shift_elites or carried is None:
            return
        for b, slot in enumerate(slots):
            if bool(torch.isfinite(carried[b]).all()):
                self._elites[slot] = carried[b].clone()
            else:
                self._elites.pop(slot, None)

    def _policy_noise(self, obs: Tensor, slots: list[int]) -> Tensor | None:
        """``(B, N, H, A)``: the action noise of each row's ``policy_sequences`` (the first
        sequence without; ``prior_std`` from the row's stream for the others); ``None`` without
        a policy or with ``policy_sequences = 0``."""
        config = self.config
        if self.policy is None or config.policy_sequences == 0:
            return None
        count, H, A = config.policy_sequences, config.horizon, self.model.action_size
        noise = torch.stack(
            [
                torch.randn((count, H, A), generator=self.generators[row], dtype=obs.dtype, device=obs.device)
                for row in slots
            ]
        )
        noise[:, 0] = 0.0
        return noise * config.prior_std * self.half_range

    def _rate_limited(self, population: Tensor, previous: Tensor) -> Tensor:
        """``population (B, P, H, A)`` kept inside the constraints' rate bounds, each row's
        first step from ``previous (B, A)`` (:meth:`~hybrid.constraints.Constraints.rate_limited`):
        without them most samples of a tight rate bound would be infeasible. Unchanged without
        rate bounds; closed-loop candidates, made during the scoring, are scored as they are."""
        if self.constraints is None or not self.constraints.rates:
            return population
        return self.constraints.rate_limited(population, previous[:, None], self.memory.low, self.memory.high)

    def _policy(self) -> PolicyFunction:
        assert self.policy is not None
        return self.policy

    def _sample(
        self, mean: Tensor, std: Tensor, priors: Sequence[Tensor | None], rows: list[int], count: int
    ) -> Tensor:
        """``(B, count, H, A)``: per row the mean, then (first iteration) the prior and samples
        around it, then samples around the mean with ``noise_exponent``-coloured noise, each row
        from its slot's stream; all clipped."""
        config = self.config
        shape = (count, mean.shape[1], mean.shape[2])
        noise = torch.stack(
            [colored_noise(shape, config.noise_exponent, self.generators[row], mean.dtype) for row in rows]
        )
        samples = mean[:, None] + std[:, None] * noise
        samples[:, 0] = mean
        n_prior = min(count - 1, max(1, round(config.prior_fraction * count)))
        for b, prior in enumerate(priors):
            if prior is not None and count > 1:
                samples[b, 1 : 1 + n_prior] = (
                    prior + config.prior_std * self.half_range * noise[b, 1 : 1 + n_prior]
                )
                samples[b, 1] = prior
        return self.memory.clip(samples)

    @staticmethod
    def _elite_means(values: Tensor) -> Tensor:
        """``(B,)`` the mean of each row's finite elite returns (NaN for a row with none)."""
        finite = torch.isfinite(values)
        total = torch.where(finite, values, torch.zeros_like(values)).sum(dim=1)
        return total / finite.sum(dim=1)

    def _update(
        self, mean: Tensor, std: Tensor, population: Tensor, returns: Tensor, top: Tensor, finite: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The new ``(mean, std)`` ``(B, H, A)`` from each row's ``elites`` best of the
        ``population (B, P, H, A)`` (``top (B, elites)`` their indices; CEM) or its whole scored
        population (MPPI); a ``-inf`` return never counts, and a row with no finite return
        (``finite (B,)`` counts them) keeps its distribution."""
        config = self.config
        B = population.shape[0]
        if config.update == "cem":
            elites = population[torch.arange(B)[:, None], top]  # (B, elites, H, A)
            new_mean, new_std = elites.mean(dim=1), elites.std(dim=1, unbiased=False)
            for b in torch.nonzero((finite > 0) & (finite < config.elites)).flatten().tolist():
                few = elites[b, : int(finite[b])]  # only the finite ones
                new_mean[b], new_std[b] = few.mean(dim=0), few.std(dim=0, unbiased=False)
        else:
            shifted = returns - returns.max(dim=1, keepdim=True).values  # exp(-inf) = 0
            weights = torch.softmax(shifted / config.temperature, dim=1)
            new_mean = torch.einsum("bp,bpha->bha", weights, population)
            new_std = torch.einsum("bp,bpha->bha", weights, (population - new_mean[:, None]) ** 2).sqrt()
        keep = (finite == 0)[:, None, None]
        new_mean, new_std = torch.where(keep, mean, new_mean), torch.where(keep, std, new_std)
        mean = config.momentum * mean + (1 - config.momentum) * new_mean
        std = config.momentum * std + (1 - config.momentum) * new_std
        return mean, std.clamp(config.min_std * self.half_range, config.max_std * self.half_range)
