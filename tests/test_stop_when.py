"""[study] stop_when: a study stops after the first chunk where its criterion holds, with the
same samples as the full run, the same decision when resumed, and its reason in the file."""

import h5py
import numpy as np
import pytest

from ductjax.analysis.study import run_study
from ductjax.engine import verdicts as vd
from ductjax.model.config import StudyError, load_study
from ductjax.model.metrics import METRIC_NAMES
from ductjax.store import open_results


def _study(tmp_path, stop_when=None, limit=None, name="s", n=40):
    d = {
        "study": {
            "name": name,
            "n_samples": n,
            "chunk_size": 8,
            "trace_samples": 0,
            "controllers": ["backstepping_ipd"],
            "out": str(tmp_path / f"{name}.h5"),
        },
        "time": {"horizon": 0.5, "control_dt": 0.02, "substeps": 2},
    }
    if stop_when is not None:
        d["study"]["stop_when"] = stop_when
    if limit is not None:
        d["requirements"] = {"pos_max": limit}
    return d


def test_stop_when_is_validated():
    for bad, key in [
        ({"metric": "nope", "ci_halfwidth": 1.0}, "stop_when.metric"),
        ({"metric": "pos_rms", "ci_halfwidth": -1.0}, "stop_when.ci_halfwidth"),
        ({"metric": "pos_rms"}, "stop_when"),
        ({"requirement": "pos_max", "p_fail_upper": 0.01}, "stop_when.requirement"),
    ]:
        with pytest.raises(StudyError, match=rf"\[study\] {key}"):
            load_study({"study": {"stop_when": bad}})
    with pytest.raises(StudyError, match="p_fail_upper"):
        load_study(
            {
                "study": {"stop_when": {"requirement": "all", "p_fail_upper": 1.5}},
                "requirements": {"pos_max": 0.05},
            }
        )
    with pytest.raises(StudyError, match="'pos_ss' is not in"):
        load_study(
            {
                "study": {"stop_when": {"requirement": "pos_ss", "p_fail_upper": 0.1}},
                "requirements": {"pos_max": 0.05},
            }
        )
    # the criterion is not part of the fingerprint: a study resumes whatever it says
    a = load_study({"study": {"stop_when": {"metric": "pos_rms", "ci_halfwidth": 1e-3}}})
    assert a.fingerprint() == load_study({}).fingerprint()


def test_certifying_stops_at_the_zero_failure_sample_size(tmp_path):
    # a limit no sample reaches: certified once the exact upper bound 1 - 0.05^(1/n) < 0.2,
    # i.e. at n_zero_fail = 14, so after the chunk that reaches 16
    assert vd.n_zero_fail(0.95, 0.2) == 14
    out = run_study(
        _study(tmp_path, {"requirement": "pos_max", "p_fail_upper": 0.2}, limit=10.0),
        progress=False,
    )
    r = open_results(out)
    assert r.attrs["n_samples"] == 16 and r.attrs["n_samples_cap"] == 40
    assert "stopped at 16 of 40 samples" in r.attrs["stop_reason"]
    assert "certified" in r.attrs["stop_reason"]
    assert len(r.metrics["backstepping_ipd"]["pos_rms"]) == 16
    assert len(r.samples["mu_y"]) == 16
    assert r.requirements["backstepping_ipd"]["all"]["attrs"]["n"] == 16
    with h5py.File(out) as f:
        assert f["errors/backstepping_ipd/e_pos"].shape[0] == 16


def test_uncertifiable_stops_at_once_and_samples_equal_the_full_run(tmp_path):
    out = run_study(
        _study(tmp_path, {"requirement": "all", "p_fail_upper": 0.2}, limit=1e-6, name="a"),
        progress=False,
    )
    full = run_study(_study(tmp_path, limit=1e-6, name="b"), progress=False)
    a, b = open_results(out), open_results(full)
    assert a.attrs["n_samples"] == 8 and "shown above target" in a.attrs["stop_reason"]
    assert "stop_reason" not in b.attrs and b.attrs["n_samples"] == 40
    for m, v in a.metrics["backstepping_ipd"].items():
        np.testing.assert_array_equal(v, b.metrics["backstepping_ipd"][m][:8])


