"""The closed loop written once for the NumPy, numba and scipy peers.

Notation is that of :mod:`ductjax.model.plant` and :mod:`ductjax.model.controllers.backstepping` (docs/model.md §2,
§4). Every function here is written with NumPy functions and tuples only, so that the same
source runs on [batch] arrays (the NumPy port), on Python floats (the scipy port) and, each
function wrapped in ``numba.njit``, on scalars in compiled code (the numba port). Build the
functions with :func:`build`, passing the wrapper (``lambda f: f`` for plain Python).

The reference is the paper's sine (docs/model.md §3) with its derivatives written out:

    x = v_r t,  y = A sin(w t),  w = 2 pi / P
    x' = v_r,   y' = A w cos(w t),   y'' = -A w^2 sin(w t),   y''' = -A w^3 cos(w t)
    (x'' = x''' = 0, so cross = x' y'' and dot = y' y'')

A bench *spec* is a plain dict that the harness builds from a resolved study (keys ``plant``,
``gains``, ``reference``, ``dt``, ``substeps``, ``n_steps``, ``batch``); :func:`pack` turns it
into the named tuples these functions take.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "Plant",
    "Gains",
    "Sine",
    "Packed",
    "pack",
    "phases",
    "build",
    "finalize",
    "METRIC_NAMES",
    "N_ACC",
]

#: the metrics of docs/model.md §7 that the peers reproduce, in the order of
#: ``ductjax.model.metrics.METRICS`` (this package imports no ductjax): a metric declared there
#: later is compared by the bench where both sides have it, with no edit here
METRIC_NAMES = (
    "pos_rms",
    "pos_max",
    "pos_ss",
    "pos_final",
    "heading_rms",
    "vel_rms",
    "omega_rms",
    "effort",
    "tau_peak",
    "sat_fraction",
    "status",
)
#: running sums: sum e_pos^2, max e_pos, sum e_pos (t >= 2T/3), last e_pos, sum e_phi^2,
#: sum (v_c1 - v)^2, sum (v_c2 - omega)^2, sum (tau_R^2 + tau_L^2), max |tau|
N_ACC = 9
DIVERGENCE_LIMIT = 1.0  # [m], as ductjax.model.metrics
STATUS_OK, STATUS_NONFINITE, STATUS_DIVERGED = 0, 1, 2  # as ductjax.model.metrics


class Plant(NamedTuple):
    """The robot's parameters as floats (docs/model.md §6 names); the arm phase is per trajectory."""

    length: float
    track: float
    wheel_radius: float
    mass: float
    inertia: float
    tool_mass: float
    arm_length: float
    mu_x: float
    mu_y: float
    gravity: float
    friction_eps: float
    arm_frequency: float
    cm_offset: float


class Gains(NamedTuple):
    k1: float
    k2: float
    k3: float
    k4: float


class Sine(NamedTuple):
    speed: float  # v_r [m/s]
    amplitude: float  # A [m]
    period: float  # P [s]


class Packed(NamedTuple):
    plant: Plant  # the true robot (the CM shift is modelled; no disturbance)
    model: Plant  # the controller's nominal model (the same values; it ignores the CM shift)
    gains: Gains
    sine: Sine
    dt: float
    substeps: int
    n_steps: int
    batch: int


def pack(spec: dict[str, Any]) -> Packed:
    """The named tuples of a bench spec (floats, so numba sees one type per field)."""
    plant = Plant(**{f: float(spec["plant"][f]) for f in Plant._fields})
    return Packed(
        plant=plant,
        model=plant,
        gains=Gains(**{f: float(spec["gains"][f]) for f in Gains._fields}),
        sine=Sine(**{f: float(spec["reference"][f]) for f in Sine._fields}),
        dt=float(spec["dt"]),
        substeps=int(spec["substeps"]),
        n_steps=int(spec["n_steps"]),
        batch=int(spec["batch"]),
    )


def phases(batch: int) -> np.ndarray:
    """Arm phase psi_arm of trajectory i: 2 pi i / batch [rad], shape [batch]."""
    return 2.0 * math.pi * np.arange(batch, dtype=np.float64) / batch


