"""Reference paths (spec §3).

A path is a frozen pytree with a ``position(t) -> (x_r, y_r)`` method [m]. Heading, speed, yaw
rate and their time derivatives follow from it exactly, through nested ``jax.jvp`` (no finite
differences):

    phi_r = atan2(y', x'),   v_ref = |p'|,   omega_r = (x' y'' - y' x'') / |p'|^2
    v_ref' = (p' . p'') / |p'|
    omega_r' = (x' y''' - y' x''') / |p'|^2 - 2 (x' y'' - y' x'') (p' . p'') / |p'|^4

A path that needs v_ref = 0 (a pivot turn) overrides ``sample`` and supplies phi_r and omega_r
itself. Adding a path is adding one class here and one entry in :data:`PATHS`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["RefSample", "PaperSine", "PATHS", "sample_from_position"]


class RefSample(NamedTuple):
    """The reference at one time t; every field is a scalar."""

    X: Any  # X_r [m]
    Y: Any  # Y_r [m]
    phi: Any  # phi_r [rad]
    v: Any  # v_ref [m/s]
    omega: Any  # omega_r [rad/s]
    dv: Any  # d v_ref / dt [m/s^2]
    domega: Any  # d omega_r / dt [rad/s^2]


def _derivatives(position: Callable[[Any], Any], t: Any) -> tuple[Any, Any, Any, Any]:
    """p, p', p'', p''' of a position function at t, by nested forward-mode differentiation."""
    one = jnp.ones_like(t)

    def d1(s):
        return jax.jvp(position, (s,), (one,))

    def d2(s):
        return jax.jvp(lambda u: d1(u)[1], (s,), (one,))

    def d3(s):
        return jax.jvp(lambda u: d2(u)[1], (s,), (one,))

    p, dp = d1(t)
    _, ddp = d2(t)
    _, dddp = d3(t)
    return p, dp, ddp, dddp


def sample_from_position(position: Callable[[Any], Any], t: Any) -> RefSample:
    """The full reference at t from a position function p_r(t) -> (x, y) (spec §3)."""
    (x, y), (dx, dy), (ddx, ddy), (dddx, dddy) = _derivatives(
        lambda s: jnp.stack(position(s)), t
    )
    speed2 = dx * dx + dy * dy
    speed = jnp.sqrt(speed2)
    cross = dx * ddy - dy * ddx
    dot = dx * ddx + dy * ddy
    return RefSample(
        X=x,
        Y=y,
        phi=jnp.arctan2(dy, dx),
        v=speed,
        omega=cross / speed2,
        dv=dot / speed,
        domega=(dx * dddy - dy * dddx) / speed2 - 2.0 * cross * dot / (speed2 * speed2),
    )


def _pytree(cls: type) -> type:
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in dataclasses.fields(cls)], meta_fields=[]
    )


@_pytree
class PaperSine:
    """The paper's path (§3): p_r(t) = (v_r t, A sin(2 pi t / P))."""

    speed: Any = 0.1  # v_r [m/s]
    amplitude: Any = 0.5  # A [m]
    period: Any = 60.0  # P [s]

    def position(self, t: Any) -> tuple[Any, Any]:
        return self.speed * t, self.amplitude * jnp.sin(2.0 * jnp.pi * t / self.period)

    def sample(self, t: Any) -> RefSample:
        return sample_from_position(self.position, t)


#: ``[reference] kind`` -> path class. The other keys of ``[reference]`` are its fields.
PATHS: dict[str, type] = {"paper_sine": PaperSine}
