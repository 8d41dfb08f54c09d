"""Statistics of the online study."""

from __future__ import annotations

import numpy as np

from policies.common.stats import bootstrap_mean_ci, paired_sign_test


def test_paired_sign_test():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, 40)
    assert paired_sign_test(a + 1.0, a) < 0.01
    assert paired_sign_test(a + rng.normal(0, 0.01, 40), a) > 0.05


def test_bootstrap_mean_interval_stays_within_the_values():
    # Few, skewed, non-negative values (latencies): a normal interval would go below 0.
    x = np.array([0.25, 0.25, 0.5, 9.0])
    m, lo, hi = bootstrap_mean_ci(x, np.random.default_rng(0))
    assert m == x.mean()
    assert 0.25 <= lo < m < hi <= 9.0
    normal_low = m - 1.96 * x.std(ddof=1) / np.sqrt(len(x))
    assert normal_low < 0  # the case the bootstrap is for


def test_bootstrap_mean_interval_of_one_or_no_value():
    assert bootstrap_mean_ci(np.array([3.0]), np.random.default_rng(0))[0] == 3.0
    assert np.isnan(bootstrap_mean_ci(np.array([3.0]), np.random.default_rng(0))[1])
    assert all(np.isnan(bootstrap_mean_ci(np.array([]), np.random.default_rng(0))))
