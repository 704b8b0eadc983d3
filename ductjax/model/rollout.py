"""One closed-loop trajectory as a ``lax.scan`` over control periods (docs/model.md §4-5, §7).

A control step is a short list of pure stages:

    reference(t_k) -> measure -> controller.step -> saturate -> metrics -> integrate
    over [t_k, t_k + dt)

``measure`` adds the sensor noise (``ductjax.model.sensor``; the identity when it is off) and
``saturate`` clips the torque to the motor limit (``plant.saturate``; the identity at
tau_max = inf). The controller sees the measurement; the metrics, the recorded signals and
the plant use the true state and the applied (clipped) torque.

The scan is nested: an outer loop over the K kept steps and an inner scan over the
``trace_every`` control steps between them, so only decimated signals ever leave the loop.
:func:`rollout` compiles the horizon in (the gradient programs and the formula
requirements need it static); :func:`rollout_segment`, the forward engine's, takes it as a
run-time value and runs a fixed number of blocks per call, so one program serves every
horizon (docs/model.md §5).
Batching (``vmap``) and compilation (``jit``) happen outside, in :mod:`ductjax.engine.montecarlo`.

A trajectory that diverges (e_pos > 1 m) or goes non-finite gets its status (docs/model.md §7) and its
state is frozen from then on, so its metrics stay finite and the batch carries on.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from ductjax.base.jaxsetup import require_x64
from ductjax.base.lazyjax import jax, jnp
from ductjax.model import metrics as M
from ductjax.model.controllers.base import Controller
from ductjax.model.disturbance import brush_force
from ductjax.model.params import ControllerParams, PlantParams, SensorParams, TimeGrid
from ductjax.model.plant import SUBSTEP_UNROLL, PlantState, at_limit, cm_shift, integrate, saturate
from ductjax.model.sensor import measure, noise_key
from ductjax.model.signals import Step, evaluate
from ductjax.model.tracking import tracking_error

__all__ = [
    "Signals",
    "SIGNAL_NAMES",
    "SIGNAL_UNITS",
    "initial_state",
    "initial_carry",
    "rollout",
    "rollout_segment",
    "Horizon",
    "horizon",
    "segment_blocks",
    "SEGMENT_STEPS",
    "e_pos_only",
]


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


def initial_carry(
    plant: PlantParams, controller: Controller, cparams: ControllerParams, *, path: Any
):
    """The loop's carry before step 0: on the reference, the controller's initial state and
    every metric's initial running state (a ``_Carry``)."""
    dtype = jnp.result_type(plant.mass)
    return _Carry(
        state=initial_state(path, dtype),
        cstate=controller.init(cparams),
        acc=M.accumulator_init(dtype),
    )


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
    loop = _loop(
        plant,
        controller,
        cparams,
        path,
        key,
        grid,
        n,
        masked=n_blocks * every != n,
        observe=observe,
        unroll=unroll,
        sensor=sensor,
        monitors=monitors,
    )
    ks = jnp.arange(n_blocks * every, dtype=jnp.int32).reshape(n_blocks, every)
    # prevent_cse=False is safe inside scan (jax.checkpoint docs) and lets XLA fuse the block.
    body = jax.checkpoint(loop.block, prevent_cse=False) if checkpoint else loop.block
    carry, (recorded, req) = jax.lax.scan(body, loop.carry0, ks)
    metrics = M.finalize(carry.acc, n, loop.dt)
    if not monitors:
        return metrics, recorded
    # [K, trace_every] -> the N control steps' signals, for each formula's robustness
    full = {name: v.reshape(-1)[:n] for name, v in zip(loop.needed, req)}
    return metrics, recorded, jnp.stack([m.rho(full) for m in monitors])


class _Loop(NamedTuple):
    """What both loops over blocks share: the first carry, the body of one block
    ((carry, ks [trace_every]) -> (carry, (observe(signals of ks[0]), req))), the dtype and
    dt, and the control-rate signals the monitors read."""

    carry0: _Carry
    block: Callable
    dtype: Any
    dt: Any
    needed: tuple[str, ...]


def _loop(
    plant: PlantParams,
    controller: Controller,
    cparams: ControllerParams,
    path: Any,
    key: Any,
    grid: TimeGrid,
    n: Any,
    *,
    masked: bool,
    observe: Callable[[Signals], Any],
    unroll: int | bool,
    sensor: SensorParams | None,
    monitors: tuple,
) -> _Loop:
    """The control step and its block for N = ``n`` steps (a Python int, or a run-time int32
    of the forward program); ``masked``: steps k >= N may run, and change nothing."""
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
        if masked:  # steps past N (only in the last block) change nothing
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

    carry0 = initial_carry(plant, controller, cparams, path=path)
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
    return _Loop(carry0, block, dtype, dt, needed)


