"""The batched gradient engine: a study's rollouts of a padded batch of samples, with one
reverse pass for the gradient of any scalar of their metrics.

One public entry point, :func:`batch_metrics`, takes the controller's parameters
(:class:`~ductjax.model.params.ControllerParams`: gains, nominal model, period) and a
:class:`Batch` (the samples' true plants and disturbance keys, and the study's fixtures: the
controller, the route, the sensor and the time grid). ``sensitivity``, ``tuning`` and the
worst-case search all call it; the Monte Carlo engine (``montecarlo.evaluate``) is the
forward-only, compiled-once twin for the study itself.

Gradient mode: reverse, with ``jax.checkpoint`` on each outer block of the rollout's nested
scan (:data:`CHECKPOINT_EVERY` control steps). Sample i's metric depends only on its own plant
p_i, so ONE reverse pass over sum_i m_i gives the gain gradient and every per-sample parameter
gradient together. The measured cost and memory of each mode are in docs/performance.md.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ductjax.base.jaxsetup import require_x64
from ductjax.engine import montecarlo as mc
from ductjax.engine import programs
from ductjax.model.config import StudyConfig
from ductjax.model.controllers.base import Controller
from ductjax.model.params import ControllerParams, GainSet, TimeGrid

__all__ = [
    "CHECKPOINT_EVERY",
    "Batch",
    "BatchMetrics",
    "Pullback",
    "batch_pullback",
    "batch_metrics",
    "compile_ahead",
    "controller_params",
    "gains_array",
    "gains_from",
    "chunk_ranges",
    "on_every_device",
]

#: Control steps per checkpointed block: the tape keeps N / 10 carries and one recomputed
#: block of 10 steps x 10 RK4 substeps; 10 is faster and smaller than 40 (docs/performance.md).
CHECKPOINT_EVERY = 10


def gains_array(gains: GainSet) -> np.ndarray:
    """A controller's gains in its order (``Controller.gains``), float64 [n_gains]."""
    return np.array([float(v) for v in gains.values()])


def gains_from(like: GainSet, values: Any) -> GainSet:
    """The gains named as in ``like`` with ``values`` [n_gains] (in that order)."""
    return like.replace(values[i] for i in range(len(like)))


#: The parameters :func:`batch_metrics` differentiates: the gains (default: the study's gains
#: of the controller), the nominal model and the control period, in the study dtype.
controller_params = mc.controller_params


@dataclasses.dataclass(frozen=True)
class Batch:
    """Samples padded to a fixed size, and what their rollouts share.

    The padding only keeps one shape, so every chunk compiles once: it has weight 0, and the
    results of :func:`batch_metrics` are cut to the ``n`` real samples. Build one with
    :meth:`of` (study samples by index) or :meth:`of_draws` (any parameter values).
    """

    n: int  # the real samples
    draws: dict[str, np.ndarray]  # uncertain parameter -> [size]
    plants: Any  # PlantParams, every leaf [size]
    keys: Any  # disturbance keys [size]
    weight: Any  # [size], 1 per real sample, 0 per padding sample
    controller: Controller
    route: Any  # the reference path, in the study dtype
    sensor: Any  # SensorParams or None (noise off)
    grid: TimeGrid

    @classmethod
    def of_draws(
        cls,
        config: StudyConfig | mc.Prepared,
        controller: str | Controller,
        draws: dict[str, Any],
        *,
        keys: Any,
        n: int | None = None,
    ) -> Batch:
        """The batch of plants ``draws`` (uncertain parameter -> [size]; the others at the
        study's values) with disturbance keys ``keys`` [size]; the first ``n`` (default all)
        are real. ``config``: the prepared study (``montecarlo.prepare``) or its config."""
        engine = mc.prepare(config)
        size = len(keys)
        n = size if n is None else n
        grid = engine.grid
        return cls(
            n=n,
            draws=draws,
            plants=mc.plant_batch(engine, draws, size),
            keys=keys,
            weight=jnp.asarray(np.arange(size) < n, engine.dtype),
            controller=engine.controller(controller),
            route=engine.path,
            sensor=engine.sensor,
            grid=dataclasses.replace(grid, trace_every=min(CHECKPOINT_EVERY, grid.n_steps)),
        )

    @classmethod
    def of(
        cls,
        config: StudyConfig | mc.Prepared,
        controller: str | Controller,
        indices: np.ndarray,
        *,
        size: int | None = None,
    ) -> Batch:
        """Study samples ``indices`` [n] (their draws and disturbance keys, docs/model.md §8),
        padded with repeats of the last to ``size``."""
        engine = mc.prepare(config)
        indices = np.asarray(indices, np.int64)
        n = len(indices)
        size = max(size or n, n)
        idx = np.concatenate([indices, np.full(size - n, indices[-1])]).astype(np.uint32)
        draws = mc.draw_samples(engine, idx)
        keys = mc.sample_keys(engine.study.seed, idx)[1]
        return cls.of_draws(engine, controller, draws, keys=keys, n=n)


