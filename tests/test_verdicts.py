"""Requirement verdicts: exact bounds against scipy's binomial test, failure rules on hand-made
metrics, the [requirements] table, and `run` / `verify` end to end."""

import dataclasses
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy import stats

import ductjax
from ductjax.engine import verdicts as vd
from ductjax.model.config import StudyError, load_study, study_from_toml_text
from ductjax.model.metrics import METRIC_NAMES, STATUS_DIVERGED, STATUS_NONFINITE

ROOT = Path(__file__).resolve().parents[1]

KN = [
    (0, 1),
    (1, 1),
    (0, 5),
    (5, 5),
    (2, 5),
    (0, 16),
    (3, 16),
    (16, 16),
    (0, 299),
    (1, 299),
    (7, 1000),
    (0, 1000),
    (999, 1000),
    (1000, 1000),
    (50, 10000),
    (0, 10000),
]


@pytest.mark.parametrize("confidence", [0.8, 0.95, 0.99])
@pytest.mark.parametrize("k,n", KN)
def test_clopper_pearson_matches_scipy_exact_interval(k, n, confidence):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    lo, hi = vd.clopper_pearson(k, n, confidence)
    # scipy finds the bounds by root-finding on the binomial tail (brentq, xtol ~1e-12)
    assert lo == pytest.approx(ref.low, rel=1e-8, abs=1e-11)
    assert hi == pytest.approx(ref.high, rel=1e-8, abs=1e-11)
    # and the bounds solve their defining equations: P(X >= k | lo) = P(X <= k | hi) = α/2
    a = (1 - confidence) / 2
    if k > 0:
        assert stats.binom.sf(k - 1, n, lo) == pytest.approx(a, rel=1e-9)
    if k < n:
        assert stats.binom.cdf(k, n, hi) == pytest.approx(a, rel=1e-9)


@pytest.mark.parametrize("confidence", [0.9, 0.95])
@pytest.mark.parametrize("k,n", KN)
def test_one_sided_upper_bound_matches_scipy(k, n, confidence):
    ref = stats.binomtest(k, n, alternative="less").proportion_ci(
        confidence_level=confidence, method="exact"
    )
    assert vd.upper_bound(k, n, confidence) == pytest.approx(ref.high, rel=1e-8, abs=1e-11)


def test_clopper_pearson_vectorised_equals_scalar():
    k = np.array([0, 3, 10, 10])
    lo, hi = vd.clopper_pearson(k, 10, 0.95)
    for i, ki in enumerate(k):
        assert (lo[i], hi[i]) == vd.clopper_pearson(int(ki), 10, 0.95)


