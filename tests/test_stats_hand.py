"""The summary statistics against hand-made arrays (with ties and not-ok samples) and scipy.

The percentiles follow numpy's default ("linear", Hyndman-Fan type 7) definition, worked by
hand below. The bootstrap CI is compared with ``scipy.stats.bootstrap`` (percentile method)
run from the same seed: both draw the resample indices as one ``rng.integers(0, n, (B, n))``
stream, so the resamples are the same and the intervals agree to rounding (the two sum the
resample means and interpolate the quantiles in a different order: ~1e-16 relative).
"""

import math

import numpy as np
import pytest

from ductjax.base import stats

scipy_stats = pytest.importorskip("scipy.stats")


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _scipy_ci(x, seed, n_boot=stats.N_BOOT, level=0.95):
    r = scipy_stats.bootstrap(
        (np.asarray(x, np.float64),),
        np.mean,
        n_resamples=n_boot,
        method="percentile",
        confidence_level=level,
        rng=_rng(seed),
        vectorized=True,
    )
    return r.confidence_interval.low, r.confidence_interval.high


# --- bootstrap_mean_ci ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n, seed, level", [(2, 0, 0.95), (7, 1, 0.95), (37, 2, 0.9), (200, 3, 0.5)]
)
def test_bootstrap_ci_is_scipys_percentile_interval(n, seed, level):
    x = np.round(_rng(100 + n).lognormal(size=n), 2)  # rounded: many ties
    lo, hi = stats.bootstrap_mean_ci(x, _rng(seed), level=level)
    np.testing.assert_allclose((lo, hi), _scipy_ci(x, seed, level=level), rtol=1e-13, atol=0)
    assert lo <= hi


def test_bootstrap_ci_in_blocks_equals_scipy():
    """n = 2500 resamples in blocks of 4e6 // n = 1600 and then 400: the same stream."""
    x = _rng(9).normal(size=2500)
    lo, hi = stats.bootstrap_mean_ci(x, _rng(4))
    np.testing.assert_allclose((lo, hi), _scipy_ci(x, 4), rtol=1e-13, atol=0)


def test_bootstrap_ci_small_cases_by_hand():
    # every resample mean of a constant sample is the constant
    assert stats.bootstrap_mean_ci(np.full(5, 2.5), _rng()) == (2.5, 2.5)
    # x = (0, 1): resample means 0, 1/2, 1 with probabilities 1/4, 1/2, 1/4, so over 2000
    # resamples the 2.5 % and 97.5 % quantiles are 0 and 1
    assert stats.bootstrap_mean_ci(np.array([0.0, 1.0]), _rng()) == (0.0, 1.0)
    # ... and the central 40 % interval is the middle value
    assert stats.bootstrap_mean_ci(np.array([0.0, 1.0]), _rng(), level=0.4) == (0.5, 0.5)
    # a single value
    assert stats.bootstrap_mean_ci(np.array([3.0]), _rng()) == (3.0, 3.0)


def test_bootstrap_ci_empty_is_nan():
    lo, hi = stats.bootstrap_mean_ci(np.array([]), _rng())
    assert math.isnan(lo) and math.isnan(hi)


def test_bootstrap_ci_level_and_n_boot_are_used():
    x = _rng(1).normal(size=40)
    w50 = np.diff(stats.bootstrap_mean_ci(x, _rng(), level=0.5))[0]
    w95 = np.diff(stats.bootstrap_mean_ci(x, _rng(), level=0.95))[0]
    # the 95 % percentile interval of a mean is about 1.96 / 0.674 = 2.9 times the 50 % one
    assert 2.4 < w95 / w50 < 3.5
    np.testing.assert_allclose(
        stats.bootstrap_mean_ci(x, _rng(2), n_boot=50), _scipy_ci(x, 2, n_boot=50), rtol=1e-13
    )


