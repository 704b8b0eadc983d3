"""The gradient worst-case search and the margin bisection against answers found independently
with the forward engine (grid searches over the box), and the two commands' contracts.

Every test uses one time grid, one controller, one metric and one batch shape, so the reverse
pass (minutes to compile) compiles once per test session.
"""

from __future__ import annotations

import itertools

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.analysis import worstcase as W
from ductjax.commands import main as cli_main
from ductjax.engine import montecarlo as mc
from ductjax.model.config import StudyError, load_study

pytest.importorskip("optax")

CTRL, METRIC = "backstepping", "pos_max"
SETTINGS = {
    "n_starts": 4,
    "steps": 12,
    "learning_rate": 0.2,
    "n_disturbances": 2,
    "margin_starts": 4,
    "margin_steps": 6,
}


def study(uncertainty: dict, **extra) -> dict:
    return {
        "study": {"name": "wc", "n_samples": 8, "controllers": [CTRL]},
        "time": {"horizon": 2.0},
        "uncertainty": uncertainty,
        "worst_case": SETTINGS,
    } | extra


def grid_values(config, box: W.Box, xs: np.ndarray) -> np.ndarray:
    """max over the shared disturbance draws of the metric at plants xs [n, d], straight from
    the forward Monte Carlo engine (in pieces of the search's own batch shape)."""
    keys = W.disturbance_keys(config)
    r, s = len(keys), config.worst_case.n_starts
    out = []
    for a in range(0, len(xs), s):
        x = xs[a : a + s]
        draws = {n: np.repeat(x[:, j], r) for j, n in enumerate(box.names)}
        m, _ = mc.evaluate(
            config, CTRL, draws, disturbance_keys=jnp.tile(keys, len(x)), pad_to=s * r
        )
        out.append(np.asarray(getattr(m, METRIC)).reshape(len(x), r).max(axis=1))
    return np.concatenate(out)


def box_grid(box: W.Box, n: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, n) for lo, hi in zip(box.lo, box.hi)]
    return np.array(list(itertools.product(*axes)))


NO_MC = np.zeros((0, 1))


def test_one_parameter_monotone_worst_case_is_the_bound():
    # Over 2 s, pos_max falls steeply with mu_y below the nominal 0.5 and rises gently
    # above it (measured on a grid: 94.8, 47.7, 1.08, 1.15, 1.18 mm at mu_y = 0.3..0.7).
    config = load_study(study({"mu_y": {"uniform": [0.5, 0.7]}}))
    box = W.support_box(config)
    grid = box_grid(box, 5)
    f = grid_values(config, box, grid)
    assert np.all(np.diff(f) > 0), f  # the premise: monotone on [0.5, 0.7]
    wc = W.worst_case(config, CTRL, METRIC, mc_u=NO_MC, box=box)
    assert wc.x[0] == pytest.approx(0.7, abs=1e-12)
    assert box.faces(wc.x) == {"mu_y": "hi"}
    assert wc.value == pytest.approx(f[-1], rel=1e-9)  # the forward re-evaluation at the bound
    assert wc.history.shape == (SETTINGS["steps"], SETTINGS["n_starts"])


def test_two_parameters_reach_the_grid_maximum():
    config = load_study(
        study(
            {
                "mu_y": {"uniform": [0.3, 0.7]},
                "arm_phase": {"uniform": [0.0, 6.283185307179586]},
            }
        )
    )
    box = W.support_box(config)
    grid = box_grid(box, 7)
    g = grid_values(config, box, grid)
    wc = W.worst_case(config, CTRL, METRIC, mc_u=NO_MC, box=box)
    assert wc.value >= g.max() * (1 - 1e-9), (wc.value, g.max(), grid[np.argmax(g)], wc.x)
    # the reported value is the forward engine's, not the gradient code's
    assert wc.value == pytest.approx(grid_values(config, box, wc.x[None])[0], rel=1e-12)