def test_ci_halfwidth_stop_and_resume_make_the_same_decision(tmp_path, capsys):
    # find the half-width after each chunk on a full run, then pick a target between the
    # values after chunks 2 and 3: the study must stop at 24, also when killed and resumed
    from ductjax.analysis.study import stop_check

    full = open_results(run_study(_study(tmp_path, name="f"), progress=False))
    cfg = load_study(_study(tmp_path, {"metric": "pos_rms", "ci_halfwidth": 1.0}, name="f"))
    halves = []
    for k in (8, 16, 24, 32, 40):
        _, line = stop_check(
            cfg, {c: {m: v[:k] for m, v in ms.items()} for c, ms in full.metrics.items()}
        )
        halves.append(float(line.split("half-width ")[1].split()[0]))
    assert halves[2] < halves[1] and halves[2] < halves[0]
    target = 0.5 * (halves[2] + min(halves[:2]))
    crit = {"metric": "pos_rms", "ci_halfwidth": target}
    once = open_results(run_study(_study(tmp_path, crit, name="once"), progress=True))
    assert once.attrs["n_samples"] == 24
    # progress lines show the criterion against its target, not only samples/s
    err = capsys.readouterr().err
    assert f"pos_rms 95% CI half-width {halves[0]:.4g} (target {target:g})" in err

    def kill(start, stop):
        if stop == 16:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(_study(tmp_path, crit, name="r"), progress=False, on_chunk=kill)
    resumed = open_results(run_study(_study(tmp_path, crit, name="r"), progress=False))
    assert resumed.attrs["n_samples"] == 24
    assert resumed.attrs["stop_reason"] == once.attrs["stop_reason"]
    np.testing.assert_array_equal(
        resumed.metrics["backstepping_ipd"]["pos_rms"], once.metrics["backstepping_ipd"]["pos_rms"]
    )

    # a partial study that went further (no criterion, killed at 32) stops where the
    # criterion first held when resumed with it, and keeps only those samples
    def kill32(start, stop):
        if stop == 32:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(_study(tmp_path, name="g"), progress=False, on_chunk=kill32)
    later = open_results(run_study(_study(tmp_path, crit, name="g"), progress=False))
    assert later.attrs["n_samples"] == 24
    np.testing.assert_array_equal(
        later.metrics["backstepping_ipd"]["pos_rms"], once.metrics["backstepping_ipd"]["pos_rms"]
    )
    # the summary's CI is the one that stopped it
    s = once.summary["backstepping_ipd"]["pos_rms"]
    assert 0.5 * (s["ci95_hi"] - s["ci95_lo"]) == pytest.approx(
        halves[2], rel=1e-3
    )  # printed to 4 digits


def test_under_sobol_sampling_the_stop_uses_the_summarys_interval():
    """Sobol sampling: /summary's CI of the mean is the Student t over the scrambles, and the
    ci_halfwidth stop must judge that interval, not a bootstrap one (which, on 2 samples of
    8 replicates, is far narrower and stopped a study at once)."""
    from ductjax.analysis.study import stop_check, summarize_metrics

    cfg = load_study(
        {
            "study": {
                "n_samples": 64,
                "sampling": "sobol",
                "controllers": ["backstepping"],
                "stop_when": {"metric": "pos_rms", "ci_halfwidth": 0.004},
            }
        }
    )
    rng = np.random.default_rng(0)
    for k in (2, 3, 8, 24):
        metrics = {"backstepping": {m: rng.normal(0.05, 0.005, k) for m in METRIC_NAMES}}
        metrics["backstepping"]["status"] = np.zeros(k, np.int8)
        summary, _ = summarize_metrics(cfg, metrics)
        s = summary["backstepping"]["pos_rms"]
        half = 0.5 * (s["ci95_hi"] - s["ci95_lo"])
        holds, line = stop_check(cfg, metrics)
        assert holds == (half <= 0.004), (k, half, line)
        assert f"half-width {half:.4g}" in line, (k, half, line)