def test_bootstrap_ci_covers_the_mean_at_about_its_level():
    """Coverage over 400 normal samples of n = 30 (seeded, so deterministic: 95.25 % and
    81.75 %). The bounds are about 3 binomial sd (1.1 % and 2 %) around the nominal level,
    with room below for the percentile interval being a little narrow at small n."""
    rng = _rng(11)
    hits = {0.95: 0, 0.8: 0}
    for _ in range(400):
        x = rng.normal(size=30)
        for level in hits:
            lo, hi = stats.bootstrap_mean_ci(x, rng, n_boot=400, level=level)
            hits[level] += lo <= 0.0 <= hi
    assert 0.89 <= hits[0.95] / 400 <= 0.98
    assert 0.70 <= hits[0.8] / 400 <= 0.86


# --- summarize --------------------------------------------------------------------------------

# 11 ok values with ties, and two not-ok samples whose values would change every statistic
X = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 1e6, 9.0, 2.0, 6.0, 5.0, -1e6, 3.0, 5.0])
OK = np.array([1, 1, 1, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1], bool)


def test_summarize_by_hand():
    s = stats.summarize(X, OK, _rng(3))
    v = np.sort(X[OK])  # 1 1 2 3 3 4 5 5 5 6 9
    assert list(v) == [1, 1, 2, 3, 3, 4, 5, 5, 5, 6, 9]
    assert s["n_ok"] == 11
    assert s["mean"] == pytest.approx(44 / 11, rel=1e-15)
    # sample std (ddof = 1): sum of squared deviations from 4 is 56, over n - 1 = 10
    assert s["std"] == pytest.approx(math.sqrt(56 / 10), rel=1e-14)
    # type-7 percentiles: h = (n - 1) p = 10 p, between v[floor h] and v[floor h + 1]
    assert s["p05"] == pytest.approx(1.0 + 0.5 * (1.0 - 1.0))  # h = 0.5, a tie
    assert s["p50"] == 4.0  # h = 5
    assert s["p95"] == pytest.approx(6.0 + 0.5 * (9.0 - 6.0))  # h = 9.5
    for p, key in ((5, "p05"), (50, "p50"), (95, "p95")):
        assert s[key] == pytest.approx(scipy_stats.scoreatpercentile(v, p), rel=1e-15)
    # the CI is the bootstrap of the ok values, from the generator passed in
    np.testing.assert_allclose((s["ci95_lo"], s["ci95_hi"]), _scipy_ci(X[OK], 3), rtol=1e-13)
    assert set(s) == {"mean", "std", "p05", "p50", "p95", "ci95_lo", "ci95_hi", "n_ok"}


def test_summarize_accepts_an_integer_mask_and_plain_lists():
    a = stats.summarize(list(X), OK.astype(np.int8), _rng(3))
    b = stats.summarize(X, OK, _rng(3))
    assert a == b


def test_summarize_one_and_zero_ok_samples():
    s = stats.summarize(np.array([7.0, 2.0]), np.array([False, True]), _rng())
    assert s == dict(mean=2.0, std=0.0, p05=2.0, p50=2.0, p95=2.0, ci95_lo=2.0, ci95_hi=2.0, n_ok=1)
    e = stats.summarize(np.array([7.0, 2.0]), np.array([False, False]), _rng())
    assert set(e) == set(s) and e["n_ok"] == 0  # the same keys as a full summary
    assert all(math.isnan(e[k]) for k in e if k != "n_ok")


def test_summarize_two_samples_std():
    s = stats.summarize(np.array([1.0, 4.0]), np.array([True, True]), _rng())
    assert s["std"] == pytest.approx(math.sqrt(4.5), rel=1e-15)  # ((1.5)^2 * 2) / 1
    assert s["p50"] == 2.5 and s["p05"] == pytest.approx(1.15) and s["p95"] == pytest.approx(3.85)


# --- paired_difference ------------------------------------------------------------------------

# baseline a, the other controller b; index 6 is not ok (a b win there that must not count)
A = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 9.0, 0.5])
B = np.array([1.0, 1.0, 4.0, 4.0, 0.0, 9.0, 0.0, 0.5])
PAIR_OK = np.array([1, 1, 1, 1, 1, 1, 0, 1], bool)


