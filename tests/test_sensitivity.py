"""Gain and parameter gradients: against central differences, exact zeros, finiteness, CLI."""

import dataclasses
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax import load_study
from ductjax.analysis import sensitivity as S
from ductjax.commands import main as cli_main
from ductjax.engine import autodiff as AD
from ductjax.engine import montecarlo as mc
from ductjax.model.metrics import STATUS_OK
from ductjax.store import open_results

ROOT = Path(__file__).resolve().parents[1]

#: One horizon [s] for every test here, command-line runs included, and batches of the
#: study's gradient piece (:func:`S.piece_size`, 8 for these small studies): the gradient
#: programs are static in both (docs/performance.md), so the tests share them and each
#: compiles once per session.
HORIZON = 1.0


def _short(**study):
    return load_study(
        {
            "study": {"name": "sens", "n_samples": 3, "chunk_size": 2} | study,
            "time": {"horizon": HORIZON},
        }
    )


def _paper_short(n=4):
    raw = tomllib.loads((ROOT / "studies" / "paper_mc.toml").read_text())
    raw["study"] |= {"n_samples": n, "chunk_size": n}
    raw["time"] = raw.get("time", {}) | {"horizon": HORIZON}
    return load_study(raw)


# slow: the default run must stay under 10 min with a cold compilation cache (README): one
# controller in it, both with -m slow
BOTH = [pytest.param("backstepping", marks=pytest.mark.slow), "backstepping_ipd"]


@pytest.mark.parametrize("controller", BOTH)
def test_gain_gradient_matches_central_differences(controller):
    cfg = _short()
    gains = cfg.gains_of(controller)
    J, grad, n_ok, _ = S.mean_and_grad(cfg, controller, gains, n=3, metric="pos_rms")
    assert n_ok == 3 and J > 0
    fd = S.central_differences(cfg, controller, gains, n=3, metric="pos_rms", step=1e-4)
    assert grad.shape == fd.shape == (len(gains),) and np.all(np.isfinite(fd))
    checked = np.abs(grad) > 1e-6 * J
    assert checked.sum() >= 3
    err = S.relative_error(fd, grad)[checked]
    assert err.max() < 1e-4, dict(zip(np.array(gains.names)[checked], err))


def test_backstepping_reads_only_its_own_gains():
    cfg = _short()
    gains = cfg.gains_of("backstepping")
    assert gains.names == ("k1", "k2", "k3", "k4")
    _, grad, _, _ = S.mean_and_grad(cfg, "backstepping", gains, n=3, metric="pos_rms")
    assert np.all(grad != 0.0)


def test_parameter_gradient_is_per_sample_and_matches_central_differences():
    """One reverse pass gives dm_i/dp_i for every sample i; check sample 1's mu_y."""
    cfg = _short()
    c = "backstepping_ipd"
    cp = AD.controller_params(cfg, c)
    b = AD.Batch.of(cfg, c, np.arange(3), size=S.piece_size(cfg))
    # the sum of all five metrics: the program of the paper-study test below
    p_bar = AD.batch_metrics(cp, b, METRICS, reduce=_sum_all).grad_params
    h = 1e-5
    out = []
    for sign in (1.0, -1.0):
        mu_y = np.asarray(b.plants.mu_y).copy()
        mu_y[1] += sign * h
        bb = dataclasses.replace(b, plants=dataclasses.replace(b.plants, mu_y=jnp.asarray(mu_y)))
        out.append(AD.batch_metrics(cp, bb, METRICS).values.sum(axis=0))
    fd = (out[0] - out[1]) / (2 * h)
    np.testing.assert_allclose(fd[[0, 2]], 0.0, atol=1e-14)  # other samples do not move
    np.testing.assert_allclose(p_bar["mu_y"][1], fd[1], rtol=1e-5)


METRICS = ("pos_rms", "pos_ss", "heading_rms", "vel_rms", "effort")


def _sum_all(values, status, weight):
    return jnp.sum(weight * values)