def test_gradients_finite_at_faces_and_corners():
    config = load_study(
        study(
            {
                "mu_x": {"uniform": [0.05, 0.15]},
                "mu_y": {"uniform": [0.3, 0.7]},
                "cm_offset": {"uniform": [-0.02, 0.02]},
                "arm_phase": {"normal": [0.2, 0.02]},  # a normal where no bound is in reach
            }
        )
    )
    box = W.support_box(config)
    assert box.lo[2] == pytest.approx(0.2 - 3 * 0.02)  # sigma_box = 3 by default
    corners = np.array(list(itertools.product([0.0, 1.0], repeat=4)), float)
    faces = np.full((4, 4), 0.5)
    faces[np.arange(4), np.arange(4)] = [0.0, 1.0, 0.0, 1.0]
    for u in np.split(np.concatenate([corners, faces]), 5):
        f, g = W.objective_and_grad(config, CTRL, box, u=u, metric=METRIC)
        assert np.all(np.isfinite(f)) and np.all(np.isfinite(g)), (u, f, g)
        assert np.any(g != 0)


def test_margin_bracket_against_forward_and_grid():
    config = load_study(study({"mu_y": {"uniform": [0.3, 0.7]}, "mu_x": {"uniform": [0.05, 0.15]}}))
    box = W.support_box(config)
    nominal = grid_values(config, box, box.nominal[None])[0]
    top = grid_values(config, box, box.hi[None])[0]
    limit = nominal + 0.4 * (top - nominal)
    m = W.margin(config, CTRL, METRIC, limit=limit, box=box, mc_u=NO_MC)
    assert 0 < m.alpha_lo < m.alpha_hi < 1 and m.alpha_hi - m.alpha_lo <= W.ALPHA_TOL
    x_hi = np.array([m.at_hi.params[n] for n in box.names])
    assert grid_values(config, box, x_hi[None])[0] > limit  # violated at alpha_hi
    lo_box = box.scaled(m.alpha_lo)
    assert np.all(grid_values(config, box, box_grid(lo_box, 6)) <= limit)  # met at alpha_lo
    tree = m.tree()
    assert tree["attrs"]["alpha_hi"] == m.alpha_hi and set(tree["params"]["attrs"]) == set(
        box.names
    )


def test_margin_meets_at_study_box_has_no_alpha_hi():
    config = load_study(study({"mu_y": {"uniform": [0.3, 0.7]}}))
    m = W.margin(config, CTRL, METRIC, limit=1.0, box=W.support_box(config), mc_u=NO_MC)
    assert m.alpha_lo == 1.0 and m.alpha_hi is None
    assert "alpha_hi" not in m.tree()["attrs"] and m.tree()["attrs"]["meets_at_study_box"]


def test_box_scaling_and_mc_starts():
    config = load_study(
        study({"mu_y": {"uniform": [0.3, 0.7]}, "arm_phase": {"normal": [0.001, 0.002]}})
    )
    box = W.support_box(config)
    np.testing.assert_allclose(box.lo, [0.3, 0.001 - 0.006])
    np.testing.assert_allclose(box.nominal, [0.5, 0.001])
    half = box.scaled(0.5)
    np.testing.assert_allclose(half.lo, [0.4, 0.001 - 0.003])
    np.testing.assert_allclose(half.hi, [0.6, 0.001 + 0.003])
    only = box.only("mu_y")
    np.testing.assert_allclose(only.lo, [0.3, 0.001])
    np.testing.assert_allclose(only.hi, [0.7, 0.001])
    samples = {"mu_y": np.array([0.31, 0.69, 0.5]), "arm_phase": np.array([0.0, 0.5, 0.0])}
    u = W.mc_starts(samples, np.array([1.0, 3.0, np.nan]), box, n=2)  # a NaN run is the worst
    np.testing.assert_allclose(u, [[0.5, (0.0 - box.lo[1]) / 0.012], [0.9750, 1.0]])


def write_study(tmp_path, **extra):
    p = tmp_path / "wc.toml"
    lines = [
        "[study]",
        'name = "wc"',
        "n_samples = 8",
        f'controllers = ["{CTRL}"]',
        "[time]",
        "horizon = 2.0",
        "[uncertainty]",
        "mu_y = { uniform = [0.3, 0.7] }",
        "mu_x = { uniform = [0.05, 0.15] }",
        "[worst_case]",
    ]
    lines += [f"{k} = {v}" for k, v in (SETTINGS | extra).items()]
    p.write_text("\n".join(lines) + "\n")
    return p