@dataclasses.dataclass(frozen=True)
class BatchMetrics:
    """What :func:`batch_metrics` returns, cut to the batch's real samples.

    ``value`` is ``reduce(values, status, weights)`` (NaN without ``reduce``);
    ``grad_gains`` [n_gains] is d value / d gains in the controller's order and
    ``grad_params`` maps each uncertain parameter p to d value / d p_i [n] (both empty
    without ``reduce``)."""

    values: np.ndarray  # [len(names) + len(monitors), n]
    status: np.ndarray  # [n]
    value: float = float("nan")
    grad_gains: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    grad_params: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def _nothing(signals: Any) -> tuple[()]:
    return ()


def _metrics(cparams, plants, keys, route, sensor, controller, grid, names, checkpoint, monitors):
    """The metrics ``names``, then the robustness rho of each of ``monitors``, as rows
    [len(names) + len(monitors), size], and the status [size]."""
    out = mc.batch_rollout(
        plants,
        cparams,
        route,
        keys,
        sensor,
        controller=controller,
        grid=grid,
        observe=_nothing,
        checkpoint=checkpoint,
        monitors=monitors,
    )
    m = out[0]
    rows = [getattr(m, k) for k in names]
    if monitors:  # rho [size, R]: one row per formula
        rows += [out[2][:, j] for j in range(len(monitors))]
    return jnp.stack(rows), m.status


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names", "monitors"))
def _forward(cparams, plants, keys, route, sensor, *, controller, grid, names, monitors=()):
    return _metrics(cparams, plants, keys, route, sensor, controller, grid, names, False, monitors)


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names", "reduce", "monitors"))
def _value_and_grads(
    cparams, plants, keys, route, sensor, weights, *, controller, grid, names, reduce, monitors=()
):
    def f(g, p):
        cp = dataclasses.replace(cparams, gains=g)
        values, status = _metrics(
            cp, p, keys, route, sensor, controller, grid, names, True, monitors
        )
        return reduce(values, status, weights), (values, status)

    (value, (values, status)), (g_bar, p_bar) = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(
        cparams.gains, plants
    )
    return value, values, status, g_bar, p_bar


def _pulled(cparams, plants, keys, route, sensor, controller, grid, names):
    """``jax.vjp`` of the metrics w.r.t. (gains, plants): (values, pullback, status)."""

    def f(g, p):
        cp = dataclasses.replace(cparams, gains=g)
        return _metrics(cp, p, keys, route, sensor, controller, grid, names, True, ())

    return jax.vjp(f, cparams.gains, plants, has_aux=True)


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names"))
def _values_and_pullback(cparams, plants, keys, route, sensor, *, controller, grid, names):
    # The pullback leaves the program as its residual arrays, not as the vjp function: a
    # function's tree holds its jaxpr, which neither pickles nor prints without an address,
    # so neither this program nor _pull would have a key without tracing
    # (ductjax.engine.program_keys) and a warm process would trace both.
    values, pullback, status = _pulled(
        cparams, plants, keys, route, sensor, controller, grid, names
    )
    return values, status, jax.tree_util.tree_leaves(pullback)