@pytest.mark.parametrize("sampling", ["random", "sobol"])
@pytest.mark.parametrize(
    "order", [("backstepping", "backstepping_ipd"), ("backstepping_ipd", "backstepping")]
)
def test_ci_halfwidth_waits_for_every_controller(sampling, order):
    """With several controllers, ci_halfwidth holds only once the widest interval is within
    the target: two controllers whose half-widths straddle it do not stop the study, in
    either order of the controllers, and the line names the widest."""
    from ductjax.analysis.study import stop_check, summarize_metrics

    n = 40
    rng = np.random.default_rng(3)
    spread = {"backstepping": 0.02, "backstepping_ipd": 0.001}  # the first is ~20x wider
    metrics = {}
    for c in order:
        metrics[c] = {m: rng.normal(0.05, spread[c], n) for m in METRIC_NAMES}
        metrics[c]["status"] = np.zeros(n, np.int8)

    def cfg(target):
        study = {"n_samples": n, "controllers": list(order), "sampling": sampling}
        study["stop_when"] = {"metric": "pos_rms", "ci_halfwidth": target}
        return load_study({"study": study})

    # the half-widths of /summary (computed independently of stop_check)
    summary, _ = summarize_metrics(cfg(1.0), metrics)
    half = {
        c: 0.5 * (s["pos_rms"]["ci95_hi"] - s["pos_rms"]["ci95_lo"]) for c, s in summary.items()
    }
    wide, narrow = half["backstepping"], half["backstepping_ipd"]
    assert narrow < 0.2 * wide
    # targets between the two (above their mean, too), just below the wider, at it, above it
    for target, holds in (
        (0.5 * (narrow + wide), False),
        (0.25 * narrow + 0.75 * wide, False),
        (wide * (1 - 1e-9), False),
        (wide, True),
        (2 * wide, True),
    ):
        got, line = stop_check(cfg(target), metrics)
        assert got is holds, (target, half, line)
        assert f"half-width {wide:.4g}" in line, line


def test_p_fail_upper_waits_until_every_controller_is_decided():
    """p_fail_upper holds once every controller is certified (one-sided upper bound below the
    target) or shown above it (two-sided lower bound above it), with scipy's exact bounds;
    one undecided controller keeps the study going. n_zero_fail(0.95, 0.05) = 59 samples
    without a failure certify, 58 do not."""
    from scipy import stats

    from ductjax.analysis.study import stop_check

    ctrls = ["backstepping", "backstepping_ipd"]
    cfg = load_study(
        {
            "study": {
                "n_samples": 100,
                "controllers": ctrls,
                "stop_when": {"requirement": "pos_max", "p_fail_upper": 0.05},
            },
            "requirements": {"pos_max": 0.05, "confidence": 0.95},
        }
    )
    assert vd.n_zero_fail(0.95, 0.05) == 59

    def metrics(n, fails):
        out = {}
        for c, k in zip(ctrls, fails):
            m = {name: np.zeros(n) for name in METRIC_NAMES}
            m["pos_max"] = np.where(np.arange(n) < k, 0.06, 0.01)
            m["status"] = np.zeros(n, np.int8)
            out[c] = m
        return out

    for n, fails, states, holds in (
        (59, (0, 10), ("certified", "shown above target"), True),
        (58, (0, 10), ("undecided", "shown above target"), False),
        (59, (0, 3), ("certified", "undecided"), False),
        (59, (3, 0), ("undecided", "certified"), False),
        (59, (10, 12), ("shown above target", "shown above target"), True),
    ):
        got, line = stop_check(cfg, metrics(n, fails))
        assert got is holds, line
        for c, k, state in zip(ctrls, fails, states):
            ub = stats.binomtest(k, n, alternative="less").proportion_ci(0.95).high
            lo = stats.binomtest(k, n).proportion_ci(0.95).low
            assert (ub < 0.05, lo > 0.05) == (state == "certified", state == "shown above target")
            assert f"{c} p_fail {k}/{n}, upper bound {ub:.4g}, lower {lo:.4g}: {state}" in line