class Model(NamedTuple):
    cm_shift: Callable
    dynamics: Callable
    rk4_step: Callable
    reference: Callable
    initial_state: Callable
    control: Callable
    accumulate: Callable


def build(jit: Callable[[Callable], Callable]) -> Model:
    """The closed-loop functions, each wrapped by ``jit``. They call one another through this
    closure, so that numba compiles each callee too."""

    @jit
    def smooth_sign(x, eps):
        return np.tanh(x / eps)

    @jit
    def cm_shift(p, psi, t):
        """dCM(t) [m] with arm phase psi (eq. 10)."""
        theta = 0.5 * np.pi * (1.0 - np.cos(2.0 * np.pi * p.arm_frequency * t + psi))
        return p.cm_offset + (p.tool_mass / p.mass) * p.arm_length * np.cos(theta)

    @jit
    def resistance(p, v, omega, W_R, W_L):
        """(R_x, M_r) of eqs. 2-4, 11."""
        side_load = 0.5 * p.mu_x * p.mass * p.gravity
        R_R = side_load * smooth_sign(v + omega * W_R, p.friction_eps)
        R_L = side_load * smooth_sign(v - omega * W_L, p.friction_eps)
        half_L = 0.5 * p.length
        M_lat = p.mu_y * p.mass * p.gravity * half_L * smooth_sign(omega * half_L, p.friction_eps)
        return R_R + R_L, M_lat + W_R * R_R - W_L * R_L

    @jit
    def dynamics(p, s, tau_R, tau_L, dcm):
        """s' for s = (X, Y, phi, v, omega), no disturbance (docs/model.md §2)."""
        X, Y, phi, v, omega = s
        half_W = 0.5 * p.track
        W_R = half_W + dcm
        W_L = half_W - dcm
        R_x, M_r = resistance(p, v, omega, W_R, W_L)
        inv_r = 1.0 / p.wheel_radius
        force = (tau_R + tau_L) * inv_r - R_x
        moment = (W_R * tau_R - W_L * tau_L) * inv_r - M_r
        return (v * np.cos(phi), v * np.sin(phi), omega, force / p.mass, moment / p.inertia)

    @jit
    def rk4_step(p, psi, s, tau_R, tau_L, t, h):
        """One classical RK4 step from t, torques held, dCM at each stage time (docs/model.md §5)."""
        X, Y, phi, v, omega = s
        dcm_half = cm_shift(p, psi, t + 0.5 * h)
        a = dynamics(p, s, tau_R, tau_L, cm_shift(p, psi, t))
        hh = 0.5 * h
        b = dynamics(
            p,
            (X + hh * a[0], Y + hh * a[1], phi + hh * a[2], v + hh * a[3], omega + hh * a[4]),
            tau_R,
            tau_L,
            dcm_half,
        )
        c = dynamics(
            p,
            (X + hh * b[0], Y + hh * b[1], phi + hh * b[2], v + hh * b[3], omega + hh * b[4]),
            tau_R,
            tau_L,
            dcm_half,
        )
        d = dynamics(
            p,
            (X + h * c[0], Y + h * c[1], phi + h * c[2], v + h * c[3], omega + h * c[4]),
            tau_R,
            tau_L,
            cm_shift(p, psi, t + h),
        )
        w = h / 6.0
        return (
            X + w * (a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0]),
            Y + w * (a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1]),
            phi + w * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2]),
            v + w * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3]),
            omega + w * (a[4] + 2.0 * b[4] + 2.0 * c[4] + d[4]),
        )

    @jit
    def reference(r, t):
        """(X_r, Y_r, phi_r, v_ref, omega_r, v_ref', omega_r') of the paper sine at t."""
        w = 2.0 * np.pi / r.period
        sn, cs = np.sin(w * t), np.cos(w * t)
        dx = r.speed
        dy = r.amplitude * w * cs
        ddy = -r.amplitude * w * w * sn
        dddy = -r.amplitude * w * w * w * cs
        speed2 = dx * dx + dy * dy
        speed = np.sqrt(speed2)
        cross = dx * ddy
        dot = dy * ddy
        return (
            r.speed * t,
            r.amplitude * sn,
            np.arctan2(dy, dx),
            speed,
            cross / speed2,
            dot / speed,
            dx * dddy / speed2 - 2.0 * cross * dot / (speed2 * speed2),
        )

    @jit
    def initial_state(r):
        """On the reference at t = 0 (docs/model.md §5)."""
        ref = reference(r, 0.0)
        return (ref[0], ref[1], ref[2], ref[3], ref[4])

    @jit
    def control(c, g, s, ref):
        """Backstepping with computed torque (eqs. 12-14, 9) by the nominal model ``c``.

        Returns (tau_R, tau_L, e_x, e_y, e_phi, v_c1, v_c2)."""
        X, Y, phi, v, omega = s
        Xr, Yr, phir, vr, wr, dvr, dwr = ref
        cp, sp = np.cos(phi), np.sin(phi)
        dX, dY = Xr - X, Yr - Y
        ex = cp * dX + sp * dY
        ey = -sp * dX + cp * dY
        a = phir - phi
        ephi = a - 2.0 * np.pi * np.ceil((a - np.pi) / (2.0 * np.pi))
        ce, se = np.cos(ephi), np.sin(ephi)
        dex = -v + omega * ey + vr * ce
        dey = -omega * ex + vr * se
        dephi = wr - omega
        vc1 = vr * ce + g.k1 * ex
        vc2 = wr + g.k2 * vr * ey + g.k3 * vr * se
        dvc1 = dvr * ce - vr * se * dephi + g.k1 * dex
        dvc2 = dwr + g.k2 * (dvr * ey + vr * dey) + g.k3 * (dvr * se + vr * ce * dephi)
        u1 = dvc1 + g.k4 * (vc1 - v)
        u2 = dvc2 + g.k4 * (vc2 - omega)
        half_W = 0.5 * c.track
        R_x, M_r = resistance(c, v, omega, half_W, half_W)
        ta = 0.5 * c.wheel_radius * (c.mass * u1 + R_x)
        tb = (c.wheel_radius / c.track) * (c.inertia * u2 + M_r)
        return ta + tb, ta - tb, ex, ey, ephi, vc1, vc2

    @jit
    def accumulate(acc, in_ss, e_pos, ephi, ev, ew, tau_R, tau_L):
        """Add one control step to the running sums; ``in_ss``: t_k >= 2T/3 (a bool)."""
        return (
            acc[0] + e_pos * e_pos,
            np.maximum(acc[1], e_pos),
            acc[2] + (e_pos if in_ss else 0.0 * e_pos),
            e_pos,
            acc[4] + ephi * ephi,
            acc[5] + ev * ev,
            acc[6] + ew * ew,
            acc[7] + tau_R * tau_R + tau_L * tau_L,
            np.maximum(acc[8], np.maximum(np.abs(tau_R), np.abs(tau_L))),
        )

    return Model(
        cm_shift=cm_shift,
        dynamics=dynamics,
        rk4_step=rk4_step,
        reference=reference,
        initial_state=initial_state,
        control=control,
        accumulate=accumulate,
    )


def finalize(acc: np.ndarray, status: np.ndarray, n_steps: int, dt: float) -> dict[str, np.ndarray]:
    """docs/model.md §7 metrics from the running sums ``acc`` [batch, N_ACC] and ``status``."""
    n = float(n_steps)
    n_ss = float(n_steps - (-(-2 * n_steps // 3)))  # the window t_k >= 2T/3 is 3k >= 2N
    with np.errstate(invalid="ignore", divide="ignore"):  # n_ss = 0 in a warm-up run
        pos_ss = acc[:, 2] / n_ss
    return {
        "pos_rms": np.sqrt(acc[:, 0] / n),
        "pos_max": acc[:, 1],
        "pos_ss": pos_ss,
        "pos_final": acc[:, 3],
        "heading_rms": np.sqrt(acc[:, 4] / n),
        "vel_rms": np.sqrt(acc[:, 5] / n),
        "omega_rms": np.sqrt(acc[:, 6] / n),
        "effort": acc[:, 7] * dt,
        "tau_peak": acc[:, 8],
        # the bench loop has no torque limit (tau_max = inf), so never at it
        "sat_fraction": np.zeros_like(acc[:, 8]),
        "status": np.asarray(status, np.int8),
    }
