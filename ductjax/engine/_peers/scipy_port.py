"""The usual single-trajectory approach: one ``scipy.integrate.solve_ivp`` call per control
period, per trajectory, with the torques held over the call and dCM(t) evaluated wherever the
solver asks (docs/model.md §5). The controller and the metrics are :mod:`._model`'s, on Python floats.

The solver is RK45 (``solve_ivp``'s default method) with tight tolerances, ``rtol = 1e-8``
and ``atol = 1e-10``, so that it converges to the exact solution of the sampled loop (to about
1e-6 of pos_rms). It therefore differs from the engine by the engine's own RK4 truncation
error at 10 substeps, 2.6e-5 of pos_rms on the paper sine (the 10 -> 20 substep ratio is
16, fourth order), and the harness checks it at 1e-4, not at the 1e-6 of the RK4 peers. At the
default tolerances (1e-3, 1e-6) it would take about a third of the steps and be 1% off.
Throughput is counted in the engine's units, batch x control steps x substeps per second of
wall time, whatever steps RK45 took; ``nfev`` per control step is reported beside it.

Only a few trajectories are timed; the harness scales the time to the batch.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from . import _model

__all__ = ["RTOL", "ATOL", "trajectory", "indices", "run"]

RTOL, ATOL = 1e-8, 1e-10
_M = _model.build(lambda f: f)


def trajectory(pk: _model.Packed, psi: float, solve_ivp: Any) -> tuple[np.ndarray, int, int]:
    """(running sums [N_ACC], status, number of right-hand-side evaluations) of one
    trajectory with arm phase ``psi``."""
    p, n, dt = pk.plant, pk.n_steps, pk.dt

    def rhs(t, y, tau_R, tau_L):
        return _M.dynamics(p, (y[0], y[1], y[2], y[3], y[4]), tau_R, tau_L, _M.cm_shift(p, psi, t))

    s = tuple(float(x) for x in _M.initial_state(pk.sine))
    acc = (0.0,) * _model.N_ACC
    status, nfev = _model.STATUS_OK, 0
    for k in range(n):
        t = k * dt
        tau_R, tau_L, ex, ey, ephi, vc1, vc2 = _M.control(
            pk.model, pk.gains, s, _M.reference(pk.sine, t)
        )
        e_pos = float(np.sqrt(ex * ex + ey * ey))
        acc = _M.accumulate(acc, 3 * k >= 2 * n, e_pos, ephi, vc1 - s[3], vc2 - s[4], tau_R, tau_L)
        if status == _model.STATUS_OK and e_pos > _model.DIVERGENCE_LIMIT:
            status = _model.STATUS_DIVERGED
        if status != _model.STATUS_OK:  # frozen, as in ductjax.model.rollout
            continue
        sol = solve_ivp(
            rhs, (t, t + dt), s, method="RK45", rtol=RTOL, atol=ATOL, args=(tau_R, tau_L)
        )
        nfev += sol.nfev
        new = sol.y[:, -1]
        if sol.status != 0 or not np.all(np.isfinite(new)):
            status = _model.STATUS_NONFINITE
            continue
        s = tuple(float(x) for x in new)
    return np.asarray(acc, np.float64), status, nfev


def indices(batch: int, count: int) -> list[int]:
    """The trajectories to time: ``count`` of them spread over the batch (0 always first)."""
    count = max(1, min(count, batch))
    return sorted({(i * batch) // count for i in range(count)})


def run(spec: dict[str, Any], repeat: int = 1, trajectories: int = 2) -> dict[str, Any]:
    """Time ``trajectories`` whole trajectories (``repeat`` is ignored: they are slow enough).
    ``wall_s`` is that time scaled to the batch."""
    from scipy.integrate import solve_ivp

    pk = _model.pack(spec)
    psi = _model.phases(pk.batch)
    idx = indices(pk.batch, trajectories)
    trajectory(pk._replace(n_steps=1), float(psi[0]), solve_ivp)  # warm-up: imports, caches
    acc = np.empty((len(idx), _model.N_ACC))
    status = np.empty(len(idx), np.int8)
    nfev = 0
    t0 = time.perf_counter()
    for row, i in enumerate(idx):
        acc[row], status[row], nf = trajectory(pk, float(psi[i]), solve_ivp)
        nfev += nf
    measured = time.perf_counter() - t0
    return {
        "wall_s": measured * pk.batch / len(idx),
        "compile_s": None,
        "indices": idx,
        "metrics": _model.finalize(acc, status, pk.n_steps, pk.dt),
        "extra": {
            "timed_trajectories": len(idx),
            "measured_wall_s": measured,
            "scaled_to_batch": True,
            "method": "RK45",
            "rtol": RTOL,
            "atol": ATOL,
            "nfev_per_control_step": nfev / (len(idx) * pk.n_steps),
        },
    }
