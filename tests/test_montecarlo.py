"""The batched engine: chunking, common random numbers, single-run equivalence, failures."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ductjax import load_study
from ductjax.engine import montecarlo as mc
from ductjax.model.controllers import CONTROLLERS
from ductjax.model.metrics import METRIC_NAMES, STATUS_DIVERGED, STATUS_OK
from ductjax.model.params import STREAM_ORDER, PlantParams, cast
from ductjax.model.rollout import rollout


def test_chunk_size_does_not_change_any_bit(short_study):
    cfg = load_study(short_study(n_samples=20))
    idx = np.arange(20)
    ref, _ = mc.run_samples(cfg, "backstepping_ipd", idx, pad_to=64)
    # The largest device call: 1024 samples cut into pieces of DEVICE_BATCH (512).
    assert mc.piece_size(1024, jax.local_device_count()) == mc.DEVICE_BATCH
    big, _ = mc.run_samples(cfg, "backstepping_ipd", idx, pad_to=1024)
    for m in METRIC_NAMES:
        np.testing.assert_array_equal(big[m], ref[m], err_msg=f"{m}, pieces of 512")
    for chunk in (3, 8):
        parts = [
            mc.run_samples(cfg, "backstepping_ipd", idx[i : i + chunk], pad_to=chunk)[0]
            for i in range(0, 20, chunk)
        ]
        for m in METRIC_NAMES:
            got = np.concatenate([p[m] for p in parts])
            np.testing.assert_array_equal(got, ref[m], err_msg=f"{m}, chunk {chunk}")


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 5000), n_devices=st.integers(1, 8), n_programs=st.integers(1, 4))
def test_piece_size_is_the_cheapest_bucket(n, n_devices, n_programs):
    """Against every candidate: the busiest device's calls, each its samples plus the fixed
    cost, made as short as any of the sizes 8, 32, 64, ..., DEVICE_BATCH makes it; the
    largest such."""
    piece = mc.piece_size(n, n_devices, n_programs)

    def span(b):
        calls = math.ceil(n_programs * math.ceil(n / b) / n_devices)
        return calls * (b + mc._CALL_COST)

    candidates = [8] + [2**i for i in range(5, 10)]
    assert mc.piece_sizes() == tuple(reversed(candidates))
    best = min(span(b) for b in candidates)
    assert piece in candidates
    assert piece <= min(b for b in candidates if b >= min(n, mc.DEVICE_BATCH))  # no idle call
    assert span(piece) == best
    assert piece == max(b for b in candidates if span(b) == best)


def test_another_sample_count_of_a_small_study_keeps_its_call_size():
    """A study of 9 to 32 samples (its chunk, and its nominal run and traces beside it) on two
    controllers runs calls of 32, whatever its count, so its program is compiled once."""
    assert {mc.piece_size(n, 2, 2) for n in range(9, 33)} == {32}
    assert mc.piece_sizes(65536)[:2] == (65536, 32768) and mc.piece_sizes(65536)[-2:] == (32, 8)


def test_a_chunk_of_every_controller_fills_the_devices_in_one_call_each():
    """paper_mc's chunk: 2 controllers x 256 samples on 2 devices is one call of 256 per
    device; one controller alone is cut in two; three controllers take pieces of 128."""
    assert mc.piece_size(256, 2, 2) == 256
    assert mc.piece_size(256, 2, 1) == 128
    assert mc.piece_size(256, 2, 3) == 128
    assert mc.piece_size(4096, 2) == 512


def test_the_budget_pads_as_the_engine_does():
    from ductjax.engine import budget

    assert (budget._LANES, budget._DEVICE_BATCH) == (mc._LANES, mc.DEVICE_BATCH)


def test_draws_depend_only_on_seed_and_index(short_study):
    cfg = load_study(short_study())
    a = mc.draw_samples(cfg, np.arange(10))
    b = mc.draw_samples(cfg, np.array([7, 3, 9]))
    for k in a:
        np.testing.assert_array_equal(b[k], a[k][[7, 3, 9]])
    other = load_study(short_study(seed=1))
    assert not np.array_equal(mc.draw_samples(other, np.arange(10))["mu_x"], a["mu_x"])


def test_draws_follow_their_distributions():
    cfg = load_study(
        {
            "study": {"n_samples": 4000},
            "uncertainty": {"mu_x": {"uniform": [0.05, 0.15]}, "arm_phase": {"normal": [8.0, 0.5]}},
        }
    )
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
        lambda: rollout(
            plant,
            CONTROLLERS[controller],
            mc.controller_params(cfg),
            cast(cfg.reference, jnp.float64),
            disturbance_keys[0],
            mc.time_grid(cfg),
        )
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


@pytest.mark.slow
def test_one_compile_per_controller_and_device_count_free_bits(tmp_path, assert_bitwise_equal):
    """A study compiles its rollout once per controller (nominal, traces and samples share
    one program, and the devices share one executable), and its results are bitwise those
    of a one-device run."""
    import os
    import subprocess
    import sys

    study = tmp_path / "s.toml"
    study.write_text(
        '[study]\nname = "d"\nn_samples = 20\nchunk_size = 16\n'
        "trace_samples = 3\n[time]\nhorizon = 2.0\n"
    )
    runs = {}
    for n_dev in ("2", "1"):
        env = os.environ | {
            "DUCTJAX_CACHE_DIR": "none",
            "JAX_LOG_COMPILES": "1",
            "JAX_NUM_CPU_DEVICES": n_dev,
        }
        out = tmp_path / f"dev{n_dev}.h5"
        runs[n_dev] = subprocess.run(
            [sys.executable, "-m", "ductjax", "run", str(study), "--out", str(out), "--no-report"],
            env=env,
            capture_output=True,
            text=True,
        )
        assert runs[n_dev].returncode == 0, runs[n_dev].stderr
    compiles = runs["2"].stderr.count("Finished XLA compilation of jit(batch_rollout)")
    assert compiles == 2, runs["2"].stderr[-2000:]
    assert_bitwise_equal(tmp_path / "dev2.h5", tmp_path / "dev1.h5")


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_one_study_program_gives_each_single_programs_bits(short_study, dtype):
    """run_samples and run_traces run one program that records every signal and e_pos; its
    e_pos, signals and metrics are bitwise those of the programs recording one of them."""
    from ductjax.model.rollout import SIGNAL_NAMES, e_pos_only

    cfg = load_study(short_study(dtype=dtype) | {"time": {"horizon": 1.0}})
    idx = np.arange(8)
    m, e_pos = mc.run_samples(cfg, "backstepping_ipd", idx)
    _, keys, draws = mc._keys_and_draws(cfg.study.seed, idx, cfg.uncertainty)
    m_ref, e_ref = mc.evaluate(
        cfg, "backstepping_ipd", draws, disturbance_keys=keys, observe=e_pos_only
    )
    assert e_pos.dtype == np.float32 and np.array_equal(e_pos, e_ref)
    for k, v in zip(METRIC_NAMES, m_ref):
        assert np.array_equal(m[k], v, equal_nan=True), k
    traces = mc.run_traces(cfg, "backstepping_ipd", idx)
    _, sig_ref = mc.evaluate(
        cfg, "backstepping_ipd", draws, disturbance_keys=keys, observe=mc._signals
    )
    for k, v in zip(SIGNAL_NAMES, sig_ref):
        assert np.array_equal(traces[k], v, equal_nan=True), k


def test_draws_and_keys_do_not_depend_on_the_batch(short_study):
    """Keys and draws are padded to a power of two; a sample's draws and keys are the same
    bits in a batch of 3 (padded to 256) as in one of 300 (padded to 512)."""
    cfg = load_study(short_study())
    pk_a, dk_a, a = mc._keys_and_draws(cfg.study.seed, np.arange(3), cfg.uncertainty)
    pk_b, dk_b, b = mc._keys_and_draws(cfg.study.seed, np.arange(300), cfg.uncertainty)
    assert set(a) == set(b) and a
    for k in a:
        assert np.array_equal(a[k], b[k][:3]), k
    for x, y in ((pk_a, pk_b), (dk_a, dk_b)):
        assert np.array_equal(jax.random.key_data(x), jax.random.key_data(y)[:3])
    # and the same as an unpadded, unjitted draw
    root = jax.random.key(cfg.study.seed)
    ref = jax.random.split(jax.random.fold_in(root, 2))
    assert np.array_equal(jax.random.key_data(dk_a[2]), jax.random.key_data(ref[1]))


# The random-stream order (docs/model.md §8), written out: parameter j of this list is drawn
# from fold_in(plant_key, j). Reordering it changes every study's draws, so it must fail here.
_STREAM_ORDER = (
    "length",
    "track",
    "wheel_radius",
    "mass",
    "inertia",
    "tool_mass",
    "arm_length",
    "mu_x",
    "mu_y",
    "gravity",
    "friction_eps",
    "arm_frequency",
    "arm_phase",
    "cm_offset",
    "pressing_force",
    "disturbance_fraction",
)


def test_stream_order_is_pinned():
    assert STREAM_ORDER == _STREAM_ORDER
    assert "load_transfer" not in STREAM_ORDER and "tau_max" not in STREAM_ORDER


def test_each_uncertain_parameter_draws_from_its_stream(short_study):
    """Every uncertain parameter, all drawn at once, is lo + (hi - lo) U with U from
    fold_in(plant_key, j), j its index in the pinned order (lo, hi chosen so that the
    arithmetic is exact)."""
    uncertainty = {k: {"uniform": [1.0, 2.0]} for k in _STREAM_ORDER}
    uncertainty["cm_offset"] = {"uniform": [0.0, 0.25]}  # below half of the smallest track
    cfg = load_study(short_study() | {"uncertainty": uncertainty})
    idx = np.arange(4)
    d = mc.draw_samples(cfg, idx)
    pk, _ = mc.sample_keys(cfg.study.seed, idx)
    for j, k in enumerate(_STREAM_ORDER):
        u = np.array(
            [jax.random.uniform(jax.random.fold_in(pk[i], j), (), jnp.float64) for i in idx]
        )
        lo, hi = uncertainty[k]["uniform"]
        np.testing.assert_array_equal(np.asarray(d[k]), lo + (hi - lo) * u, err_msg=k)
