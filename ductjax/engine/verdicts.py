"""Requirement verdicts: which samples fail a study's ``[requirements]``, the probability of
failure with exact Clopper–Pearson bounds, how many samples would certify it, and the exact
McNemar comparison of each controller with the baseline (docs/results-format.md,
"/requirements"; the statistics are stated in docs/model.md, "Requirements").

Pure computation on the per-sample metrics: numpy and scipy's special functions, no file
access. The
results are plain dicts laid out as the ``/requirements`` group, so the store writes them as
they are (:func:`requirements_tree`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ductjax.base.verdict_table import ALL, NOT_CERTIFIABLE, certification, format_verdicts
from ductjax.model.metrics import STATUS_OK
from ductjax.model.signals import RHO_PREFIX

if TYPE_CHECKING:
    from ductjax.model.config import StudyConfig

try:  # the Boost ufuncs scipy.stats's beta.ppf and binom.cdf call (see _beta_ppf)
    from scipy.special._ufuncs import _beta_ppf as _boost_beta_ppf
    from scipy.special._ufuncs import _binom_cdf as _boost_binom_cdf
except ImportError:  # pragma: no cover - a scipy that moved them: scipy.stats's own
    _boost_beta_ppf = _boost_binom_cdf = None

__all__ = [
    "ALL",
    "N_WORST",
    "NOT_CERTIFIABLE",
    "certification",
    "fail_masks",
    "margins",
    "clopper_pearson",
    "upper_bound",
    "n_zero_fail",
    "n_more",
    "mcnemar_exact",
    "requirement_verdict",
    "verdict_groups",
    "requirements_tree",
    "exceedance_curves",
    "format_verdicts",
]

N_WORST = 10  # how many of the worst samples each verdict names

Limits = Sequence[tuple[str, float]]
#: ((name, formula), ...) of ``[requirements.<name>] formula``; each one's rho per sample is
#: ``metrics[RHO_PREFIX + name]``.
Formulas = Sequence[tuple[str, str]]


def _not_ok(metrics: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.asarray(metrics["status"]) != STATUS_OK


def margins(
    metrics: Mapping[str, np.ndarray], limits: Limits, formulas: Formulas = ()
) -> dict[str, np.ndarray]:
    """Per requirement, the margin of every sample, the negated robustness -rho: [n] metric −
    limit (in the metric's unit) for a limit, -rho for a formula (in its predicates' unit);
    +inf where the status is not ok, where a limit's metric is not finite or a formula's rho
    is NaN (a formula of boolean atoms only has rho = +-inf). For "all", the largest
    *relative* margin over the requirements, (metric − limit) / limit for a limit and -rho
    for a formula, since their units differ. A sample fails where its margin is > 0 (rho <
    0): a metric exactly at its limit passes."""
    bad = _not_ok(metrics)
    out: dict[str, np.ndarray] = {}
    for name, limit in limits:
        m = np.asarray(metrics[name], np.float64) - limit
        out[name] = np.where(bad | ~np.isfinite(m), np.inf, m)
    for name, _ in formulas:
        m = -np.asarray(metrics[RHO_PREFIX + name], np.float64)
        out[name] = np.where(bad | np.isnan(m), np.inf, m)
    scaled = [out[name] / limit for name, limit in limits] + [out[n] for n, _ in formulas]
    out[ALL] = np.max(scaled, axis=0)
    return out


def fail_masks(
    metrics: Mapping[str, np.ndarray], limits: Limits, formulas: Formulas = ()
) -> dict[str, np.ndarray]:
    """Per requirement and for "all": [n] bool, the samples that fail it (metric > limit or
    rho < 0, or status not ok, or a non-finite metric)."""
    return {k: m > 0 for k, m in margins(metrics, limits, formulas).items()}


def with_stored_rho(
    metrics: Mapping[str, Mapping[str, np.ndarray]],
    requirements: Mapping[str, Any],
    formulas: Formulas,
) -> tuple[dict[str, dict[str, np.ndarray]], list[str]]:
    """``metrics`` (controller -> name -> [n]) with each formula's rho per sample taken from
    a stored ``/requirements`` tree (``verify`` re-derives the verdicts without simulating),
    and the "controller/name" entries that the tree lacks or holds for another formula."""
    out, missing = {}, []
    for c, ms in metrics.items():
        out[c] = dict(ms)
        for name, text in formulas:
            g = requirements.get(c, {}).get(name, {})
            if "rho" not in g or str(g.get("attrs", {}).get("formula")) != text:
                missing.append(f"{c}/{name}")
                continue
            out[c][RHO_PREFIX + name] = np.asarray(g["rho"], np.float64)
    return out, missing


def _beta_ppf(q: Any, a: Any, b: Any) -> np.ndarray:
    """``scipy.stats.beta.ppf(q, a, b)``, bit for bit, without importing scipy.stats (about
    0.6 s, most of a study's verdicts): the same Boost ufunc where 0 < q < 1 and a, b > 0,
    the support's ends at q = 0 and 1, NaN elsewhere, as ``rv_continuous.ppf`` gives."""
    if _boost_beta_ppf is None:  # pragma: no cover
        from scipy import stats

        return np.asarray(stats.beta.ppf(q, a, b), np.float64)
    q, a, b = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (q, a, b)))
    valid = (a > 0) & (b > 0)
    inside = valid & (q > 0) & (q < 1)
    with np.errstate(invalid="ignore"):
        x = _boost_beta_ppf(
            np.where(inside, q, 0.5), np.where(valid, a, 1.0), np.where(valid, b, 1.0)
        )
    return np.where(
        inside, x, np.where(valid & (q == 0), 0.0, np.where(valid & (q == 1), 1.0, np.nan))
    )


