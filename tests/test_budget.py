"""The budgeted gate: its share holds on shifting scores, the cap is never exceeded, ties go
to random, and it still plans where the scores are high."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from hybrid.core import GateDecision
from hybrid.errors import ConfigError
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
