"""iCEM in the CEM planner (coloured noise, population decay, elite keeping and shifting,
policy sequences) against closed forms and plain CEM on the same model; and the model rows
every planner and the imagination count, against counts by hand."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from hybrid.agent import AgentConfig, HybridAgent, imagine
from hybrid.core import Task
from hybrid.gates import AlwaysPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.mpc import LinearModel
from hybrid.planners import PLAIN_CEM, CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.planners.cem import colored_noise
from hybrid.tasks import never_terminates
from tests.fake_models import ScaledEnsemble

pytestmark = pytest.mark.timeout(120)

H = 15
ICEM = {**PLAIN_CEM, "noise_exponent": 2.0, "population_decay": 1.25, "keep_elites": 0.3}
"""iCEM's settings for smooth tasks (Pinneri et al. 2020), without the elite shift and the
policy's sequences."""


def clock() -> LinearDynamics:
    """``t' = t + 1``: the state is the time step, the action moves nothing."""
    return LinearDynamics(LinearModel(np.eye(1), np.zeros((1, 1)), np.eye(1), c=np.ones(1)), device="cpu")


def tracking() -> Task:
    """``r = -(u - 0.8 sin(2 pi t / H))^2``: a known quadratic whose optimum is a smooth
    sequence, of return 0 (inside the box of +-1)."""

    def reward(obs, action, next_obs):
        return -((action[..., 0] - 0.8 * torch.sin(2 * math.pi * obs[..., 0] / H)) ** 2)

    return Task("tracking", reward, never_terminates)


BOX = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def mean_gap(config: SamplingConfig, seeds: range = range(8)) -> tuple[float, int]:
    """The mean distance to the optimal return (0) over ``seeds``, and a plan's model rows."""
    gaps, rows = [], 0
    for seed in seeds:
        plan = CEMPlanner(clock(), tracking(), BOX, dataclasses.replace(config, seed=seed)).plan(
            torch.zeros(1)
        )
        gaps.append(-plan.expected_return)
        rows = plan.model_rows
    return float(np.mean(gaps)), rows


