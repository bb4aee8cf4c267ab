"""Percentile bootstrap intervals (stats.bootstrap): deterministic, bracketing the statistic, with the normal
interval's width on normal data, and paired rows resampled together."""

import math

import numpy as np
import pytest

from omega_jax.stats import bootstrap


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    x = np.random.default_rng(3).normal(1.5, 2.0, 50)
    lo, hi = bootstrap.bootstrap_mean_interval(x)
    assert (lo, hi) == bootstrap.bootstrap_mean_interval(x.copy())
    assert lo < x.mean() < hi
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)  # the normal interval, for scale
    assert hi - lo == pytest.approx(2 * half, rel=0.2)
    assert all(math.isnan(v) for v in bootstrap.bootstrap_mean_interval([1.0]))


def test_bootstrap_interval_of_a_median_resamples_rows():
    x = np.random.default_rng(1).normal(0.0, 1.0, (60, 2))
    lo, hi = bootstrap.bootstrap_interval(x[:, 0] - x[:, 1], np.median)
    assert lo < np.median(x[:, 0] - x[:, 1]) < hi
    # Rows stay together: a statistic of paired columns that is the same for every resample has a point interval.
    same = np.stack([x[:, 0], x[:, 0] + 1.0], -1)
    lo, hi = bootstrap.bootstrap_interval(same, lambda s, axis: np.mean(s[..., 1] - s[..., 0], axis=axis))
    assert lo == pytest.approx(1.0) and hi == pytest.approx(1.0)