@pytest.mark.parametrize("controller", BOTH)
def test_gradients_are_finite_on_the_paper_study(controller):
    """Reverse and forward mode, through e_pos = 0 at t = 0 (sqrt), the e_phi wrap and the
    I-PD ``where``; forward mode was NaN there before e_pos used safe_sqrt."""
    cfg = _paper_short()
    b = AD.Batch.of(cfg, controller, np.arange(4), size=S.piece_size(cfg))
    cp = AD.controller_params(cfg, controller)
    # A non-finite entry cannot cancel in a sum, so one pass checks all five metrics.
    r = AD.batch_metrics(cp, b, METRICS, reduce=_sum_all)
    assert np.all(r.status == STATUS_OK) and np.all(np.isfinite(r.values))
    assert np.isfinite(r.value) and np.all(np.isfinite(r.grad_gains)), r.grad_gains
    for k, v in r.grad_params.items():
        assert np.all(np.isfinite(v)), k

    def pos_rms(gains):
        m, _ = mc.batch_rollout(
            b.plants,
            dataclasses.replace(cp, gains=gains),
            b.route,
            b.keys,
            b.sensor,
            controller=b.controller,
            grid=b.grid,
            observe=lambda s: (),
        )
        return m.pos_rms

    tangent = AD.gains_from(cp.gains, jnp.ones(len(cp.gains)))
    _, jvp = jax.jvp(pos_rms, (cp.gains,), (tangent,))
    assert np.all(np.isfinite(np.asarray(jvp)))


def test_diverged_samples_keep_the_gradient_finite():
    cfg = load_study(
        {"study": {"n_samples": 2}, "time": {"horizon": HORIZON}, "gains": {"k4": -30.0}}
    )
    J, grad, n_ok, params = S.mean_and_grad(
        cfg, "backstepping", cfg.gains_of("backstepping"), n=2, metric="pos_rms"
    )
    assert n_ok == 0
    assert np.all(np.isfinite(grad))
    assert np.all(np.isnan(params["mu_x"]))  # a diverged sample has no local sensitivity


def test_cli_needs_a_results_file_or_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    study = tmp_path / "s.toml"
    study.write_text(
        f'[study]\nname = "s"\nn_samples = 2\n[time]\nhorizon = {HORIZON}\n'
        "[sensitivity]\nfd_samples = 1\n"
    )
    assert cli_main(["sensitivity", str(study)]) == 2
    assert "ductjax run" in capsys.readouterr().err
    assert not (tmp_path / "results").exists()
    out = tmp_path / "x.h5"
    assert cli_main(["sensitivity", str(study), "--out", str(out)]) == 0
    res = open_results(out)
    assert set(res.samples) == {u.name for u in res.config.uncertainty}
    for c in ("backstepping", "backstepping_ipd"):
        g = res.extra["sensitivity"][c]
        names = res.config.controller(c).gain_names
        assert list(g["gain_names"]) == list(names)
        for k in ("grad", "elasticity", "fd_grad", "fd_rel_err"):
            assert g[k].shape == (len(names),)
        assert g["attrs"]["metric"] == "pos_rms" and g["attrs"]["J"] > 0
        assert set(g["param_grad"]) - {"attrs"} == set(res.samples)
        assert all(g["param_grad"][k].shape == (2,) for k in res.samples)
    cap = capsys.readouterr()
    assert "elasticity" in cap.out and "mu_y" in cap.out
    # The plain-line progress on stderr: per controller the gradient pass (one piece of 2
    # samples), then the FD check: the gradient over its 1 sample and 2 forward passes per
    # gain (one piece of 1 sample each), run together.
    err = cap.err.splitlines()
    assert any(
        ln.startswith("[sensitivity] backstepping: gradient 1/1 piece (100.0%)") and "ETA 0 s" in ln
        for ln in err
    )
    assert any(
        ln.startswith("[sensitivity] backstepping: fd check 9/9 pieces (100.0%)") for ln in err
    )  # 4 gains
    assert any(
        ln.startswith("[sensitivity] backstepping_ipd: fd check 17/17 pieces") for ln in err
    )  # 8 gains
    assert any(
        ln.startswith("[sensitivity] backstepping: fd check 1/9 pieces") and "ETA" in ln
        for ln in err
    )
    assert cli_main(["sensitivity", str(study), "--out", str(out), "-q"]) == 0
    assert "[sensitivity]" not in capsys.readouterr().err