def test_icem_reaches_the_optimum_of_a_known_quadratic_with_fewer_rows_than_plain_cem() -> None:
    tolerance = 0.1
    needed = {}
    for name, extra in (("plain", PLAIN_CEM), ("icem", ICEM)):
        for population in (16, 32, 64, 128, 256, 512):
            config = SamplingConfig(
                horizon=H, population=population, elites=max(2, population // 10), iterations=8, min_std=0.01
            )
            gap, rows = mean_gap(dataclasses.replace(config, **extra))
            if gap <= tolerance:
                needed[name] = rows
                break
    print(f"model rows to come within {tolerance} of the optimum: {needed}")
    assert set(needed) == {"plain", "icem"}
    # measured: plain CEM 15,360 rows (population 128), iCEM 4,200 (population 64)
    assert needed["icem"] * 3 <= needed["plain"]


@pytest.mark.parametrize("exponent", [0.0, 1.0, 2.0])
def test_coloured_noise_has_the_power_spectrum_of_its_exponent(exponent) -> None:
    generator = torch.Generator().manual_seed(0)
    steps = 256
    noise = colored_noise((2000, steps, 1), exponent, generator, torch.float64)[..., 0]  # (P, H)
    assert float(noise.var()) == pytest.approx(1.0, abs=0.05)  # unit variance at every step
    assert torch.allclose(noise.var(dim=0), torch.ones(steps, dtype=torch.float64), atol=0.15)
    power = (torch.fft.rfft(noise, dim=1).abs() ** 2).mean(dim=0)
    frequencies = torch.fft.rfftfreq(steps, dtype=torch.float64)
    inner = slice(1, steps // 2)  # leave out the zero and Nyquist frequencies
    slope = np.polyfit(np.log(frequencies[inner].numpy()), np.log(power[inner].numpy()), 1)[0]
    assert slope == pytest.approx(-exponent, abs=0.1)


class ScorerSpy:
    """Records every population the planner's scorer is asked to score, with its returns."""

    def __init__(self, planner: CEMPlanner) -> None:
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []
        original = planner.scorer.score_batch

        def recording(obs, actions, deadline=None, **options):
            scores = original(obs, actions, deadline, **options)
            self.calls.append((actions.clone(), scores.returns.clone()))
            return scores

        planner.scorer.score_batch = recording


def test_the_elite_shift_carries_the_previous_plans_elites_one_step() -> None:
    config = SamplingConfig(
        horizon=H, population=40, elites=10, iterations=3, **{**ICEM, "shift_elites": True}
    )
    planner = CEMPlanner(clock(), tracking(), BOX, config)
    spy = ScorerSpy(planner)
    planner.plan(torch.zeros(1))
    last_population, last_returns = spy.calls[-1]
    kept = round(0.3 * 10)
    elites = last_population[0, torch.topk(last_returns[0], kept).indices]  # (3, H, A)
    planner.plan(torch.ones(1))
    first_population = spy.calls[3][0][0]
    shifted = torch.cat([elites[:, 1:], elites[:, -1:]], dim=1)
    torch.testing.assert_close(first_population[-kept:], shifted)
    # within the plan, each iteration scores the previous iteration's kept elites again
    for (earlier, returns), (later, _) in zip(spy.calls[3:5], spy.calls[4:6], strict=True):
        best = earlier[0, torch.topk(returns[0], kept).indices]
        torch.testing.assert_close(later[0, -kept:], best)
    planner.reset()
    planner.plan(torch.ones(1))
    assert spy.calls[6][0].shape[1] == 40  # a reset forgets them: no carried elites


def needle() -> Task:
    """Reward 1 only where ``u = -0.5 x`` to within 0.01 (on ``x' = x + u``): a sequence that
    random samples around the box middle all but never find, and the policy's closed loop does."""

    def reward(obs, action, next_obs):
        return ((action[..., 0] + 0.5 * obs[..., 0]).abs() < 0.01).to(obs.dtype)

    return Task("needle", reward, never_terminates)


def halving_policy(states: torch.Tensor) -> torch.Tensor:
    return -0.5 * states[:, :1]


def test_a_planner_whose_only_good_sequence_is_the_policys_picks_it() -> None:
    integrator = LinearDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), device="cpu")
    config = SamplingConfig(
        horizon=8, population=32, elites=4, iterations=2, **{**PLAIN_CEM, "policy_sequences": 4}
    )
    obs = torch.tensor([1.6], dtype=torch.float64)
    with_policy = CEMPlanner(integrator, needle(), BOX, config, policy=halving_policy).plan(obs)
    assert with_policy.expected_return == 8.0  # every step of the policy's closed loop scores
    expected = 1.6 * (-0.5) * 0.5 ** torch.arange(8, dtype=torch.float64)  # u_t = -0.5 x_t
    torch.testing.assert_close(with_policy.actions[:, 0], expected)
    assert with_policy.stats["planner/policy_sequences"] == 4
    without = CEMPlanner(integrator, needle(), BOX, config).plan(obs)
    assert without.expected_return <= 1.0


