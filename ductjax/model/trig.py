"""sin and cos of the same float64 angle from one range reduction, in plain vectorisable
arithmetic (docs/model.md §5, "Sine and cosine").

XLA's CPU backend evaluates a float64 ``sin`` or ``cos`` as a call per element (about 20 ns
each, measured: docs/performance.md), and the plant needs four of each per RK4 step plus two
cosines per stage time for the CM shift: they were most of the engine's time. Here the angle
is reduced to r in [-pi/4, pi/4] with x = n pi/2 + r (Cody-Waite, pi/2 in three parts of 33,
33 and 53 bits, so n pi/2 is exact for |n| < 2^20), and sin r, cos r come from fdlibm's
minimax polynomials (``__kernel_sin``, ``__kernel_cos``, as in musl), both of which XLA fuses
and vectorises with the rest of the step.

Accuracy (tests/test_trig.py, against NumPy's libm): within 1 ulp for |x| <= 10 and 2 ulp
for |x| < 10^5, which covers every angle of the model (the heading, and the arm's
2 pi f t + psi up to f t ~ 10^4). The derivative is exact in the same sense: d sin = cos dx,
d cos = -sin dx (a ``custom_jvp``; the polynomials' own derivatives are not used).

float32 (and any other dtype) uses ``jnp.sin`` and ``jnp.cos`` unchanged: the split of pi/2
above is exact in float64 only.
"""

from __future__ import annotations

from typing import Any

from ductjax.base import lazyjax
from ductjax.base.lazyjax import jax, jnp

__all__ = ["sincos", "sin", "cos"]

# fdlibm k_sin.c / k_cos.c: minimax on [-pi/4, pi/4].
_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10
_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11
# fdlibm e_rem_pio2.c: 2/pi, and pi/2 = _PIO2_1 + _PIO2_2 + _PIO2_2T (33 + 33 + 53 bits).
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_2T = 2.02226624879595063154e-21


def _kernel_sin(r: Any, z: Any) -> Any:
    w = z * z
    p = _S2 + z * (_S3 + z * _S4) + z * w * (_S5 + z * _S6)
    return r + (z * r) * (_S1 + z * p)


def _kernel_cos(z: Any) -> Any:
    w = z * z
    p = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
    half = 0.5 * z
    one_minus = 1.0 - half
    # (1 - one_minus) - half recovers the rounding error of 1 - z/2 (fdlibm's trick).
    return one_minus + (((1.0 - one_minus) - half) + z * p)


def sincos(x: Any) -> tuple[Any, Any]:
    """(sin x, cos x), elementwise, same shape and dtype as x [rad].

    A non-finite x gives NaN for both, as ``jnp.sin`` does. Once JAX is imported, the
    module's ``sincos`` is this function as a ``jax.custom_jvp`` with the derivative
    (cos x, -sin x) (:func:`_with_derivative`); read it as ``trig.sincos``.
    """
    if jnp.result_type(x) != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    n = jnp.round(x * _INV_PIO2)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_2T
    z = r * r
    s, c = _kernel_sin(r, z), _kernel_cos(z)
    # The quadrant n mod 4 (two's complement & 3 is the mod for negative n too); a NaN n
    # gives some quadrant, and s, c are NaN already.
    q = jnp.where(jnp.isfinite(n), n, 0.0).astype(jnp.int32) & 3
    sin_x = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos_x = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin_x, cos_x


def _sincos_jvp(primals: tuple, tangents: tuple) -> tuple:
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def _with_derivative() -> None:
    # jax.custom_jvp is made when JAX is imported, not at this module's import: the model
    # imports JAX when it first computes (ductjax.base.lazyjax)
    global sincos
    if isinstance(sincos, jax.custom_jvp):  # made already (this module reloaded)
        return
    rule = jax.custom_jvp(sincos)
    rule.defjvp(_sincos_jvp)
    sincos = rule


lazyjax.when_imported(_with_derivative)


def sin(x: Any) -> Any:
    """sin x [rad -> 1], see :func:`sincos`."""
    return sincos(x)[0]


def cos(x: Any) -> Any:
    """cos x [rad -> 1], see :func:`sincos`."""
    return sincos(x)[1]