@functools.partial(jax.jit, static_argnames=("controller", "grid", "names"), keep_unused=True)
def _pull(cparams, plants, keys, route, sensor, residuals, cotangent, *, controller, grid, names):
    # The vjp's tree, from an abstract trace of the same function (nothing of it is staged
    # into this program), filled with the residuals _values_and_pullback computed. The
    # rollout's inputs are only read for their shapes; they are kept as unused parameters
    # (keep_unused), because an executable loaded from the store is called with the
    # arguments it was compiled for, and the one jit compiles without them does not load.
    tree = jax.tree_util.tree_structure(
        jax.eval_shape(
            lambda *a: _pulled(*a, controller, grid, names)[1], cparams, plants, keys, route, sensor
        )
    )
    return jax.tree_util.tree_unflatten(tree, residuals)(cotangent)


def _rollout_args(
    cparams: ControllerParams, batch: Batch, names: tuple[str, ...], monitors: tuple = ()
) -> tuple[tuple, dict]:
    """(args, static) of the gradient engine's programs for ``batch``; ``monitors`` only
    where there are some, so that a metrics-only call is the program it always was."""
    statics = {"controller": batch.controller, "grid": batch.grid, "names": names}
    if monitors:
        statics["monitors"] = tuple(monitors)
    return (cparams, batch.plants, batch.keys, batch.route, batch.sensor), statics


def _call(
    cparams: ControllerParams,
    batch: Batch,
    names: tuple[str, ...],
    reduce: Callable | None,
    weights: Any,
    monitors: tuple = (),
) -> tuple[Any, str, tuple, dict]:
    """The program of :func:`batch_metrics` as (jitted, tag, args, static)."""
    args, statics = _rollout_args(cparams, batch, names, monitors)
    if reduce is None:
        return _forward, "forward", args, statics
    weights = batch.weight if weights is None else weights
    return _value_and_grads, "gradient", (*args, weights), {**statics, "reduce": reduce}


def batch_metrics(
    cparams: ControllerParams,
    batch: Batch,
    names: tuple[str, ...],
    *,
    reduce: Callable[[Any, Any, Any], Any] | None = None,
    weights: Any = None,
    monitors: tuple = (),
) -> BatchMetrics:
    """The metrics ``names`` of every sample of ``batch`` under ``cparams``; with ``reduce``,
    also one reverse pass of ``reduce(values [len(names), size], status [size], weights)``
    w.r.t. the gains and every sample's uncertain parameters.

    ``reduce`` must be a module-level function (it is a static argument of ``jit``);
    ``weights`` is any pytree it needs (default: the batch's weights, 0 on padding). The
    program runs on the current default device (``jax.default_device``, the first local
    device otherwise), compiled once per process for every device (:mod:`ductjax.engine.programs`).

    ``monitors`` (:class:`ductjax.model.stl.Monitor`, static) add one row per formula after the
    metrics' rows: its exact robustness rho at t = 0 [the predicates' unit], computed inside
    the program from the per-step signals (``rollout(..., monitors=)``); ``reduce`` and its
    reverse pass see them like the metrics (min and max have a subgradient: the active
    sample's, docs/model.md "Worst case and margins").
    """
    require_x64()
    f, tag, args, static = _call(cparams, batch, names, reduce, weights, tuple(monitors))
    out = programs.run(f, tag, args, static=static, device=programs.current_device())
    n = batch.n
    if reduce is None:
        values, status = out
        return BatchMetrics(np.asarray(values)[:, :n], np.asarray(status)[:n])
    value, values, status, g_bar, p_bar = out
    return BatchMetrics(
        values=np.asarray(values)[:, :n],
        status=np.asarray(status)[:n],
        value=float(value),
        grad_gains=gains_array(g_bar),
        grad_params={k: np.asarray(getattr(p_bar, k))[:n] for k in batch.draws},
    )


def compile_ahead(
    calls: list[tuple[ControllerParams, Batch, tuple[str, ...], Callable | None, Any]],
    pullbacks: list[tuple[ControllerParams, Batch, tuple[str, ...]]] = (),
) -> None:
    """Compile the programs of the :func:`batch_metrics` calls ``calls`` [(cparams, batch,
    names, reduce, weights)] and of the :func:`batch_pullback` calls ``pullbacks`` [(cparams,
    batch, names)] (its two programs: the reverse pass from the forward pass's abstract
    output) at once, one per device thread, before they are made."""
    requests = [_call(*c) for c in calls]
    for cparams, batch, names in pullbacks:
        args, statics = _rollout_args(cparams, batch, names)
        # the residuals' shapes: from the forward program where this process or the store
        # has it, without tracing; else from an abstract trace
        out = programs.output_shapes(_values_and_pullback, "values-pullback", args, static=statics)
        values, _, residuals = out or _values_and_pullback.eval_shape(*args, **statics)
        cotangent = jax.ShapeDtypeStruct((values.shape[0], len(batch.keys)), values.dtype)
        requests += [
            (_values_and_pullback, "values-pullback", args, statics),
            (_pull, "pullback", (*args, _abstract(residuals), cotangent), statics),
        ]
    programs.compile_ahead(requests)


