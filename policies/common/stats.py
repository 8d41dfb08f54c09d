"""Statistics for the online study: bootstrap intervals and a paired sign-flip test (numpy only)."""

from __future__ import annotations

import numpy as np


def paired_sign_test(a: np.ndarray, b: np.ndarray, n: int = 20000, seed: int = 0) -> float:
    """Two-sided p-value that paired samples ``a`` and ``b`` have the same mean (sign flips)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    if d.size == 0 or np.allclose(d, 0):
        return 1.0
    rng = np.random.default_rng(seed)
    flips = rng.choice((-1.0, 1.0), size=(n, d.size))
    stat = np.abs((flips * d).mean(1))
    return float((np.sum(stat >= abs(d.mean()) - 1e-12) + 1) / (n + 1))


def ratio_ci(num: np.ndarray, den: np.ndarray, rng: np.random.Generator, n_boot: int = 2000
             ) -> tuple[float, float, float]:
    """A ratio of sums with a percentile-bootstrap 95% interval over episodes.

    Args:
        num: per-episode numerator counts (e.g. engaged visitors).
        den: per-episode denominator counts (e.g. receptive visitors).
        rng: the bootstrap's generator.
        n_boot: bootstrap resamples.

    Returns:
        (ratio, low, high); NaNs when the denominator is 0.
    """
    if den.sum() == 0:
        return float("nan"), float("nan"), float("nan")
    idx = rng.integers(0, len(num), (n_boot, len(num)))
    boot = num[idx].sum(1) / np.maximum(den[idx].sum(1), 1e-12)
    return float(num.sum() / den.sum()), float(np.percentile(boot, 2.5)), float(
        np.percentile(boot, 97.5))


def mean_ci(x: np.ndarray) -> tuple[float, float, float]:
    """The mean with a normal-approximation 95% interval (mean, low, high; NaN when undefined)."""
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(np.mean(x))
    half = 1.96 * float(np.std(x, ddof=1)) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return m, m - half, m + half


def bootstrap_mean_ci(x: np.ndarray, rng: np.random.Generator, n_boot: int = 2000
                      ) -> tuple[float, float, float]:
    """The mean with a percentile-bootstrap 95% interval (mean, low, high).

    The interval's ends are means of resamples, so they stay within the values' range: a
    latency's interval is never negative (a normal approximation's can be, with few or skewed
    values). NaNs when ``x`` is empty; the ends are NaN for a single value (no spread known).
    """
    x = np.asarray(x, float)
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    if len(x) == 1:
        return m, float("nan"), float("nan")
    boot = x[rng.integers(0, len(x), (n_boot, len(x)))].mean(1)
    return m, float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))
