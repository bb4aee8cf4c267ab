"""Percentile bootstrap intervals of a statistic of paired rows (pure numpy): the closed-loop evaluation's paired
differences (``evaluation.paired``) and the planning experiments' tuned-vs-default differences use these.

Rows (one per layout or problem) are resampled with replacement, so paired columns stay together; a fixed seed
makes equal inputs give equal intervals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "bootstrap_interval", "bootstrap_mean_interval"]

BOOTSTRAP_RESAMPLES = 4000
BOOTSTRAP_SEED = 0


def bootstrap_interval(values, statistic, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                       level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` (a function of an (n, ...) array along axis 0 that takes
    ``axis=1`` over a stack of resamples, e.g. ``np.mean``) of ``values`` (n, ...): rows (one per layout or
    problem, so paired columns stay together) resampled with replacement ``resamples`` times from a generator
    seeded ``seed``, so equal inputs give equal intervals; (nan, nan) for fewer than 2 rows."""
    x = np.asarray(values, float)
    if x.shape[0] < 2:
        return math.nan, math.nan
    idx = np.random.default_rng(seed).integers(0, x.shape[0], (resamples, x.shape[0]))
    stats = statistic(x[idx], axis=1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def bootstrap_mean_interval(values: Sequence[float], resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (paired differences, one per layout)
    (:func:`bootstrap_interval`)."""
    return bootstrap_interval(np.asarray(values, float).ravel(), np.mean, resamples, seed, level)
