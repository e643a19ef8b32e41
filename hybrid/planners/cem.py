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
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import torch
from torch import Tensor

from hybrid.core import DynamicsModel, Plan, Proposal, ValueFunction
from hybrid.errors import ConfigError
from hybrid.planners.common import SequenceMemory, validated_obs
from hybrid.planners.rollout import Propagation, TrajectoryScorer
from hybrid.tasks import Task
from models.limits import MAX_HORIZON, MAX_ITERATIONS, MAX_POPULATION, check_count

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
        self.generator = torch.Generator(device=model.device).manual_seed(self.config.seed)

    def reset(self) -> None:
        """Forget the previous plan (the warm start)."""
        self.memory.clear()

    @torch.no_grad()
    def plan(self, obs: Tensor, proposal: Proposal | None = None) -> Plan:
        """Plan ``H`` actions from ``obs (S,)``; see the module docstring for the seeding."""
        start = time.perf_counter()
        config = self.config
        deadline = None if config.time_budget_ms is None else start + config.time_budget_ms / 1e3
        obs = validated_obs(obs, self.model)
        prior = self.memory.fit_to_horizon(proposal.actions) if proposal is not None else None
        mean = self.memory.initial_mean(prior)
        std = (config.initial_std * self.half_range).expand_as(mean).clone()
        best_actions, best_return, completed, reason = None, -math.inf, 0, ""
        finite_share, elite_history = 0.0, []
        for iteration in range(config.iterations):
            population = self._sample(mean, std, prior if iteration == 0 else None)
            scores = self.scorer.score(obs, population, deadline)
            if scores is None:
                reason = f"time budget of {config.time_budget_ms} ms: stopped after {completed} iterations"
                break
            completed += 1
            returns = scores.returns
            finite = torch.isfinite(returns)
            finite_share = float(finite.float().mean())
            if not bool(finite.any()):
                continue
            top = torch.topk(returns, min(config.elites, int(finite.sum())))  # finite ones only
            elite_history.append(float(top.values.mean()))
            if float(top.values[0]) > best_return:
                best_actions, best_return = population[top.indices[0]], float(top.values[0])
            if config.update != "random_shooting":
                mean, std = self._update(mean, std, population[top.indices], population, returns)
        stats = {
            "planner/iterations": float(completed),
            "planner/ms": (time.perf_counter() - start) * 1e3,
            "planner/finite_share": finite_share,
        }
        if elite_history:
            stats["planner/elite_return_first"] = elite_history[0]
            stats["planner/elite_return_last"] = elite_history[-1]
        if best_actions is None:
            why = f"{reason}; no trajectory with a finite return" if reason else "every return was non-finite"
            return Plan(self.memory.fallback(prior), -math.inf, False, why, stats)
        if config.choose == "final_mean" and not reason:
            final = self.memory.clip(mean)
            scored = self.scorer.score(obs, final[None], deadline)
            if scored is not None and bool(torch.isfinite(scored.returns[0])):
                best_actions, best_return = final, float(scored.returns[0])
        self.memory.remember(best_actions)
        return Plan(best_actions.clone(), best_return, True, reason, stats)

    def _sample(self, mean: Tensor, std: Tensor, prior: Tensor | None) -> Tensor:
        """``(P, H, A)``: the mean, then (first iteration) the prior and samples around it, then
        Gaussian samples around the mean; all clipped to the box."""
        config = self.config
        P = config.population
        noise = torch.randn((P, *mean.shape), generator=self.generator, dtype=mean.dtype, device=mean.device)
        samples = mean + std * noise
        samples[0] = mean
        if prior is not None and P > 1:
            n_prior = min(P - 1, max(1, round(config.prior_fraction * P)))
            samples[1 : 1 + n_prior] = prior + config.prior_std * self.half_range * noise[1 : 1 + n_prior]
            samples[1] = prior
        return self.memory.clip(samples)

    def _update(
        self, mean: Tensor, std: Tensor, elites: Tensor, population: Tensor, returns: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The new ``(mean, std)`` ``(H, A)`` from the ``elites (k, H, A)`` (CEM) or the whole
        scored ``population (P, H, A)`` (MPPI); a ``-inf`` return never counts."""
        config = self.config
        if config.update == "cem":
            new_mean, new_std = elites.mean(dim=0), elites.std(dim=0, unbiased=False)
        else:
            weights = torch.softmax((returns - returns.max()) / config.temperature, dim=0)  # exp(-inf) = 0
            new_mean = torch.einsum("p,pha->ha", weights, population)
            new_std = torch.einsum("p,pha->ha", weights, (population - new_mean) ** 2).sqrt()
        mean = config.momentum * mean + (1 - config.momentum) * new_mean
        std = config.momentum * std + (1 - config.momentum) * new_std
        return mean, std.clamp(config.min_std * self.half_range, config.max_std * self.half_range)