def _abstract(tree: Any) -> Any:
    """``tree`` with each leaf as a ``jax.ShapeDtypeStruct`` of its shape, dtype and weak type
    only (no device: the program is placed where it is compiled), the signature the real
    arrays will have."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(x.weak_type)), tree
    )


@dataclasses.dataclass(frozen=True)
class Pullback:
    """The forward pass of :func:`batch_pullback`: the metrics, and the reverse pass kept
    for any cotangent (its residuals: one carry per checkpointed block per sample, on the
    device that ran it)."""

    values: np.ndarray  # [len(names), n]
    status: np.ndarray  # [n]
    batch: Batch
    cparams: ControllerParams
    names: tuple[str, ...]
    residuals: list  # the reverse pass's residual arrays, on ``device``
    device: Any

    def __call__(self, cotangent: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """d/d(gains, uncertain parameters) of sum(cotangent * values), with ``cotangent``
        [len(names), n]: (grad_gains [n_gains], uncertain parameter -> [n])."""
        size, n = len(self.batch.keys), self.batch.n
        ct = np.zeros((self.values.shape[0], size))
        ct[:, :n] = cotangent  # the padding's metrics count for nothing
        args, statics = _rollout_args(self.cparams, self.batch, self.names)
        args = (*args, self.residuals, jnp.asarray(ct, self.values.dtype))
        g_bar, p_bar = programs.run(_pull, "pullback", args, static=statics, device=self.device)
        grads = {k: np.asarray(getattr(p_bar, k))[:n] for k in self.batch.draws}
        return gains_array(g_bar), grads


def batch_pullback(cparams: ControllerParams, batch: Batch, names: tuple[str, ...]) -> Pullback:
    """The metrics ``names`` of ``batch`` under ``cparams`` and their reverse pass, to be
    pulled back later with any cotangent: two programs where :func:`batch_metrics` is one,
    for an objective that needs every sample's metrics before its cotangent is known (the
    tuner's CVaR), with the samples split over the devices."""
    require_x64()
    args, statics = _rollout_args(cparams, batch, names)
    device = programs.current_device()
    values, status, residuals = programs.run(
        _values_and_pullback, "values-pullback", args, static=statics, device=device
    )
    n = batch.n
    return Pullback(
        np.asarray(values)[:, :n], np.asarray(status)[:n], batch, cparams, names, residuals, device
    )


def chunk_ranges(n: int, size: int) -> list[tuple[int, int]]:
    """[start, stop) of the chunks of ``size`` that cover samples 0..n-1."""
    return [(a, min(a + size, n)) for a in range(0, n, size)]


def on_every_device(
    fn: Callable[[Any], Any], items: list, on_done: Callable[[Any], None] | None = None
) -> list:
    """[fn(item) for item in items] over the local devices, one thread per device, each
    taking the next item as it becomes free (a CPU device computes in the thread that waits
    for it; see ``montecarlo.evaluate``). Each call is the same program on the same inputs
    wherever it runs, so the results are bitwise those of one device; they come back in
    item order.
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

    queue = iter(range(len(items)))  # each thread takes the next item as it is free

    def worker(d: int) -> list[tuple[int, Any]]:
        done = []
        with jax.default_device(devices[d]):
            while (j := next_item()) is not None:
                done.append((j, run(items[j])))
        return done

    def next_item() -> int | None:
        with lock:
            return next(queue, None)

    with ThreadPoolExecutor(max_workers=len(devices)) as pool:
        done = dict(r for rs in pool.map(worker, range(min(len(devices), len(items)))) for r in rs)
    return [done[j] for j in range(len(items))]


def _devices() -> list:
    return jax.local_devices()