def test_the_bounds_and_mcnemar_are_scipy_stats_bit_for_bit():
    # verdicts calls scipy.stats's own Boost ufuncs, so that a run need not import
    # scipy.stats; the committed verdicts keep their bits only if they are the same numbers
    n = np.array([1, 5, 16, 299, 1000, 10000] * 4, np.float64)
    k = np.concatenate([np.zeros(6), np.ones(6), 0.37 * n[:6], n[:6]])  # fractional k too
    for conf in (0.8, 0.95, 0.99):
        a = 1 - conf
        lo = stats.beta.ppf(a / 2, np.maximum(k, 1e-300), n - k + 1)
        hi = stats.beta.ppf(1 - a / 2, k + 1, np.maximum(n - k, 1e-300))
        ub = stats.beta.ppf(conf, k + 1, np.maximum(n - k, 1e-300))
        got_lo, got_hi = vd.clopper_pearson(k, n, conf)
        np.testing.assert_array_equal(got_lo, np.where(k > 0, lo, 0.0))
        np.testing.assert_array_equal(got_hi, np.where(k < n, hi, 1.0))
        np.testing.assert_array_equal(vd.upper_bound(k, n, conf), np.where(k < n, ub, 1.0))
    q = np.array([0.0, 0.3, 1.0, 0.5, 0.5, np.nan])
    a_, b_ = np.array([2.0, 2.0, 2.0, -1.0, 0.0, 1.0]), np.array([3.0, 3.0, 3.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(vd._beta_ppf(q, a_, b_), stats.beta.ppf(q, a_, b_))
    for b in range(0, 60, 3):
        for c in range(0, 60, 7):
            if b + c:
                ref = min(1.0, 2.0 * stats.binom.cdf(min(b, c), b + c, 0.5))
                assert vd.mcnemar_exact(b, c) == ref


def test_verdicts_do_not_import_scipy_stats():
    code = (
        "import sys; import numpy as np; from ductjax.engine import verdicts as vd; "
        "vd.clopper_pearson(np.arange(5), 10, 0.95); vd.upper_bound(0, 10, 0.95); "
        "vd.mcnemar_exact(3, 4); print('scipy.stats' in sys.modules)"
    )
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "b,c", [(0, 0), (0, 1), (1, 0), (3, 3), (0, 7), (2, 9), (12, 4), (40, 25), (100, 130), (0, 30)]
)
def test_mcnemar_exact_matches_binomial_test(b, c):
    ref = 1.0 if b + c == 0 else stats.binomtest(b, b + c, 0.5).pvalue
    assert vd.mcnemar_exact(b, c) == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize(
    "conf,eps,n",
    [(0.95, 0.01, 299), (0.99, 0.01, 459), (0.95, 0.05, 59), (0.9, 0.1, 22), (0.5, 0.5, 1)],
)
def test_zero_failure_sample_size(conf, eps, n):
    # by hand: ln(0.05)/ln(0.99) = 298.07, ln(0.01)/ln(0.99) = 458.2, ln(0.05)/ln(0.95) =
    # 58.4, ln(0.1)/ln(0.9) = 21.85, ln(0.5)/ln(0.5) = 1 exactly
    assert vd.n_zero_fail(conf, eps) == n
    # it is the smallest n whose zero-failure bound certifies eps
    assert vd.upper_bound(0, n, conf) <= eps
    if n > 1:
        assert vd.upper_bound(0, n - 1, conf) > eps


def test_n_more():
    assert vd.n_more(0, 100, 0.95, eps=0.01) == 199  # 299 - 100
    assert vd.n_more(0, 400, 0.95, eps=0.01) == 0  # already certified
    assert vd.n_more(2, 100, 0.95, eps=0.01) == vd.NOT_CERTIFIABLE  # 2% observed > 1%
    assert vd.n_more(1, 100, 0.95, eps=0.01) == vd.NOT_CERTIFIABLE  # p̂ = eps: never below
    assert vd.n_more(3, 1000, 0.95, eps=0.01) == 0  # bound 0.0078 < 0.01
    for k, n in [(1, 300), (3, 500), (5, 700)]:  # bounds 0.016, 0.015, 0.015
        more = vd.n_more(k, n, 0.95, eps=0.01)
        assert more > 0
        big, p = n + more, k / n
        assert vd.upper_bound(p * big, big, 0.95) < 0.01
        assert vd.upper_bound(p * (big - 1), big - 1, 0.95) >= 0.01
    # at n + more samples with the observed count rounded down the bound certifies
    big = 500 + vd.n_more(3, 500, 0.95, eps=0.01)
    assert vd.upper_bound(math.floor(3 / 500 * big), big, 0.95) < 0.01


CERTIFY = [(0.95, 0.01), (0.9, 0.05), (0.99, 0.001), (0.8, 0.2)]


@pytest.mark.parametrize("conf,eps", CERTIFY)
def test_certified_from_n_zero_fail_samples_without_failure_and_not_from_one_fewer(conf, eps):
    n0 = vd.n_zero_fail(conf, eps)
    for n, certified in ((n0, True), (n0 - 1, False)):
        a = vd.requirement_verdict(np.full(n, -1.0), 1.0, conf, eps=eps)["attrs"]
        assert (a["n"], a["n_fail"]) == (n, 0)
        # the bound that decides is the one-sided one: 1 - (1 - conf)^(1/n) at k = 0
        ref = stats.binomtest(0, n, alternative="less").proportion_ci(confidence_level=conf)
        assert a["p_fail_ub"] == pytest.approx(ref.high, rel=1e-8)
        assert a["p_fail_ub"] == pytest.approx(1 - (1 - conf) ** (1 / n), rel=1e-10)
        assert a["certified"] is certified, (n, a)
        assert vd.certification(a) == ("certified" if certified else "needs +1 samples")


@pytest.mark.parametrize("conf", [0.9, 0.95])
@pytest.mark.parametrize("k,n", [(1, 400), (3, 1000), (7, 1000), (2, 50), (50, 10000)])
def test_certified_with_failures_is_scipys_one_sided_bound_below_the_target(k, n, conf):
    # scipy's exact one-sided Clopper-Pearson bound, and the beta quantile it is
    ub = stats.binomtest(k, n, alternative="less").proportion_ci(confidence_level=conf).high
    assert ub == pytest.approx(stats.beta.ppf(conf, k + 1, n - k), rel=1e-8)
    margin = np.where(np.arange(n) < k, 1.0, -1.0)
    # a target a hair on either side of the bound: the two-sided upper bound is above both
    # and the lower bound and the observed rate below both, so a verdict decided by any of
    # them gets one of the two wrong
    for eps, certified in ((ub * (1 + 1e-6), True), (ub * (1 - 1e-6), False)):
        a = vd.requirement_verdict(margin, 1.0, conf, eps=eps)["attrs"]
        assert a["n_fail"] == k and a["p_fail_ub"] == pytest.approx(ub, rel=1e-8)
        assert a["certified"] is certified, (eps, a)
        assert (a["n_more"] == 0) is certified


def _metrics(pos_max, pos_ss, status):
    n = len(status)
    m = {k: np.zeros(n) for k in METRIC_NAMES}
    m["pos_max"], m["pos_ss"] = np.asarray(pos_max, float), np.asarray(pos_ss, float)
    m["status"] = np.asarray(status, np.int8)
    return m


LIMITS = (("pos_max", 0.05), ("pos_ss", 0.02))


def test_fail_rules_on_hand_made_metrics():
    m = _metrics(
        pos_max=[0.01, 0.05, 0.0500001, 0.01, 0.01, 0.01, np.nan],
        pos_ss=[0.01, 0.02, 0.01, 0.03, 0.01, 0.01, 0.01],
        status=[0, 0, 0, 0, STATUS_DIVERGED, STATUS_NONFINITE, 0],
    )
    f = vd.fail_masks(m, LIMITS)
    # exactly at the limit passes (sample 1); a not-ok status fails all (4, 5); NaN fails (6)
    assert f["pos_max"].tolist() == [False, False, True, False, True, True, True]
    assert f["pos_ss"].tolist() == [False, False, False, True, True, True, False]
    assert f["all"].tolist() == [False, False, True, True, True, True, True]
    v = vd.requirement_verdict(vd.margins(m, LIMITS)["pos_max"], 0.05, 0.95, eps=0.01)
    a = v["attrs"]
    assert (a["n"], a["n_fail"], a["p_fail"]) == (7, 4, 4 / 7)
    assert not a["certified"] and a["n_more"] == vd.NOT_CERTIFIABLE
    # worst: the not-ok (and non-finite) samples first in index order, then by margin
    assert v["worst_samples"].tolist()[:4] == [4, 5, 6, 2]
    assert v["worst_samples"].tolist()[4:] == [1, 0, 3]  # margin 0 before -0.04 (0 and 3 tie)
    assert v["worst_margins"][3] == pytest.approx(1e-7)


def test_worst_samples_are_the_ten_largest_margins():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 0.1, 50)
    m = _metrics(x, np.zeros(50), np.zeros(50))
    v = vd.requirement_verdict(vd.margins(m, LIMITS)["pos_max"], 0.05, 0.95, eps=0.01)
    assert v["worst_samples"].tolist() == np.argsort(-x)[:10].tolist()
    assert v["attrs"]["n_fail"] == int((x > 0.05).sum())


