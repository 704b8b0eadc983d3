"""Robust tuning: the CVaR, a tiny problem that must improve, disjoint held-out samples, CLI."""

import dataclasses
import itertools

import numpy as np
import pytest

from ductjax import load_study
from ductjax.analysis import tuning as T
from ductjax.commands import main as cli_main
from ductjax.engine.montecarlo import run_samples
from ductjax.model.params import Gains
from ductjax.store import open_results

pytest.importorskip("optax")


def test_cvar_is_the_mean_of_the_worst_tail():
    x = np.arange(20.0)
    assert float(T.cvar(x)) == pytest.approx(18.5)  # the worst 2 of 20
    x = np.random.default_rng(0).permutation(np.arange(15.0))
    assert float(T.cvar(x)) == pytest.approx((14 + 0.5 * 13) / 1.5)  # 1.5 samples
    assert float(T.cvar(np.full(7, 3.0))) == pytest.approx(3.0)


#: One horizon [s] for every test here, the command-line run's included: the tuner's
#: gradient programs are static in it, so the tests share them (each compiles once).
HORIZON = 1.0


def _tiny(**tuning):
    return load_study(
        {
            "study": {"name": "tiny", "n_samples": 4, "chunk_size": 4},
            "time": {"horizon": HORIZON},
            "tuning": {"n_train": 3, "n_heldout": 4, "steps": 4, "learning_rate": 0.05} | tuning,
        }
    )


@pytest.fixture(scope="module")
def tiny_result():
    return T.tune(_tiny())


def test_tuning_lowers_the_training_objective(tiny_result):
    h = tiny_result.history
    assert h.shape == (5,)
    assert np.mean(np.diff(h)) < 0 and np.sum(np.diff(h) < 0) >= 3
    assert h[tiny_result.tuned_step] == h.min() < h[0]
    # log-space keeps the gains that must be positive positive
    g = dict(zip(tiny_result.gain_names, tiny_result.tuned))
    assert g["Ti"] > 0 and g["Td"] > 0 and g["eta"] > 0


def test_heldout_samples_are_disjoint_from_training(tiny_result):
    train, held = set(tiny_result.train), set(tiny_result.heldout)
    assert train == set(range(3)) and held == set(range(3, 7))
    assert tiny_result.heldout_initial.shape == (4,)


def test_heldout_values_are_the_study_metrics_of_the_heldout_samples(tiny_result):
    """The held-out J values are what ``ductjax run`` gives on samples 3..6 (the study path,
    not the gradient engine), with the initial and with the tuned gains."""
    cfg, r = _tiny(), tiny_result
    c, m = cfg.tuning.controller, cfg.tuning.metric
    tuned_cfg = dataclasses.replace(
        cfg, gains=Gains(**dict(zip(T.GAIN_NAMES, map(float, r.tuned))))
    )
    initial, _ = run_samples(cfg, c, r.heldout)
    tuned, _ = run_samples(tuned_cfg, c, r.heldout)
    np.testing.assert_allclose(r.heldout_initial, initial[m], rtol=1e-10)
    np.testing.assert_allclose(r.heldout_tuned, tuned[m], rtol=1e-10)
    assert not np.allclose(r.heldout_initial, r.heldout_tuned)  # the tuning changed something


def test_piecewise_gradient_is_one_reverse_pass_and_device_count_free(monkeypatch):
    """The tuner's F and dF/dg, from pieces of TRAIN_PIECE samples (forward passes, then the
    reverse passes with F's cotangent), agree with one reverse pass of F over the whole batch
    (an independent program), and are bitwise the same on one device as on several."""
    import jax
    import jax.numpy as jnp

    from ductjax.engine import autodiff as AD

    cfg = _tiny(n_train=T.TRAIN_PIECE + 8)  # two pieces, the second padded
    c, names = cfg.tuning.controller, (cfg.tuning.metric, "effort")
    cp = AD.controller_params(cfg, c, cfg.gains_of(c))
    weights = (jnp.asarray(0.5), jnp.asarray(0.01))
    idx = T.train_indices(cfg)
    pieces = [
        AD.Batch.of(cfg, c, idx[a:b], size=T.TRAIN_PIECE)
        for a, b in AD.chunk_ranges(len(idx), T.TRAIN_PIECE)
    ]
    value, grad = T._objective_and_grad(cp, pieces, names, weights)
    one = AD.batch_metrics(cp, AD.Batch.of(cfg, c, idx), names, reduce=T.objective, weights=weights)
    assert value == pytest.approx(one.value, rel=1e-13)
    np.testing.assert_allclose(grad, one.grad_gains, rtol=1e-11, atol=1e-13 * np.abs(grad).max())
    assert np.all(grad != 0)

    assert jax.local_device_count() > 1, "needs several CPU devices"
    monkeypatch.setattr(AD, "_devices", lambda: jax.local_devices()[:1])
    value_1, grad_1 = T._objective_and_grad(cp, pieces, names, weights)
    assert value_1 == value and np.array_equal(grad_1, grad)


