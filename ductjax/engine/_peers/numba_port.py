"""The numba port: :mod:`._model`'s closed loop compiled with ``numba.njit``, one trajectory
per ``prange`` iteration, scalar RK4 inside. It stands in for compiled code on this CPU.

numba is imported when the kernel is first built, never at import time.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np

from . import _model
from ._timing import best_of

__all__ = ["kernel", "simulate", "run"]


@functools.cache
def kernel():
    """The compiled batch kernel (built once per process; compiled on its first call)."""
    import numba

    M = _model.build(numba.njit)
    rk4_step, reference = M.rk4_step, M.reference
    initial_state, control, accumulate = M.initial_state, M.control, M.accumulate
    limit = _model.DIVERGENCE_LIMIT
    ok, nonfinite, diverged = _model.STATUS_OK, _model.STATUS_NONFINITE, _model.STATUS_DIVERGED

    @numba.njit(parallel=True)
    def run_batch(p, c, g, r, psi, dt, substeps, n_steps, acc_out, status_out):
        h = dt / substeps
        for i in numba.prange(psi.shape[0]):
            s = initial_state(r)
            acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            status = ok
            for k in range(n_steps):
                t = k * dt
                tau_R, tau_L, ex, ey, ephi, vc1, vc2 = control(c, g, s, reference(r, t))
                e_pos = np.sqrt(ex * ex + ey * ey)
                acc = accumulate(
                    acc, 3 * k >= 2 * n_steps, e_pos, ephi, vc1 - s[3], vc2 - s[4], tau_R, tau_L
                )
                if status == ok and e_pos > limit:
                    status = diverged
                new = s
                for j in range(substeps):
                    new = rk4_step(p, psi[i], new, tau_R, tau_L, t + j * h, h)
                if status == ok and not (
                    np.isfinite(new[0])
                    and np.isfinite(new[1])
                    and np.isfinite(new[2])
                    and np.isfinite(new[3])
                    and np.isfinite(new[4])
                ):
                    status = nonfinite
                if status == ok:  # a failed trajectory is frozen, as in ductjax.model.rollout
                    s = new
            for m in range(len(acc)):
                acc_out[i, m] = acc[m]
            status_out[i] = status

    return run_batch


def simulate(pk: _model.Packed, psi: np.ndarray) -> dict[str, np.ndarray]:
    """Metrics of the trajectories with arm phases ``psi`` [batch] (float64)."""
    acc = np.empty((psi.shape[0], _model.N_ACC))
    status = np.empty(psi.shape[0], np.int64)
    kernel()(
        pk.plant, pk.model, pk.gains, pk.sine, psi, pk.dt, pk.substeps, pk.n_steps, acc, status
    )
    return _model.finalize(acc, status, pk.n_steps, pk.dt)


def run(spec: dict[str, Any], repeat: int = 1) -> dict[str, Any]:
    """Compile time is that of the first call on one trajectory of one step (numba compiles
    per argument type, not per shape, so that call is almost all compilation)."""
    import numba

    pk = _model.pack(spec)
    psi = _model.phases(pk.batch)
    t0 = time.perf_counter()
    simulate(pk._replace(n_steps=1), psi[:1])
    compile_s = time.perf_counter() - t0
    wall, metrics = best_of(lambda: simulate(pk, psi), repeat)
    return {
        "wall_s": wall,
        "compile_s": compile_s,
        "indices": list(range(pk.batch)),
        "metrics": metrics,
        "extra": {"numba_threads": numba.get_num_threads()},
    }
