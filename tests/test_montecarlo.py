"""The batched engine: chunking, common random numbers, single-run equivalence, failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax import load_study, montecarlo as mc
from ductjax.controllers import CONTROLLERS
from ductjax.metrics import METRIC_NAMES, STATUS_DIVERGED, STATUS_OK
from ductjax.params import PlantParams, cast
from ductjax.rollout import rollout


def test_chunk_size_does_not_change_any_bit(short_study):
    cfg = load_study(short_study(n_samples=20))
    idx = np.arange(20)
    ref, _ = mc.run_samples(cfg, "backstepping_ipd", idx, pad_to=64)
    for chunk in (3, 8):
        parts = [mc.run_samples(cfg, "backstepping_ipd", idx[i : i + chunk], pad_to=chunk)[0]
                 for i in range(0, 20, chunk)]
        for m in METRIC_NAMES:
            got = np.concatenate([p[m] for p in parts])
            np.testing.assert_array_equal(got, ref[m], err_msg=f"{m}, chunk {chunk}")


def test_draws_depend_only_on_seed_and_index(short_study):
    cfg = load_study(short_study())
    a = mc.draw_samples(cfg, np.arange(10))
    b = mc.draw_samples(cfg, np.array([7, 3, 9]))
    for k in a:
        np.testing.assert_array_equal(b[k], a[k][[7, 3, 9]])
    other = load_study(short_study(seed=1))
    assert not np.array_equal(mc.draw_samples(other, np.arange(10))["mu_x"], a["mu_x"])


def test_draws_follow_their_distributions():
    cfg = load_study({"study": {"n_samples": 4000},
                      "uncertainty": {"mu_x": {"uniform": [0.05, 0.15]},
                                      "arm_phase": {"normal": [8.0, 0.5]}}})
    d = mc.draw_samples(cfg, np.arange(4000))
    assert set(d) == {"mu_x", "arm_phase"}
    assert d["mu_x"].min() >= 0.05 and d["mu_x"].max() <= 0.15
    assert abs(d["mu_x"].mean() - 0.1) < 0.003  # sd of the mean is 0.0005
    assert abs(d["arm_phase"].mean() - 8.0) < 0.05 and abs(d["arm_phase"].std() - 0.5) < 0.03


@pytest.mark.parametrize("controller", sorted(CONTROLLERS))
def test_sample_equals_a_single_run(short_study, controller):
    """Sample i of the batch is the single trajectory with sample i's plant and disturbance."""
    cfg = load_study(short_study())
    i = 4
    batch, e_pos = mc.run_samples(cfg, controller, np.arange(8))
    draws = {k: float(v[0]) for k, v in mc.draw_samples(cfg, np.array([i])).items()}
    plant = cast(PlantParams(**(dict(cfg.plant.__dict__) | draws)), jnp.float64)
    _, disturbance_keys = mc.sample_keys(cfg.study.seed, np.array([i]))
    m, sig = jax.jit(
        lambda: rollout(plant, CONTROLLERS[controller], mc.controller_params(cfg),
                        cast(cfg.reference, jnp.float64), disturbance_keys[0], mc.time_grid(cfg))
    )()
    for name, value in zip(METRIC_NAMES, m):
        np.testing.assert_allclose(batch[name][i], value, rtol=1e-12, err_msg=name)
    np.testing.assert_allclose(e_pos[i], np.hypot(sig.ex, sig.ey), rtol=1e-6)


def test_both_controllers_see_the_same_draws(short_study):
    """Common random numbers: same plant values and disturbance keys for every controller,
    so a controller-independent signal (the CM shift) is identical."""
    cfg = load_study(short_study())
    a = mc.run_traces(cfg, "backstepping", np.arange(3))
    b = mc.run_traces(cfg, "backstepping_ipd", np.arange(3))
    np.testing.assert_array_equal(a["dcm"], b["dcm"])
    np.testing.assert_array_equal(a["Xr"], b["Xr"])
    assert not np.array_equal(a["X"], b["X"])


def test_destabilising_gains_are_data_not_a_crash(short_study):
    cfg = load_study(short_study() | {"gains": {"k4": -30.0}})
    m, _ = mc.run_samples(cfg, "backstepping", np.arange(6))
    assert np.all(m["status"] == STATUS_DIVERGED)
    for name in METRIC_NAMES:  # a not-ok sample has no metrics (docs/model.md §7)
        if name != "status":
            assert np.all(np.isnan(m[name])), name
    ok, _ = mc.run_samples(load_study(short_study()), "backstepping", np.arange(6))
    assert np.all(ok["status"] == STATUS_OK)
