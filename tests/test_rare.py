"""Subset simulation: against an analytic linear limit state with a known P(fail) ≈ 1e-4,
against OpenTURNS's SubsetSampling on the same problem, the chain-correlation factor, the
disturbance-key moves, the [rare] table, and `ductjax rare` on a small study against plain
Monte Carlo."""

import math
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy import stats

from ductjax.analysis import rare
from ductjax.model.config import StudyError, load_study

ROOT = Path(__file__).resolve().parents[1]

D = 10
P_TRUE = 1e-4
BETA = float(stats.norm.isf(P_TRUE))  # P(sum z / sqrt(d) > beta) = Phi(-beta) exactly


def linear(z: np.ndarray, keys: np.ndarray) -> np.ndarray:
    return z.sum(axis=1) / math.sqrt(D) - BETA


def test_linear_gaussian_estimate_within_its_interval_in_18_of_20():
    covered, est, covs = 0, [], []
    for rep in range(20):
        r = rare.subset_simulation(linear, D, p0=0.1, n_per_level=1000, seed=rep)
        lo, hi = rare.lognormal_interval(r.p_fail, r.cov, 0.95)
        covered += lo <= P_TRUE <= hi
        est.append(r.p_fail)
        covs.append(r.cov)
        assert r.converged and len(r.thresholds) >= 3
        # each intermediate level is exactly p0 by construction; the last is in (0, 1]
        # an intermediate level is p0, or a little less where a tie crosses the cut
        assert np.all((r.level_p[:-1] <= 0.1) & (r.level_p[:-1] > 0.08))
        assert 0 < r.level_p[-1] <= 1
        assert np.all(np.diff(r.thresholds) > 0)
        assert r.n_simulations == 1000 + 900 * (r.n_levels - 1)
    assert covered >= 18
    # unbiased within the spread of 20 estimates (about 7% of p), and the stated c.o.v.
    # is the spread between repetitions to within a factor 1.5
    est = np.array(est)
    assert abs(est.mean() / P_TRUE - 1) < 3 * est.std() / math.sqrt(20) / P_TRUE + 0.05
    assert 1 / 1.5 < np.mean(covs) / (est.std() / est.mean()) < 1.5


def test_failing_samples_are_failures_and_the_curve_is_the_exact_ccdf():
    r = rare.subset_simulation(linear, D, p0=0.1, n_per_level=1000, seed=3, curve_down_to=1e-6)
    assert len(r.fail_z) > 50
    assert np.all(linear(r.fail_z, r.fail_keys) > 0)
    assert np.allclose(linear(r.fail_z, r.fail_keys), r.fail_g)
    assert len(np.unique(r.fail_z, axis=0)) == len(r.fail_z)
    # the CCDF from the levels against the exact P(g > x) = Phi(-(beta + x)), in log terms,
    # down to 1e-6: within 3 stated c.o.v.s of the deepest level
    sel = r.curve_p > 1e-6
    x, p = r.curve_x[sel], r.curve_p[sel]
    exact = stats.norm.sf(BETA + x)
    assert np.all(np.abs(np.log(p / exact)) < 3 * math.sqrt(np.sum(r.level_cov**2)) + 0.05)
    # extra levels for the curve leave p_fail where the threshold crossed 0
    base = rare.subset_simulation(linear, D, p0=0.1, n_per_level=1000, seed=3)
    assert r.p_fail == base.p_fail and r.n_simulations > base.n_simulations
    assert r.n_simulations_p_fail == base.n_simulations


_TAB = np.random.default_rng(11).standard_normal(10**7)


def _with_disturbance(beta):
    """g = (z_1 + .. + z_4 + 2 w(key)) / sqrt(8) − beta, w(key) ~ N(0, 1) read from the key:
    half the variance is the 'disturbance', which only the key redraw can move."""

    def g(z, keys):
        return (z.sum(axis=1) + 2.0 * _TAB[keys]) / math.sqrt(8.0) - beta

    return g