class Horizon(NamedTuple):
    """The horizon as run-time values of the forward program (:func:`rollout_segment`), so
    that one compiled program serves every horizon (docs/model.md §5)."""

    n_steps: Any  # N, int32
    inv_n: Any  # 1 / N in the study dtype (metrics.reciprocals)
    inv_ss: Any  # 1 / (steps in the steady-state window)


def horizon(n_steps: int, dtype: Any) -> Horizon:
    """The run-time :class:`Horizon` of N = ``n_steps`` control steps, as host (numpy) values,
    in float ``dtype``."""
    import numpy as np

    return Horizon(np.int32(n_steps), *M.reciprocals(n_steps, dtype))


def segment_blocks(trace_every: int) -> int:
    """Blocks of ``trace_every`` control steps per call of the forward program: at least
    :data:`SEGMENT_STEPS` control steps (one block when trace_every is longer)."""
    return max(1, -(-SEGMENT_STEPS // trace_every))


#: Control steps per call of the forward program (:func:`rollout_segment`), rounded up to
#: whole blocks: a call's cost is its samples' steps plus a fixed ~0.1 ms, and its recorded
#: signals take ``segment_blocks`` rows whatever the horizon (docs/performance.md,
#: "One forward program for every horizon").
SEGMENT_STEPS = 1024


def rollout_segment(
    plant: PlantParams,
    controller: Controller,
    cparams: ControllerParams,
    path: Any,
    key: Any,
    carry: _Carry,
    start: Any,
    steps: Horizon,
    *,
    trace_every: int,
    dt: float,
    substeps: int,
    observe: Callable[[Signals], Any] = lambda s: s,
    unroll: int | bool = SUBSTEP_UNROLL,
    sensor: SensorParams | None = None,
) -> tuple[_Carry, M.Metrics, Any]:
    """Blocks ``start`` .. ``start + segment_blocks(trace_every) - 1`` of a trajectory of
    ``steps.n_steps`` control steps: :func:`rollout` with the horizon and the block a
    run-time value, so that one compiled program serves every horizon; the caller runs the
    calls in turn, each from the carry the last one returned. The arithmetic of each step is
    :func:`rollout`'s, so the bits are too.

    Args:
        carry: the carry after block ``start - 1`` (a ``_Carry``, as the last call returned
            it); ignored when ``start`` is 0, where the trajectory starts on the reference.
        start: int32, the first block of this call (a multiple of ``segment_blocks``).
        steps: the run-time horizon (:func:`horizon`).
        trace_every, dt, substeps: the static part of the time grid.
        observe, unroll, sensor: as for :func:`rollout` (no monitors: formulas read the whole
            horizon's control-rate signals, so their program is compiled per horizon).

    Returns:
        (the carry after this call's last block, the metrics over the blocks run so far as if
        they were all N steps: the trajectory's metrics after its last call, and
        ``observe(signals)`` of this call's kept steps [segment_blocks(trace_every)], whose
        rows past K = ceil(N / trace_every) are zeros).
    """
    require_x64()
    n = steps.n_steps
    grid = TimeGrid(n_steps=trace_every, dt=dt, substeps=substeps, trace_every=trace_every)
    loop = _loop(
        plant,
        controller,
        cparams,
        path,
        key,
        grid,
        n,
        masked=True,
        observe=observe,
        unroll=unroll,
        sensor=sensor,
        monitors=(),
    )
    size = segment_blocks(trace_every)
    first = start == 0
    carry = jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), loop.carry0, carry)
    blank = Signals(*[jax.ShapeDtypeStruct((), loop.dtype)] * len(SIGNAL_NAMES))
    out = jax.tree_util.tree_map(
        lambda s: jnp.zeros((size, *s.shape), s.dtype), jax.eval_shape(observe, blank)
    )
    out = _varying(out, plant.mass)  # batched from the start, as the carry (see rollout)
    offsets = jnp.arange(trace_every, dtype=jnp.int32)

    def body(j: Any, c: tuple) -> tuple:
        carry, out = c
        carry, (rec, _) = loop.block(carry, j * trace_every + offsets)
        out = jax.tree_util.tree_map(
            lambda o, r: jax.lax.dynamic_update_index_in_dim(o, r, j - start, 0), out, rec
        )
        return carry, out

    stop = jnp.minimum(start + size, (n + trace_every - 1) // trace_every)
    carry, out = jax.lax.fori_loop(start, stop, body, (carry, out))
    return carry, M.finalize(carry.acc, n, loop.dt, inverse=(steps.inv_n, steps.inv_ss)), out