def test_a_process_that_forgot_its_programs_traces_neither_pass(monkeypatch, caplog):
    """The tuner's two programs (the forward pass that keeps its residuals, the reverse pass)
    have keys without tracing (ductjax.engine.program_keys): with this process's programs
    forgotten, as in a new process on a warm store, ``compile_ahead`` and both passes trace
    neither of them, and give the same bits."""
    import logging

    import jax

    from ductjax.base import cache
    from ductjax.engine import autodiff as AD
    from ductjax.engine import programs

    assert cache.active()
    cfg = _tiny()
    c, names = cfg.tuning.controller, (cfg.tuning.metric, "effort")
    cp = AD.controller_params(cfg, c, cfg.gains_of(c))
    batch = AD.Batch.of(cfg, c, T.train_indices(cfg), size=T.TRAIN_PIECE)
    ct = np.linspace(0.5, 1.5, 2 * batch.n).reshape(2, batch.n)

    def passes():
        AD.compile_ahead([], [(cp, batch, names)])
        pb = AD.batch_pullback(cp, batch, names)
        return pb.values, *pb(ct)

    def forget() -> None:  # ductjax's programs, and JAX's traces
        monkeypatch.setattr(programs, "_PROGRAMS", {})
        jax.clear_caches()

    # Which ductjax modules are loaded is part of a key, and an earlier test here may have
    # compiled these programs with fewer loaded: the passes run once to load what they
    # import, then once forgotten, to find or put their keys in the store in this state.
    passes()
    forget()
    values, g, p = passes()
    forget()
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            values_2, g_2, p_2 = passes()
            jax.jit(lambda x: x + 1)(1.0)  # the log is read: a trace shows in it
    finally:
        jax.config.update("jax_log_compiles", False)
    traced = [r.getMessage() for r in caplog.records if "Finished tracing" in r.getMessage()]
    assert any("<lambda>" in t for t in traced), traced
    assert not [t for t in traced if "_pull" in t or "_values_and_pullback" in t], traced
    assert values.tobytes() == values_2.tobytes() and g.tobytes() == g_2.tobytes()
    assert sorted(p) == sorted(p_2) and all(p[k].tobytes() == p_2[k].tobytes() for k in p)


def _exact_bootstrap_quantiles(x, qs):
    """Quantiles of the exact bootstrap distribution of the mean of a small sample: all n^n
    equally likely resamples, enumerated."""
    x = np.asarray(x, np.float64)
    idx = np.array(list(itertools.product(range(len(x)), repeat=len(x))))
    return np.quantile(x[idx].mean(axis=1), qs)


def test_heldout_statistics_recomputed_from_the_arrays(tiny_result):
    """Means, win rate and CIs against the held-out arrays. The CIs are percentile bootstraps
    of 2000 resamples of 4 values; the exact bootstrap distribution (4^4 resamples) brackets
    its 2.5 % and 97.5 % quantiles between its 1 % and 5 % (95 % and 99 %) ones: ~4 sd of an
    empirical quantile of 2000 draws."""
    s, a, b = tiny_result.heldout_stats, tiny_result.heldout_initial, tiny_result.heldout_tuned
    assert s["heldout_n_ok_initial"] == s["heldout_n_ok_tuned"] == 4
    assert s["heldout_J_initial"] == pytest.approx(np.mean(a), rel=1e-14)
    assert s["heldout_J_tuned"] == pytest.approx(np.mean(b), rel=1e-14)
    assert s["heldout_improvement"] == pytest.approx(np.mean(a - b), rel=1e-12)
    assert s["heldout_win_rate"] == np.mean(a > b)
    for key, x in (
        ("heldout_J_initial", a),
        ("heldout_J_tuned", b),
        ("heldout_improvement", a - b),
    ):
        q01, q05, q95, q99 = _exact_bootstrap_quantiles(x, [0.01, 0.05, 0.95, 0.99])
        assert q01 <= s[key + "_ci95_lo"] <= q05, key
        assert q95 <= s[key + "_ci95_hi"] <= q99, key


# slow: the default run must stay under 10 min with a cold compilation cache (README); the I-PD
# tuning tests stay in it
@pytest.mark.slow
def test_backstepping_tunes_only_its_own_gains():
    r = T.tune(_tiny(controller="backstepping", steps=1))
    assert r.gain_names == ("k1", "k2", "k3", "k4") and r.gain_history.shape == (2, 4)
    assert np.all(r.gain_history[1] != r.initial)


def test_cli_writes_the_group_and_a_loadable_gains_snippet(tmp_path, capsys):
    study = tmp_path / "s.toml"
    study.write_text(
        f'[study]\nname = "s"\nn_samples = 2\n[time]\nhorizon = {HORIZON}\n'
        "[tuning]\nn_train = 2\nn_heldout = 3\nsteps = 1\n"
    )
    out = tmp_path / "x.h5"
    assert cli_main(["tune", str(study), "--out", str(out)]) == 0
    g = open_results(out).extra["tuning"]["backstepping_ipd"]
    for k in ("gain_names", "initial", "tuned"):
        assert g[k].shape == (8,)  # backstepping_ipd reads all eight shared gains
    assert g["history"].shape == (2,)
    for k in ("heldout_J_initial", "heldout_J_tuned", "heldout_J_tuned_ci95_lo"):
        assert np.isfinite(g["attrs"][k])
    snippet = tmp_path / "x_tuned_backstepping_ipd.toml"
    tuned = load_study(snippet).gains
    np.testing.assert_allclose([getattr(tuned, k) for k in T.GAIN_NAMES], g["tuned"])
    cap = capsys.readouterr()
    assert "improvement" in cap.out
    # The plain-line progress (what a log or CI sees) on stderr: the phase, the step count,
    # the ETA, the objective and the best so far, then the held-out evaluation.
    err = cap.err.splitlines()
    steps = [ln for ln in err if ln.startswith("[tune] descend ") and "ETA" in ln]
    assert steps[0].startswith("[tune] descend 1/2 steps (50.0%)")
    assert steps[-1].startswith("[tune] descend 2/2 steps (100.0%)")
    j = g["history"]
    assert f"objective {j[1]:.4g}, best {min(j):.4g}" in steps[-1]
    assert "[tune] descend done: 2 steps in" in cap.err
    assert any(ln.startswith("[tune] held-out 2/2 chunks") for ln in err)
    assert cli_main(["tune", str(study), "--out", str(out), "--quiet"]) == 0
    assert "[tune]" not in capsys.readouterr().err
