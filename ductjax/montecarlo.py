"""The batched engine: sampling with per-sample keys, ``vmap`` over samples, ``jit`` once.

Keys (docs/model.md §8, common random numbers): with ``root = key(seed)``, sample i uses
``fold_in(root, i)``, split into a plant key and a disturbance key. Uncertain parameter j (its
index in the canonical key list) is drawn from ``fold_in(plant_key, j)``. A sample's draws
therefore depend only on (seed, i), never on chunking, batching or which controller runs it;
both controllers of a sample see the same plant and the same disturbance sequence. The nominal
run uses the reserved index :data:`NOMINAL_INDEX`. The sensor noise, when on, comes from a
stream derived from the disturbance key (``ductjax.sensor``), so it too is common to both
controllers and turning it on leaves the brush forces as they were.
"""

from __future__ import annotations

import dataclasses
import functools
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import jax
import jax.numpy as jnp
import jax.scipy.special
import numpy as np

from ductjax.config import UNCERTAIN_KEYS, StudyConfig
from ductjax.controllers import Controller
from ductjax.metrics import METRIC_NAMES, STATUS_OK
from ductjax.params import ControllerParams, PlantParams, SensorParams, TimeGrid, cast, is_static
from ductjax.rollout import SIGNAL_NAMES, e_pos_only, rollout

__all__ = [
    "NOMINAL_INDEX",
    "time_grid",
    "dtype_of",
    "sample_keys",
    "draw_samples",
    "plant_batch",
    "controller_params",
    "sensor_params",
    "batch_rollout",
    "evaluate",
    "run_nominal",
    "run_samples",
    "defined_metrics",
    "run_traces",
]

NOMINAL_INDEX = 2**32 - 1  # fold_in index reserved for the nominal run's disturbance


def dtype_of(config: StudyConfig) -> Any:
    return jnp.float32 if config.study.dtype == "float32" else jnp.float64


def time_grid(config: StudyConfig, trace_every: int | None = None) -> TimeGrid:
    return TimeGrid(
        n_steps=config.time.n_steps,
        dt=config.time.control_dt,
        substeps=config.time.substeps,
        trace_every=config.study.trace_every if trace_every is None else trace_every,
    )


def sample_keys(seed: int, indices: Any) -> tuple[Any, Any]:
    """(plant keys, disturbance keys) for sample ``indices`` [n] (uint32)."""
    root = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(root, i)))(
        jnp.asarray(indices, jnp.uint32)
    )
    return keys[:, 0], keys[:, 1]


@functools.partial(jax.jit, static_argnames=("uncertainty",))
def _draw(plant_keys: Any, uncertainty: tuple) -> dict[str, Any]:
    out = {}
    for u in uncertainty:
        j = UNCERTAIN_KEYS.index(u.name)
        ks = jax.vmap(lambda k: jax.random.fold_in(k, j))(plant_keys)
        if u.dist == "uniform":
            x = jax.vmap(lambda k: jax.random.uniform(k, (), jnp.float64))(ks)
            out[u.name] = u.a + (u.b - u.a) * x
        elif u.dist == "truncated_normal":
            x = jax.vmap(lambda k: jax.random.uniform(k, (), jnp.float64))(ks)
            out[u.name] = _truncated_normal(x, u.a, u.b, u.lo, u.hi)
        else:
            x = jax.vmap(lambda k: jax.random.normal(k, (), jnp.float64))(ks)
            out[u.name] = u.a + u.b * x
    return out


def _truncated_normal(u: Any, mean: float, std: float, lo: float, hi: float) -> Any:
    """Inverse-CDF draws of normal(mean, std) cut to [lo, hi] from uniforms ``u`` in [0, 1)
    (docs/model.md §8). In the upper tail the mirror image is drawn, where the CDF keeps its
    precision; the clip only absorbs the last bit of rounding at the ends."""
    alpha, beta = (lo - mean) / std, (hi - mean) / std
    sign = 1.0
    if alpha > 0:
        alpha, beta, sign, u = -beta, -alpha, -1.0, 1.0 - u
    pa, pb = jax.scipy.special.ndtr(alpha), jax.scipy.special.ndtr(beta)
    z = jax.scipy.special.ndtri(pa + u * (pb - pa))
    return jnp.clip(mean + sign * std * z, lo, hi)