def test_disturbance_key_block_moves_cover_the_exact_answer():
    g = _with_disturbance(float(stats.norm.isf(1e-3)))
    covered = 0
    for rep in range(20):
        r = rare.subset_simulation(g, 4, p0=0.1, n_per_level=2000, seed=100 + rep, key_redraw=0.5)
        lo, hi = rare.lognormal_interval(r.p_fail, r.cov, 0.95)
        covered += lo <= 1e-3 <= hi
    assert covered >= 18


@pytest.mark.slow
def test_disturbance_key_redraw_is_unbiased():
    """The redraw is an exact move, so the estimate converges to the right P as N grows
    (measured: mean of 20 at N = 8000 is 0.999 ± 0.017 of P; at N = 500-2000 a +15% finite-N
    bias of subset simulation with slowly mixing chains, docs/model.md)."""
    g = _with_disturbance(float(stats.norm.isf(1e-3)))
    est = np.array(
        [
            rare.subset_simulation(g, 4, n_per_level=8000, seed=300 + rep, key_redraw=0.5).p_fail
            for rep in range(20)
        ]
    )
    assert abs(est.mean() / 1e-3 - 1) < 3 * est.std() / math.sqrt(20) / 1e-3


def test_gamma_of_constant_and_independent_chains():
    ns, nc = 10, 50
    const = np.repeat(np.arange(nc)[None, :] % 2 == 0, ns, axis=0)
    assert rare._gamma(const) == pytest.approx(ns - 1)  # rho(k) = 1: 2 sum (1 - k/Ns)
    rng = np.random.default_rng(0)
    ind = rng.random((ns, 20000)) < 0.3
    assert abs(rare._gamma(ind)) < 0.05


def test_lognormal_interval():
    lo, hi = rare.lognormal_interval(1e-4, 0.3, 0.95)
    s = math.sqrt(math.log(1 + 0.09))
    assert lo == pytest.approx(1e-4 * math.exp(-1.959963985 * s))
    assert hi == pytest.approx(1e-4 * math.exp(1.959963985 * s))


def test_agrees_with_openturns_subset_sampling():
    ot = pytest.importorskip("openturns")
    ot.RandomGenerator.SetSeed(5)
    xs = [f"x{i}" for i in range(D)]
    f = ot.SymbolicFunction(xs, [f"({'+'.join(xs)})/sqrt({D})-{BETA!r}"])
    event = ot.ThresholdEvent(
        ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(D))), ot.Greater(), 0.0
    )
    theirs, ours = [], []
    for rep in range(8):
        algo = ot.SubsetSampling(event)
        algo.setMaximumOuterSampling(1000)
        algo.setBlockSize(1)
        algo.setConditionalProbability(0.1)
        algo.run()
        res = algo.getResult()
        theirs.append((res.getProbabilityEstimate(), res.getCoefficientOfVariation()))
        r = rare.subset_simulation(linear, D, p0=0.1, n_per_level=1000, seed=500 + rep)
        ours.append((r.p_fail, r.cov))
    pt, ct = np.array(theirs).T
    po, co = np.array(ours).T
    # the same estimator: mean estimates agree within their combined standard errors, and
    # the stated c.o.v.s within 30% of each other
    se = math.sqrt(np.var(pt) / 8 + np.var(po) / 8)
    assert abs(pt.mean() - po.mean()) < 3 * se
    assert np.mean(co) == pytest.approx(np.mean(ct), rel=0.3)


def test_rare_section_is_validated():
    assert load_study({"rare": {"p0": 0.2, "n_per_level": 50}}).rare.p0 == 0.2
    for table, key in [
        ({"p0": 0.3}, "p0"),
        ({"p0": 1.0}, "p0"),
        ({"n_per_level": 55}, "n_per_level"),
        ({"key_redraw": 2.0}, "key_redraw"),
        ({"spread": 0.0}, "spread"),
        ({"max_levels": 0}, "max_levels"),
        ({"levels": 3}, "levels"),
        ({"curve_down_to": 0.0}, "curve_down_to"),
    ]:
        with pytest.raises(StudyError, match=rf"\[rare\] {key}"):
            load_study({"rare": table})
    # [rare] does not change the samples: the fingerprint, and so resuming, ignore it
    assert load_study({"rare": {"n_per_level": 50}}).fingerprint() == load_study({}).fingerprint()


