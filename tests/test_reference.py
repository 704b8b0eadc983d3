"""Reference derivatives against finite differences of the path's own position function."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ductjax.reference import PATHS


@pytest.mark.parametrize("kind", sorted(PATHS))
def test_reference_derivatives_match_finite_differences(kind):
    path = PATHS[kind]()
    ts = np.linspace(0.5, 40.0, 9)
    h = 1e-4

    def fd(f, t):
        return (f(t + h) - f(t - h)) / (2 * h)

    s = jax.jit(path.sample)
    for t in ts:
        r = s(jnp.float64(t))
        x, y = path.position(jnp.float64(t))
        np.testing.assert_allclose([r.X, r.Y], [x, y], atol=1e-14)
        vx = fd(lambda u: float(path.position(jnp.float64(u))[0]), t)
        vy = fd(lambda u: float(path.position(jnp.float64(u))[1]), t)
        np.testing.assert_allclose(float(r.v), np.hypot(vx, vy), rtol=1e-6)
        np.testing.assert_allclose(float(r.phi), np.arctan2(vy, vx), atol=1e-6)
        np.testing.assert_allclose(float(r.omega), fd(lambda u: float(s(jnp.float64(u)).phi), t),
                                   rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(float(r.dv), fd(lambda u: float(s(jnp.float64(u)).v), t),
                                   rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(float(r.domega),
                                   fd(lambda u: float(s(jnp.float64(u)).omega), t),
                                   rtol=1e-4, atol=1e-8)