def test_tree_is_generic_over_controllers_first_is_baseline():
    rng = np.random.default_rng(1)
    n = 40
    metrics = {
        c: _metrics(rng.uniform(0, 0.1, n), rng.uniform(0, 0.04, n), np.zeros(n))
        for c in ("a", "b", "c")
    }
    t = vd.requirements_tree(metrics, ("b", "a", "c"), LIMITS, confidence=0.9, eps=0.05)
    assert t["attrs"]["baseline"] == "b" and t["attrs"]["requirements"] == [
        "pos_max",
        "pos_ss",
        "all",
    ]
    assert set(t["paired"]) == {"a", "c"}
    for c in ("a", "c"):
        for r in ("pos_max", "pos_ss", "all"):
            p = t["paired"][c][r]
            fb = vd.fail_masks(metrics["b"], LIMITS)[r]
            fc = vd.fail_masks(metrics[c], LIMITS)[r]
            assert p["only_baseline_fails"].tolist() == np.flatnonzero(fb & ~fc).tolist()
            assert p["only_controller_fails"].tolist() == np.flatnonzero(fc & ~fb).tolist()
            bb, cc = len(p["only_baseline_fails"]), len(p["only_controller_fails"])
            ref = 1.0 if bb + cc == 0 else stats.binomtest(bb, bb + cc, 0.5).pvalue
            assert p["attrs"]["mcnemar_p"] == pytest.approx(ref)
            assert p["attrs"]["baseline"] == "b"
    assert "paired" not in vd.requirements_tree(metrics, ("a",), LIMITS, confidence=0.9, eps=0.05)
    text = vd.format_verdicts(t)
    assert "pos_max <= 0.05" in text and "c against b" in text


