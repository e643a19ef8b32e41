"""The statistics of gate claims against closed forms, brute force and their coverage."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from hybrid.eval.stats import auroc, mean_interval, paired_difference, rank_correlation

pytestmark = pytest.mark.timeout(60)

T_975_DF9 = 2.2621571627409915  # Student's t, 97.5% quantile, 9 degrees of freedom (tables)


def test_the_t_interval_of_ten_seeds_is_the_textbook_one() -> None:
    values = np.array([-120.0, -131.5, -118.2, -140.0, -125.3, -122.8, -135.1, -119.9, -128.4, -126.6])
    interval = mean_interval(values)
    half_width = T_975_DF9 * values.std(ddof=1) / math.sqrt(10)
    assert interval.n == 10 and interval.mean == pytest.approx(values.mean())
    assert (interval.low, interval.high) == pytest.approx(
        (values.mean() - half_width, values.mean() + half_width)
    )


def test_few_values_widen_the_interval_and_one_value_has_none() -> None:
    three = mean_interval([1.0, 2.0, 3.0])
    assert three.low < 1.0 and three.high > 3.0  # wider than [min, max], unlike a 3-seed bootstrap
    one = mean_interval([5.0])
    assert one.mean == 5.0 and one.n == 1 and math.isnan(one.low) and math.isnan(one.high)
    flat = mean_interval([2.0, 2.0, 2.0])
    assert (flat.low, flat.high) == (2.0, 2.0)


def test_the_t_interval_covers_the_true_mean_95_percent_of_the_time_with_three_seeds() -> None:
    rng = np.random.default_rng(0)
    trials = rng.normal(10.0, 3.0, size=(4000, 3))
    covered = [(i.low <= 10.0 <= i.high) for i in map(mean_interval, trials)]
    assert 0.935 <= np.mean(covered) <= 0.965


def test_paired_differences_count_the_positive_seeds() -> None:
    gate = np.array([3.0, 1.0, 2.0, -1.0, 4.0])
    control = np.array([1.0, 1.0, 0.5, 0.0, 1.0])
    paired = paired_difference(gate, control)
    assert paired.n == 5 and paired.positive == 3  # +2, 0, +1.5, -1, +3: zero is not positive
    assert paired.mean == pytest.approx(1.1)
    assert paired == paired_difference(list(gate), list(control))
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference(gate, control[:4])


def test_auroc_equals_the_pairwise_probability() -> None:
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 6, size=40).astype(float)  # many ties
    positive = rng.random(40) < 0.4
    pairs = list(itertools.product(scores[positive], scores[~positive]))
    brute = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for p, n in pairs])
    assert auroc(scores, positive) == pytest.approx(brute)
    assert auroc(np.arange(10.0), np.arange(10) >= 5) == 1.0
    assert np.isnan(auroc(np.arange(3.0), np.zeros(3, bool)))


def test_rank_correlation_is_pearsons_of_the_ranks() -> None:
    rng = np.random.default_rng(3)
    scores, benefit = rng.normal(size=40), rng.normal(size=40)
    benefit[:5] = 0.0  # ties, ranked by their mean rank

    def ranks(values: np.ndarray) -> np.ndarray:
        order = np.argsort(values, kind="stable")
        ranked = np.empty(len(values))
        ranked[order] = np.arange(len(values), dtype=float)
        for value in np.unique(values):  # ties share their mean rank
            ranked[values == value] = ranked[values == value].mean()
        return ranked

    expected = np.corrcoef(ranks(scores), ranks(benefit))[0, 1]
    assert rank_correlation(scores, benefit) == pytest.approx(expected, abs=1e-12)
    assert rank_correlation(scores, 2.0 * scores + 1.0) == pytest.approx(1.0)
    assert math.isnan(rank_correlation(scores, np.zeros(40))) and math.isnan(
        rank_correlation([1.0, 2.0], [1.0, 2.0])
    )