def draw_samples(config: StudyConfig, indices: Any) -> dict[str, np.ndarray]:
    """The drawn plant values of samples ``indices``: parameter name -> float64 [n]."""
    plant_keys, _ = sample_keys(config.study.seed, indices)
    return {k: np.asarray(v) for k, v in _draw(plant_keys, config.uncertainty).items()}


def plant_batch(config: StudyConfig, draws: dict[str, Any], n: int) -> PlantParams:
    """The true plants of n samples: every leaf a [n] array in the study dtype (static fields,
    such as ``load_transfer``, stay the study's)."""
    dtype = dtype_of(config)
    leaves = {}
    for f in dataclasses.fields(PlantParams):
        v = getattr(config.plant, f.name)
        if is_static(f):
            leaves[f.name] = v
        elif f.name in draws:
            leaves[f.name] = jnp.asarray(draws[f.name], dtype)
        else:
            leaves[f.name] = jnp.full((n,), v, dtype)
    return PlantParams(**leaves)


def controller_params(
    config: StudyConfig, controller: str | Controller | None = None, gains: Any = None
) -> ControllerParams:
    """The controller's gains, nominal model and period, in the study dtype.

    The gains are ``gains`` if given, else the study's :class:`~ductjax.params.GainSet` of
    ``controller``; with neither, the shared ``[gains]`` table (which every built-in reads).
    """
    dtype = dtype_of(config)
    if gains is None:
        gains = config.gains if controller is None else config.gains_of(controller)
    return ControllerParams(
        gains=cast(gains, dtype),
        model=cast(config.plant, dtype),
        dt=jnp.asarray(config.time.control_dt, dtype),
    )


def sensor_params(config: StudyConfig) -> SensorParams | None:
    """The ``[sensor]`` std devs in the study dtype, or None when every one is 0 (noise off:
    the rollout then draws no noise at all)."""
    if config.sensor.is_off():
        return None
    return cast(config.sensor, dtype_of(config))


def batch_rollout(
    plants: PlantParams,
    cparams: ControllerParams,
    path: Any,
    disturbance_keys: Any,
    sensor: SensorParams | None = None,
    *,
    controller: Controller,
    grid: TimeGrid,
    observe: Callable = e_pos_only,
    unroll: int | bool = 1,
    checkpoint: bool = False,
) -> tuple[Any, Any]:
    """``vmap`` of :func:`~ductjax.rollout.rollout` over samples (leading axis of ``plants``
    and ``disturbance_keys``); the controller and the sensor are shared. ``checkpoint``: see
    ``rollout``."""

    def one(p, key):
        return rollout(
            p, controller, cparams, path, key, grid, observe, unroll, sensor, checkpoint=checkpoint
        )

    return jax.vmap(one)(plants, disturbance_keys)


_batch_jit = jax.jit(batch_rollout, static_argnames=("controller", "grid", "observe", "unroll"))


def _signals(s: Any) -> Any:
    return s


def run_nominal(config: StudyConfig, controller: str | Controller) -> tuple[dict, dict]:
    """The nominal run (docs/results-format.md ``/nominal``): nominal plant, disturbance on, drawn from the
    seed. Returns (metrics: name -> scalar, signals: name -> [K])."""
    _, disturbance_keys = sample_keys(config.study.seed, np.array([NOMINAL_INDEX]))
    m, sig = evaluate(config, controller, {}, disturbance_keys, observe=_signals)
    metrics = {k: v[0] for k, v in defined_metrics(m).items()}
    signals = {k: v[0] for k, v in zip(SIGNAL_NAMES, sig)}
    return metrics, signals


# Each device call's batch is a multiple of this. XLA's CPU kernels for a batch of 1 or 4
# differ from the general vectorised loop in the last bits (docs/performance.md); from 8 on,
# every size tried gives the same bits, so chunking never shows.
_LANES = 8
#: Largest batch of one device call. CPU time per sample grows with the batch once the
#: working set leaves the core's cache (docs/performance.md).
DEVICE_BATCH = 128


