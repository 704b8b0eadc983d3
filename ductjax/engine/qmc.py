"""Randomised quasi-Monte Carlo sampling (``[study] sampling = "sobol"``; docs/model.md,
"Quasi-Monte Carlo"): scrambled Sobol points for the uncertain plant parameters, and
intervals from the spread between independent scrambles.

Sample i belongs to replicate r = i mod R (R = ``qmc_replicates``) and is point i div R of
that replicate's scrambled Sobol sequence, seeded by (study seed, r). A sample's point
depends only on (seed, R, i), so chunking, resuming and devices give the same bits. The
disturbance keys stay those of :func:`ductjax.engine.montecarlo.sample_keys`.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from scipy.stats import qmc as _qmc

from ductjax.model.config import StudyConfig

__all__ = ["sobol_points", "sobol_draws", "replicate_interval"]


def sobol_points(seed: int, replicates: int, dim: int, *, indices: np.ndarray) -> np.ndarray:
    """The points u [n, dim] in (0, 1) of samples ``indices`` [n]."""
    indices = np.asarray(indices, np.int64)
    out = np.empty((len(indices), dim))
    rep, pos = indices % replicates, indices // replicates
    with warnings.catch_warnings():  # balance properties of non-power-of-2 runs: not used
        warnings.simplefilter("ignore", UserWarning)
        for r in np.unique(rep):
            sel = rep == r
            lo, hi = int(pos[sel].min()), int(pos[sel].max()) + 1
            eng = _qmc.Sobol(dim, scramble=True, seed=np.random.default_rng([seed, 7919, int(r)]))
            if lo:
                eng.fast_forward(lo)
            pts = eng.random(hi - lo)
            out[sel] = pts[pos[sel] - lo]
    # a scrambled point is never exactly 0 or 1 in exact arithmetic; keep the normal map finite
    return np.clip(out, 1e-16, 1 - 1e-16)


def sobol_draws(config: StudyConfig, indices: np.ndarray) -> dict[str, np.ndarray]:
    """Plant values of samples ``indices``: each parameter's inverse CDF of its coordinate
    (:meth:`ductjax.model.distributions.Distribution.from_unit`): uniform (lo, hi) -> lo + (hi − lo) u,
    normal (mean, std) -> mean + std Φ⁻¹(u), truncated normal by the inverse CDF of its random
    draws (docs/model.md §8)."""
    unc = config.uncertainty
    u = sobol_points(
        config.study.seed, config.study.qmc_replicates, max(len(unc), 1), indices=indices
    )
    return {p.name: p.dist.from_unit(u[:, j]) for j, p in enumerate(unc)}


def replicate_interval(
    values: np.ndarray, ok: np.ndarray, replicates: int, *, stat: Any, confidence: float = 0.95
) -> tuple[float, float, float]:
    """(estimate, lo, hi) of a statistic from the R replicates: the mean of the replicates'
    ``stat`` (over their ok samples) ± t_{R−1} · sd / √R (Student t on R independent
    scrambles, each an unbiased estimate of the mean; for a percentile, a consistent one)."""
    from scipy import stats as _st

    idx = np.arange(len(values))
    per = []
    for r in range(replicates):
        sel = (idx % replicates == r) & np.asarray(ok, bool)
        if sel.any():
            per.append(float(stat(np.asarray(values, np.float64)[sel])))
    per = np.array(per)
    if len(per) < 2:
        return float("nan"), float("nan"), float("nan")
    m, sd = per.mean(), per.std(ddof=1)
    h = _st.t.ppf(0.5 + confidence / 2, len(per) - 1) * sd / np.sqrt(len(per))
    return float(m), float(m - h), float(m + h)