def _binom_cdf(k: int, n: int, p: float) -> float:
    """``scipy.stats.binom.cdf(k, n, p)`` for 0 <= k < n, bit for bit (the same Boost ufunc,
    clipped to [0, 1] as ``rv_discrete.cdf`` does), without importing scipy.stats."""
    if _boost_binom_cdf is None:  # pragma: no cover
        from scipy import stats

        return float(stats.binom.cdf(k, n, p))
    return float(np.clip(_boost_binom_cdf(float(math.floor(k)), float(n), float(p)), 0.0, 1.0))


def clopper_pearson(k: Any, n: Any, confidence: float) -> tuple[Any, Any]:
    """The exact two-sided Clopper–Pearson interval of a binomial proportion.

    Args:
        k: failures (scalar or array; may be non-integer for :func:`n_more`'s projection).
        n: trials, >= 1.
        confidence: the coverage, in (0, 1).

    Returns:
        (lo, hi) with lo = Beta⁻¹(α/2; k, n−k+1) (0 at k = 0) and hi = Beta⁻¹(1−α/2; k+1, n−k)
        (1 at k = n), α = 1 − confidence.
    """
    k, n = np.asarray(k, np.float64), np.asarray(n, np.float64)
    a = 1.0 - confidence
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(k > 0, _beta_ppf(a / 2, np.maximum(k, 1e-300), n - k + 1), 0.0)
        hi = np.where(k < n, _beta_ppf(1 - a / 2, k + 1, np.maximum(n - k, 1e-300)), 1.0)
    return (float(lo), float(hi)) if lo.ndim == 0 else (lo, hi)