def test_cli_writes_worst_case_and_margin(tmp_path, capsys):
    # margin's searches short (they are checked in test_margin_bracket_against_forward_and_grid):
    # here the command's output and layout are
    toml = write_study(tmp_path, margin_starts=2, margin_steps=3)
    out = tmp_path / "r.h5"
    assert cli_main(["worst-case", str(toml), "--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    with h5py.File(out, "r") as f:
        g = f["worst_case"][CTRL]
        # progress on stderr: the ascent steps of all starts, the best metric so far
        best = np.max(g["history"][...])
        n, s = SETTINGS["steps"], SETTINGS["n_starts"]
        last = [
            ln
            for ln in err
            if ln.startswith(f"[worst-case] {CTRL}: ascent from {s} starts {n}/{n} steps (100.0%)")
        ]
        assert last and "ETA 0 s" in last[0] and f"starts {s}, best {best:.4g}" in last[0]
        assert g.attrs["metric"] == METRIC and np.isnan(g.attrs["mc_max"])
        assert g.attrs["n_simulations"] == pytest.approx(
            SETTINGS["steps"] * 4 * 2 * W.GRADIENT_COST + 4 * 2
        )
        assert set(g["params"].attrs) == {"mu_x", "mu_y"}
        assert g["history"].shape == (SETTINGS["steps"], SETTINGS["n_starts"])
        assert g["cross"].attrs[CTRL] == g.attrs["value"]
        value = g.attrs["value"]
    limit = 0.5 * value
    assert cli_main(["margin", str(toml), "--out", str(out), "--limit", str(limit)]) == 0
    cap = capsys.readouterr()
    assert f"[margin] {CTRL} {METRIC}: bisection 1, alpha 0.5 " in cap.err
    assert f"[margin] {CTRL} {METRIC} mu_x only: bisection 0, alpha 1 " in cap.err
    with h5py.File(out, "r") as f:
        assert "worst_case" in f  # kept
        g = f["margin"][CTRL][METRIC]
        assert g.attrs["limit"] == limit and g.attrs["alpha_hi"] - g.attrs["alpha_lo"] <= 0.01
        assert g.attrs["value_hi"] > limit
        assert set(g["per_parameter"]) == {"mu_x", "mu_y"}
        assert g.attrs["per_parameter_ranking"] == "gradient |df/du|"
    assert "margin alpha" in cap.out
    assert cli_main(["worst-case", str(toml), "--out", str(out), "--quiet"]) == 0
    assert "[worst-case]" not in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["worst-case", "{toml}", "--metric", "nope"],
        ["worst-case", "{toml}", "--controller", "backstepping_ipd"],
        ["margin", "{toml}", "--limit", "-1"],
        ["margin", "{toml}", "--limit", "0.01", "--parameters", "-1"],
        ["margin", "{toml}"],  # no [requirements] and no --limit
    ],
)
def test_bad_flags_exit_2_and_write_nothing(tmp_path, capsys, argv):
    toml = write_study(tmp_path)
    out = tmp_path / "r.h5"
    argv = [a.format(toml=toml) for a in argv] + ["--out", str(out)]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: ") and err.count("\n") == 1
    assert not out.exists()


def test_requirement_limits_read_whatever_form_the_table_takes():
    from types import SimpleNamespace as NS

    assert W.requirement_limits(NS()) == {}
    table = {"pos_max": 0.05, "pos_ss": 0.02, "confidence": 0.95, "target_p_fail": 0.01}
    want = {"pos_max": 0.05, "pos_ss": 0.02}
    assert W.requirement_limits(NS(requirements=table)) == want
    assert list(W.requirement_limits(NS(requirements=table))) == ["pos_max", "pos_ss"]
    assert W.requirement_limits(NS(requirements=NS(limits=want, confidence=0.9))) == want
    assert W.requirement_limits(NS(requirements=(("pos_max", 0.05), ("pos_ss", 0.02)))) == want


def test_worst_case_section_is_validated():
    with pytest.raises(StudyError, match=r"\[worst_case\] bogus: unknown key"):
        load_study({"worst_case": {"bogus": 1}})
    with pytest.raises(StudyError, match=r"\[worst_case\] sigma_box: must be > 0"):
        load_study({"worst_case": {"sigma_box": 0.0}})
    with pytest.raises(StudyError, match=r"\[worst_case\] steps: must be >= 1"):
        load_study({"worst_case": {"steps": 0}})
    a = load_study({})
    b = load_study({"worst_case": {"sigma_box": 2.0}})
    assert a.fingerprint() == b.fingerprint()  # the search settings do not change the samples
    assert load_study({"worst_case": {"n_starts": 3}}).worst_case.n_starts == 3
