"""The statistics every gate claim of ``hybrid-eval`` rests on, from ``scipy.stats``.

- :func:`mean_interval`: the mean over seeds with its Student-t interval. A percentile bootstrap
  over 3 seeds is exactly their ``[min, max]`` (and covered the true mean 74% of the time in a
  simulation); the t-interval widens with few seeds as it should, and needs ``n >= 2``.
- :func:`paired_difference`: per-seed differences of two agents on the same start states, their
  mean with a t-interval, and how many of the ``n`` seeds came out positive.
- :func:`auroc`: the area under the ROC curve, from the Mann-Whitney U statistic.
- :func:`where_all_present`: the pairing of rows with missing entries (an episode that ended
  before a change has no after-change return).

Every result carries ``n``, and every table prints it beside the interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Interval:
    """A mean over ``n`` values with its two-sided ``CONFIDENCE`` interval (NaN for ``n < 2``)."""

    mean: float
    low: float
    high: float
    n: int


@dataclass(frozen=True)
class PairedDifference(Interval):
    """:class:`Interval` of per-seed differences, and how many were above zero."""

    positive: int
    """Seeds whose difference is > 0 (the ``k`` of "k of n seeds positive")."""


def mean_interval(values: np.ndarray | list[float], confidence: float = CONFIDENCE) -> Interval:
    """Mean of ``values (n,)`` with its Student-t interval ``mean +- t_{n-1} s / sqrt(n)``; a
    zero spread gives the point itself, ``n < 2`` gives NaN bounds."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(values.mean())
    if n < 2:
        return Interval(mean, math.nan, math.nan, n)
    error = float(stats.sem(values))
    if error == 0.0:
        return Interval(mean, mean, mean, n)
    low, high = stats.t.interval(confidence, df=n - 1, loc=mean, scale=error)
    return Interval(mean, float(low), float(high), n)


def paired_difference(
    treated: np.ndarray | list[float], control: np.ndarray | list[float], confidence: float = CONFIDENCE
) -> PairedDifference:
    """``treated - control`` seed by seed (the same seeds, so the same start states): its mean,
    t-interval and count of positive seeds."""
    treated, control = np.asarray(treated, dtype=np.float64), np.asarray(control, dtype=np.float64)
    if treated.shape != control.shape:
        raise ValueError(f"paired values need the same seeds: {treated.shape} against {control.shape}")
    differences = treated - control
    interval = mean_interval(differences, confidence)
    return PairedDifference(
        interval.mean, interval.low, interval.high, interval.n, int((differences > 0).sum())
    )


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores (n,)`` for the ``positive (n,)`` class: the chance
    that a positive outscores a negative, ties counting half (``U / (n_pos n_neg)`` of the
    Mann-Whitney test); NaN when either class is empty."""
    scores, positive = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    if positive.all() or not positive.any():
        return math.nan
    statistic = stats.mannwhitneyu(scores[positive], scores[~positive], alternative="two-sided").statistic
    return float(statistic) / (int(positive.sum()) * int((~positive).sum()))


def rank_correlation(scores: np.ndarray, benefit: np.ndarray) -> float:
    """Spearman's correlation of ``scores (n,)`` and ``benefit (n,)`` (ties ranked by their mean
    rank); NaN for fewer than 3 pairs or a constant side."""
    scores, benefit = np.asarray(scores, dtype=np.float64), np.asarray(benefit, dtype=np.float64)
    if len(scores) < 3 or np.ptp(scores) == 0.0 or np.ptp(benefit) == 0.0:
        return math.nan
    return float(stats.spearmanr(scores, benefit).statistic)


def where_all_present(*rows: Sequence[float | None]) -> list[np.ndarray]:
    """Each of equal-length ``rows`` (``None`` for a missing entry) at the positions where every
    row has an entry, as float64 arrays: the pairs a paired comparison may use."""
    if len({len(row) for row in rows}) > 1:
        raise ValueError(f"paired rows need equal lengths, got {[len(row) for row in rows]}")
    kept = [all(row[j] is not None for row in rows) for j in range(len(rows[0]))]
    return [
        np.array([v for v, keep in zip(row, kept, strict=True) if keep], dtype=np.float64) for row in rows
    ]
