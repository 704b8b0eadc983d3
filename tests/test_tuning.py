"""Robust tuning: the CVaR, a tiny problem that must improve, disjoint held-out samples, CLI."""

import numpy as np
import pytest

from ductjax import load_study, tuning as T
from ductjax.cli import main as cli_main
from ductjax.montecarlo import draw_samples
from ductjax.store import open_results

pytest.importorskip("optax")


def test_cvar_is_the_mean_of_the_worst_tail():
    x = np.arange(20.0)
    assert float(T.cvar(x)) == pytest.approx(18.5)  # the worst 2 of 20
    x = np.random.default_rng(0).permutation(np.arange(15.0))
    assert float(T.cvar(x)) == pytest.approx((14 + 0.5 * 13) / 1.5)  # 1.5 samples
    assert float(T.cvar(np.full(7, 3.0))) == pytest.approx(3.0)


def _tiny(**tuning):
    return load_study({
        "study": {"name": "tiny", "n_samples": 4, "chunk_size": 4},
        "time": {"horizon": 1.0},
        "tuning": {"n_train": 3, "n_heldout": 4, "steps": 4, "learning_rate": 0.05} | tuning,
    })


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
    cfg = _tiny()
    train, held = set(tiny_result.train), set(tiny_result.heldout)
    assert train == set(range(3)) and len(held) == 4 and not train & held
    a, b = draw_samples(cfg, tiny_result.train), draw_samples(cfg, tiny_result.heldout)
    assert not set(a["mu_x"]) & set(b["mu_x"])
    assert tiny_result.heldout_initial.shape == (4,)
    s = tiny_result.heldout_stats
    lo, hi = s["heldout_J_initial_ci95_lo"], s["heldout_J_initial_ci95_hi"]
    assert lo <= s["heldout_J_initial"] <= hi
    np.testing.assert_allclose(
        s["heldout_improvement"],
        np.mean(tiny_result.heldout_initial - tiny_result.heldout_tuned),
    )


def test_backstepping_tunes_only_its_own_gains():
    r = T.tune(_tiny(controller="backstepping", steps=1))
    assert r.gain_names == ("k1", "k2", "k3", "k4") and r.gain_history.shape == (2, 4)
    assert np.all(r.gain_history[1] != r.initial)


def test_cli_writes_the_group_and_a_loadable_gains_snippet(tmp_path, capsys):
    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "s"\nn_samples = 2\n[time]\nhorizon = 0.3\n'
                     '[tuning]\nn_train = 2\nn_heldout = 3\nsteps = 1\n')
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
    assert "improvement" in capsys.readouterr().out