def upper_bound(k: Any, n: Any, confidence: float) -> Any:
    """The exact one-sided Clopper–Pearson upper bound Beta⁻¹(confidence; k+1, n−k) (1 at
    k = n): p_fail is below it with probability ``confidence``. At k = 0 it is
    1 − (1 − confidence)^(1/n), which is what :func:`n_zero_fail` inverts."""
    k, n = np.asarray(k, np.float64), np.asarray(n, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ub = np.where(k < n, _beta_ppf(confidence, k + 1, np.maximum(n - k, 1e-300)), 1.0)
    return float(ub) if ub.ndim == 0 else ub


def n_zero_fail(confidence: float, eps: float) -> int:
    """The zero-failure sample size ⌈ln(1 − confidence) / ln(1 − eps)⌉: with that many
    samples and none failing, p_fail < eps holds at ``confidence``."""
    x = math.log1p(-confidence) / math.log1p(-eps)
    n = math.ceil(x)
    # ln ratios of "round" inputs land a hair above an integer (e.g. 1e-15 over): that
    # integer already satisfies (1 - eps)^n <= 1 - confidence.
    if n - 1 >= 1 and (1.0 - eps) ** (n - 1) <= 1.0 - confidence:
        n -= 1
    return int(n)


def n_more(k: int, n: int, confidence: float, *, eps: float) -> int:
    """How many more samples would certify p_fail < eps if failures kept coming at the
    observed rate p̂ = k/n: the smallest N >= n with upper_bound(p̂·N, N) < eps, minus n
    (the projected failure count p̂·N is left fractional: the beta quantile is smooth in it,
    so N does not jump with the rounding). 0 if already certified; NOT_CERTIFIABLE (-1) if
    p̂ >= eps, since the bound then never falls below eps. At k = 0 it is n_zero_fail − n."""
    if n < 1:
        return n_zero_fail(confidence, eps)
    if upper_bound(k, n, confidence) < eps:
        return 0
    p = k / n
    if p >= eps:
        return NOT_CERTIFIABLE
    if k == 0:
        return n_zero_fail(confidence, eps) - n

    def ok(N: int) -> bool:
        return upper_bound(p * N, N, confidence) < eps

    lo, hi = n, 2 * n  # ok(lo) is false; grow hi until ok(hi)
    while not ok(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi - n


def mcnemar_exact(b: int, c: int) -> float:
    """The exact (binomial) McNemar test of b against c discordant pairs: the two-sided
    p-value of b successes in b + c trials at p = 1/2, min(1, 2·P(X <= min(b, c))); 1 when
    there is no discordant pair."""
    n = b + c
    if n == 0:
        return 1.0
    # min(b, c) <= n / 2 < n: inside binom's support, where _binom_cdf is scipy's
    return float(min(1.0, 2.0 * _binom_cdf(min(b, c), n, 0.5)))


def _worst(margin: np.ndarray, n_worst: int = N_WORST) -> np.ndarray:
    """Indices of the ``n_worst`` largest margins, worst first (not-ok samples, at +inf,
    first; ties by sample index)."""
    order = np.lexsort((np.arange(len(margin)), -margin))
    return order[:n_worst].astype(np.int64)


def requirement_verdict(
    margin: np.ndarray, limit: float, confidence: float, *, eps: float
) -> dict[str, Any]:
    """The verdict of one controller on one requirement.

    Args:
        margin: [n] the samples' margins (:func:`margins`); a sample fails where > 0.
        limit: the requirement's limit (NaN for "all").
        confidence: of the interval and of the certificate.
        eps: target_p_fail.

    Returns:
        {"attrs": {limit, n, n_fail, p_fail, p_fail_lo, p_fail_hi, p_fail_ub, confidence,
        target_p_fail, n_zero_fail, certified, n_more}, "worst_samples": [<=10] int64,
        "worst_margins": [<=10] float64}.
    """
    n = int(len(margin))
    k = int(np.count_nonzero(margin > 0))
    lo, hi = clopper_pearson(k, n, confidence) if n else (0.0, 1.0)
    ub = upper_bound(k, n, confidence) if n else 1.0
    worst = _worst(margin)
    return {
        "attrs": {
            "limit": float(limit),
            "n": n,
            "n_fail": k,
            "p_fail": k / n if n else float("nan"),
            "p_fail_lo": lo,
            "p_fail_hi": hi,
            "p_fail_ub": ub,
            "confidence": float(confidence),
            "target_p_fail": float(eps),
            "n_zero_fail": n_zero_fail(confidence, eps),
            "certified": bool(ub < eps),
            "n_more": n_more(k, n, confidence, eps=eps),
        },
        "worst_samples": worst,
        "worst_margins": margin[worst].astype(np.float64),
    }


def requirements_tree(
    metrics: Mapping[str, Mapping[str, np.ndarray]],
    controllers: Sequence[str],
    limits: Limits,
    *,
    confidence: float,
    eps: float,
    formulas: Formulas = (),
) -> dict[str, Any]:
    """The ``/requirements`` group as a tree for ``store.write_group``.

    Args:
        metrics: controller -> metric -> [n] (with "status"; and RHO_PREFIX + name, each
            formula's rho per sample).
        controllers: the study's controllers; the first is the baseline of the paired tests.
        limits: ((metric, limit), ...) of ``[requirements]``.
        confidence, eps: ``[requirements] confidence`` and ``target_p_fail``.
        formulas: ((name, formula), ...) of ``[requirements.<name>]``: their verdicts (limit
            NaN) also hold the attribute "formula" and the dataset "rho" [n] (float64).

    Returns:
        {controller: {requirement or "all": verdict}, "paired": {controller: {requirement or
        "all": {"attrs": {baseline, n, n_only_baseline_fails, n_only_controller_fails,
        mcnemar_p}, "only_baseline_fails": [b] int64, "only_controller_fails": [c] int64}}}}
        (paired only with two or more controllers), plus "attrs": {baseline, controllers,
        requirements (the names, in order: HDF5 lists groups alphabetically), confidence,
        target_p_fail}.
    """
    limit_of = dict(limits) | {ALL: float("nan")} | {n: float("nan") for n, _ in formulas}
    names = [name for name, _ in limits] + [name for name, _ in formulas] + [ALL]
    tree: dict[str, Any] = {
        "attrs": {
            "baseline": controllers[0],
            "controllers": list(controllers),
            "requirements": names,
            "confidence": float(confidence),
            "target_p_fail": float(eps),
        }
    }
    fails = {}
    for c in controllers:
        mg = margins(metrics[c], limits, formulas)
        fails[c] = {r: mg[r] > 0 for r in names}
        tree[c] = {r: requirement_verdict(mg[r], limit_of[r], confidence, eps=eps) for r in names}
        for name, text in formulas:
            tree[c][name]["attrs"]["formula"] = text
            tree[c][name]["rho"] = np.asarray(metrics[c][RHO_PREFIX + name], np.float64)
    base = controllers[0]
    paired = {}
    for c in controllers[1:]:
        paired[c] = {}
        for r in names:
            fb, fc = fails[base][r], fails[c][r]
            only_b = np.flatnonzero(fb & ~fc).astype(np.int64)
            only_c = np.flatnonzero(fc & ~fb).astype(np.int64)
            paired[c][r] = {
                "attrs": {
                    "baseline": base,
                    "n": int(len(fb)),
                    "n_only_baseline_fails": int(len(only_b)),
                    "n_only_controller_fails": int(len(only_c)),
                    "mcnemar_p": mcnemar_exact(len(only_b), len(only_c)),
                },
                "only_baseline_fails": only_b,
                "only_controller_fails": only_c,
            }
    if paired:
        tree["paired"] = paired
    return tree


def exceedance_curves(
    metrics: Mapping[str, Mapping[str, np.ndarray]],
    limits: Limits,
    confidence: float,
    *,
    n_points: int = 200,
) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """P(metric > x) against x, per requirement metric and controller, with its exact
    two-sided Clopper–Pearson band: what p_fail would be for every other limit x.

    A not-ok sample exceeds every x. The grid spans the finite values of all controllers
    (so that the curves of one metric share it) and the limit, ``n_points`` points.

    Returns:
        metric -> controller -> {"x": [P], "p": [P], "lo": [P], "hi": [P]}, plus
        metric -> "limit" -> float.
    """
    out: dict[str, dict[str, Any]] = {}
    for name, limit in limits:
        vals = {c: np.asarray(ms[name], np.float64) for c, ms in metrics.items()}
        bad = {c: _not_ok(ms) | ~np.isfinite(vals[c]) for c, ms in metrics.items()}
        finite = np.concatenate([v[~bad[c]] for c, v in vals.items()] + [np.array([limit])])
        x = np.linspace(min(0.0, finite.min()), max(finite.max(), limit) * 1.02, n_points)
        curves: dict[str, Any] = {"limit": float(limit)}
        for c, v in vals.items():
            n = len(v)
            good = np.sort(v[~bad[c]])
            k = bad[c].sum() + (len(good) - np.searchsorted(good, x, side="right"))
            lo, hi = clopper_pearson(k, n, confidence) if n else (np.zeros_like(x),) * 2
            curves[c] = {"x": x, "p": k / max(n, 1), "lo": lo, "hi": hi}
        out[name] = curves
    return out


def verdict_groups(
    config: StudyConfig, metrics: Mapping[str, Mapping[str, np.ndarray]]
) -> dict[str, dict]:
    """{"requirements": tree} of the study's [requirements] (docs/results-format.md), or {}
    for a study without them; ``run`` and ``verify`` both write exactly this."""
    req = config.requirements
    if not req.names:
        return {}
    tree = requirements_tree(
        metrics,
        config.controller_names,
        req.limits,
        confidence=req.confidence,
        eps=req.target_p_fail,
        formulas=req.formulas,
    )
    return {"requirements": tree}
