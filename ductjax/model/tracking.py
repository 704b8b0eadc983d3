"""Tracking error in the body frame and its derivative (eq. 12, docs/model.md §4).

    e_x   =  cos phi (X_r - X) + sin phi (Y_r - Y)
    e_y   = -sin phi (X_r - X) + cos phi (Y_r - Y)
    e_phi =  wrap(phi_r - phi) into (-pi, pi]

    e_x'   = -v + omega e_y + v_ref cos e_phi
    e_y'   = -omega e_x + v_ref sin e_phi
    e_phi' =  omega_r - omega

with the measured v and omega (the paper's "x_r'" is v_ref).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from ductjax.base.lazyjax import jnp
from ductjax.model.plant import PlantState
from ductjax.model.reference import RefSample

__all__ = ["TrackingError", "wrap_angle", "tracking_error"]


class TrackingError(NamedTuple):
    """e and e' of eq. 12; scalars."""

    ex: Any  # [m]
    ey: Any  # [m]
    ephi: Any  # [rad]
    dex: Any  # [m/s]
    dey: Any  # [m/s]
    dephi: Any  # [rad/s]


def wrap_angle(a: Any) -> Any:
    """a wrapped into (-pi, pi] [rad].

    ``ceil`` has a zero derivative, so d wrap(a)/da = 1 everywhere, the wrap point included.
    """
    two_pi = 2.0 * jnp.pi
    return a - two_pi * jnp.ceil((a - jnp.pi) / two_pi)


def tracking_error(s: PlantState, ref: RefSample) -> TrackingError:
    """The body-frame tracking error and its derivative at the measured state (eq. 12)."""
    c, sn = jnp.cos(s.phi), jnp.sin(s.phi)
    dX, dY = ref.X - s.X, ref.Y - s.Y
    ex = c * dX + sn * dY
    ey = -sn * dX + c * dY
    ephi = wrap_angle(ref.phi - s.phi)
    return TrackingError(
        ex=ex,
        ey=ey,
        ephi=ephi,
        dex=-s.v + s.omega * ey + ref.v * jnp.cos(ephi),
        dey=-s.omega * ex + ref.v * jnp.sin(ephi),
        dephi=ref.omega - s.omega,
    )
