"""Gradient-based gain sensitivity of the Monte Carlo study (``ductjax sensitivity``).

For each controller, with the study's samples and disturbance sequences held fixed (common
random numbers, docs/model.md §8):

    J(g)       = (1 / n_ok) sum_{i ok} m_i(g, p_i)       m = ``[sensitivity] metric``
    dJ/dg                                                gradient w.r.t. each of its gains
    E_g        = g (dJ/dg) / J                           elasticity [-]
    dm_i/dp_i                                            per-sample local robustness sensitivity
                                                         to each uncertain plant parameter p

"ok" is status 0 (docs/model.md §7), as in ``/summary``. Results go to ``/sensitivity/<controller>/``.

Gradient mode: reverse, with ``jax.checkpoint`` on each outer block of the rollout's nested
scan (:data:`CHECKPOINT_EVERY` control steps). Sample i's metric depends only on its own plant
p_i, so ONE reverse pass over sum_i m_i gives the gain gradient and every per-sample parameter
gradient together (8 gain and 7 x n parameter directions). Forward mode needs one tangent per
direction: 8 for the gains, and 7 more (one broadcast tangent per parameter) for the
per-sample parameter gradients. It needs no tape, but its cost grows with the directions.

The measured cost and memory of each mode are in docs/performance.md.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ductjax import montecarlo as mc
from ductjax.config import SensitivitySection, StudyConfig, StudyError, TuningSection
from ductjax.jaxsetup import require_x64
from ductjax.metrics import STATUS_OK
from ductjax.params import ControllerParams, GainSet, TimeGrid, cast
from ductjax.progress import Progress, add_quiet_argument, silent

__all__ = [
    "HELP",
    "CHECKPOINT_EVERY",
    "Batch",
    "gains_array",
    "gains_from",
    "chunk_ranges",
    "evaluate",
    "value_and_grads",
    "mean_and_grad",
    "mean_metric",
    "on_every_device",
    "central_differences",
    "GainSensitivity",
    "gain_sensitivity",
    "check_target",
    "ensure_target",
    "format_table",
    "add_arguments",
    "main",
]

HELP = "gradient of the mean metric w.r.t. the gains, elasticities, FD check, parameter gradients"

#: Control steps per checkpointed block: the tape keeps N / 10 carries and one recomputed
#: block of 10 steps x 10 RK4 substeps; 10 is faster and smaller than 40 (docs/performance.md).
CHECKPOINT_EVERY = 10


def _nothing(signals: Any) -> tuple[()]:
    return ()


def _grid(config: StudyConfig) -> TimeGrid:
    return mc.time_grid(config, trace_every=min(CHECKPOINT_EVERY, config.time.n_steps))


def gains_array(gains: GainSet) -> np.ndarray:
    """A controller's gains in its order (``Controller.gains``), float64 [n_gains]."""
    return np.array([float(v) for v in gains.values()])


def gains_from(like: GainSet, values: Any) -> GainSet:
    """The gains named as in ``like`` with ``values`` [n_gains] (in that order)."""
    return like.replace(values[i] for i in range(len(like)))


@dataclasses.dataclass(frozen=True)
class Batch:
    """Samples ``indices`` padded to a fixed size: their true plants, disturbance keys and a
    weight of 1 per real sample and 0 per padding sample (padding only keeps one shape, so
    every chunk compiles once). Build it with :meth:`of`."""

    indices: np.ndarray  # [n] the real samples
    n: int
    draws: dict[str, np.ndarray]  # uncertain parameter -> [size]
    plants: Any  # PlantParams, every leaf [size]
    keys: Any  # disturbance keys [size]
    weight: Any  # [size]

    @classmethod
    def of(cls, config: StudyConfig, indices: np.ndarray, size: int | None = None) -> Batch:
        indices = np.asarray(indices, np.int64)
        n = len(indices)
        size = max(size or n, n)
        idx = np.concatenate([indices, np.full(size - n, indices[-1])]).astype(np.uint32)
        draws = mc.draw_samples(config, idx)
        return cls(
            indices=indices,
            n=n,
            draws=draws,
            plants=mc.plant_batch(config, draws, size),
            keys=mc.sample_keys(config.study.seed, idx)[1],
            weight=jnp.asarray(np.arange(size) < n, mc.dtype_of(config)),
        )


def _static(config: StudyConfig) -> tuple[Any, Any, Any, Any]:
    """(nominal model, dt, route, sensor) of the controller, in the study dtype."""
    cp = mc.controller_params(config)
    return cp.model, cp.dt, cast(config.reference, mc.dtype_of(config)), mc.sensor_params(config)