def evaluate(
    config: StudyConfig,
    controller: str | Controller,
    draws: dict[str, Any],
    disturbance_keys: Any,
    *,
    pad_to: int = 0,
    observe: Callable = e_pos_only,
) -> tuple[Any, Any]:
    """Run n trajectories with the given plant values and disturbance keys.

    The batch is cut into pieces of at most :data:`DEVICE_BATCH` (a multiple of 8), padded by
    repeating the last sample, and the pieces are dispatched asynchronously round-robin over
    every local device. Each device runs the same single-device executable, so a sample's
    result depends on nothing but its own inputs: not on n, the padding or the device count.
    (An SPMD-partitioned ``jit`` over a ``NamedSharding`` compiles to a different program whose
    results differ in the last bits, measured 4e-14 relative, so it is not used.)

    Args:
        controller: the study's controller, or its name.
        draws: parameter name -> [n] plant values (the other parameters stay nominal).
        disturbance_keys: [n] disturbance keys.
        pad_to: pad the batch to at least this many samples, so that a study's last, short
            chunk has the same piece shape (and compiled program) as the others.
        observe: what the rollout records at each kept step.

    Returns:
        (Metrics of [n] numpy arrays, observe(signals) with leading axes [n, K]).
    """
    devices = jax.local_devices()
    n = len(disturbance_keys)
    size = max(pad_to, n)
    piece = min(DEVICE_BATCH, -(-size // len(devices)))
    piece = _LANES * -(-piece // _LANES)
    n_pieces = -(-size // piece)
    total = piece * n_pieces
    take = np.minimum(np.arange(total), n - 1)  # pad by repeating the last sample
    plants = plant_batch(config, {k: np.asarray(v)[take] for k, v in draws.items()}, total)
    keys = disturbance_keys[take]
    controller = config.controller(controller)
    shared = (
        controller_params(config, controller),
        cast(config.reference, dtype_of(config)),
        sensor_params(config),
    )
    grid = time_grid(config)

    def piece_on(j: int) -> Any:
        part = slice(j * piece, (j + 1) * piece)
        plants_j, keys_j, (cparams_j, path_j, sensor_j) = jax.device_put(
            (jax.tree_util.tree_map(lambda x: x[part], plants), keys[part], shared),
            devices[j % len(devices)],
        )
        out = _batch_jit(plants_j, cparams_j, path_j, keys_j, sensor_j,
                         controller=controller, grid=grid, observe=observe)
        return jax.tree_util.tree_map(np.asarray, out)

    def device_worker(d: int) -> list[tuple[int, Any]]:
        return [(j, piece_on(j)) for j in range(d, n_pieces, len(devices))]

    # One thread per device: a CPU device runs a computation in the thread that waits for it,
    # so asynchronous dispatch from one thread runs the devices one after the other
    # (docs/performance.md); a thread per device is bitwise equal to one device.
    with ThreadPoolExecutor(max_workers=len(devices)) as pool:
        done = [r for rs in pool.map(device_worker, range(min(len(devices), n_pieces)))
                for r in rs]
    outs = [out for _, out in sorted(done, key=lambda r: r[0])]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *outs)


def _run(config: StudyConfig, controller: str | Controller, indices: np.ndarray, pad_to: int, observe):
    idx = np.asarray(indices, np.uint32)
    _, keys = sample_keys(config.study.seed, idx)
    return evaluate(
        config, controller, draw_samples(config, idx), keys, pad_to=pad_to, observe=observe
    )


def defined_metrics(m: Any) -> dict[str, np.ndarray]:
    """Metrics (name -> [n]) with NaN in every metric of a sample whose status is not ok.

    A diverged or non-finite trajectory's sums hold whatever its frozen state gave (inf, NaN
    or huge), so they are not metrics of anything (docs/model.md §7); NaN keeps them out of
    any statistic that forgets to filter on status, and the status says why."""
    out = {k: np.asarray(v) for k, v in zip(METRIC_NAMES, m)}
    bad = out["status"] != STATUS_OK
    if bad.any():
        for k in METRIC_NAMES:
            if k != "status":
                out[k] = np.where(bad, np.nan, out[k])
    return out


def run_samples(
    config: StudyConfig, controller: str | Controller, indices: np.ndarray, pad_to: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Metrics (name -> [n]; NaN where status is not ok) and float32 e_pos [n, K] of Monte
    Carlo samples ``indices``."""
    m, e_pos = _run(config, controller, indices, pad_to, e_pos_only)
    return defined_metrics(m), e_pos


def run_traces(config: StudyConfig, controller: str | Controller, indices: np.ndarray) -> dict[str, np.ndarray]:
    """All signals (name -> [n, K]) of Monte Carlo samples ``indices`` (``/traces``)."""
    _, sig = _run(config, controller, indices, 0, _signals)
    return dict(zip(SIGNAL_NAMES, sig))
