"""The budgeted gate: its share holds on shifting scores, the cap is never exceeded, ties go
to random, and it still plans where the scores are high."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from hybrid.core import GateDecision
from hybrid.errors import ConfigError
from hybrid.eval.benchmarks.budget import longest_run
from hybrid.gates import Budget, BudgetedGate, calibrate, calibrate_fixed_point, calibration_episodes

pytestmark = pytest.mark.timeout(120)


class Scripted:
    """A signal gate whose scores are a given stream (the proposal is not read)."""

    def __init__(self, scores: np.ndarray) -> None:
        self.scores: Iterator[float] = iter(scores.tolist())

    def decide(self, proposal) -> GateDecision:
        return GateDecision(False, next(self.scores))


def decisions(scores: np.ndarray, budget: Budget) -> np.ndarray:
    gate = BudgetedGate(Scripted(scores), budget)
    return np.array([gate.decide(None).use_planner for _ in scores])  # type: ignore[arg-type]


def window_shares(planned: np.ndarray, window: int) -> np.ndarray:
    return np.convolve(planned.astype(float), np.ones(window), "valid") / window


STREAM = np.random.default_rng(1).lognormal(0.0, 1.0, 4000)


@pytest.mark.parametrize("target", [0.1, 0.2, 0.3])
@pytest.mark.parametrize("jump", [100.0, 0.01])
def test_the_share_holds_in_every_window_when_the_scores_jump_half_way(target: float, jump: float) -> None:
    scores = STREAM.copy()
    scores[2000:] *= jump  # a changed world: the signal's scale moves 100x up or down
    planned = decisions(scores, Budget(target))
    shares = window_shares(planned[200:], 200)  # every window of 200 steps after the first
    assert np.all(np.abs(shares - target) <= 0.05), (shares.min(), shares.max())
    # a threshold calibrated on the first half misses the target on the second by far
    threshold = np.quantile(scores[:2000], 1 - target)
    assert abs(np.mean(scores[2000:] > threshold) - target) >= 0.09


def test_the_hard_cap_is_never_exceeded() -> None:
    for scores in (STREAM, np.full(1000, 5.0), np.linspace(0.0, 1.0, 1000)):  # rising: all top-ranked
        planned = decisions(scores, Budget(0.5, cap=(3, 20)))
        assert window_shares(planned, 20).max() * 20 <= 3 + 1e-9
    assert not decisions(STREAM[:300], Budget(0.3, cap=(0, 5))).any()


def test_the_ceiling_holds_on_episodes_shorter_than_the_window() -> None:
    """Reset every 15 decisions (an episode; a reset forgets the scores too, so each episode's
    first 10 decisions are the warm-up's draws at the target), on rising scores (each the
    highest yet, so every ranked one wants to plan): at most 35% of each episode plans, and an
    episode's first decision may."""
    gate = BudgetedGate(Scripted(np.linspace(0.0, 1.0, 300)), Budget(0.3))
    firsts = []
    for _ in range(20):
        gate.reset()
        planned = [gate.decide(None).use_planner for _ in range(15)]  # type: ignore[arg-type]
        assert sum(planned) <= math.floor(0.35 * 15)
        firsts.append(planned[0])
    assert any(firsts)
    never = BudgetedGate(Scripted(np.linspace(0.0, 1.0, 20)), Budget(0.0, tolerance=0.0))
    assert not any(never.decide(None).use_planner for _ in range(20))  # type: ignore[arg-type]


def test_ties_go_to_random_and_near_ties_are_still_ranked() -> None:
    tied = np.full(2000, 0.7)  # exact repeats (a surprise of 0 at every episode's first step)
    planned = decisions(tied, Budget(0.2, seed=3))
    assert abs(planned.mean() - 0.2) <= 0.02  # neither all nor none
    assert abs(planned[:1000].mean() - planned[1000:].mean()) <= 0.05  # spread over the stream
    np.testing.assert_array_equal(planned, decisions(tied, Budget(0.2, seed=3)))
    assert not np.array_equal(planned, decisions(tied, Budget(0.2, seed=4)))
    # like the drone's hover scores: differences in the 6th significant digit carry the signal
    near_tied = 1.0 + 1e-6 * STREAM[:2000]
    near = decisions(near_tied, Budget(0.2, seed=3))
    top = near_tied > np.quantile(near_tied, 0.8)
    assert top[near].mean() >= 0.7


