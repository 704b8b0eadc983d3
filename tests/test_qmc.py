"""[study] sampling = "sobol": points by sample index (chunking-proof), the replicate
interval, the random default untouched, and a run end to end."""

import numpy as np
import pytest
from scipy import stats
from scipy.stats import qmc

from ductjax.analysis.study import run_study
from ductjax.engine import montecarlo as mc
from ductjax.engine.qmc import replicate_interval, sobol_points
from ductjax.model.config import StudyError, load_study
from ductjax.store import open_results


def test_sobol_points_are_the_scrambled_sequence_by_index():
    u = sobol_points(3, 4, 7, indices=np.arange(64))
    # sample i is point i // 4 of replicate i % 4: the replicate's 16 points are a
    # (0, 4, 7)-net of a base-2 Sobol sequence, so each of the 16 equal bins of every
    # coordinate holds exactly one
    for r in range(4):
        pts = u[r::4]
        for j in range(7):
            assert sorted(np.floor(pts[:, j] * 16).astype(int)) == list(range(16))
    # any index range gives the same bits as the whole sequence
    np.testing.assert_array_equal(sobol_points(3, 4, 7, indices=np.arange(37, 61)), u[37:61])
    # and it is scipy's own scrambled sequence for that seed
    ref = qmc.Sobol(7, scramble=True, seed=np.random.default_rng([3, 7919, 2])).random(16)
    np.testing.assert_array_equal(u[2::4], ref)


def test_random_sampling_is_unchanged_and_sobol_is_validated():
    a = load_study({})
    b = load_study({"study": {"sampling": "random", "qmc_replicates": 8}})
    assert a.fingerprint() == b.fingerprint() and a.to_toml() == b.to_toml()
    s = load_study({"study": {"sampling": "sobol"}})
    assert s.fingerprint() != a.fingerprint()
    for bad, key in [
        ({"sampling": "halton"}, "sampling"),
        ({"qmc_replicates": 1}, "qmc_replicates"),
    ]:
        with pytest.raises(StudyError, match=rf"\[study\] {key}"):
            load_study({"study": bad})
    d = mc.draw_samples(s, np.arange(4000))
    for u in s.uncertainty:  # the image of the points is the parameter's distribution
        assert (
            stats.kstest(d[u.name], stats.uniform(u.dist.lo, u.dist.hi - u.dist.lo).cdf).pvalue
            > 0.01
        )


def test_replicate_interval_is_student_t_over_replicates():
    x = np.arange(40.0)
    m, lo, hi = replicate_interval(x, np.ones(40, bool), 4, stat=np.mean)
    per = np.array([x[r::4].mean() for r in range(4)])
    h = stats.t.ppf(0.975, 3) * per.std(ddof=1) / 2
    assert (m, lo, hi) == pytest.approx((per.mean(), per.mean() - h, per.mean() + h))


def test_sobol_study_end_to_end(tmp_path):
    d = {
        "study": {
            "name": "q",
            "n_samples": 32,
            "chunk_size": 12,
            "trace_samples": 0,
            "controllers": ["backstepping_ipd"],
            "sampling": "sobol",
            "qmc_replicates": 4,
            "out": str(tmp_path / "q.h5"),
        },
        "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2},
    }
    r = open_results(run_study(d, progress=False))
    assert r.attrs["sampling"] == "sobol" and r.attrs["qmc_replicates"] == 4
    cfg = load_study(d)
    want = mc.draw_samples(cfg, np.arange(32))
    for k, v in want.items():
        np.testing.assert_array_equal(r.samples[k], v)
    s = r.summary["backstepping_ipd"]["pos_rms"]
    m, lo, hi = replicate_interval(
        r.metrics["backstepping_ipd"]["pos_rms"],
        r.metrics["backstepping_ipd"]["status"] == 0,
        4,
        stat=np.mean,
    )
    assert (s["ci95_lo"], s["ci95_hi"]) == pytest.approx((lo, hi))
    assert "Sobol" in str(s["ci_method"]) and s["p95_ci95_lo"] < s["p95"] < s["p95_ci95_hi"]