def test_paired_difference_by_hand_with_ties():
    p = stats.paired_difference(A, B, PAIR_OK, rng=_rng(5))
    d = np.array([0.0, 1.0, -1.0, 0.0, 5.0, -3.0, 0.0])  # a - b over the ok samples
    assert p["n_ok"] == 7
    assert p["mean"] == pytest.approx(2.0 / 7.0, rel=1e-15)
    # b wins where a is strictly greater: samples 1 and 4; the three ties are not wins
    assert p["win_rate"] == pytest.approx(2.0 / 7.0, rel=1e-15)
    np.testing.assert_allclose((p["ci95_lo"], p["ci95_hi"]), _scipy_ci(d, 5), rtol=1e-13)
    assert set(p) == {"mean", "ci95_lo", "ci95_hi", "win_rate", "n_ok"}


def test_paired_win_rate_all_ties_is_zero_and_direction_matters():
    x = np.array([0.3, 0.1, 0.2])
    ok = np.ones(3, bool)
    assert stats.paired_difference(x, x.copy(), ok, rng=_rng())["win_rate"] == 0.0
    lower = x - 0.05
    assert stats.paired_difference(x, lower, ok, rng=_rng())["win_rate"] == 1.0
    assert stats.paired_difference(lower, x, ok, rng=_rng())["win_rate"] == 0.0
    assert stats.paired_difference(lower, x, ok, rng=_rng())["mean"] == pytest.approx(-0.05)


def test_paired_difference_no_ok_sample():
    p = stats.paired_difference(A, B, np.zeros(8, bool), rng=_rng())
    assert set(p) == {"mean", "ci95_lo", "ci95_hi", "win_rate", "n_ok"}
    assert p["n_ok"] == 0 and all(math.isnan(p[k]) for k in p if k != "n_ok")


def test_paired_difference_one_ok_sample():
    ok = np.zeros(8, bool)
    ok[4] = True  # a - b = 5
    p = stats.paired_difference(A, B, ok, rng=_rng())
    assert p == dict(mean=5.0, ci95_lo=5.0, ci95_hi=5.0, win_rate=1.0, n_ok=1)


def test_paired_difference_accepts_an_integer_mask():
    """ok as 0/1 integers is a mask (as a bool array), not a list of indices."""
    want = stats.paired_difference(A, B, PAIR_OK, rng=_rng(5))
    assert stats.paired_difference(list(A), list(B), PAIR_OK.astype(np.int64), rng=_rng(5)) == want


# A value exactly between two float64 numbers, representable where long double is wider
# (x86: 64-bit mantissa); the statistics are float64, so it must round to 1.0 first.
_LD_WIDER = np.finfo(np.longdouble).nmant > np.finfo(np.float64).nmant
_TINY = np.longdouble(2.0) ** -60


@pytest.mark.skipif(not _LD_WIDER, reason="long double is float64 here")
def test_statistics_are_taken_in_float64():
    x = np.array([1.0, 1.0], np.longdouble) + np.array([0.0, _TINY])
    s = stats.summarize(x, np.ones(2, bool), _rng())
    assert s["std"] == 0.0 and s["mean"] == 1.0
    ok = np.ones(2, bool)
    one = np.ones(2)
    # a - b is 0 in float64 on either side, so no win and a zero mean
    for a, b in ((x, one), (one, 2.0 - x)):
        p = stats.paired_difference(a, b, ok, rng=_rng())
        assert p["win_rate"] == 0.0 and p["mean"] == 0.0


@pytest.mark.skipif(not _LD_WIDER, reason="long double is float64 here")
def test_bootstrap_means_are_float64_sums():
    """x = (2^53, 1, 1): a resample with two 2^53 sums to 2^54 in float64 (the 1 is lost)
    but to 2^54 + 1 in long double. At level 0.7 the upper quantile (0.85) lies inside the
    mass of those resamples (P(at most one 2^53) = 0.741, P(at most two) = 0.963)."""
    x = np.array([2.0**53, 1.0, 1.0], np.longdouble)
    lo, hi = stats.bootstrap_mean_ci(x, _rng(), level=0.7)
    assert lo == 1.0
    assert hi == np.float64(2.0**54) / 3.0
