"""Global sensitivity: the Sobol machinery against the Ishigami function's analytic indices,
then a tiny robot GSA through the CLI that writes /gsa with the right shapes."""

import h5py
import numpy as np
import pytest

pytest.importorskip("SALib")

from ductjax.analysis.gsa import sobol_indices, sobol_problem  # noqa: E402
from ductjax.model.config import Uncertain  # noqa: E402
from ductjax.model.distributions import Normal, Uniform  # noqa: E402


def ishigami(x, a=7.0, b=0.1):
    return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])


def ishigami_indices(a=7.0, b=0.1):
    """Analytic S1 and ST of the Ishigami function (Saltelli et al., Global Sensitivity
    Analysis: The Primer, 2008, §4.5)."""
    v1 = 0.5 * (1 + b * np.pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = b**2 * np.pi**8 * (1 / 18 - 1 / 50)
    var = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / var, np.array([v1 + v13, v2, v13]) / var


def test_ishigami_analytic_values():
    s1, st = ishigami_indices()
    np.testing.assert_allclose(s1, [0.3139, 0.4424, 0.0], atol=1e-4)
    np.testing.assert_allclose(st, [0.5576, 0.4424, 0.2437], atol=1e-4)


def test_sobol_indices_match_ishigami():
    pi = float(np.pi)
    problem, fixed = sobol_problem([Uncertain(f"x{i}", Uniform(-pi, pi)) for i in (1, 2, 3)])
    assert fixed == {} and problem["dists"] == ["unif"] * 3
    res = sobol_indices(problem, ishigami, n_base=2**13, seed=1)
    s1, st = ishigami_indices()
    assert res["values"].shape == (2**13 * 5,)
    np.testing.assert_allclose(res["S1"], s1, atol=0.02)
    np.testing.assert_allclose(res["ST"], st, atol=0.02)
    # The bootstrap intervals are honest: each covers the truth within 2 half-widths.
    assert np.all(np.abs(res["S1"] - s1) < 2 * res["S1_conf"] + 1e-3)
    assert np.all(np.abs(res["ST"] - st) < 2 * res["ST_conf"] + 1e-3)
    # Same seed, same answer.
    again = sobol_indices(problem, ishigami, n_base=2**13, seed=1)
    np.testing.assert_array_equal(again["ST"], res["ST"])


def test_sobol_problem_maps_distributions_and_holds_constants():
    problem, fixed = sobol_problem(
        [
            Uncertain("mu_x", Uniform(0.05, 0.15)),
            Uncertain("mass", Normal(7.8, 0.2)),
            Uncertain("cm_offset", Uniform(0.01, 0.01)),
            Uncertain("mu_y", Normal(0.5, 0.0)),
        ]
    )
    assert problem == {
        "num_vars": 2,
        "names": ["mu_x", "mass"],
        "bounds": [[0.05, 0.15], [7.8, 0.2]],
        "dists": ["unif", "norm"],
    }
    assert fixed == {"cm_offset": 0.01, "mu_y": 0.5}


def _tiny_study(tmp_path, uncertainty):
    body = "\n".join(
        [
            "[study]",
            'name = "tiny"',
            "chunk_size = 5",
            'controllers = ["backstepping"]',
            "[time]",
            "horizon = 2.0",
            "substeps = 2",
            "[brush]",
            "disturbance_fraction = 0.0",  # so pressing_force has no effect at all
            "[uncertainty]",
            *uncertainty,
        ]
    )
    study = tmp_path / "tiny.toml"
    study.write_text(body)
    return study


def test_tiny_robot_gsa_writes_the_group(tmp_path, capsys):
    from ductjax.commands import main

    study = _tiny_study(
        tmp_path,
        [
            "mu_x = { uniform = [0.05, 0.15] }",
            "pressing_force = { uniform = [10.0, 30.0] }",
            "cm_offset = { uniform = [0.01, 0.01] }",
        ],
    )
    out = tmp_path / "gsa.h5"
    assert main(["gsa", str(study), "--out", str(out), "--n-base", "4"]) == 0
    cap = capsys.readouterr()
    assert "mu_x" in cap.out
    # N (D + 2) = 4 (2 + 2) = 16 rows in chunks of 5: progress lines at 5, 10, 15 and 16
    err = [ln for ln in cap.err.splitlines() if ln.startswith("[gsa] backstepping: Saltelli")]
    assert [ln.split(" samples")[0].split()[-1] for ln in err[:4]] == [
        "5/16",
        "10/16",
        "15/16",
        "16/16",
    ]
    assert "ETA" in err[0] and err[-1].startswith("[gsa] backstepping: Saltelli design done")
    with h5py.File(out, "r") as f:
        assert f.attrs["schema"] == "ductjax-study/2" and "config" in f.attrs
        g = f["gsa/backstepping"]
        assert [n.decode() for n in g["names"][()]] == ["mu_x", "pressing_force"]
        for k in ("S1", "S1_conf", "ST", "ST_conf"):
            assert g[k].shape == (2,)
        assert g["values"].shape == (4 * (2 + 2),)
        assert g.attrs["metric"] == "pos_rms"
        assert g.attrs["n_base"] == 4 and g.attrs["n_evaluations"] == 16
        assert g.attrs["fixed"] == "cm_offset = 0.01"
        # With no brush disturbance the pressing force changes nothing: its rows give
        # bit-identical runs and its total index is exactly 0, while mu_x matters.
        assert g["ST"][1] == 0.0
        assert g["ST"][0] > 0.5
        assert np.all(np.isfinite(g["values"][()]))
    # A second run adds to the same file (replacing /gsa) and is deterministic.
    before = h5py.File(out, "r")["gsa/backstepping/values"][()]
    assert main(["gsa", str(study), "--out", str(out), "--n-base", "4"]) == 0
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["gsa/backstepping/values"][()], before)
    # It will not mix in the indices of another study.
    study.write_text(study.read_text().replace("horizon = 2.0", "horizon = 3.0"))
    assert main(["gsa", str(study), "--out", str(out), "--n-base", "4"]) == 2
    assert "different study" in capsys.readouterr().err