def _stop_note(g, max_levels):
    """format_rare's line of a subset simulation of g, with the study's 7 uncertain
    parameters as the coordinates."""
    cfg = load_study({"requirements": {"pos_max": 0.05}, "rare": {"max_levels": max_levels}})
    res = rare.subset_simulation(
        g, len(cfg.uncertainty), n_per_level=100, max_levels=max_levels, seed=3
    )
    text = rare.format_rare(rare.rare_tree(cfg, {"c": res}, {"c": 0.0}))
    return res, text.splitlines()[1]


def test_rare_says_why_its_levels_stopped_below_the_limit():
    """g = min(z_0, 1) - 2 tops out at -1, which 16% of level 0 reach: the 11 largest g tie,
    no threshold lies above the cut and the levels stop at once. That said "max_levels
    reached ... raise [rare] max_levels" at max_levels = 10^9, which could not help."""
    res, line = _stop_note(lambda z, k: np.minimum(z[:, 0], 1.0) - 2.0, 10**9)
    assert not res.converged and res.n_levels == 1
    assert "levels stopped moving after 1 of at most 1000000000" in line, line
    assert "failure region g > 0 was not reached" in line and "max_levels" not in line, line
    # a g that keeps rising, cut off by max_levels, still says so
    res, line = _stop_note(lambda z, k: z[:, 0] - 10.0, 2)
    assert not res.converged and res.n_levels == 2
    assert "max_levels reached below the limit" in line and "stopped moving" not in line, line


def test_rare_progress_claims_no_total_of_max_levels(monkeypatch):
    """The levels end where the thresholds reach the failure region; max_levels = 10^9 was
    the phase's total, and its ETA read 1.2e9 s."""
    import io

    from ductjax.base.progress import Progress

    cfg = load_study(
        {"requirements": {"pos_max": 0.05}, "rare": {"max_levels": 10**9, "n_per_level": 100}}
    )
    monkeypatch.setattr(rare, "study_limit_state", lambda config, c: lambda z, k: z[:, 0] - 2.0)
    stream = io.StringIO()
    res, _ = rare.run_rare(cfg, "backstepping", Progress("rare", stream=stream))
    lines = stream.getvalue().splitlines()
    assert res.converged and len(lines) == res.n_levels + 1, lines
    assert lines[0].startswith("[rare] backstepping: levels (at most 1000000000) 1 level,")
    assert not any("ETA" in x or "/1000000000" in x for x in lines), lines


def test_isoprobabilistic_map_round_trip():
    cfg = load_study(
        {"uncertainty": {"mu_y": {"uniform": [0.3, 0.7]}, "arm_phase": {"normal": [1.0, 0.2]}}}
    )
    z = np.random.default_rng(1).standard_normal((500, 2))
    x = rare.to_physical(cfg, z)
    assert np.all((x["mu_y"] > 0.3) & (x["mu_y"] < 0.7))
    assert np.allclose(rare.to_standard(cfg, x), z)
    # the uniform's image is uniform: Kolmogorov-Smirnov against U(0.3, 0.7)
    big = rare.to_physical(cfg, np.random.default_rng(2).standard_normal((20000, 2)))
    assert stats.kstest(big["mu_y"], stats.uniform(0.3, 0.4).cdf).pvalue > 1e-3


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "ductjax", *args], cwd=cwd, env=env, capture_output=True, text=True
    )


