"""The worst-case search and the margin count a run that is not ok (diverged, non-finite) as
the worst value, +inf, wherever they meet one: a controller that never finishes a trajectory
is not certified. And no RuntimeWarning reaches the user on the way."""

from __future__ import annotations

import warnings

import h5py
import numpy as np
import pytest

from ductjax.analysis import worstcase as W
from ductjax.commands import main as cli_main
from ductjax.model.config import StudyError, load_study

pytest.importorskip("optax")

# The built-in law with a NaN torque: every run goes non-finite at its first step (status 1)
# and the rollout freezes it, with finite metrics.
NAN_TORQUE = """
import jax.numpy as jnp
from ductjax import Controller
from ductjax.model.controllers.backstepping import backstepping_input, computed_torque


def init(params):
    return ()


def step(cstate, obs, ref, params):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return jnp.nan * computed_torque(params.model, obs, u), cstate, info


NAN = Controller(name="nan_torque", label="NaN torque", init=init, step=step,
                 gains={"k1": 9.0, "k2": 40.0, "k3": 0.0, "k4": 20.0})
"""


def test_a_failed_run_is_the_worst_value_and_the_worst_start():
    v = np.array([0.1, 0.3, 0.2, np.nan, 0.05])
    status = np.array([0, 0, 1, 0, 2], np.int8)
    got = W.worst_values(v, status)
    np.testing.assert_array_equal(got, [0.1, 0.3, np.inf, np.inf, np.inf])
    assert W.sample_values({"pos_max": v, "status": status}, "pos_max").tolist() == got.tolist()
    assert W.sample_values({"pos_max": v}, "pos_max")[:3].tolist() == [0.1, 0.3, 0.2]
    assert W.sample_values({}, "pos_max") is None and W.sample_values(None, "pos_max") is None
    # the starts: the failed samples first (in sample order), then the largest ok value
    config = load_study({"uncertainty": {"mu_y": {"uniform": [0.0, 1.0]}}})
    box = W.support_box(config)
    samples = {"mu_y": np.array([0.0, 0.25, 0.5, 0.75, 1.0])}
    u = W.mc_starts(samples, got, box, n=4)
    np.testing.assert_array_equal(u[:, 0], [0.5, 0.75, 1.0, 0.25])


def _study(tmp_path):
    (tmp_path / "nan_ctrl.py").write_text(NAN_TORQUE)
    p = tmp_path / "nan.toml"
    p.write_text(
        "[study]\n"
        'name = "nan"\n'
        "n_samples = 4\n"
        "chunk_size = 4\n"
        "trace_samples = 0\n"
        'controllers = ["nan_ctrl:NAN"]\n'
        f'out = "{tmp_path / "out" / "nan.h5"}"\n'
        "[time]\nhorizon = 1.0\n"
        "[uncertainty]\nmu_y = { uniform = [0.4, 0.6] }\narm_phase = { normal = [0.0, 0.5] }\n"
        "[worst_case]\n"
        "n_starts = 2\nsteps = 1\nn_disturbances = 1\nmargin_starts = 2\nmargin_steps = 1\n"
    )
    return p


def test_worst_case_and_margin_of_a_controller_that_never_finishes(tmp_path, capsys):
    study = _study(tmp_path)
    out = tmp_path / "out" / "nan.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # none may reach the user
        assert cli_main(["run", str(study), "--quiet", "--no-report"]) == 0
        with h5py.File(out) as f:
            assert np.all(f["metrics/nan_torque/status"][()] == 1)  # the premise
        capsys.readouterr()
        assert cli_main(["worst-case", str(study), "--quiet"]) == 0
        said = capsys.readouterr().out
        assert "worst pos_max = inf (forward) vs Monte Carlo max inf" in said, said
        with h5py.File(out) as f:
            g = f["worst_case/nan_torque"]
            assert g.attrs["value"] == np.inf and g.attrs["mc_max"] == np.inf
            assert np.all(g["history"][()] == np.inf)  # the gradient engine's f too
            assert np.all(g["best_per_start"][()] == np.inf)
            assert g["cross"].attrs["nan_torque"] == np.inf
        assert cli_main(["margin", str(study), "--limit", "0.5", "--parameters", "0"]) == 0
        said = capsys.readouterr().out
    # it fails even at alpha = 0, the nominal plant alone
    assert "[0.000, 0.000]" in said and "meets" not in said, said
    with h5py.File(out) as f:
        a = f["margin/nan_torque/pos_max"].attrs
        assert not a["meets_at_study_box"] and a["alpha_lo"] == 0.0 and a["alpha_hi"] == 0.0
        assert a["value_hi"] == np.inf


@pytest.mark.parametrize("sigma", [8.5, 1e308])
def test_sigma_box_is_at_most_8_std(tmp_path, capsys, sigma):
    assert load_study({"worst_case": {"sigma_box": 8.0}}).worst_case.sigma_box == 8.0
    with pytest.raises(StudyError, match=r"\[worst_case\] sigma_box: must be <= 8 std devs"):
        load_study({"worst_case": {"sigma_box": sigma}})
    p = tmp_path / "s.toml"
    p.write_text(
        f'[study]\nout = "{tmp_path / "out" / "s.h5"}"\n[worst_case]\nsigma_box = {sigma!r}\n'
    )
    assert cli_main(["worst-case", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ductjax: error: [worst_case] sigma_box: ") and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
