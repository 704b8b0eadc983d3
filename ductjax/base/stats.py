"""Summary statistics of a study (docs/results-format.md ``/summary``): percentiles, a percentile bootstrap
CI of the mean, and paired comparisons on common random numbers. Plain numpy, with an explicit
``numpy.random.Generator`` (never the global RNG)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["bootstrap_mean_ci", "summarize", "paired_difference", "N_BOOT"]

N_BOOT = 2000


def bootstrap_mean_ci(
    x: np.ndarray, rng: np.random.Generator, n_boot: int = N_BOOT, *, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of ``x`` [n]; (nan, nan) for an empty ``x``."""
    x = np.asarray(x, np.float64)
    n = len(x)
    if n == 0:
        return float("nan"), float("nan")
    # Resample in blocks so that memory stays near 4e6 indices whatever n is.
    block = max(1, min(n_boot, 4_000_000 // n))
    means = np.empty(n_boot)
    for i in range(0, n_boot, block):
        b = min(block, n_boot - i)
        means[i : i + b] = x[rng.integers(0, n, size=(b, n))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def summarize(x: np.ndarray, ok: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """mean, std, p05, p50, p95, ci95_lo, ci95_hi over the samples where ``ok``, and n_ok."""
    v = np.asarray(x, np.float64)[np.asarray(ok, bool)]
    if len(v) == 0:
        nan = float("nan")
        return dict(mean=nan, std=nan, p05=nan, p50=nan, p95=nan, ci95_lo=nan, ci95_hi=nan, n_ok=0)
    lo, hi = bootstrap_mean_ci(v, rng)
    p05, p50, p95 = np.quantile(v, [0.05, 0.5, 0.95])
    return dict(
        mean=float(v.mean()),
        std=float(v.std(ddof=1)) if len(v) > 1 else 0.0,
        p05=float(p05),
        p50=float(p50),
        p95=float(p95),
        ci95_lo=lo,
        ci95_hi=hi,
        n_ok=int(len(v)),
    )


def paired_difference(
    a: np.ndarray, b: np.ndarray, ok: np.ndarray, *, rng: np.random.Generator
) -> dict[str, Any]:
    """Statistics of a - b per sample over the samples where ``ok`` (both controllers ok).

    ``win_rate`` is the share of those samples where b is lower than a.
    """
    ok = np.asarray(ok, bool)
    # Mask first: a not-ok sample's metrics may be NaN or inf, and inf - inf warns.
    d = np.asarray(a, np.float64)[ok] - np.asarray(b, np.float64)[ok]
    if len(d) == 0:
        nan = float("nan")
        return dict(mean=nan, ci95_lo=nan, ci95_hi=nan, win_rate=nan, n_ok=0)
    lo, hi = bootstrap_mean_ci(d, rng)
    return dict(
        mean=float(d.mean()),
        ci95_lo=lo,
        ci95_hi=hi,
        win_rate=float(np.mean(d > 0)),
        n_ok=int(len(d)),
    )