def test_gsa_refuses_bad_input_before_running(tmp_path, capsys, monkeypatch):
    from ductjax.commands import main

    monkeypatch.chdir(tmp_path)  # the default results file is relative to the cwd

    study = _tiny_study(tmp_path, ["mu_x = { uniform = [0.05, 0.15] }"])
    assert main(["gsa", str(study), "--n-base", "6"]) == 2
    assert "--n-base: must be a power of 2" in capsys.readouterr().err
    assert main(["gsa", str(study), "--n-base", "4"]) == 2  # no results file yet
    assert "no results file for study" in capsys.readouterr().err
    bogus = tmp_path / "x.h5"
    bogus.write_text("not hdf5")
    assert main(["gsa", str(study), "--out", str(bogus)]) == 2
    assert "not a ductjax results file" in capsys.readouterr().err
    assert bogus.read_text() == "not hdf5"
    assert not (tmp_path / "results").exists()


def test_the_bootstrap_half_widths_repeat_with_the_default_seed_0():
    """SALib reads seed 0 as "no seed"; the half-widths must still be the same every time."""
    from ductjax.analysis.gsa import bootstrap_seed, sobol_indices

    problem = {"num_vars": 2, "names": ["a", "b"], "bounds": [[0.0, 1.0], [0.0, 1.0]]}

    def f(x):
        return x[:, 0] + 0.3 * x[:, 1] ** 2

    runs = [sobol_indices(problem, f, 16, seed=0) for _ in range(2)]
    for k in ("S1_conf", "ST_conf"):
        assert np.array_equal(runs[0][k], runs[1][k]), k
    assert bootstrap_seed(0) != 0 and bootstrap_seed(0) != bootstrap_seed(1)


def test_the_gsa_budget_counts_the_parameters_the_design_varies():
    """The budget's Saltelli rows are n_base x (varied parameters + 2): a parameter with no
    spread (a point uniform, a normal or lognormal of zero width) is one the design holds
    fixed, as sobol_problem does, not one more column."""
    from ductjax.engine import budget
    from ductjax.model.config import load_study

    cfg = load_study(
        {
            "study": {"name": "g", "n_samples": 4, "controllers": ["backstepping"]},
            "time": {"horizon": 1.0},
            "uncertainty": {
                "mu_y": {"uniform": [0.3, 0.7]},
                "mu_x": {"uniform": [0.1, 0.1]},
                "mass": {"normal": [1.0, 0.0]},
                "inertia": {"lognormal": [-3.0, 0.0]},
            },
        }
    )
    problem, fixed = sobol_problem(cfg.uncertainty)
    assert problem["names"] == ["mu_y"] and set(fixed) == {"mu_x", "mass", "inertia"}
    est = budget.analysis_estimate(cfg, "gsa")
    rows = 64 * (problem["num_vars"] + 2)  # --n-base 64, the default
    assert est.steps == rows * cfg.time.n_steps * cfg.time.substeps