def test_cli_adds_the_group_to_the_study_results_file(tmp_path, monkeypatch):
    from ductjax import run_study

    monkeypatch.chdir(tmp_path)
    study = tmp_path / "s.toml"
    study.write_text(
        '[study]\nname = "s"\nn_samples = 2\ntrace_samples = 1\n'
        f"[time]\nhorizon = {HORIZON}\n[sensitivity]\nfd_samples = 1\n"
    )
    out = run_study(load_study(study), progress=False)
    assert cli_main(["sensitivity", str(study)]) == 0
    res = open_results(out)
    assert set(res.extra["sensitivity"]) - {"attrs"} == {"backstepping", "backstepping_ipd"}
    assert set(res.metrics) == {"backstepping", "backstepping_ipd"}  # the study is intact
    other = tmp_path / "o.toml"
    other.write_text(study.read_text().replace("n_samples = 2", "n_samples = 3"))
    assert cli_main(["sensitivity", str(other), "--out", str(out)]) == 2  # another study


# slow: the default run must stay under 10 min with a cold compilation cache (README), like the
# forward engine's device-count test
@pytest.mark.slow
def test_gradient_on_every_device_is_one_devices_bitwise(monkeypatch):
    """mean_and_grad and mean_metric split their pieces over the devices; the sums are
    bitwise those of one device."""
    import jax

    assert jax.local_device_count() > 1, "needs several CPU devices"
    cfg = load_study(
        {"study": {"name": "g", "n_samples": 72, "chunk_size": 8}, "time": {"horizon": 1.0}}
    )
    assert S.piece_size(cfg) == 64  # two pieces, the second padded
    many = S.mean_and_grad(
        cfg, "backstepping_ipd", cfg.gains_of("backstepping_ipd"), n=72, metric="pos_rms"
    )
    j_many = S.mean_metric(
        cfg, "backstepping_ipd", cfg.gains_of("backstepping_ipd"), n=72, metric="pos_rms"
    )
    monkeypatch.setattr(AD, "_devices", lambda: jax.local_devices()[:1])
    one = S.mean_and_grad(
        cfg, "backstepping_ipd", cfg.gains_of("backstepping_ipd"), n=72, metric="pos_rms"
    )
    j_one = S.mean_metric(
        cfg, "backstepping_ipd", cfg.gains_of("backstepping_ipd"), n=72, metric="pos_rms"
    )
    assert many[0] == one[0] and many[2] == one[2] and j_many == j_one
    assert np.array_equal(many[1], one[1])
    for k in one[3]:
        assert np.array_equal(many[3][k], one[3][k], equal_nan=True), k


def test_sensitivity_is_chunk_size_free_and_reuses_the_shared_pieces(monkeypatch):
    """The gradient passes are fixed pieces of the study's samples, not chunks: the whole
    result is bitwise the same at another ``chunk_size``. The FD set's gradient (over fewer
    samples) is the gradient over its own samples, and reuses the pieces it shares with the
    study's: it is bitwise ``mean_and_grad`` over those samples. (Pieces of 8 here, so that
    the programs are those of the other tests of this file.)"""
    monkeypatch.setattr(S, "PIECE", 8)

    def study(chunk_size):
        cfg = _short(n_samples=12, chunk_size=chunk_size)
        return dataclasses.replace(
            cfg, sensitivity=dataclasses.replace(cfg.sensitivity, fd_samples=10)
        )

    cfg = study(3)
    assert S.piece_size(cfg) == 8  # the FD set shares the first piece, not the second
    a = S.gain_sensitivity(cfg, "backstepping_ipd")
    b = S.gain_sensitivity(study(256), "backstepping_ipd")
    for k in ("J", "grad", "fd_grad", "fd_grad_ad", "n_ok"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    for k in a.param_grad:
        assert np.array_equal(a.param_grad[k], b.param_grad[k], equal_nan=True), k
    gains = cfg.gains_of("backstepping_ipd")
    ref = S.mean_and_grad(cfg, "backstepping_ipd", gains, n=10, metric="pos_rms")[1]
    assert np.array_equal(a.fd_grad_ad, ref)
    assert not np.array_equal(a.fd_grad_ad, a.grad)
