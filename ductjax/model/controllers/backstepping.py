"""Backstepping kinematic controller with computed torque (eqs. 9, 13, 14; docs/model.md §4).

    v_c1  = v_ref cos e_phi + k1 e_x                                           eq. 13
    v_c2  = omega_r + k2 v_ref e_y + k3 v_ref sin e_phi
    v_c1' = v_ref' cos e_phi - v_ref sin e_phi e_phi' + k1 e_x'
    v_c2' = omega_r' + k2 (v_ref' e_y + v_ref e_y') + k3 (v_ref' sin e_phi + v_ref cos e_phi e_phi')
    u     = v_c' + k4 (v_c - (v, omega))                                        eq. 14

Computed torque (eq. 9 with S^T M S' = 0 and S^T F = (R_x, M_r)), evaluated with the
controller's nominal model at the measured (v, omega) and W_R = W_L = W/2:

    a = (r/2)(m u_1 + R_x),   b = (r/W)(I u_2 + M_r),   tau_R = a + b,   tau_L = a - b
"""

from __future__ import annotations

from typing import Any

from ductjax.base.lazyjax import jnp
from ductjax.model.controllers.base import ControlInfo, Controller
from ductjax.model.params import ControllerParams, Gains, GainSet, PlantParams
from ductjax.model.plant import PlantState, resistance
from ductjax.model.reference import RefSample
from ductjax.model.tracking import TrackingError, tracking_error

__all__ = ["velocity_command", "backstepping_input", "computed_torque", "backstepping"]


def velocity_command(e: TrackingError, ref: RefSample, g: GainSet) -> tuple[Any, Any, Any, Any]:
    """(v_c1, v_c2, v_c1', v_c2') of eq. 13 [m/s, rad/s, m/s^2, rad/s^2]."""
    ce, se = jnp.cos(e.ephi), jnp.sin(e.ephi)
    vc1 = ref.v * ce + g.k1 * e.ex
    vc2 = ref.omega + g.k2 * ref.v * e.ey + g.k3 * ref.v * se
    dvc1 = ref.dv * ce - ref.v * se * e.dephi + g.k1 * e.dex
    dvc2 = (
        ref.domega
        + g.k2 * (ref.dv * e.ey + ref.v * e.dey)
        + g.k3 * (ref.dv * se + ref.v * ce * e.dephi)
    )
    return vc1, vc2, dvc1, dvc2


def backstepping_input(
    obs: PlantState, ref: RefSample, g: GainSet
) -> tuple[Any, ControlInfo, TrackingError]:
    """u of eq. 14, shape [2] [m/s^2, rad/s^2], with the command and the tracking error."""
    e = tracking_error(obs, ref)
    vc1, vc2, dvc1, dvc2 = velocity_command(e, ref, g)
    u = jnp.stack([dvc1 + g.k4 * (vc1 - obs.v), dvc2 + g.k4 * (vc2 - obs.omega)])
    return u, ControlInfo(vc1=vc1, vc2=vc2), e


def computed_torque(model: PlantParams, obs: PlantState, u: Any) -> Any:
    """(tau_R, tau_L) [N m] from the input u [2] by the nominal model (eq. 9)."""
    half_W = 0.5 * model.track
    res = resistance(model, obs.v, obs.omega, W_R=half_W, W_L=half_W)
    a = 0.5 * model.wheel_radius * (model.mass * u[0] + res.R_x)
    b = (model.wheel_radius / model.track) * (model.inertia * u[1] + res.M_r)
    return jnp.stack([a + b, a - b])


def _init(params: ControllerParams) -> tuple[()]:
    return ()


def _step(cstate: tuple[()], obs: PlantState, ref: RefSample, params: ControllerParams):
    u, info, _ = backstepping_input(obs, ref, params.gains)
    return computed_torque(params.model, obs, u), cstate, info


backstepping = Controller(
    name="backstepping",
    label="backstepping",
    init=_init,
    step=_step,
    gains={k: getattr(Gains(), k) for k in ("k1", "k2", "k3", "k4")},  # docs/model.md defaults
)
