"""Peer implementations of the ductjax closed loop, for ``ductjax bench``.

Each peer runs the same closed loop as the engine: the backstepping controller (eqs. 13, 14,
computed torque eq. 9) on the nominal plant with its time-varying CM shift (eq. 10), sampled
every dt and integrated with ``substeps`` classical RK4 steps, torques held (docs/model.md §5). The
brush disturbance is zero in every peer (``disturbance_fraction = 0``), so that they agree
without sharing a random stream. Trajectory i has its own arm phase 2 pi i / batch.

    engine        ductjax itself: ``jit(vmap(scan))`` (float64 and float32)
    numpy_port    NumPy, vectorised over the batch, a Python loop over time
    scipy_port    one ``scipy.integrate.solve_ivp`` call per control period, per trajectory
    numba_port    ``numba.njit(parallel=True)``, ``prange`` over trajectories, scalar RK4

This package imports neither ``ductjax`` nor JAX (only :mod:`.engine` does), so that a peer
run in its own process reports its own peak RSS, not that of an imported JAX. numba and scipy
are imported inside the peer that needs them: they are the ``bench`` extra, not runtime
dependencies.
"""

#: peer name -> (module in this package, dtype, what it is)
PEERS: dict[str, tuple[str, str, str]] = {
    "ductjax-f64": ("engine", "float64", "ductjax engine, jit(vmap(scan))"),
    "ductjax-f32": ("engine", "float32", "ductjax engine, jit(vmap(scan)), float32"),
    "numpy": ("numpy_port", "float64", "NumPy, vectorised over the batch, Python loop over time"),
    "numba": ("numba_port", "float64", "numba njit(parallel=True), prange over trajectories"),
    "scipy": ("scipy_port", "float64", "solve_ivp(RK45) per control period per trajectory"),
}

#: the peer every other one is compared with and measured against
REFERENCE_PEER = "ductjax-f64"

#: the import each optional peer needs
REQUIRES: dict[str, str] = {"numba": "numba", "scipy": "scipy"}