def test_exceedance_curve_at_the_limit_is_p_fail():
    rng = np.random.default_rng(2)
    n = 200
    m = _metrics(rng.uniform(0, 0.1, n), rng.uniform(0, 0.04, n), rng.integers(0, 2, n) * 2)
    curves = vd.exceedance_curves({"x": m}, LIMITS, 0.95, n_points=7)
    for name, limit in LIMITS:
        c = curves[name]["x"]
        vals = np.where(m["status"] == 0, m[name], np.inf)
        for xi, p, lo, hi in zip(c["x"], c["p"], c["lo"], c["hi"]):
            k = int((vals > xi).sum())
            assert p == k / n
            assert (lo, hi) == pytest.approx(vd.clopper_pearson(k, n, 0.95))
        # the verdict is the curve at x = limit
        k = vd.requirement_verdict(vd.margins(m, LIMITS)[name], limit, 0.95, eps=0.01)["attrs"]
        assert k["n_fail"] == int((vals > limit).sum())


# ----------------------------------------------------------------------------------------
# The [requirements] table


def test_requirements_table_round_trips_and_leaves_other_studies_alone():
    base = load_study({"study": {"n_samples": 8}})
    cfg = load_study(
        {
            "study": {"n_samples": 8},
            "requirements": {"pos_max": 0.05, "pos_ss": 0.02, "confidence": 0.9},
        }
    )
    assert cfg.requirements.limits == (("pos_max", 0.05), ("pos_ss", 0.02))
    assert cfg.requirements.confidence == 0.9 and cfg.requirements.target_p_fail == 0.01
    assert study_from_toml_text(cfg.to_toml()) == cfg
    assert "[requirements]" not in base.to_toml()
    # the limits do not change what the samples are: a study resumes across an edit of them
    assert cfg.fingerprint() == base.fingerprint()
    # and a study without them writes no /requirements group
    from ductjax.engine.verdicts import verdict_groups

    m = {c: _metrics([0.1], [0.1], [0]) for c in base.study.controllers}
    assert verdict_groups(base, m) == {}
    assert set(verdict_groups(cfg, m)) == {"requirements"}


@pytest.mark.parametrize(
    "table,key",
    [
        ({"pos_maxx": 0.05}, "pos_maxx"),
        ({"status": 1.0}, "status"),
        ({"pos_max": 0.0}, "pos_max"),
        ({"pos_max": -1}, "pos_max"),
        ({"pos_max": float("nan")}, "pos_max"),
        ({"pos_max": "5 cm"}, "pos_max"),
        ({"pos_max": 0.05, "confidence": 1.0}, "confidence"),
        ({"pos_max": 0.05, "target_p_fail": 0}, "target_p_fail"),
        ({"confidence": 0.9}, "[requirements]"),
    ],
)
def test_bad_requirements_name_the_key(table, key):
    with pytest.raises(StudyError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_study({"requirements": table})


# ----------------------------------------------------------------------------------------
# End to end: `run` writes /requirements, `verify` writes the same from the stored metrics

STUDY = """[study]
name = "v"
n_samples = 16
chunk_size = 16
trace_samples = 0
store_errors = false
[time]
horizon = 2.0
[requirements]
pos_max = 0.012
pos_ss = 0.006
confidence = 0.9
target_p_fail = 0.05
"""


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "ductjax", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=600,
    )


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify")
    (d / "v.toml").write_text(STUDY)
    out = ductjax.run_study(load_study(d / "v.toml"), out=d / "v.h5", progress=False)
    return d, out