def test_it_plans_where_the_scores_are_high() -> None:
    planned = decisions(STREAM, Budget(0.2))
    top = np.quantile(STREAM, 0.8) < STREAM
    assert top[planned].mean() >= 0.7  # a random gate at 20% would give 0.2
    assert abs(planned.mean() - 0.2) <= 0.01


def test_a_nan_score_plans_and_a_bad_budget_is_refused() -> None:
    scores = STREAM[:50].copy()
    scores[30] = np.nan
    gate = BudgetedGate(Scripted(scores), Budget(0.2))
    planned = [gate.decide(None).use_planner for _ in scores]  # type: ignore[arg-type]
    assert planned[30]
    for bad in ({"target": 1.5}, {"target": 0.2, "window": 0}, {"target": 0.2, "cap": (5, 3)}):
        with pytest.raises(ConfigError):
            Budget(**bad)
    with pytest.raises(ConfigError, match="decide"):
        BudgetedGate(object(), Budget(0.2))  # type: ignore[arg-type]


def toy_play(threshold: float, steps: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """A toy agent whose visited states depend on its gate: a state drifts (x' = 1.05 x + noise);
    where its score |x| is above the threshold the agent thinks, which pulls x back to a tenth.
    Policy alone, |x| grows large; a thinking agent keeps it small, so its scores are smaller."""
    noise = np.random.default_rng(0).normal(0.0, 1.0, steps)
    x, scores, planned = 0.0, np.zeros(steps), np.zeros(steps, dtype=bool)
    for t in range(steps):
        scores[t], planned[t] = abs(x), abs(x) > threshold
        x = (0.1 * x if planned[t] else 1.05 * x) + noise[t]
        x = float(np.clip(x, -100.0, 100.0))
    return scores, planned


def test_the_fixed_point_calibration_converges_where_policy_only_calibration_misses() -> None:
    policy_only = toy_play(math.inf)[0]
    naive = calibrate(policy_only, 0.2)
    assert abs(toy_play(naive)[1].mean() - 0.2) > 0.1  # calibrated on the policy's states: far off
    result = calibrate_fixed_point(toy_play, 0.2, naive, iterations=10, tolerance=0.02)
    assert result.converged and abs(toy_play(result.threshold)[1].mean() - 0.2) <= 0.02
    assert result.thresholds[0] == naive and len(result.thresholds) <= 10


def test_the_calibration_episode_count_follows_the_binomial_rule() -> None:
    assert calibration_episodes(0.2, 0.02, episode_steps=200) == 8  # 1,600 steps
    assert calibration_episodes(0.2, 0.05, episode_steps=1000) == 5  # at least five start states
    with pytest.raises(ConfigError):
        calibration_episodes(0.2, 0.0, episode_steps=200)


@pytest.mark.timeout(60)
def test_the_default_calibration_count_is_the_rules_on_the_envs_episodes() -> None:
    """``hybrid-train`` and ``hybrid-eval`` calibrate on the rule's count unless told a number:
    the share within 2 points on the env's own episode length."""
    import gymnasium as gym

    from hybrid.eval.sweep import SweepConfig
    from hybrid.gates import episode_steps
    from hybrid.training import TrainConfig
    from hybrid.training.parts import RunParts

    parts = RunParts.build(TrainConfig(env="Pendulum-v1"))
    assert episode_steps(parts.env) == 200
    assert parts.calibration_episodes() == calibration_episodes(0.2, 0.02, episode_steps=200) == 8
    assert RunParts.build(TrainConfig(env="Pendulum-v1", calibration_episodes=3)).calibration_episodes() == 3
    assert episode_steps(gym.make("Pendulum-v1").unwrapped) == 1000  # the raw env: no time limit
    assert SweepConfig().calibration_episodes is None
    with pytest.raises(ConfigError, match="calibration_episodes"):
        SweepConfig(calibration_episodes=0)
    with pytest.raises(ConfigError, match="calibration-episodes"):
        TrainConfig(calibration_episodes=-1)


@pytest.mark.parametrize("target", [0.1, 0.2, 0.3])
def test_the_integral_controller_holds_the_share_without_long_all_or_nothing_stretches(target) -> None:
    """On the jump streams and on constant scores: every window of 200 after the first within
    the tolerance, and no stretch of plans or of non-plans after the first 200 longer than
    twice what a Bernoulli(target) stream of the same length has in expectation
    (``ln n / -ln p``, ``p`` the target or one minus it: 35-78 steps without, 2-7 with)."""
    for seed in range(3):
        base = np.random.default_rng(seed).lognormal(0.0, 1.0, 4000)
        for scores in (base * np.r_[np.ones(2000), np.full(2000, 100.0)], base * 0.0 + 1.0):
            planned = decisions(scores, Budget(target))
            settled = planned[200:]
            shares = window_shares(settled, 200)
            assert np.all(np.abs(shares - target) <= 0.05 + 1e-9), (seed, shares.min(), shares.max())
            expected = math.log(len(settled))
            assert longest_run(settled) <= 2 * expected / -math.log(target)
            assert longest_run(~settled) <= 2 * expected / -math.log(1 - target)


def test_the_proportional_controller_of_older_records_still_acts_as_written() -> None:
    """Budgets stored before the integral controller load as proportional (record.migrate) and
    act as the bang-bang rule did: just above the target it plans nothing, however high the score."""
    gate = BudgetedGate(Scripted(np.r_[STREAM[:300], 1e9]), Budget(0.2, controller="proportional"))
    for _ in range(300):
        gate.decide(None)  # type: ignore[arg-type]
    share = gate.realised_share
    wanted = gate.decide(None).use_planner  # type: ignore[arg-type]  # the highest score seen
    assert wanted == (0.2 + 10.0 * (0.2 - share) > 0.0)
    from hybrid.record import migrate

    record = {"gate": {"name": "disagreement", "budget": {"target": 0.2}}}
    assert migrate(record, 2)["gate"]["budget"]["controller"] == "proportional"
    new = {"gate": {"name": "disagreement", "budget": {"target": 0.2, "controller": "integral"}}}
    assert migrate(new, 2)["gate"]["budget"]["controller"] == "integral"


class HeightScore:
    """A signal gate scoring a proposal by its first state's height (the drone's row 0)."""

    def decide(self, proposal) -> GateDecision:
        return GateDecision(False, float(proposal.states[0, 0]))


def lockstep_plans(drone, heights: np.ndarray) -> tuple[np.ndarray, object]:
    """Which rows planned at each of ``heights (T, N)``'s steps, one lockstep batch a step."""
    from tests.builders import make_agent

    agent = make_agent(drone, BudgetedGate(HeightScore(), Budget(0.3, window=20, history=30, seed=1)))
    planned = []
    for row_heights in heights:
        obs = np.stack([[h, 0.0, 2.0] for h in row_heights]).astype(np.float32)
        planned.append([choice.source == "planner" for choice in agent.choose_batch(obs)])
    return np.array(planned), agent


def test_a_lockstep_batchs_gate_decisions_do_not_depend_on_the_row_order(drone) -> None:
    """Each env row has its own budget: permuting the rows permutes the decisions and shares."""
    rng = np.random.default_rng(0)
    heights = rng.uniform(0.5, 4.0, (40, 4)) * np.array([1.0, 2.0, 0.5, 1.5])  # rows differ in scale
    planned, agent = lockstep_plans(drone, heights)
    permutation = np.array([2, 0, 3, 1])
    permuted, _ = lockstep_plans(drone, heights[:, permutation])
    np.testing.assert_array_equal(permuted, planned[:, permutation])
    for row in range(4):  # every row near its own 30%, though their scales differ 4x
        assert abs(planned[20:, row].mean() - 0.3) <= 0.15
        assert agent.gate_of(row).realised_share == pytest.approx(planned[-20:, row].mean())


def test_reset_resets_the_gates_of_the_rows_it_names(drone) -> None:
    heights = np.random.default_rng(1).uniform(0.5, 4.0, (15, 3))
    _, agent = lockstep_plans(drone, heights)
    before = [agent.gate_of(row).realised_share for row in range(3)]
    assert all(math.isfinite(share) for share in before)
    agent.reset(np.array([False, True, False]))
    assert math.isnan(agent.gate_of(1).realised_share)
    assert [agent.gate_of(row).realised_share for row in (0, 2)] == [before[0], before[2]]
    agent.reset()
    assert all(math.isnan(agent.gate_of(row).realised_share) for row in range(3))