def cem_rows_by_hand(config: SamplingConfig, members: int, populations: list[int], extra: int) -> int:
    """Model rows of a plan: each iteration's candidates (padded to a multiple of the members
    with ``split``) times the horizon (times the members with ``all``)."""
    rows = 0
    for population in populations:
        candidates = population + extra
        if config.propagation == "split":
            rows += -(-candidates // members) * members * config.horizon
        else:
            rows += candidates * members * config.horizon
    return rows


@pytest.mark.parametrize("propagation", ["split", "all"])
@pytest.mark.parametrize("update", ["cem", "mppi", "random_shooting"])
def test_cem_model_rows_are_the_count_by_hand(update, propagation) -> None:
    E = 3
    model = ScaledEnsemble(1, E)
    task = Task("scaled", None, None)
    base = SamplingConfig(
        horizon=5, population=23, elites=4, iterations=3, update=update, propagation=propagation, **PLAIN_CEM
    )
    plain = CEMPlanner(model, task, BOX, base).plan(torch.tensor([0.5]))
    assert plain.model_rows == cem_rows_by_hand(base, E, [23, 23, 23], 0)
    icem = dataclasses.replace(base, population_decay=1.5, keep_elites=0.5, policy_sequences=4)
    planner = CEMPlanner(model, task, BOX, icem, policy=halving_policy)
    assert planner.populations() == [23, 15, 10]  # 23 / 1.5^i, never under 2 elites
    plan = planner.plan(torch.tensor([0.5]))
    kept = round(0.5 * 4)
    # the policy's 4 sequences are candidates of every iteration: with "split" rolled out in the
    # first iteration's own model calls, with "all" first on their own (split on the members)
    rollout = 0 if propagation == "split" else -(-4 // E) * E * icem.horizon
    assert plan.model_rows == cem_rows_by_hand(icem, E, [23, 15 + kept, 10 + kept], extra=4) + rollout
    final = dataclasses.replace(base, choose="final_mean")
    mean_plan = CEMPlanner(model, task, BOX, final).plan(torch.tensor([0.5]))
    one = E * base.horizon  # the final mean scored once more: one candidate on every member either way
    assert mean_plan.model_rows == cem_rows_by_hand(base, E, [23, 23, 23], 0) + one
    batch = CEMPlanner(model, task, BOX, base).plan_batch(torch.tensor([[0.5], [-0.2]]))
    assert [p.model_rows for p in batch] == [plain.model_rows] * 2  # each row its own share


@pytest.mark.parametrize("propagation", ["split", "all"])
def test_qp_model_rows_are_the_count_by_hand(propagation) -> None:
    E, S, A = 3, 1, 1
    model = ScaledEnsemble(S, E)
    config = QPPlannerConfig(horizon=4, sqp_iterations=2, step_sizes=(1.0, 0.5), propagation=propagation)
    plan = QPPlanner(model, Task("scaled", None, None), BOX, config).plan(torch.tensor([0.5]))
    iterations = int(plan.stats["planner/sqp_iterations"])
    assert iterations >= 1
    Hq = config.horizon

    def scored(candidates: int) -> int:
        """Scoring ``candidates`` once: on every member, or spread over the members."""
        return (-(-candidates // E) * E if propagation == "split" else candidates * E) * Hq

    first_path = (Hq - 1) * E  # no warm start, no proposal: the box middle rolled out on the mean
    linearisation = 2 * S * Hq * E  # forward and one reverse pass on S copies
    quadratisation = 3 * (S + A) * Hq * E  # the learned reward: forward and two passes on S + A copies
    final = scored(1 + iterations + 1)  # the box middle, each iterate, the half step toward the last
    by_hand = first_path + iterations * (linearisation + quadratisation) + final
    assert plan.model_rows == by_hand


def test_imagination_and_a_plan_add_up_to_the_choices_model_rows() -> None:
    E = 3
    model = ScaledEnsemble(1, E)
    proposal = imagine(
        lambda s: (halving_policy(s), None), model, torch.tensor([0.5], dtype=torch.float64), 6
    )
    assert proposal.model_rows == 6 * E
    config = SamplingConfig(horizon=5, population=12, elites=3, iterations=2, **PLAIN_CEM)
    planner = CEMPlanner(model, Task("scaled", None, None), BOX, config)

    class Halving:
        def act(self, obs):
            return np.asarray(-0.5 * obs[:1], dtype=np.float32)

        def reset(self):
            pass

    agent = HybridAgent(Halving(), model, planner, AlwaysPlan(), BOX, AgentConfig(imagination_horizon=6))
    first = agent.choose(np.array([0.5]))
    second = agent.choose(np.array([0.3]))
    plan_rows = cem_rows_by_hand(config, E, [12, 12], 0)
    assert first.model_rows == 6 * E + plan_rows
    assert second.model_rows == 6 * E + E + plan_rows  # the surprise's prediction of the last step


def test_seeded_icem_plans_are_bit_for_bit_reproducible() -> None:
    config = SamplingConfig(
        horizon=H, population=40, elites=8, iterations=3, **{**ICEM, "shift_elites": True}
    )
    integrator = LinearDynamics(LinearModel(np.eye(1), np.eye(1), np.eye(1)), device="cpu")

    def run() -> list[torch.Tensor]:
        planner = CEMPlanner(
            integrator,
            tracking(),
            BOX,
            dataclasses.replace(config, policy_sequences=3),
            policy=halving_policy,
        )
        return [planner.plan(torch.tensor([x])).actions for x in (0.0, 0.4, -0.3)]

    for first, again in zip(run(), run(), strict=True):
        assert torch.equal(first, again)
