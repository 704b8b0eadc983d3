"""ductjax.model.trig against NumPy's libm: values within 1-2 ulp, derivatives, non-finite input,
and the float32 path unchanged."""

from __future__ import annotations

import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.model import trig

ROOT = Path(__file__).resolve().parents[1]


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    # ulp of the true value, floored at the ulp of 1e-300 so that exact zeros compare
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))


@pytest.mark.parametrize(
    ("limit", "max_ulp"), [(np.pi / 4, 1.0), (10.0, 1.0), (1e3, 2.0), (1e5, 2.0)]
)
def test_within_ulps_of_libm(limit: float, max_ulp: float) -> None:
    x = np.random.default_rng(7).uniform(-limit, limit, 100_000)
    s, c = jax.jit(trig.sincos)(jnp.asarray(x))
    assert _ulps(np.asarray(s), np.sin(x)).max() <= max_ulp
    assert _ulps(np.asarray(c), np.cos(x)).max() <= max_ulp


def test_quadrant_boundaries_and_special_points() -> None:
    """Every quadrant and the points where sin or cos crosses zero (a wrong sign or a swapped
    quadrant shows as an error of order 1)."""
    k = np.arange(-40, 41)
    x = np.concatenate([k * np.pi / 2, k * np.pi / 2 + 1e-9, k * np.pi / 4, [0.0, -0.0, 1e-300]])
    s, c = (np.asarray(a) for a in trig.sincos(jnp.asarray(x)))
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=4e-16 * np.maximum(1, np.abs(x)).max())
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=4e-16 * np.maximum(1, np.abs(x)).max())
    assert s[-3] == 0.0 and c[-3] == 1.0 and s[-1] == 1e-300


def test_non_finite_gives_nan() -> None:
    s, c = trig.sincos(jnp.asarray([np.inf, -np.inf, np.nan]))
    assert np.all(np.isnan(np.asarray(s))) and np.all(np.isnan(np.asarray(c)))


def test_derivatives_are_cos_and_minus_sin() -> None:
    x = jnp.asarray(np.linspace(-7.0, 7.0, 101))
    ds = jax.vmap(jax.grad(trig.sin))(x)
    dc = jax.vmap(jax.grad(trig.cos))(x)
    np.testing.assert_allclose(np.asarray(ds), np.cos(np.asarray(x)), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dc), -np.sin(np.asarray(x)), rtol=0, atol=1e-15)
    # and the second derivative through the custom rule
    d2s = jax.vmap(jax.grad(jax.grad(trig.sin)))(x)
    np.testing.assert_allclose(np.asarray(d2s), -np.sin(np.asarray(x)), rtol=0, atol=1e-15)


def test_float32_is_jnp_unchanged() -> None:
    x = jnp.asarray(np.linspace(-100.0, 100.0, 1001), jnp.float32)
    s, c = trig.sincos(x)
    assert s.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(s), np.asarray(jnp.sin(x)))
    np.testing.assert_array_equal(np.asarray(c), np.asarray(jnp.cos(x)))


def test_paper_study_metrics_within_1e_9_of_libm_trig(monkeypatch: pytest.MonkeyPatch) -> None:
    """The engine with ductjax.model.trig against the same engine with XLA's (libm's) sin and cos:
    every float64 metric within 1e-9 relative and the same statuses (docs/model.md §5)."""
    from ductjax.engine import montecarlo as mc
    from ductjax.model.config import load_study
    from ductjax.model.metrics import METRIC_NAMES

    raw = tomllib.loads((ROOT / "studies" / "paper_mc.toml").read_text())
    raw["study"] |= {"n_samples": 16, "chunk_size": 16}
    raw["time"] = raw.get("time", {}) | {"horizon": 10.0}
    cfg = load_study(raw)
    c = cfg.controller("backstepping_ipd")
    keys, draws = mc._study_draws(cfg, np.arange(16))
    args = (
        mc.plant_batch(cfg, draws, 16),
        mc.controller_params(cfg, c),
        mc.cast(cfg.reference, mc.dtype_of(cfg)),
        keys,
        mc.sensor_params(cfg),
    )

    def run() -> dict[str, np.ndarray]:
        # a new function each time, so that jit traces it again (with whichever sincos)
        def program(*xs):
            return mc.batch_rollout(*xs, controller=c, grid=mc.time_grid(cfg))[0]

        return mc.defined_metrics(jax.jit(program)(*args))

    fast = run()
    with monkeypatch.context() as m:
        m.setattr(trig, "sincos", lambda x: (jnp.sin(x), jnp.cos(x)))
        libm = run()
    np.testing.assert_array_equal(fast["status"], libm["status"])
    differs = False
    for k in METRIC_NAMES:
        if k == "status":
            continue
        np.testing.assert_allclose(fast[k], libm[k], rtol=1e-9, atol=0, err_msg=k)
        differs |= not np.array_equal(fast[k], libm[k])
    assert differs  # the two engines really are different programs
