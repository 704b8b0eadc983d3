"""An example of a controller defined outside ductjax: kinematic backstepping with a PI
velocity loop, which feeds no torque forward.

The built-in controllers turn the backstepping velocity command v_c (eq. 13 of
docs/model.md) into torques through the nominal model (computed torque, eq. 9), so their
robustness depends on how wrong that model is. This one has no model to be wrong: it
closes a PI loop on the velocity errors and turns its outputs straight into torques,

    e_v = v_c1 - v,   e_w = v_c2 - omega,   z_k = z_{k-1} + dt (e_v, e_w)
    a   = kv e_v + kiv z_v                 [N m]   (common torque)
    b   = kw e_w + kiw z_w                 [N m]   (differential torque)
    tau_R = a + b,   tau_L = a - b

The integral states carry the rolling resistance and the scrubbing moment that the computed
torque would have fed forward. k1, k2 and k3 are the backstepping gains shared by name with
the built-ins (a study sets them in ``[gains]``); kv, kiv, kw and kiw are this controller's
own gains (``[gains.kinematic_backstepping]``).

Use it in a study file next to this one (the study's folder is put on sys.path):

    [study]
    controllers = ["backstepping", "backstepping_ipd", "kinematic_backstepping:CONTROLLER"]
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from ductjax import ControlInfo, Controller
from ductjax.model.controllers.backstepping import velocity_command
from ductjax.model.tracking import tracking_error


def init(params: Any) -> Any:
    """The integral z = (z_v, z_w) of the velocity errors, zero at t = 0 [m, rad]."""
    return jnp.zeros(2, dtype=jnp.result_type(params.dt))


def step(z: Any, obs: Any, ref: Any, params: Any) -> tuple[Any, Any, Any]:
    g = params.gains
    e = tracking_error(obs, ref)
    vc1, vc2, _, _ = velocity_command(e, ref, g)  # eq. 13: reads k1, k2, k3
    err = jnp.stack([vc1 - obs.v, vc2 - obs.omega])
    z = z + params.dt * err
    a = g.kv * err[0] + g.kiv * z[0]
    b = g.kw * err[1] + g.kiw * z[1]
    return jnp.stack([a + b, a - b]), z, ControlInfo(vc1=vc1, vc2=vc2)


CONTROLLER = Controller(
    name="kinematic_backstepping",
    label="kinematic backstepping + PI",
    init=init,
    step=step,
    gains={"k1": 9.0, "k2": 40.0, "k3": 0.0, "kv": 6.0, "kiv": 60.0, "kw": 2.0, "kiw": 20.0},
)