def _bits(v):
    """A value as (dtype, bytes), so that NaN == NaN; strings as a list."""
    a = np.asarray(v)
    return a.tolist() if a.dtype.kind == "O" else (a.dtype.str, a.shape, a.tobytes())


def _attrs(path):
    """Every attribute and dataset under /requirements, as {path: bits}."""
    got = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            for k, v in obj.attrs.items():
                got[f"{name}@{k}"] = _bits(v)
            if isinstance(obj, h5py.Dataset):
                got[name] = _bits(obj[()])

        f["requirements"].visititems(visit)
        for k, v in f["requirements"].attrs.items():
            got[f"@{k}"] = _bits(v)
    return got


def test_run_writes_requirements_and_verify_writes_the_same(ran):
    d, out = ran
    r = ductjax.open_results(out)
    req = r.requirements
    assert "requirements" not in r.extra
    for c in ("backstepping", "backstepping_ipd"):
        for name in ("pos_max", "pos_ss", "all"):
            a = req[c][name]["attrs"]
            for key in (
                "limit",
                "n",
                "n_fail",
                "p_fail",
                "p_fail_lo",
                "p_fail_hi",
                "confidence",
                "target_p_fail",
                "n_zero_fail",
                "certified",
                "n_more",
            ):
                assert key in a, key
            assert a["n"] == 16 and a["confidence"] == 0.9
            assert a["n_zero_fail"] == vd.n_zero_fail(0.9, 0.05) == 45
            if name != "all":
                metric = r.metrics[c][name]
                assert a["n_fail"] == int((metric > a["limit"]).sum())
            assert len(req[c][name]["worst_samples"]) == 10
        a = req["backstepping_ipd"]["pos_max"]["attrs"]
        assert (a["p_fail_lo"], a["p_fail_hi"]) == pytest.approx(
            tuple(stats.binomtest(a["n_fail"], 16).proportion_ci(0.9))
        )
    p = req["paired"]["backstepping_ipd"]["all"]["attrs"]
    assert p["baseline"] == "backstepping"
    before = _attrs(out)

    copy = d / "copy.h5"
    shutil.copyfile(out, copy)
    with h5py.File(copy, "a") as f:
        del f["requirements"]
    res = _cli("verify", "v.toml", "copy.h5", cwd=d)
    assert res.returncode == 0, res.stderr
    assert "certified" in res.stdout and "pos_max <= 0.012" in res.stdout
    assert _attrs(copy) == before  # bitwise the same values and dtypes
    assert len(before) > 100


def test_summary_and_report_open_with_the_verdicts(ran, tmp_path):
    from ductjax.commands.run import format_summary
    from ductjax.figures.report import render_html, report_figures, write_report

    _, out = ran
    r = ductjax.open_results(out)
    text = format_summary(r)
    assert text.startswith("requirements: p_fail")
    assert "pos_ss <= 0.006" in text.splitlines()[3]
    page = write_report(r, tmp_path).read_text()
    assert page.index("Requirement verdicts") < page.index("Monte Carlo summary")
    assert (tmp_path / "requirements_p_fail.png").stat().st_size > 1000
    # a study without [requirements] keeps its summary and report as they were (its page
    # and figure list, without drawing the figures again)
    bare = ductjax.open_results(out)
    bare.requirements = {}
    assert not format_summary(bare).startswith("requirements")
    assert "Requirement verdicts" not in render_html(bare, [], "png")
    names = [s.name for s in report_figures(bare)]
    assert "requirements_p_fail" not in names and "mc_distributions" in names