def test_rare_without_requirements_is_a_one_line_error(tmp_path):
    (tmp_path / "s.toml").write_text('[study]\nname = "s"\n')
    out = _cli("rare", "s.toml", "--out", "x.h5", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.startswith("ductjax: error:") and "[requirements]" in out.stderr
    assert not (tmp_path / "x.h5").exists()


SMALL = """
[study]
name = "small"
n_samples = {n}
controllers = ["backstepping_ipd"]
trace_samples = 0
store_errors = false
[time]
horizon = 2.0
control_dt = 0.02
substeps = 2
[requirements]
pos_max = {limit}
[rare]
n_per_level = {level}
seed = 4
"""


def _small_study(tmp_path, n, limit, level):
    (tmp_path / "small.toml").write_text(SMALL.format(n=n, limit=limit, level=level))
    r = _cli("run", "small.toml", "--no-report", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _cli("rare", "small.toml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "results/small/small.h5") as f:
        a = dict(f["rare/backstepping_ipd"].attrs)
        mc = dict(f["requirements/backstepping_ipd/all"].attrs)
        g = f["rare/backstepping_ipd"]
        fail = {k: g["failing_params"][k][()] for k in g["failing_params"]}
        thr = g["thresholds"][()]
        fz = g["failing_z"][()]
    return a, mc, fail, thr, fz


@pytest.mark.slow
def test_rare_on_a_study_agrees_with_plain_monte_carlo(tmp_path):
    # pos_max's 98th percentile of this 2-second study is 0.0763 (samples 0..999)
    a, mc, fail, thr, fz = _small_study(tmp_path, 500, 0.0763, 100)
    _check_agreement(a, mc, fail, thr, fz)


@pytest.mark.slow
def test_rare_on_a_study_agrees_with_10000_monte_carlo_samples(tmp_path):
    # P(fail) about 1e-2: pos_max's 99th percentile over 10^4 samples is 0.0800
    a, mc, fail, thr, fz = _small_study(tmp_path, 10000, 0.0800, 500)
    _check_agreement(a, mc, fail, thr, fz)


def test_rare_writes_its_group_into_the_study_file_and_the_report_draws_it(
    tmp_path, capsys, monkeypatch
):
    """Layout end to end on a tiny study (0.5 s horizon): /rare next to the study's groups,
    and the report's P(fail) curve. ``rare`` runs once as a process of its own, the other
    commands through ``main`` here (the same code and exit status, without a process's
    import and tracing)."""
    from ductjax.commands import main

    (tmp_path / "small.toml").write_text(
        SMALL.format(n=40, limit=0.02, level=20).replace("horizon = 2.0", "horizon = 0.5")
    )
    monkeypatch.chdir(tmp_path)
    assert main(["rare", "small.toml"]) == 2
    assert "run `ductjax run small.toml` first" in capsys.readouterr().err
    assert main(["run", "small.toml", "--no-report"]) == 0
    capsys.readouterr()
    out = _cli("rare", "small.toml", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "p_fail =" in out.stdout
    # progress in plain lines (stderr is no terminal): the phase, levels so far, threshold
    assert "[rare] backstepping_ipd: levels (at most 10) 1 level," in out.stderr
    assert "threshold_g" in out.stderr and "ETA" not in out.stderr
    assert main(["rare", "small.toml", "-q"]) == 0
    assert capsys.readouterr().err == ""
    path = tmp_path / "results/small/small.h5"
    with h5py.File(path) as f:
        assert {"metrics", "requirements", "rare"} <= set(f)
        g = f["rare/backstepping_ipd"]
        a = dict(g.attrs)
        for k in ("p_fail", "cov", "p_fail_lo", "p_fail_hi", "n_simulations"):
            assert k in a
        assert a["n_simulations"] == 20 + 18 * (len(g["thresholds"]))
        assert g["failing_z"].shape == (a["n_failing"], 7)
        assert len(g["curve_g"]) == len(g["curve_p"]) > 0
    from ductjax.figures.report import report_figures
    from ductjax.store import open_results

    assert "rare_p_fail" in [s.name for s in report_figures(open_results(path))]


def _check_agreement(a, mc, fail, thr, fz):
    assert a["converged"] and a["n_failing"] == len(fz) > 0
    assert 0 < a["p_fail_lo"] < a["p_fail"] < a["p_fail_hi"]
    # the two intervals overlap (subset simulation: lognormal on its c.o.v.; Monte Carlo:
    # exact Clopper-Pearson)
    assert a["p_fail_lo"] < mc["p_fail_hi"] and mc["p_fail_lo"] < a["p_fail_hi"]
    assert len(thr) == a["n_levels"] - 1
    assert set(fail) == {
        "arm_length",
        "mu_x",
        "mu_y",
        "arm_frequency",
        "arm_phase",
        "cm_offset",
        "pressing_force",
    }
    assert np.all((fail["mu_y"] >= 0.3) & (fail["mu_y"] <= 0.7))
