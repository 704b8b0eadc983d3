"""One closed-loop trajectory as a ``lax.scan`` over control periods (docs/model.md §4-5, §7).

A control step is a short list of pure stages:

    reference(t_k) -> measure -> controller.step -> saturate -> metrics -> integrate
    over [t_k, t_k + dt)

``measure`` adds the sensor noise (``ductjax.model.sensor``; the identity when it is off) and
``saturate`` clips the torque to the motor limit (``plant.saturate``; the identity at
tau_max = inf). The controller sees the measurement; the metrics, the recorded signals and
the plant use the true state and the applied (clipped) torque.

The scan is nested: an outer scan over the K kept steps and an inner scan over the
``trace_every`` control steps between them, so only decimated signals ever leave the loop.
Batching (``vmap``) and compilation (``jit``) happen outside, in :mod:`ductjax.engine.montecarlo`.

A trajectory that diverges (e_pos > 1 m) or goes non-finite gets its status (docs/model.md §7) and its
state is frozen from then on, so its metrics stay finite and the batch carries on.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ductjax.base.jaxsetup import require_x64
from ductjax.model import metrics as M
from ductjax.model.controllers.base import Controller
from ductjax.model.disturbance import brush_force
from ductjax.model.params import ControllerParams, PlantParams, SensorParams, TimeGrid
from ductjax.model.plant import SUBSTEP_UNROLL, PlantState, at_limit, cm_shift, integrate, saturate
from ductjax.model.sensor import measure, noise_key
from ductjax.model.signals import Step, evaluate
from ductjax.model.tracking import tracking_error

__all__ = ["Signals", "SIGNAL_NAMES", "SIGNAL_UNITS", "initial_state", "rollout", "e_pos_only"]


class Signals(NamedTuple):
    """The recorded signals at one kept control step k (docs/results-format.md ``/nominal``)."""

    t: Any  # t_k [s]
    X: Any  # [m]
    Y: Any  # [m]
    phi: Any  # [rad]
    v: Any  # [m/s]
    omega: Any  # [rad/s]
    Xr: Any  # [m]
    Yr: Any  # [m]
    phir: Any  # [rad]
    ex: Any  # [m]
    ey: Any  # [m]
    ephi: Any  # [rad]
    ev: Any  # v_c1 - v [m/s]
    eomega: Any  # v_c2 - omega [rad/s]
    tau_R: Any  # torque applied from t_k on, after saturation [N m]
    tau_L: Any  # [N m]
    dcm: Any  # CM shift [m]


SIGNAL_NAMES: tuple[str, ...] = Signals._fields
SIGNAL_UNITS: dict[str, str] = {
    "t": "s",
    "X": "m",
    "Y": "m",
    "phi": "rad",
    "v": "m/s",
    "omega": "rad/s",
    "Xr": "m",
    "Yr": "m",
    "phir": "rad",
    "ex": "m",
    "ey": "m",
    "ephi": "rad",
    "ev": "m/s",
    "eomega": "rad/s",
    "tau_R": "N m",
    "tau_L": "N m",
    "dcm": "m",
}


def e_pos_only(s: Signals) -> Any:
    """An ``observe`` function that keeps only e_pos [m] as float32 (docs/results-format.md ``/errors``)."""
    return jnp.sqrt(s.ex * s.ex + s.ey * s.ey).astype(jnp.float32)


def initial_state(path: Any, dtype: Any = None) -> PlantState:
    """On the reference at t = 0: (X_r, Y_r, phi_r, v_ref, omega_r) (docs/model.md §5)."""
    ref = path.sample(jnp.zeros((), dtype))
    return PlantState(X=ref.X, Y=ref.Y, phi=ref.phi, v=ref.v, omega=ref.omega)


class _Carry(NamedTuple):
    state: PlantState
    cstate: Any
    acc: M.Accumulator


def _varying(tree: Any, like: Any, floats_only: bool = False) -> Any:
    """``tree`` with the same values, but varying wherever ``like`` does (under vmap: batched
    like it); with ``floats_only``, its floating-point leaves only."""
    same = like == like  # True but for NaN, and where(p, x, x) is x either way

    def vary(x: Any) -> Any:
        if floats_only and not jnp.issubdtype(jnp.result_type(x), jnp.inexact):
            return x
        return jnp.where(same, x, x)

    return jax.tree_util.tree_map(vary, tree)


def rollout(
    plant: PlantParams,
    controller: Controller,
    cparams: ControllerParams,
    path: Any,
    key: Any,
    grid: TimeGrid,
    *,
    observe: Callable[[Signals], Any] = lambda s: s,
    unroll: int | bool = SUBSTEP_UNROLL,
    sensor: SensorParams | None = None,
    checkpoint: bool = False,
    monitors: tuple = (),
) -> tuple[M.Metrics, Any] | tuple[M.Metrics, Any, Any]:
    """Simulate one trajectory.

    Args:
        plant: the true robot.
        controller: an (init, step) pair.
        cparams: the controller's gains, nominal model and period.
        path: a reference path (``ductjax.model.reference``).
        key: the trajectory's disturbance key (the sensor noise key is derived from it).
        grid: static time grid (N, dt, substeps, trace_every).
        observe: maps the :class:`Signals` of a kept step to what is recorded.
        unroll: ``unroll`` of the RK4 substep scan (``plant.SUBSTEP_UNROLL``).
        sensor: the sensor noise std devs, or None for exact measurements (static choice).
        checkpoint: wrap each outer block (``trace_every`` control steps) in
            ``jax.checkpoint``, so that reverse mode stores one carry per block and recomputes
            the block's inside; memory for a gradient then grows with K, not with N x substeps.
        monitors: requirement formulas (:class:`ductjax.model.stl.Monitor`, static): the signals
            they read (:mod:`ductjax.model.signals`) are recorded at every control step, at the
            control rate, and each formula's exact robustness rho at t = 0 is computed from
            them inside the program (docs/model.md, "Requirements as formulas"); only the
            [R] robustness values leave it.

    Returns:
        The :class:`~ductjax.model.metrics.Metrics` and ``observe(signals)`` stacked over the
        K = ceil(N / trace_every) kept steps (leading axis K); with ``monitors``, also rho
        [R], one per monitor, in their order.

    Raises:
        PrecisionError: ``jax_enable_x64`` is off (a Python check at trace time: free per
            step).
    """
    require_x64()
    n, every = grid.n_steps, grid.trace_every
    n_blocks = grid.n_kept
    padded = n_blocks * every != n
    dtype = jnp.result_type(plant.mass)
    dt = jnp.asarray(grid.dt, dtype)
    nkey = noise_key(key) if sensor is not None else None
    needed = tuple(sorted({name for m in monitors for name in m.signals}))

    def step(carry: _Carry, k: Any) -> tuple[_Carry, tuple[Signals, tuple]]:
        t = k.astype(dtype) * dt
        ref = path.sample(t)
        state = carry.state
        obs = measure(sensor, state, nkey, k=k)
        e = tracking_error(state, ref)
        tau_cmd, cstate, info = controller.step(carry.cstate, obs, ref, cparams)
        tau = saturate(plant, tau_cmd)
        e_pos = M.safe_sqrt(e.ex * e.ex + e.ey * e.ey)
        ev, ew = info.vc1 - state.v, info.vc2 - state.omega
        acc = M.accumulate(
            carry.acc,
            k,
            e_pos,
            ephi=e.ephi,
            ev=ev,
            ew=ew,
            tau=tau,
            n_steps=n,
            saturated=at_limit(plant, tau_cmd),
        )

        status = jnp.where(
            (acc.status == M.STATUS_OK) & (e_pos > M.DIVERGENCE_LIMIT),
            jnp.int8(M.STATUS_DIVERGED),
            acc.status,
        )
        d = brush_force(plant, key, k)
        new = integrate(plant, state, tau, d=d, t0=t, dt=dt, substeps=grid.substeps, unroll=unroll)
        finite = jnp.all(jnp.stack([jnp.isfinite(x) for x in new]))
        status = jnp.where((status == M.STATUS_OK) & ~finite, jnp.int8(M.STATUS_NONFINITE), status)
        keep = status == M.STATUS_OK
        new = PlantState(*(jnp.where(keep, a, b) for a, b in zip(new, state)))
        out = _Carry(state=new, cstate=cstate, acc=acc._replace(status=status))
        if padded:  # steps past N (only in the last block) change nothing
            active = k < n
            out = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), out, carry)

        sig = Signals(
            t=t,
            X=state.X,
            Y=state.Y,
            phi=state.phi,
            v=state.v,
            omega=state.omega,
            Xr=ref.X,
            Yr=ref.Y,
            phir=ref.phi,
            ex=e.ex,
            ey=e.ey,
            ephi=e.ephi,
            ev=ev,
            eomega=ew,
            tau_R=tau[0],
            tau_L=tau[1],
            dcm=cm_shift(plant, t),
        )
        at = Step(t, dt, state, ref, e, ev, ew, tau, tau_cmd, plant, path)
        return out, (sig, evaluate(needed, at))

    def block(carry: _Carry, ks: Any) -> tuple[_Carry, Any]:
        carry, (sigs, req) = jax.lax.scan(step, carry, ks)
        first = jax.tree_util.tree_map(lambda x: x[0], sigs)
        return carry, (observe(first), req)

    carry0 = _Carry(
        state=initial_state(path, dtype),
        cstate=controller.init(cparams),
        acc=M.accumulator_init(dtype),
    )
    # Under vmap a scan finds which carry leaves vary over the batch by batching its body
    # until that set stops growing: twice when the carry starts as constants, and so on
    # down the nested scans. The state, the metrics and the controller's floats vary in any
    # case, so they vary from the start, and the body is batched once: half the tracing
    # time, the same program (docs/performance.md). The values are untouched.
    carry0 = carry0._replace(
        state=_varying(carry0.state, plant.mass),
        acc=_varying(carry0.acc, plant.mass),
        cstate=_varying(carry0.cstate, plant.mass, floats_only=True),
    )
    ks = jnp.arange(n_blocks * every, dtype=jnp.int32).reshape(n_blocks, every)
    # prevent_cse=False is safe inside scan (jax.checkpoint docs) and lets XLA fuse the block.
    body = jax.checkpoint(block, prevent_cse=False) if checkpoint else block
    carry, (recorded, req) = jax.lax.scan(body, carry0, ks)
    metrics = M.finalize(carry.acc, n, dt)
    if not monitors:
        return metrics, recorded
    # [K, trace_every] -> the N control steps' signals, for each formula's robustness
    full = {name: v.reshape(-1)[:n] for name, v in zip(needed, req)}
    return metrics, recorded, jnp.stack([m.rho(full) for m in monitors])
