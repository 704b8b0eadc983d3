"""Backstepping plus the discrete I-PD of eqs. 15-16, exactly as printed (docs/model.md §4).

On e_k = (e_x, e_y) at each sample, with beta = Td / (dt + eta Td):

    Delta d_k = (eta beta - 1) d_{k-1} + beta (e_k - e_{k-1})
    d_k       = d_{k-1} + Delta d_k
    Delta u_k = kp [ (e_k - e_{k-1}) + (dt / Ti) e_k + Delta d_k ]
    u_PID,k   = u_PID,k-1 + Delta u_k

starting from e_{-1} = e_0 and d_{-1} = u_PID,-1 = 0. The combined input is u' = u + u_PID
(eq. 16): the e_x component drives the linear channel and e_y the angular one.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from ductjax.base.lazyjax import jnp
from ductjax.model.controllers.backstepping import backstepping, backstepping_input, computed_torque
from ductjax.model.controllers.base import Controller
from ductjax.model.params import ControllerParams, Gains, GainSet
from ductjax.model.plant import PlantState
from ductjax.model.reference import RefSample

__all__ = ["IPDState", "ipd_init", "ipd_update", "backstepping_ipd"]


class IPDState(NamedTuple):
    """I-PD memory; every field has shape [2] (the e_x and e_y channels)."""

    e_prev: Any  # e_{k-1} [m]
    d_prev: Any  # d_{k-1}
    u_prev: Any  # u_PID,k-1
    started: Any  # False before the first sample, so that e_{-1} = e_0


def ipd_init(params: ControllerParams) -> IPDState:
    zero = jnp.zeros(2, dtype=jnp.result_type(params.dt))
    return IPDState(e_prev=zero, d_prev=zero, u_prev=zero, started=jnp.bool_(False))


def ipd_update(state: IPDState, e: Any, g: GainSet, *, dt: Any) -> tuple[Any, IPDState]:
    """One sample of eq. 15. ``e`` has shape [2]; returns (u_PID,k, new state)."""
    e_prev = jnp.where(state.started, state.e_prev, e)
    de = e - e_prev
    beta = g.Td / (dt + g.eta * g.Td)
    delta_d = (g.eta * beta - 1.0) * state.d_prev + beta * de
    delta_u = g.kp * (de + (dt / g.Ti) * e + delta_d)
    u = state.u_prev + delta_u
    return u, IPDState(e_prev=e, d_prev=state.d_prev + delta_d, u_prev=u, started=jnp.bool_(True))


def _step(cstate: IPDState, obs: PlantState, ref: RefSample, params: ControllerParams):
    u, info, e = backstepping_input(obs, ref, params.gains)
    u_pid, cstate = ipd_update(cstate, jnp.stack([e.ex, e.ey]), params.gains, dt=params.dt)
    return computed_torque(params.model, obs, u + u_pid), cstate, info


backstepping_ipd = Controller(
    name="backstepping_ipd",
    label="backstepping + I-PD",
    init=ipd_init,
    step=_step,
    gains=backstepping.gains | {k: getattr(Gains(), k) for k in ("kp", "Ti", "Td", "eta")},
)
