"""Formula requirements in the gradient engine, ``worst-case`` and ``margin``.

- d rho / d gains through the simulator (the reverse pass of :func:`ductjax.engine.autodiff.
  batch_metrics` with a monitor) against central differences of the exact forward rho, on
  samples whose active time step (the sample at which the min and max select rho) is the
  same in the +h and -h runs;
- the commands on a formula requirement: the reported worst rho is the exact forward value
  at the worst plant (checked with the monitor on signals recorded at every step, an
  independent path), the search costs what a metric search costs, ``--requirement`` picks
  one, an unknown one is refused.

One time grid (2.5 s), one controller and one batch shape per program, so that each program
compiles once per session.
"""

from __future__ import annotations

import dataclasses

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.analysis import worstcase as W
from ductjax.commands import main as cli_main
from ductjax.engine import autodiff as ad
from ductjax.engine import montecarlo as mc
from ductjax.model.config import load_study

pytest.importorskip("optax")

CTRL = "backstepping"
C_HEADING = 0.05  # [rad]
#: nested windows and both a max (eventually) and a min (always) over time
FORMULA = f"eventually[0, 0.5] always[0, 1] (abs(ephi) <= {C_HEADING})"
SETTINGS = {
    "n_starts": 4,
    "steps": 2,
    "learning_rate": 0.2,
    "n_disturbances": 2,
    "margin_starts": 2,
    "margin_steps": 2,
}


def study(**extra) -> dict:
    return {
        "study": {"name": "wcf", "n_samples": 4, "controllers": [CTRL], "trace_every": 1},
        "time": {"horizon": 2.5},
        "uncertainty": {"mu_y": {"uniform": [0.3, 0.7]}, "mu_x": {"uniform": [0.05, 0.15]}},
        "requirements": {"pos_max": 0.05, "heading": {"formula": FORMULA}},
        "worst_case": SETTINGS,
    } | extra


def _sum_rho(values, status, weights):
    """sum_i w_i rho_i of the one formula row (module level: a static argument of jit)."""
    return jnp.sum(weights * values[0])


def _ephi_every_step(engine, batch, cparams) -> np.ndarray:
    """e_phi [n, N] at every control step, from the forward rollout recording every step
    (another program than the gradient engine's, which records one step in ten)."""
    grid = dataclasses.replace(engine.grid, trace_every=1)
    _, sig = mc._batch_jit(
        batch.plants,
        cparams,
        batch.route,
        batch.keys,
        batch.sensor,
        controller=batch.controller,
        grid=grid,
        observe=mc._signals,
    )
    return np.asarray(sig.ephi)[: batch.n]


