"""Per-trajectory metrics (docs/model.md §7), accumulated in the scan carry so that no trajectory is kept.

Each metric is taken over the control steps k = 0..N-1 with e_pos = sqrt(e_x^2 + e_y^2),
on the true state (not the controller's noisy measurement) and the *applied* torque, i.e.
after the motor saturation clip (so tau_peak <= tau_max):

    pos_rms     sqrt(mean e_pos^2)                       [m]
    pos_max     max e_pos                                [m]
    pos_ss      mean e_pos over t_k >= 2T/3              [m]
    pos_final   e_pos at k = N-1                         [m]
    heading_rms sqrt(mean e_phi^2)                       [rad]
    vel_rms     sqrt(mean (v_c1 - v)^2)                  [m/s]
    omega_rms   sqrt(mean (v_c2 - omega)^2)              [rad/s]
    effort      sum (tau_R^2 + tau_L^2) dt               [N^2 m^2 s]
    tau_peak    max_k max(|tau_R|, |tau_L|)              [N m]
    sat_fraction  share of samples with |tau_R| or |tau_L| at tau_max   [-]
    status      0 ok, 1 a non-finite value, 2 diverged (e_pos > 1 m)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

__all__ = [
    "METRIC_NAMES",
    "METRIC_UNITS",
    "STATUS_OK",
    "STATUS_NONFINITE",
    "STATUS_DIVERGED",
    "DIVERGENCE_LIMIT",
    "Accumulator",
    "Metrics",
    "accumulator_init",
    "accumulate",
    "finalize",
    "ss_start",
    "safe_sqrt",
]

STATUS_OK, STATUS_NONFINITE, STATUS_DIVERGED = 0, 1, 2
DIVERGENCE_LIMIT = 1.0  # e_pos above this [m] marks a trajectory as diverged


class Metrics(NamedTuple):
    """The metrics of docs/model.md §7 of one trajectory; scalars ([batch] once vmapped)."""

    pos_rms: Any
    pos_max: Any
    pos_ss: Any
    pos_final: Any
    heading_rms: Any
    vel_rms: Any
    omega_rms: Any
    effort: Any
    tau_peak: Any
    sat_fraction: Any
    status: Any


METRIC_NAMES: tuple[str, ...] = Metrics._fields
METRIC_UNITS: dict[str, str] = {
    "pos_rms": "m",
    "pos_max": "m",
    "pos_ss": "m",
    "pos_final": "m",
    "heading_rms": "rad",
    "vel_rms": "m/s",
    "omega_rms": "rad/s",
    "effort": "N^2 m^2 s",
    "tau_peak": "N m",
    "sat_fraction": "1",
    "status": "",
}


class Accumulator(NamedTuple):
    """Running sums over the control steps."""

    sum_pos2: Any
    max_pos: Any
    sum_pos_ss: Any
    final_pos: Any
    sum_phi2: Any
    sum_ev2: Any
    sum_ew2: Any
    sum_tau2: Any
    tau_peak: Any
    n_sat: Any  # number of samples at the torque limit
    status: Any  # int8


def safe_sqrt(x: Any) -> Any:
    """sqrt(x) with derivative 0 instead of inf at x = 0; the value is unchanged everywhere.

    e_pos is exactly 0 at t = 0 (the robot starts on the reference, docs/model.md §5), and
    d sqrt/dx = inf there turns the zero tangent or cotangent into 0 * inf = NaN (the
    "double where" trick, JAX FAQ "gradients contain NaN where using where").
    """
    zero = x == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, x)))


def ss_start(n_steps: int) -> int:
    """First k of the steady-state window t_k >= 2T/3, i.e. 3k >= 2N (exact in integers)."""
    return -(-2 * n_steps // 3)


def accumulator_init(dtype: Any) -> Accumulator:
    z = jnp.zeros((), dtype)
    return Accumulator(z, z, z, z, z, z, z, z, z, z, jnp.int8(STATUS_OK))


def accumulate(
    acc: Accumulator,
    k: Any,
    e_pos: Any,
    ephi: Any,
    ev: Any,
    ew: Any,
    tau: Any,
    n_steps: int,
    saturated: Any = False,
) -> Accumulator:
    """Add control step k. ``tau`` [2] is the applied torque, ``saturated`` whether either
    side was at the limit; ``n_steps`` (N) is static."""
    in_ss = 3 * k >= 2 * n_steps
    return acc._replace(
        sum_pos2=acc.sum_pos2 + e_pos * e_pos,
        max_pos=jnp.maximum(acc.max_pos, e_pos),
        sum_pos_ss=acc.sum_pos_ss + jnp.where(in_ss, e_pos, 0.0),
        final_pos=e_pos,
        sum_phi2=acc.sum_phi2 + ephi * ephi,
        sum_ev2=acc.sum_ev2 + ev * ev,
        sum_ew2=acc.sum_ew2 + ew * ew,
        sum_tau2=acc.sum_tau2 + tau[0] * tau[0] + tau[1] * tau[1],
        tau_peak=jnp.maximum(acc.tau_peak, jnp.max(jnp.abs(tau))),
        n_sat=acc.n_sat + jnp.where(saturated, 1.0, 0.0),
    )


def finalize(acc: Accumulator, n_steps: int, dt: Any) -> Metrics:
    """Metrics from the sums over N = ``n_steps`` samples of period ``dt`` [s]."""
    n = float(n_steps)
    n_ss = float(n_steps - ss_start(n_steps))
    return Metrics(
        pos_rms=safe_sqrt(acc.sum_pos2 / n),
        pos_max=acc.max_pos,
        pos_ss=acc.sum_pos_ss / n_ss,
        pos_final=acc.final_pos,
        heading_rms=safe_sqrt(acc.sum_phi2 / n),
        vel_rms=safe_sqrt(acc.sum_ev2 / n),
        omega_rms=safe_sqrt(acc.sum_ew2 / n),
        effort=acc.sum_tau2 * dt,
        tau_peak=acc.tau_peak,
        sat_fraction=acc.n_sat / n,
        status=acc.status,
    )
