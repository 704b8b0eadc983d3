"""The NumPy port: every quantity a [batch] array, a Python loop over time (what a MATLAB
user writes first). The closed loop is :mod:`._model`'s, run on arrays."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _model
from ._model import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_OK
from ._timing import best_of

__all__ = ["simulate", "run"]

_M = _model.build(lambda f: f)


def simulate(pk: _model.Packed, psi: np.ndarray) -> dict[str, np.ndarray]:
    """Metrics of the trajectories with arm phases ``psi`` [batch] (float64)."""
    n, dt, h = pk.n_steps, pk.dt, pk.dt / pk.substeps
    ones = np.ones_like(psi)
    s = tuple(x * ones for x in _M.initial_state(pk.sine))
    acc = tuple(np.zeros_like(psi) for _ in range(_model.N_ACC))
    status = np.zeros(psi.shape, np.int8)
    for k in range(n):
        t = k * dt
        ref = _M.reference(pk.sine, t)
        tau_R, tau_L, ex, ey, ephi, vc1, vc2 = _M.control(pk.model, pk.gains, s, ref)
        e_pos = np.sqrt(ex * ex + ey * ey)
        acc = _M.accumulate(acc, 3 * k >= 2 * n, e_pos, ephi, vc1 - s[3], vc2 - s[4], tau_R, tau_L)
        status[(status == STATUS_OK) & (e_pos > _model.DIVERGENCE_LIMIT)] = STATUS_DIVERGED
        new = s
        for j in range(pk.substeps):
            new = _M.rk4_step(pk.plant, psi, new, tau_R, tau_L, t + j * h, h)
        finite = np.logical_and.reduce([np.isfinite(x) for x in new])
        status[(status == STATUS_OK) & ~finite] = STATUS_NONFINITE
        keep = status == STATUS_OK  # a failed trajectory is frozen, as in ductjax.model.rollout
        s = tuple(np.where(keep, a, b) for a, b in zip(new, s))
    return _model.finalize(np.stack(acc, axis=1), status, n, dt)


def run(spec: dict[str, Any], repeat: int = 1) -> dict[str, Any]:
    """Time the whole batch, after a warm-up of two control steps."""
    pk = _model.pack(spec)
    psi = _model.phases(pk.batch)
    simulate(pk._replace(n_steps=2), psi)
    wall, metrics = best_of(lambda: simulate(pk, psi), repeat)
    return {"wall_s": wall, "compile_s": None, "indices": list(range(pk.batch)), "metrics": metrics}