def _active_steps(monitor, ephi: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The step k at which each sample's rho is selected: the predicate's robustness
    c - |e_phi(k)| equals rho there (min and max only select), checked exactly."""
    pred = C_HEADING - np.abs(ephi)
    k = np.argmin(np.abs(pred - rho[:, None]), axis=1)
    np.testing.assert_allclose(pred[np.arange(len(k)), k], rho, rtol=0, atol=1e-12)
    # and the monitor on those recorded signals gives the program's rho
    indep = np.array([float(monitor.rho({"ephi": e})) for e in ephi])
    np.testing.assert_allclose(indep, rho, rtol=0, atol=1e-12)
    return k


def test_rho_gain_gradient_matches_central_differences():
    config = load_study(study())
    engine = mc.prepare(config)
    (monitor,) = engine.monitors
    batch = ad.Batch.of(engine, CTRL, np.arange(4))
    cp0 = ad.controller_params(engine, CTRL)
    g0 = ad.gains_array(cp0.gains)
    out = ad.batch_metrics(cp0, batch, (), reduce=_sum_rho, monitors=(monitor,))
    rho0 = out.values[0]
    assert out.values.shape == (1, 4) and np.all(np.isfinite(rho0))
    assert np.all(np.abs(rho0) < 1)  # a margin in rad, no atom's +-inf
    assert out.value == pytest.approx(rho0.sum(), rel=1e-12)
    k0 = _active_steps(monitor, _ephi_every_step(engine, batch, cp0), rho0)

    fd = np.empty_like(g0)
    for i in range(len(g0)):
        h = 1e-5 * max(abs(g0[i]), 1.0)  # (a gain may be 0)
        sums, ks = [], []
        for sgn in (+1, -1):
            g = g0.copy()
            g[i] += sgn * h
            cp = dataclasses.replace(cp0, gains=ad.gains_from(cp0.gains, jnp.asarray(g)))
            rho = ad.batch_metrics(cp, batch, (), monitors=(monitor,)).values[0]
            ks.append(_active_steps(monitor, _ephi_every_step(engine, batch, cp), rho))
            sums.append(rho.sum())
        # away from a switch: the same time step is active at -h, 0 and +h
        np.testing.assert_array_equal(ks[0], k0)
        np.testing.assert_array_equal(ks[1], k0)
        fd[i] = (sums[0] - sums[1]) / (2 * h)
    assert np.all(np.abs(fd) > 1e-6)  # every gain moves rho: the check has teeth
    np.testing.assert_allclose(out.grad_gains, fd, rtol=1e-4, atol=1e-9)
    assert not np.allclose(-out.grad_gains, fd, rtol=0.5)  # a wrong sign would fail


def _write_toml(tmp_path, data: dict) -> str:
    def value(v):
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        nested = {k: v for k, v in table.items() if isinstance(v, dict) and "formula" in v}
        lines += [f"{k} = {value(v)}" for k, v in table.items() if k not in nested]
        for k, v in nested.items():
            lines += [f"[{section}.{k}]", f"formula = {value(v['formula'])}"]
    p = tmp_path / "wcf.toml"
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def _exact_rho_at(config, x: dict[str, float]) -> float:
    """min over the shared disturbance draws of the formula's rho at plant x, from signals
    recorded at every step and the monitor (not the search's programs)."""
    engine = mc.prepare(config)
    (monitor,) = engine.monitors
    keys = W.disturbance_keys(config)
    draws = {k: np.full(len(keys), v) for k, v in x.items()}
    _, sig = mc.evaluate(engine, CTRL, draws, disturbance_keys=keys, observe=mc._signals)
    return min(float(monitor.rho({"ephi": e})) for e in np.asarray(sig.ephi))


def test_worst_case_and_margin_on_a_formula(tmp_path, capsys):
    data = study()
    toml = _write_toml(tmp_path, data)
    out = tmp_path / "r.h5"
    assert cli_main(["run", toml, "--out", str(out), "--quiet", "--no-report"]) == 0
    # one requirement, picked by name: the formula alone, by rho
    argv = ["worst-case", toml, "--out", str(out), "--quiet", "--requirement", "heading"]
    assert cli_main(argv) == 0
    capsys.readouterr()
    config = load_study(data)
    with h5py.File(out, "r") as f:
        assert "metric" not in f["worst_case"][CTRL].attrs  # no metric searched
        g = f["worst_case"][CTRL]["requirements"]["heading"]
        a = dict(g.attrs)
        x = dict(g["params"].attrs)
        rho_mc = f["requirements"][CTRL]["heading"]["rho"][()]
        history, best = g["history"][()], g["best_per_start"][()]
    assert a["requirement"] == "heading" and a["formula"] == FORMULA
    # the reported worst is the exact forward rho at the worst plant
    assert a["value"] == pytest.approx(_exact_rho_at(config, x), abs=1e-12)
    assert a["value"] == best.min() and a["mc_min"] == rho_mc.min()
    assert a["value"] < 0 and history.shape == (SETTINGS["steps"], SETTINGS["n_starts"])
    # the cost of a metric search: steps x starts x draws gradients, starts x draws forward
    s, r = SETTINGS["n_starts"], SETTINGS["n_disturbances"]
    assert a["n_simulations"] == pytest.approx(SETTINGS["steps"] * s * r * W.GRADIENT_COST + s * r)

    # (without --requirement, every requirement: -m slow, test_worst_case_without_a_flag_...)

    # the margin of the formula: rho >= 0 bracketed by bisection
    argv = ["margin", toml, "--out", str(out), "--requirement", "heading", "--parameters", "0"]
    assert cli_main(argv) == 0
    assert "heading >= 0" in capsys.readouterr().out
    with h5py.File(out, "r") as f:
        m = dict(f["margin"][CTRL]["heading"].attrs)
        assert set(f["margin"][CTRL]) == {"heading"}
        assert "worst_case" in f
    assert m["requirement"] == "heading" and m["limit"] == 0.0
    if m["meets_at_study_box"]:
        assert "alpha_hi" not in m
    else:
        assert m["value_hi"] < 0 and m["alpha_hi"] - m["alpha_lo"] <= W.ALPHA_TOL + 1e-12


@pytest.mark.slow
def test_worst_case_without_a_flag_searches_every_requirement(tmp_path, capsys):
    """No ``--requirement``: the scalar limit as before (top level) and the formula, whose
    search is the one ``--requirement heading`` runs (the scalar limit's search is a gradient
    program of its own, which the default run's formula test does not compile)."""
    toml = _write_toml(tmp_path, study())
    out = tmp_path / "r.h5"
    assert cli_main(["run", toml, "--out", str(out), "--quiet", "--no-report"]) == 0
    argv = ["worst-case", toml, "--out", str(out), "--quiet", "--requirement", "heading"]
    assert cli_main(argv) == 0
    with h5py.File(out, "r") as f:
        a = dict(f["worst_case"][CTRL]["requirements"]["heading"].attrs)
    assert cli_main(["worst-case", toml, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    with h5py.File(out, "r") as f:
        top = f["worst_case"][CTRL]
        assert top.attrs["metric"] == "pos_max"
        assert top.attrs["n_simulations"] == a["n_simulations"]
        assert top["requirements"]["heading"].attrs["value"] == a["value"]  # same search


@pytest.mark.parametrize(
    "argv",
    [
        ["worst-case", "{toml}", "--requirement", "headng"],
        ["margin", "{toml}", "--requirement", "headng"],
        ["worst-case", "{toml}", "--requirement", "heading", "--metric", "pos_max"],
        ["margin", "{toml}", "--requirement", "heading", "--limit", "0.1"],
    ],
)
def test_bad_requirement_exits_2_and_writes_nothing(tmp_path, capsys, argv):
    toml = _write_toml(tmp_path, study())
    out = tmp_path / "r.h5"
    assert cli_main([a.format(toml=toml) for a in argv] + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: --") and err.count("\n") == 1
    if "headng" in argv:
        assert "did you mean heading?" in err and "pos_max, heading" in err
    assert not out.exists()