def test_verify_refuses_bad_input_with_one_line(ran, capsys, monkeypatch):
    """The bad key through a process of each command (the exit status a shell sees), the
    other refusals through ``main`` here (what that process would return)."""
    from ductjax.commands import main

    d, out = ran
    stamp = out.read_bytes()
    (d / "bad.toml").write_text(STUDY.replace("pos_ss = 0.006", "pos_sss = 0.006"))
    for cmd in ("verify", "run"):
        out_args = ["v.h5"] if cmd == "verify" else ["--out", "new.h5"]
        res = _cli(cmd, "bad.toml", *out_args, cwd=d)
        assert res.returncode == 2
        assert res.stderr.strip().splitlines() == [res.stderr.strip()]
        assert res.stderr.startswith("ductjax: error: [requirements] pos_sss")
    assert not (d / "new.h5").exists() and not (d / "new.h5.partial").exists()
    monkeypatch.chdir(d)
    capsys.readouterr()
    (d / "none.toml").write_text(STUDY.split("[requirements]")[0])
    assert main(["verify", "none.toml", "v.h5"]) == 2
    assert "no [requirements]" in capsys.readouterr().err
    (d / "other.toml").write_text(STUDY.replace("n_samples = 16", "n_samples = 17"))
    assert main(["verify", "other.toml", "v.h5"]) == 2
    err = capsys.readouterr().err  # verify takes no --out nor --overwrite: none is offered
    assert "different study" in err and "--o" not in err
    assert main(["verify", "v.toml", "missing.h5"]) == 2
    assert "missing.h5" in capsys.readouterr().err
    assert out.read_bytes() == stamp
    assert not (d / "missing.h5").exists()


def _smallest_target(confidence):
    """The smallest float target_p_fail whose zero-failure sample size fits an int64, found
    by stepping through the floats next to the first-order bound -ln(1 - confidence) / 2^63."""
    eps = -math.log1p(-confidence) / 2.0**63

    def fits(e):
        return math.log1p(-confidence) / math.log1p(-e) < 2.0**63

    while fits(eps):
        eps = np.nextafter(eps, 0.0)
    while not fits(eps):
        eps = np.nextafter(eps, 1.0)
    return float(eps)


def test_a_target_p_fail_whose_zero_failure_size_overflows_int64_is_refused(ran, capsys):
    """At 1e-300 verify and run wrote an object-dtype n_zero_fail (no HDF5 type), at 5e-324
    ceil(inf) raised; the smallest target whose size fits an int64 verifies, the float below
    it is one line before anything runs."""
    from ductjax import commands
    from ductjax.commands.verify import verify

    d, out = ran
    eps = _smallest_target(0.9)
    assert 1e-19 < eps < 1e-18  # -ln(0.1) / 2^63 = 2.5e-19
    copy = d / "tiny.h5"
    shutil.copyfile(out, copy)
    cfg = load_study(d / "v.toml")
    cfg = dataclasses.replace(
        cfg,
        requirements=load_study(
            {"requirements": {"pos_max": 0.012, "confidence": 0.9, "target_p_fail": eps}}
        ).requirements,
    )
    verify(cfg, copy, "v.toml")
    with h5py.File(copy) as f:
        n0 = f["requirements/backstepping/all"].attrs["n_zero_fail"]
    assert n0.dtype == np.int64 and int(n0) == vd.n_zero_fail(0.9, eps) > 2**62
    below = float(np.nextafter(eps, 0.0))
    for e in (below, 1e-300, 5e-324):
        (d / "tiny.toml").write_text(
            STUDY.replace("target_p_fail = 0.05", f"target_p_fail = {e!r}")
        )
        for cmd in ("verify", "run"):
            out = [str(d / "t.h5")] if cmd == "verify" else ["--out", str(d / "t.h5")]
            code = commands.main([cmd, str(d / "tiny.toml"), *out])
            err = capsys.readouterr().err
            assert code == 2 and err.count("\n") == 1, err
            assert err.startswith("ductjax: error: [requirements] target_p_fail:"), err
            hint = float(err.split("at least ")[1])  # the smallest target it suggests loads
            assert eps <= hint < 1.01 * eps
    load_study({"requirements": {"pos_max": 0.012, "confidence": 0.9, "target_p_fail": hint}})
    assert not (d / "t.h5").exists()
