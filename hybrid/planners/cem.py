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
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Plan, Proposal, Task, ValueFunction
from hybrid.errors import ConfigError
from hybrid.models.limits import MAX_HORIZON, MAX_ITERATIONS, MAX_POPULATION, check_count
from hybrid.planners.common import (
    RowGenerators,
    SequenceMemory,
    batch_proposals,
    batch_rows,
    validated_batch,
    validated_obs,
)
from hybrid.planners.rollout import Propagation, TrajectoryScorer

MeanUpdate = Literal["cem", "mppi", "random_shooting"]
PlanChoice = Literal["best_sample", "final_mean"]


@dataclass(frozen=True)
class SamplingConfig:
    """Settings of :class:`CEMPlanner`."""

    horizon: int = 15
    """Planned steps ``H``."""
    population: int = 400
    """Sequences sampled per iteration."""
    elites: int = 40
    """Best sequences the CEM update uses."""
    iterations: int = 5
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
    """Std of those samples, as a fraction of the action half-range."""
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
        if self.elites > self.population:
            raise ConfigError(f"elites ({self.elites}) must not exceed population ({self.population})")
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


class CEMPlanner:
    """CEM (or MPPI, or random shooting) over action sequences on a dynamics model.

    Args:
        model: the dynamics model (``EnsembleDynamics`` or an exact one).
        task: known reward and termination (``hybrid.tasks.task_for(env)``).
        action_space: a Box with finite bounds.
        config: the sampling settings.
        value: a terminal value ``gamma^H V(s_H)`` for every candidate alive at the horizon, or
            ``None`` (the horizon's rewards alone, as without one).
    """

    def __init__(
        self,
        model: DynamicsModel,
        task: Task,
        action_space: gym.Space,
        config: SamplingConfig | None = None,
        value: ValueFunction | None = None,
    ) -> None:
        self.config = config if config is not None else SamplingConfig()
        self.model = model
        config = self.config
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
        self.half_range = (self.memory.high - self.memory.low) / 2
        self.generators = RowGenerators(self.config.seed, model.device)
        """Slot ``r``'s random stream, seeded ``row_seed(config.seed, r)`` (slot 0: ``config.seed``)."""

    def reset(self, rows: Sequence[int] | None = None) -> None:
        """Forget the previous plan (the warm start) of ``rows``, of every slot when ``None``."""
        self.memory.clear(rows)

    def reseed(self, seed: int) -> None:
        """Restart every slot's random stream as if the planner had been made with ``seed``."""
        self.generators.reseed(seed)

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
        config = self.config
        deadline = None if config.time_budget_ms is None else start + config.time_budget_ms / 1e3
        B = obs.shape[0]
        priors = [self.memory.prior(proposal) for proposal in proposals]
        mean = torch.stack(
            [self.memory.initial_mean(prior, row) for prior, row in zip(priors, slots, strict=True)]
        )
        std = (config.initial_std * self.half_range).expand_as(mean).clone()
        best_actions, best_return = mean.clone(), mean.new_full((B,), -math.inf)
        completed, reason = 0, ""
        finite_share = torch.zeros(B)
        elite_history: list[Tensor] = []
        for iteration in range(config.iterations):
            population = self._sample(mean, std, priors if iteration == 0 else [None] * B, slots)
            scores = self.scorer.score_batch(obs, population, deadline)
            if scores is None:
                reason = f"time budget of {config.time_budget_ms} ms: stopped after {completed} iterations"
                break
            completed += 1
            returns = scores.returns
            finite = torch.isfinite(returns)
            finite_share = finite.float().mean(dim=1).cpu()
            top = torch.topk(returns, config.elites, dim=1)  # -inf ranks last
            elite_history.append(self._elite_means(top.values))
            improved = top.values[:, 0] > best_return
            chosen = population[torch.arange(B), top.indices[:, 0]]
            best_actions = torch.where(improved[:, None, None], chosen, best_actions)
            best_return = torch.where(improved, top.values[:, 0], best_return)
            if config.update != "random_shooting":
                mean, std = self._update(mean, std, population, returns, top.indices, finite.sum(dim=1))
        if config.choose == "final_mean" and not reason:
            final = self.memory.clip(mean)
            scored = self.scorer.score_batch(obs, final[:, None], deadline)
            if scored is not None:
                better = torch.isfinite(scored.returns[:, 0]) & torch.isfinite(best_return)
                best_actions = torch.where(better[:, None, None], final, best_actions)
                best_return = torch.where(better, scored.returns[:, 0], best_return)
        milliseconds = (time.perf_counter() - start) * 1e3
        plans = []
        for b, (prior, row) in enumerate(zip(priors, slots, strict=True)):
            stats = {
                "planner/iterations": float(completed),
                "planner/ms": milliseconds,
                "planner/batch": float(B),
                "planner/finite_share": float(finite_share[b]),
            }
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
                plans.append(Plan(self.memory.fallback(prior, row), -math.inf, False, why, stats))
                continue
            self.memory.remember(best_actions[b], row)
            plans.append(Plan(best_actions[b].clone(), float(best_return[b]), True, reason, stats))
        return plans

    def _sample(self, mean: Tensor, std: Tensor, priors: Sequence[Tensor | None], rows: list[int]) -> Tensor:
        """``(B, P, H, A)``: per row the mean, then (first iteration) the prior and samples around
        it, then Gaussian samples around the mean, each row from its slot's stream; all clipped."""
        config = self.config
        P = config.population
        noise = torch.stack(
            [
                torch.randn(
                    (P, *mean.shape[1:]), generator=self.generators[row], dtype=mean.dtype, device=mean.device
                )
                for row in rows
            ]
        )
        samples = mean[:, None] + std[:, None] * noise
        samples[:, 0] = mean
        n_prior = min(P - 1, max(1, round(config.prior_fraction * P)))
        for b, prior in enumerate(priors):
            if prior is not None and P > 1:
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