def _metrics(gains, plants, keys, model, dt, route, sensor, controller, grid, names, checkpoint):
    cparams = ControllerParams(gains=gains, model=model, dt=dt)
    m, _ = mc.batch_rollout(
        plants,
        cparams,
        route,
        keys,
        sensor,
        controller=controller,
        grid=grid,
        observe=_nothing,
        checkpoint=checkpoint,
    )
    return jnp.stack([getattr(m, k) for k in names]), m.status


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names"))
def _forward(gains, plants, keys, model, dt, route, sensor, *, controller, grid, names):
    return _metrics(gains, plants, keys, model, dt, route, sensor, controller, grid, names, False)


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names", "reduce"))
def _value_and_grads(
    gains, plants, keys, model, dt, route, sensor, weights, *, controller, grid, names, reduce
):
    def f(g, p):
        values, status = _metrics(
            g, p, keys, model, dt, route, sensor, controller, grid, names, True
        )
        return reduce(values, status, weights), (values, status)

    (value, (values, status)), (g_bar, p_bar) = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(
        gains, plants
    )
    return value, values, status, g_bar, p_bar


def evaluate(
    config: StudyConfig, controller: str, gains: GainSet, batch: Batch, names: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Forward only: (metric values [len(names), n], status [n]) of the batch's real samples."""
    require_x64()
    model, dt, route, sensor = _static(config)
    values, status = _forward(
        cast(gains, mc.dtype_of(config)),
        batch.plants,
        batch.keys,
        model,
        dt,
        route,
        sensor,
        controller=config.controller(controller),
        grid=_grid(config),
        names=names,
    )
    return np.asarray(values)[:, : batch.n], np.asarray(status)[: batch.n]


def value_and_grads(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    batch: Batch,
    names: tuple[str, ...],
    reduce: Callable[[Any, Any, Any], Any],
    weights: Any,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One reverse pass of ``reduce(values [len(names), size], status [size], weights)``.

    ``reduce`` must be a module-level function (it is a static argument of ``jit``).

    Returns:
        (value, values [len(names), n], status [n], d value/d gains [n_gains] in the
        controller's order,
        d value/d p [n] for each uncertain parameter p).
    """
    require_x64()
    model, dt, route, sensor = _static(config)
    value, values, status, g_bar, p_bar = _value_and_grads(
        cast(gains, mc.dtype_of(config)),
        batch.plants,
        batch.keys,
        model,
        dt,
        route,
        sensor,
        weights,
        controller=config.controller(controller),
        grid=_grid(config),
        names=names,
        reduce=reduce,
    )
    n = batch.n
    params = {k: np.asarray(getattr(p_bar, k))[:n] for k in batch.draws}
    return (
        float(value),
        np.asarray(values)[:, :n],
        np.asarray(status)[:n],
        gains_array(g_bar),
        params,
    )


def _ok_weighted_sum(values: Any, status: Any, weight: Any) -> Any:
    """sum_i weight_i m_i over the samples with status 0 (``values`` has one row)."""
    return jnp.sum(weight * jnp.where(status == STATUS_OK, values[0], 0.0))


def chunk_ranges(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, n)) for a in range(0, n, size)]


def mean_and_grad(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    n: int,
    metric: str,
    progress: Progress | None = None,
) -> tuple[float, np.ndarray, int, dict[str, np.ndarray]]:
    """J over samples 0..n-1 (status 0 only) and its gradient, accumulated over chunks of
    ``[study] chunk_size`` samples so that memory does not grow with n. ``progress`` (if
    given, in a phase the caller started) gets one update per chunk.

    Returns:
        (J, dJ/dg [n_gains] in the controller's order, n_ok, dm_i/dp_i [n] per uncertain parameter; NaN
        where sample i is not ok).
    """
    size = min(config.study.chunk_size, n)
    total, g_sum, n_ok = 0.0, np.zeros(len(gains)), 0
    params: dict[str, list[np.ndarray]] = {}

    def chunk(r: tuple[int, int]) -> tuple:
        b = Batch.of(config, np.arange(*r), size)
        return value_and_grads(config, controller, gains, b, (metric,), _ok_weighted_sum, b.weight)

    shown = silent(progress)
    done = [0]

    def finished(r: tuple[int, int]) -> None:
        done[0] += r[1] - r[0]
        shown.update(samples=done[0])

    # Accumulated in chunk order, whichever device ran a chunk: the same sums, bit for bit.
    for value, _, status, g_bar, p_bar in on_every_device(chunk, chunk_ranges(n, size), finished):
        ok = status == STATUS_OK
        total, g_sum, n_ok = total + value, g_sum + g_bar, n_ok + int(ok.sum())
        for k, v in p_bar.items():
            params.setdefault(k, []).append(np.where(ok, v, np.nan))
    denom = max(n_ok, 1)
    return total / denom, g_sum / denom, n_ok, {k: np.concatenate(v) for k, v in params.items()}


def on_every_device(
    fn: Callable[[Any], Any], items: list, on_done: Callable[[Any], None] | None = None
) -> list:
    """[fn(item) for item in items], item j computed on local device j mod D, one thread
    per device (a CPU device computes in the thread that waits for it; see
    ``montecarlo.evaluate``). Each call is the same program on the same inputs wherever it
    runs, so the results are bitwise those of one device; they come back in item order.
    ``on_done(item)`` is called as each item finishes (one at a time: a progress display)."""
    devices = _devices()
    lock = threading.Lock()

    def run(item: Any) -> Any:
        out = fn(item)
        if on_done is not None:
            with lock:
                on_done(item)
        return out

    if len(devices) == 1 or len(items) == 1:
        return [run(it) for it in items]

    def worker(d: int) -> list[tuple[int, Any]]:
        with jax.default_device(devices[d]):
            return [(j, run(items[j])) for j in range(d, len(items), len(devices))]

    with ThreadPoolExecutor(max_workers=len(devices)) as pool:
        done = dict(r for rs in pool.map(worker, range(min(len(devices), len(items)))) for r in rs)
    return [done[j] for j in range(len(items))]


def _devices() -> list:
    return jax.local_devices()


def mean_metric(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    n: int,
    metric: str,
    progress: Progress | None = None,
) -> float:
    """J over samples 0..n-1 (status 0 only), forward only, in chunks (one ``progress``
    update per chunk)."""
    size = min(config.study.chunk_size, n)
    total, n_ok = 0.0, 0

    def chunk(r: tuple[int, int]) -> tuple:
        return evaluate(config, controller, gains, Batch.of(config, np.arange(*r), size), (metric,))

    shown = silent(progress)
    for values, status in on_every_device(chunk, chunk_ranges(n, size), lambda _: shown.update()):
        ok = status == STATUS_OK
        total, n_ok = total + float(values[0][ok].sum()), n_ok + int(ok.sum())
    return total / max(n_ok, 1)


def central_differences(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    n: int,
    metric: str,
    step: float,
    progress: Progress | None = None,
) -> np.ndarray:
    """(J(g + h e_j) - J(g - h e_j)) / 2h for each of the controller's gains, with
    h = step |g_j| (step itself where g_j = 0); ``progress`` gets one update per forward
    chunk (2 n_gains ceil(n / chunk_size) of them)."""
    g0 = gains_array(gains)
    out = np.full(len(g0), np.nan)
    for j in range(len(g0)):
        h = step * (abs(g0[j]) or 1.0)
        plus, minus = g0.copy(), g0.copy()
        plus[j] += h
        minus[j] -= h
        jp = mean_metric(config, controller, gains_from(gains, plus), n, metric, progress)
        jm = mean_metric(config, controller, gains_from(gains, minus), n, metric, progress)
        out[j] = (jp - jm) / (2.0 * h)
    return out


def relative_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| / max(|a|, |b|), 0 where both are 0."""
    scale = np.maximum(np.abs(a), np.abs(b))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(scale > 0, np.abs(a - b) / np.where(scale > 0, scale, 1.0), 0.0)


@dataclasses.dataclass(frozen=True)
class GainSensitivity:
    """The sensitivity of one controller; gain arrays are [n_gains] in ``gain_names`` order
    (the controller's)."""

    controller: str
    metric: str
    gain_names: tuple[str, ...]
    J: float
    n_samples: int
    n_ok: int
    gains: np.ndarray
    grad: np.ndarray  # dJ/dg
    elasticity: np.ndarray  # g dJ/dg / J
    fd_samples: int  # the FD check uses samples 0..fd_samples-1
    fd_step: float
    fd_grad: np.ndarray  # central differences of J over the FD samples (NaN: not read)
    fd_grad_ad: np.ndarray  # the AD gradient of that same J
    fd_rel_err: np.ndarray
    param_grad: dict[str, np.ndarray]  # dm_i/dp_i [n_samples]
    seconds: float

    @property
    def fd_max_rel_err(self) -> float:
        """The worst relative error over the entries with |grad| > 1e-6 |J| (the
        correctness goal of the FD check)."""
        big = np.abs(self.fd_grad_ad) > 1e-6 * abs(self.J)
        big &= np.isfinite(self.fd_grad)
        return float(self.fd_rel_err[big].max()) if big.any() else 0.0

    def tree(self) -> dict[str, Any]:
        """The ``/sensitivity/<controller>/`` group for :func:`ductjax.store.write_group`."""
        return {
            "gain_names": np.array(self.gain_names),
            "gains": self.gains,
            "grad": self.grad,
            "elasticity": self.elasticity,
            "fd_grad": self.fd_grad,
            "fd_grad_ad": self.fd_grad_ad,
            "fd_rel_err": self.fd_rel_err,
            "param_grad": dict(self.param_grad),
            "attrs": {
                "metric": self.metric,
                "J": self.J,
                "n_samples": self.n_samples,
                "n_ok": self.n_ok,
                "fd_samples": self.fd_samples,
                "fd_step": self.fd_step,
                "fd_max_rel_err": self.fd_max_rel_err,
                "mode": f"reverse, jax.checkpoint every {CHECKPOINT_EVERY} control steps",
                "seconds": self.seconds,
            },
        }


def gain_sensitivity(
    config: StudyConfig, controller: str, progress: Progress | None = None
) -> GainSensitivity:
    """J, its gain gradient and elasticities, the FD check and the per-sample parameter
    gradients of one controller at the study's gains (``[sensitivity]`` keys).

    ``progress`` (silent if None) shows the phases ``<controller>: gradient`` (forward and
    reverse pass, one step per chunk) and ``<controller>: fd check`` (the forward passes of
    the central differences, one step per chunk)."""
    t0 = time.perf_counter()
    p = silent(progress)
    s = config.sensitivity
    n = config.study.n_samples
    gains = config.gains_of(controller)
    size = config.study.chunk_size
    m = n if s.fd_samples == 0 else min(s.fd_samples, n)
    chunks_n, chunks_m = len(chunk_ranges(n, min(size, n))), len(chunk_ranges(m, min(size, m)))
    p.phase(f"{controller}: gradient", chunks_n + (chunks_m if m != n else 0), "chunk")
    J, grad, n_ok, params = mean_and_grad(config, controller, gains, n, s.metric, p)
    grad_m = grad if m == n else mean_and_grad(config, controller, gains, m, s.metric, p)[1]
    p.phase(f"{controller}: fd check", 2 * len(gains) * chunks_m, "chunk")
    fd = central_differences(config, controller, gains, m, s.metric, s.fd_step, p)
    p.end()
    g0 = gains_array(gains)
    with np.errstate(invalid="ignore", divide="ignore"):
        elasticity = g0 * grad / J
    return GainSensitivity(
        controller=controller,
        metric=s.metric,
        gain_names=gains.names,
        J=J,
        n_samples=n,
        n_ok=n_ok,
        gains=g0,
        grad=grad,
        elasticity=elasticity,
        fd_samples=m,
        fd_step=s.fd_step,
        fd_grad=fd,
        fd_grad_ad=grad_m,
        fd_rel_err=np.where(np.isfinite(fd), relative_error(fd, grad_m), np.nan),
        param_grad=params,
        seconds=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------------------
# Where the group goes


def _core_fingerprint(config: StudyConfig) -> str:
    """What fixes the samples and the engine; the [sensitivity] and [tuning] keys do not."""
    return dataclasses.replace(
        config, sensitivity=SensitivitySection(), tuning=TuningSection()
    ).fingerprint()


def check_target(config: StudyConfig, out: Path | None, study_arg: str) -> Path:
    """The file the group will go to, checked before anything runs.

    Without ``out`` it is the study's own results file, which must exist. With ``out`` it is
    that file: an existing results file of the same study gets the group added, otherwise a
    new file is made (see :func:`ensure_target`).

    Raises:
        StudyError: no results file without ``out``, or a file from another study.
    """
    from ductjax import store

    path = config.default_out() if out is None else Path(out)
    if out is None and not store.is_finished(path):
        raise StudyError(
            f"{path}: no results file for study {config.name!r}; run `ductjax run {study_arg}` "
            f"first, or give --out FILE.h5 for a new file"
        )
    existing = store.existing_config(path)
    if existing is not None and _core_fingerprint(existing) != _core_fingerprint(config):
        raise StudyError(
            f"{path}: was computed from a different study (samples or model differ); "
            f"give another --out"
        )
    return path


def ensure_target(config: StudyConfig, path: Path) -> Path:
    """Create ``path`` with the root attributes and ``/samples`` if it does not exist: copied
    from the study's results file when that exists, else drawn here."""
    from ductjax import store
    from ductjax.study import provenance

    if path.exists():
        return path
    src = config.default_out()
    if store.is_finished(src) and _core_fingerprint(store.read_config(src)) == _core_fingerprint(
        config
    ):
        store.copy_study_core(src, path)
    else:
        draws = mc.draw_samples(config, np.arange(config.study.n_samples))
        store.write_study_core(path, config, provenance(0.0), draws)
    return path


# ----------------------------------------------------------------------------------------
# Command line


def format_table(r: GainSensitivity, config: StudyConfig) -> str:
    """Gains ranked by |elasticity|, then the uncertain parameters ranked by
    mean |dm/dp| x sd(p) / J (the relative change of m per one standard deviation of p)."""
    from ductjax.metrics import METRIC_UNITS

    unit = METRIC_UNITS[r.metric]
    lines = [
        f"{r.controller}: J = mean {r.metric} = {r.J:.6g} {unit} over {r.n_ok} of "
        f"{r.n_samples} samples; FD check on {r.fd_samples} samples, "
        f"max rel err {r.fd_max_rel_err:.2e}",
        f"  {'gain':5s} {'value':>9s} {'dJ/dg':>12s} {'elasticity':>11s} | FD set: "
        f"{'AD dJ/dg':>12s} {'FD dJ/dg':>12s} {'rel err':>9s}",
    ]
    for j in sorted(range(len(r.gain_names)), key=lambda j: -abs(r.elasticity[j])):
        lines.append(
            f"  {r.gain_names[j]:5s} {r.gains[j]:9.4g} {r.grad[j]:12.4e} {r.elasticity[j]:11.4f} |"
            f"         {r.fd_grad_ad[j]:12.4e} {r.fd_grad[j]:12.4e} {r.fd_rel_err[j]:9.1e}"
        )
    samples = mc.draw_samples(config, np.arange(r.n_samples))
    rows = []
    for k, g in r.param_grad.items():
        mean_abs = float(np.nanmean(np.abs(g)))
        rows.append((k, mean_abs, mean_abs * float(np.std(samples[k])) / r.J))
    lines.append(f"  {'parameter':15s} {'mean |dm/dp|':>13s} {'x sd(p) / J':>12s}")
    for k, mean_abs, rel in sorted(rows, key=lambda x: -x[2]):
        lines.append(f"  {k:15s} {mean_abs:13.4e} {rel:12.4f}")
    return "\n".join(lines)


def add_target_arguments(p: Any) -> None:
    """``--out`` and ``--quiet`` of every command that adds its group to a study's results
    file by :func:`check_target` (sensitivity, worst-case, margin, rare)."""
    p.add_argument(
        "--out",
        type=Path,
        help="write to this file instead of the study's results file (made if absent)",
    )
    add_quiet_argument(p)


def add_arguments(p: Any) -> None:
    p.add_argument("study", help="study file (TOML)")
    add_target_arguments(p)


def main(args: Any) -> int:
    from ductjax import store
    from ductjax.config import load_study

    config = load_study(args.study)
    # Checked before the lock (which makes the folder), and again under it.
    with store.writer_lock(check_target(config, args.out, args.study)):
        target = check_target(config, args.out, args.study)
        with Progress("sensitivity", quiet=args.quiet) as p:
            results = {c: gain_sensitivity(config, c, p) for c in config.controller_names}
        from ductjax.plots import use_study

        use_study(config)
        trees = {c: r.tree() for c, r in results.items()}
        store.write_group(ensure_target(config, target), "sensitivity", trees)
    for r in results.values():
        print(format_table(r, config))
    print(f"wrote /sensitivity to {target}")
    for f in figures(trees, target.parent):
        print(f"wrote {f}")
    return 0


def figures(trees: dict[str, Any], out_dir: Path) -> list[Path]:
    """The elasticity tornado per controller and the parameter bar chart (drawn by the
    report module, so that they look the same in the report)."""
    from ductjax.report import group_figures

    return group_figures("sensitivity", trees, out_dir)
