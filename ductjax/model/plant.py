"""The true skid-steer robot: shifting CM, smoothed friction, brush disturbance (docs/model.md §2).

Notation (paper's equation numbers; SI units throughout):

    state s = (X, Y, phi, v, omega)    world pose [m, m, rad], forward speed of the CM [m/s],
                                       yaw rate [rad/s]; no lateral slip (eq. 8)
    tau = (tau_R, tau_L)               per-side wheel torques [N m]; the paper's tau_1 is right
    d = (d_R, d_L)                     brush disturbance forces at the wheels [N]
    theta(t) = (pi/2)(1 - cos(2 pi f_arm t + psi_arm))                  arm angle, eq. 10
    dCM(t) = delta_0 + (m_b / m) l_arm cos theta(t)                      lateral CM shift, eq. 10
    W_L = W/2 - dCM, W_R = W/2 + dCM                                     lever arms, eq. 11
    s(x) = tanh(x / eps)                                                 smoothed sgn

    v_R = v + omega W_R,   v_L = v - omega W_L                           side slip speeds
    R_R = mu_x (m g / 2) s(v_R),   R_L = mu_x (m g / 2) s(v_L),   R_x = R_R + R_L      eq. 2
    M_lat = mu_y m g (L/2) s(omega L/2)                                  lateral scrub, eq. 3-4
    M_r = M_lat + W_R R_R - W_L R_L                                      eq. 11

Extensions (off by default; docs/model.md "Extensions"):

    load_transfer:  N_R = m g W_L / W,  N_L = m g W_R / W   (static moment balance about the
                    CM), and R_R = mu_x N_R s(v_R), R_L = mu_x N_L s(v_L) replace the m g / 2
    tau_max:        the plant receives clip(tau, -tau_max, tau_max)

    X' = v cos phi,  Y' = v sin phi,  phi' = omega
    m v'     = (tau_R + tau_L)/r - R_x + d_R + d_L                       eq. 5 projected, 6-9
    I omega' = (W_R tau_R - W_L tau_L)/r - M_r + W_R d_R - W_L d_L

Integration is classical RK4 with the torques and the disturbance held (zero-order hold) and
dCM evaluated at every stage time (docs/model.md §5). The float64 sines and cosines come from
:mod:`ductjax.model.trig` (within 1-2 ulp of libm's, and vectorised: docs/model.md §5).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from ductjax.base.lazyjax import jax, jnp
from ductjax.model import trig
from ductjax.model.params import PlantParams

__all__ = [
    "PlantState",
    "Resistance",
    "arm_angle",
    "cm_shift",
    "smooth_sign",
    "normal_loads",
    "resistance",
    "saturate",
    "at_limit",
    "dynamics",
    "rk4_step",
    "integrate",
    "SUBSTEP_UNROLL",
]


class PlantState(NamedTuple):
    """The plant state; every field a scalar (a [batch] array once vmapped)."""

    X: Any  # [m]
    Y: Any  # [m]
    phi: Any  # [rad]
    v: Any  # [m/s]
    omega: Any  # [rad/s]


class Resistance(NamedTuple):
    """Resistive force and moment at the CM (eqs. 2, 4, 11)."""

    R_R: Any  # right-side rolling resistance [N]
    R_L: Any  # left-side rolling resistance [N]
    R_x: Any  # total longitudinal resistance [N]
    M_r: Any  # resistive yaw moment [N m]


def smooth_sign(x: Any, eps: Any) -> Any:
    """s(x) = tanh(x / eps), the differentiable stand-in for sgn(x) (docs/model.md §2)."""
    return jnp.tanh(x / eps)


def arm_angle(p: PlantParams, t: Any) -> Any:
    """Brush-arm angle theta(t) in [0, pi] [rad] (eq. 10, docs/model.md §2)."""
    return 0.5 * jnp.pi * (1.0 - trig.cos(2.0 * jnp.pi * p.arm_frequency * t + p.arm_phase))


def cm_shift(p: PlantParams, t: Any) -> Any:
    """Lateral CM shift dCM(t) [m], positive towards the left wheels (eq. 10)."""
    return p.cm_offset + (p.tool_mass / p.mass) * p.arm_length * trig.cos(arm_angle(p, t))


def normal_loads(p: PlantParams, W_R: Any, W_L: Any) -> tuple[Any, Any]:
    """(N_R, N_L) [N] from the static moment balance about the CM (load transfer).

    The right wheels carry m g W_L / W and the left m g W_R / W (W_R + W_L = W): the side the
    CM moves towards carries more. With dCM = 0 both are m g / 2 in exact arithmetic.
    """
    weight_per_track = p.mass * p.gravity / p.track
    return weight_per_track * W_L, weight_per_track * W_R


def resistance(
    p: PlantParams, v: Any, omega: Any, *, W_R: Any, W_L: Any, load_transfer: bool = False
) -> Resistance:
    """Rolling resistance and resistive yaw moment at speeds (v, omega) (eqs. 2-4, 11).

    Each side carries the normal load m g / 2, or with ``load_transfer`` (static) the loads
    of :func:`normal_loads`. The lateral scrubbing M_lat is the same either way: it depends
    on the front/rear split of the weight, which a lateral CM shift leaves at half and half.
    The controller calls this with W_R = W_L = W/2, its nominal parameters and no load
    transfer.
    """
    s_R = smooth_sign(v + omega * W_R, p.friction_eps)
    s_L = smooth_sign(v - omega * W_L, p.friction_eps)
    if load_transfer:
        N_R, N_L = normal_loads(p, W_R, W_L)
        R_R = p.mu_x * N_R * s_R
        R_L = p.mu_x * N_L * s_L
    else:
        side_load = 0.5 * p.mu_x * p.mass * p.gravity
        R_R = side_load * s_R
        R_L = side_load * s_L
    half_L = 0.5 * p.length
    M_lat = p.mu_y * p.mass * p.gravity * half_L * smooth_sign(omega * half_L, p.friction_eps)
    return Resistance(R_R=R_R, R_L=R_L, R_x=R_R + R_L, M_r=M_lat + W_R * R_R - W_L * R_L)


def dynamics(p: PlantParams, s: PlantState, tau: Any, *, d: Any, dcm: Any) -> PlantState:
    """Time derivative of the state (docs/model.md §2).

    Args:
        p: the true plant.
        s: the state.
        tau: (tau_R, tau_L) [N m], shape [2].
        d: (d_R, d_L) [N], shape [2].
        dcm: the CM shift at this instant [m].
    """
    tau_R, tau_L = tau[0], tau[1]
    d_R, d_L = d[0], d[1]
    half_W = 0.5 * p.track
    W_R = half_W + dcm
    W_L = half_W - dcm
    res = resistance(p, s.v, s.omega, W_R=W_R, W_L=W_L, load_transfer=p.load_transfer)
    inv_r = 1.0 / p.wheel_radius
    force = (tau_R + tau_L) * inv_r - res.R_x + d_R + d_L
    moment = (W_R * tau_R - W_L * tau_L) * inv_r - res.M_r + W_R * d_R - W_L * d_L
    sin_phi, cos_phi = trig.sincos(s.phi)
    return PlantState(
        X=s.v * cos_phi,
        Y=s.v * sin_phi,
        phi=s.omega,
        v=force / p.mass,
        omega=moment / p.inertia,
    )


def saturate(p: PlantParams, tau: Any) -> Any:
    """The torque the motors apply: tau [2] clipped to [-tau_max, tau_max] [N m].

    ``p.tau_max`` is static: at inf (the default) no clip is traced and tau comes back as is.
    """
    if math.isinf(p.tau_max):
        return tau
    return jnp.clip(tau, -p.tau_max, p.tau_max)


def at_limit(p: PlantParams, tau: Any) -> Any:
    """True if either side of the commanded tau [2] is at or beyond the limit; constant False
    at tau_max = inf, so that ``sat_fraction`` is exactly 0 with saturation off."""
    if math.isinf(p.tau_max):
        return jnp.bool_(False)
    return jnp.any(jnp.abs(tau) >= p.tau_max)


def _axpy(a: Any, x: PlantState, y: PlantState) -> PlantState:
    return PlantState(*(yi + a * xi for xi, yi in zip(x, y)))


def rk4_step(
    p: PlantParams, s: PlantState, tau: Any, *, d: Any, h: Any, dcm: tuple[Any, Any, Any]
) -> PlantState:
    """One classical RK4 step of length h, tau and d held (docs/model.md §5).

    ``dcm`` is the CM shift at the step's start, midpoint and end [m]: it depends on time
    only, so :func:`integrate` evaluates it for all the stage times of a control period at once.
    """
    dcm0, dcm_half, dcm1 = dcm
    k1 = dynamics(p, s, tau, d=d, dcm=dcm0)
    k2 = dynamics(p, _axpy(0.5 * h, k1, s), tau, d=d, dcm=dcm_half)
    k3 = dynamics(p, _axpy(0.5 * h, k2, s), tau, d=d, dcm=dcm_half)
    k4 = dynamics(p, _axpy(h, k3, s), tau, d=d, dcm=dcm1)
    return PlantState(
        *(si + (h / 6.0) * (a + 2.0 * b + 2.0 * c + e) for si, a, b, c, e in zip(s, k1, k2, k3, k4))
    )


#: ``unroll`` of the RK4 substep scan: two substeps per loop iteration ran the paper study
#: 1.15x faster with libm's sin and cos and, with :mod:`ductjax.model.trig`, 1.6x faster than one
#: (docs/performance.md); 1 and 2 give the same forward bits for an even number of
#: substeps (the reverse pass of a gradient differs in the last bit, ~7e-16 relative).
SUBSTEP_UNROLL = 2


def integrate(
    p: PlantParams,
    s: PlantState,
    tau: Any,
    *,
    d: Any,
    t0: Any,
    dt: Any,
    substeps: int,
    unroll: int | bool = SUBSTEP_UNROLL,
) -> PlantState:
    """Advance the state over one control period [t0, t0 + dt) with ``substeps`` RK4 steps."""
    h = dt / substeps
    # The 2 substeps + 1 distinct stage times t0 + j h/2; a step's end is the next one's start.
    times = t0 + (0.5 * h) * jnp.arange(2 * substeps + 1, dtype=jnp.result_type(dt))
    dcm = cm_shift(p, times)
    stages = (dcm[0:-1:2], dcm[1::2], dcm[2::2])

    def body(state, dcm_j):
        return rk4_step(p, state, tau, d=d, h=h, dcm=dcm_j), None

    s, _ = jax.lax.scan(body, s, stages, unroll=unroll)
    return s
