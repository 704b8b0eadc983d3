"""The batched engine: sampling with per-sample keys, ``vmap`` over samples, ``jit`` once.

Keys (docs/model.md §8, common random numbers): with ``root = key(seed)``, sample i uses
``fold_in(root, i)``, split into a plant key and a disturbance key. Uncertain parameter j (its
index in the canonical key list) is drawn from ``fold_in(plant_key, j)``. A sample's draws
therefore depend only on (seed, i), never on chunking, batching or which controller runs it;
both controllers of a sample see the same plant and the same disturbance sequence. The nominal
run uses the reserved index :data:`NOMINAL_INDEX`. The sensor noise, when on, comes from a
stream derived from the disturbance key (``ductjax.model.sensor``), so it too is common to both
controllers and turning it on leaves the brush forces as they were.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ductjax.base.jaxsetup import require_x64
from ductjax.engine import programs
from ductjax.model.config import StudyConfig
from ductjax.model.controllers import Controller
from ductjax.model.metrics import STATUS_OK
from ductjax.model.params import (
    STREAM_ORDER,
    ControllerParams,
    PlantParams,
    SensorParams,
    TimeGrid,
    cast,
    is_static,
)
from ductjax.model.rollout import (
    SIGNAL_NAMES,
    SUBSTEP_UNROLL,
    Horizon,
    e_pos_only,
    horizon,
    initial_carry,
    rollout,
    rollout_segment,
    segment_blocks,
)
from ductjax.model.signals import RHO_PREFIX

__all__ = [
    "NOMINAL_INDEX",
    "Prepared",
    "prepare",
    "time_grid",
    "dtype_of",
    "sample_keys",
    "draw_samples",
    "plant_batch",
    "controller_params",
    "sensor_params",
    "batch_rollout",
    "batch_segment",
    "evaluate",
    "run_nominal",
    "run_samples",
    "run_traces",
    "defined_metrics",
    "run_nominal_and_traces",
    "run_chunk",
    "piece_size",
    "piece_sizes",
    "device_batch",
]

NOMINAL_INDEX = 2**32 - 1  # fold_in index reserved for the nominal run's disturbance


@dataclasses.dataclass(frozen=True, eq=False)  # its arrays: compared by identity
class Prepared:
    """A study as the engine computes with it, made once by :func:`prepare`: what the rollout
    takes (docs/architecture.md, the engine layer), so that the engine functions take this and
    not the :class:`~ductjax.model.config.StudyConfig` (as gymnax's ``step(key, state, action,
    params)`` takes what it computes with).

    Every engine function also accepts the ``StudyConfig`` and prepares it (:func:`prepare`
    keeps the last few, so a study is turned into this once per process)."""

    dtype: Any  # jnp.float64 or jnp.float32 (``[study] dtype``)
    grid: TimeGrid  # the study's time grid (``[study] trace_every``)
    plant: PlantParams  # the nominal plant, the study's Python values
    path: Any  # the reference path, in the study dtype
    sensor: SensorParams | None  # the sensor std devs in the study dtype; None: noise off
    controllers: tuple[Controller, ...]  # in ``[study] controllers`` order
    cparams: tuple[ControllerParams, ...]  # each controller's, with the study's gains
    uncertainty: tuple  # the ``[uncertainty]`` entries (``config.Uncertain``)
    study: Any  # the ``[study]`` settings: seed, sampling, qmc_replicates
    shared: ControllerParams  # the shared ``[gains]`` table's parameters
    #: the compiled ``[requirements.<name>] formula`` monitors and their names, in order
    monitors: tuple = ()
    formula_names: tuple[str, ...] = ()

    def controller(self, name: str | Controller) -> Controller:
        """The study's controller called ``name`` (a :class:`Controller` is returned as is)."""
        if isinstance(name, Controller):
            return name
        for c in self.controllers:
            if c.name == name:
                return c
        from ductjax.model.config import StudyError

        raise StudyError(
            f"no controller {name!r} in [study] controllers "
            f"(names: {', '.join(c.name for c in self.controllers)})"
        )


def _cparams(gains: Any, plant: PlantParams, dt: float, dtype: Any) -> ControllerParams:
    return ControllerParams(
        gains=cast(gains, dtype), model=cast(plant, dtype), dt=jnp.asarray(dt, dtype)
    )


@functools.lru_cache(maxsize=8)
def _prepare(config: StudyConfig) -> Prepared:
    dtype = jnp.float32 if config.study.dtype == "float32" else jnp.float64
    controllers = config.controllers()
    dt = config.time.control_dt
    return Prepared(
        dtype=dtype,
        grid=TimeGrid(
            n_steps=config.time.n_steps,
            dt=dt,
            substeps=config.time.substeps,
            trace_every=config.study.trace_every,
        ),
        plant=config.plant,
        path=cast(config.reference, dtype),
        sensor=None if config.sensor.is_off() else cast(config.sensor, dtype),
        controllers=controllers,
        cparams=tuple(_cparams(config.gains_of(c), config.plant, dt, dtype) for c in controllers),
        uncertainty=config.uncertainty,
        study=config.study,
        shared=_cparams(config.gains, config.plant, dt, dtype),
        monitors=config.monitors(),
        formula_names=tuple(name for name, _ in config.requirements.formulas),
    )


def prepare(config: StudyConfig | Prepared) -> Prepared:
    """The study turned into what the engine computes with (a :class:`Prepared` is returned
    as is). The last few are kept (a config is frozen and hashable), so every engine call of
    one study finds the same one."""
    if isinstance(config, Prepared):
        return config
    require_x64()  # its arrays are cast to the study dtype: never cache float32 in x64's place
    return _prepare(config)


def dtype_of(config: StudyConfig | Prepared) -> Any:
    return prepare(config).dtype


def time_grid(config: StudyConfig | Prepared, trace_every: int | None = None) -> TimeGrid:
    grid = prepare(config).grid
    return grid if trace_every is None else dataclasses.replace(grid, trace_every=trace_every)


def sample_keys(seed: int, indices: Any) -> tuple[Any, Any]:
    """(plant keys, disturbance keys) for sample ``indices`` [n] (uint32)."""
    plant_keys, disturbance_keys, _ = _keys_and_draws(seed, indices, ())
    return plant_keys, disturbance_keys


def _split_keys(seed: Any, indices: Any) -> tuple[Any, Any]:
    root = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(root, i)))(indices)
    return keys[:, 0], keys[:, 1]


def _draw(plant_keys: Any, uncertainty: tuple, numbers: tuple) -> dict[str, Any]:
    out = {}
    for u, nums in zip(uncertainty, numbers, strict=True):
        j = STREAM_ORDER.index(u.name)  # its random stream (docs/model.md §8)
        ks = jax.vmap(lambda k, j=j: jax.random.fold_in(k, j))(plant_keys)
        dist = u.dist if nums is None else u.dist.with_numbers(tuple(nums))
        out[u.name] = dist.draw(ks)  # ductjax.model.distributions
    return out


@functools.partial(jax.jit, static_argnames=("uncertainty",))
def _keys_and_draws_jit(
    seed: Any, indices: Any, numbers: tuple, uncertainty: tuple
) -> tuple[Any, Any, dict]:
    plant_keys, disturbance_keys = _split_keys(seed, indices)
    return plant_keys, disturbance_keys, _draw(plant_keys, uncertainty, numbers)


def _draw_program_args(uncertainty: tuple) -> tuple[tuple, tuple]:
    """(the static ``uncertainty`` of the draws program, its run-time numbers): a
    distribution whose numbers are run-time values (``numbers_at_run_time``) enters the
    static part with its numbers zeroed, so that one compiled program serves every range."""
    static, numbers = [], []
    for u in uncertainty:
        if type(u.dist).numbers_at_run_time:
            numbers.append(np.asarray(u.dist.numbers, np.float64))
            u = dataclasses.replace(u, dist=u.dist.with_numbers((0.0,) * len(u.dist.numbers)))
        else:
            numbers.append(None)
        static.append(u)
    return tuple(static), tuple(numbers)


#: Key and draw batches are padded to a power of two of at least this many samples, so that a
#: study's nominal run, traces and chunks share one compiled program (the draws are
#: elementwise, so the padding does not change a bit; see docs/performance.md).
_DRAW_BUCKET = 256


def _keys_and_draws(seed: int, indices: Any, uncertainty: tuple) -> tuple[Any, Any, dict]:
    """(plant keys [n], disturbance keys [n], drawn values: name -> float64 numpy [n])."""
    require_x64()  # the draws are float64 computations too
    idx = np.asarray(indices, np.uint32).reshape(-1)
    n = len(idx)
    size = max(_DRAW_BUCKET, 1 << max(n - 1, 0).bit_length())
    padded = np.concatenate([idx, np.zeros(size - n, np.uint32)])
    static, numbers = _draw_program_args(uncertainty)
    plant_keys, disturbance_keys, draws = programs.run(
        _keys_and_draws_jit,
        "draws",
        (np.int64(seed), padded, numbers),
        static={"uncertainty": static},
        device=programs.current_device(),
    )
    return (
        _take_keys(plant_keys, n),
        _take_keys(disturbance_keys, n),
        {k: np.array(v[:n]) for k, v in draws.items()},
    )


def _take_keys(keys: Any, n: int) -> Any:
    """The first n keys, sliced on the host (a device slice would compile per shape)."""
    data = np.asarray(jax.random.key_data(keys))[:n]
    return jax.random.wrap_key_data(data, impl=jax.random.key_impl(keys))


def draw_samples(config: StudyConfig | Prepared, indices: Any) -> dict[str, np.ndarray]:
    """The drawn plant values of samples ``indices``: parameter name -> float64 [n]."""
    engine = prepare(config)
    if engine.study.sampling == "sobol":  # docs/model.md, "Quasi-Monte Carlo"
        from ductjax.engine.qmc import sobol_draws

        # sobol_draws reads only .uncertainty and .study (seed, qmc_replicates)
        return sobol_draws(engine, np.asarray(indices, np.int64))
    return _keys_and_draws(engine.study.seed, indices, engine.uncertainty)[2]


def _study_draws(engine: Prepared, indices: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """(disturbance keys [n], drawn plant values) of samples ``indices``: the keys always from
    the sample's own key, the values from the Sobol points under ``sampling = "sobol"``."""
    _, disturbance_keys, draws = _keys_and_draws(engine.study.seed, indices, engine.uncertainty)
    if engine.study.sampling == "sobol":
        idx = np.asarray(indices, np.int64).reshape(-1)
        real = idx != NOMINAL_INDEX  # the nominal row's values are replaced by the nominal plant
        points = draw_samples(engine, idx[real])
        draws = {k: np.zeros(len(idx)) for k in points}
        for k, v in points.items():
            draws[k][real] = v
    return disturbance_keys, draws


def plant_batch(config: StudyConfig | Prepared, draws: dict[str, Any], n: int) -> PlantParams:
    """The true plants of n samples: every leaf a [n] array in the study dtype (static fields,
    such as ``load_transfer``, stay the study's)."""
    engine = prepare(config)
    dtype = engine.dtype
    leaves = {}
    for f in dataclasses.fields(PlantParams):
        v = getattr(engine.plant, f.name)
        if is_static(f):
            leaves[f.name] = v
        elif f.name in draws:
            leaves[f.name] = np.asarray(draws[f.name], dtype)
        else:  # numpy, not jnp: a device fill would compile one small program per shape
            leaves[f.name] = np.full((n,), v, dtype)
    return PlantParams(**leaves)


def controller_params(
    config: StudyConfig | Prepared, controller: str | Controller | None = None, gains: Any = None
) -> ControllerParams:
    """The controller's gains, nominal model and period, in the study dtype.

    The gains are ``gains`` if given, else the study's :class:`~ductjax.model.params.GainSet` of
    ``controller`` (prepared once); with neither, the shared ``[gains]`` table (which every
    built-in reads). A controller outside the study needs the ``StudyConfig`` (its own
    gains' defaults)."""
    engine = prepare(config)
    if gains is not None:
        return _cparams(gains, engine.plant, engine.grid.dt, engine.dtype)
    if controller is None:
        return engine.shared
    if isinstance(controller, str) or controller in engine.controllers:
        return engine.cparams[engine.controllers.index(engine.controller(controller))]
    if isinstance(config, Prepared):
        raise ValueError(f"controller {controller.name!r} is not one of the prepared study's")
    return _cparams(config.gains_of(controller), engine.plant, engine.grid.dt, engine.dtype)


def sensor_params(config: StudyConfig | Prepared) -> SensorParams | None:
    """The ``[sensor]`` std devs in the study dtype, or None when every one is 0 (noise off:
    the rollout then draws no noise at all)."""
    return prepare(config).sensor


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
    unroll: int | bool = SUBSTEP_UNROLL,
    checkpoint: bool = False,
    monitors: tuple = (),
) -> tuple[Any, Any] | tuple[Any, Any, Any]:
    """``vmap`` of :func:`~ductjax.model.rollout.rollout` over samples (leading axis of ``plants``
    and ``disturbance_keys``); the controller and the sensor are shared. ``checkpoint`` and
    ``monitors`` (then also rho [n, R]): see ``rollout``."""

    def one(p, key):
        return rollout(
            p,
            controller,
            cparams,
            path,
            key,
            grid,
            observe=observe,
            unroll=unroll,
            sensor=sensor,
            checkpoint=checkpoint,
            monitors=monitors,
        )

    return jax.vmap(one)(plants, disturbance_keys)


_batch_jit = jax.jit(
    batch_rollout, static_argnames=("controller", "grid", "observe", "unroll", "monitors")
)


def batch_segment(
    plants: PlantParams,
    cparams: ControllerParams,
    path: Any,
    disturbance_keys: Any,
    sensor: SensorParams | None,
    carry: Any,
    start: Any,
    steps: Horizon,
    *,
    controller: Controller,
    trace_every: int,
    dt: float,
    substeps: int,
    observe: Callable = e_pos_only,
    unroll: int | bool = SUBSTEP_UNROLL,
) -> tuple[Any, Any, Any]:
    """``vmap`` of :func:`~ductjax.model.rollout.rollout_segment` over samples (leading axis of
    ``plants``, ``disturbance_keys`` and ``carry``): the forward program, whose horizon
    ``steps`` and first block ``start`` are run-time values shared by the batch."""

    def one(p, key, c):
        return rollout_segment(
            p,
            controller,
            cparams,
            path,
            key,
            c,
            start,
            steps,
            trace_every=trace_every,
            dt=dt,
            substeps=substeps,
            observe=observe,
            unroll=unroll,
            sensor=sensor,
        )

    return jax.vmap(one)(plants, disturbance_keys, carry)


_segment_jit = jax.jit(
    batch_segment,
    static_argnames=("controller", "trace_every", "dt", "substeps", "observe", "unroll"),
)


def _signals(s: Any) -> Any:
    return s


def _signals_and_e_pos(s: Any) -> tuple[Any, Any]:
    """What a study records: every signal (for the nominal run and the traces) and the
    rollout's float32 e_pos (for ``/errors``), so that all three run one program. (e_pos
    taken from ex, ey on the host is bitwise equal in float64, but not in float32.)"""
    return s, e_pos_only(s)


def run_nominal(
    config: StudyConfig | Prepared, controller: str | Controller, *, batch_like: int = 0
) -> tuple[dict, dict]:
    """The nominal run (docs/results-format.md ``/nominal``): nominal plant, disturbance on, drawn from the
    seed. Returns (metrics: name -> scalar, signals: name -> [K])."""
    engine = prepare(config)
    nominal, _ = run_nominal_and_traces(engine, [controller], 0, batch_like=batch_like)
    return nominal[engine.controller(controller).name]


def run_nominal_and_traces(
    config: StudyConfig | Prepared, controllers: Any, n_trace: int, *, batch_like: int = 0
) -> tuple[dict, dict]:
    """The nominal run of each controller and the traces of Monte Carlo samples 0..n_trace-1,
    in one batch per controller (nominal first) on the study's one compiled program.

    Returns:
        ({controller: (metrics: name -> scalar, signals: name -> [K])},
         {controller: signals: name -> [n_trace, K]}; empty when n_trace is 0).
    """
    _, side = run_chunk(
        config, controllers, np.zeros(0, np.int64), n_trace=n_trace, batch_like=batch_like
    )
    return side


def run_chunk(
    config: StudyConfig | Prepared,
    controllers: Any,
    indices: np.ndarray,
    *,
    pad_to: int = 0,
    batch_like: int = 0,
    n_trace: int | None = None,
) -> tuple[dict[str, tuple[dict[str, np.ndarray], np.ndarray]], tuple[dict, dict] | None]:
    """:func:`run_samples` of every controller on samples ``indices``, all their pieces
    dispatched over the devices together; with ``n_trace`` given, the nominal run and the
    traces of samples 0..n_trace-1 (:func:`run_nominal_and_traces`) ride in the same batch.

    A sample's result does not depend on the batch it runs in (docs/performance.md), so the
    extra rows change no bit of the samples' results, nor theirs; a study puts them in its
    last chunk's padding, where they cost no engine time.

    Returns:
        ({controller: (metrics: name -> [n], float32 e_pos [n, K])},
         run_nominal_and_traces's pair, or None without ``n_trace``).
    """
    engine = prepare(config)
    indices = np.asarray(indices, np.int64).reshape(-1)
    m = len(indices)
    extra = np.array([] if n_trace is None else [NOMINAL_INDEX, *range(n_trace)], np.int64)
    disturbance_keys, draws = _study_draws(engine, np.concatenate([indices, extra]))
    if n_trace is not None:
        for name, v in draws.items():  # the nominal row runs the nominal plant
            v[m] = getattr(engine.plant, name)
    outs = _evaluate_many(
        engine,
        controllers,
        draws,
        disturbance_keys,
        pad_to=pad_to,
        batch_like=batch_like,
        observe=_signals_and_e_pos,
        monitors=engine.monitors,
    )
    names = engine.formula_names
    samples, nominal, traces = {}, {}, {}
    for c, (met, (sig, e_pos), *rho) in zip(controllers, outs):
        c, metrics = engine.controller(c).name, defined_metrics(met)
        for i, name in enumerate(names):  # the formulas' rho, computed in the program
            metrics[RHO_PREFIX + name] = np.asarray(rho[0][:, i], np.float64)
        samples[c] = ({k: v[:m] for k, v in metrics.items()}, e_pos[:m])
        if n_trace is None:
            continue
        nominal[c] = (
            {k: v[m] for k, v in metrics.items()},
            {k: v[m] for k, v in zip(SIGNAL_NAMES, sig)},
        )
        if n_trace:
            traces[c] = {k: v[m + 1 :] for k, v in zip(SIGNAL_NAMES, sig)}
    return samples, (None if n_trace is None else (nominal, traces))


# Each device call's batch is a multiple of this. XLA's CPU kernels for a batch of 1 or 4
# differ from the general vectorised loop in the last bits (docs/performance.md); from 8 on,
# every size tried gives the same bits, so chunking never shows.
_LANES = 8
#: Largest batch of one device call on a CPU. Per sample, a device call of 512 samples ran
#: 1.15x faster than one of 128, and one of 1024 no faster than 512 (docs/performance.md,
#: "Pieces"): a CPU core's caches, not its arithmetic, set the size.
DEVICE_BATCH = 512
#: Largest batch of one device call on an accelerator (GPU, TPU), which needs tens of
#: thousands of trajectories in flight to fill its cores. A forward call keeps per sample
#: only its carry and e_pos at the kept steps, about 0.4 MB for a 600 s horizon, so 65,536
#: samples fit in the memory of any current card (docs/scaling.md).
ACCELERATOR_BATCH = 65536


def device_batch(platform: str) -> int:
    """The largest samples per device call on ``platform`` (``jax.Device.platform``:
    ``"cpu"``, ``"gpu"``, ``"cuda"``, ``"rocm"``, ``"tpu"``)."""
    return DEVICE_BATCH if platform == "cpu" else ACCELERATOR_BATCH


#: A device call's fixed cost, in samples' worth of engine time: the speed per sample of a
#: call of b samples went as b / (b + 28) from b = 8 to 512 (docs/performance.md, "Pieces").
_CALL_COST = 28


def piece_sizes(largest: int = DEVICE_BATCH) -> tuple[int, ...]:
    """The sizes a device call may have, largest first: 8 (a call of a few trajectories: a
    nominal run, a worst case), then the powers of two from 32 up to ``largest`` (and
    ``largest`` itself). Each size is one compiled program per controller, so that a study of
    another sample count finds its program compiled (docs/performance.md, "Pieces")."""
    sizes = {_LANES, largest} | {1 << b for b in range(5, largest.bit_length()) if 1 << b < largest}
    return tuple(sorted((b for b in sizes if b >= _LANES), reverse=True))


def piece_size(n: int, n_devices: int, n_programs: int = 1, *, largest: int = DEVICE_BATCH) -> int:
    """Samples per device call when ``n_programs`` programs (a study's controllers) each run
    a batch of n samples over ``n_devices`` devices: one of :func:`piece_sizes` (``largest``
    is :func:`device_batch` of the devices' platform).

    With p pieces per program, the n_programs p calls go to the devices in turn, so the
    busiest device makes ceil(n_programs p / n_devices) of them, each costing its samples
    plus a fixed cost (:data:`_CALL_COST`). The piece kept makes that shortest (of equals,
    the largest). It depends on these three numbers only, so calls that give the same ones
    run one compiled program."""
    n = max(n, 1)

    def cost(piece: int) -> int:
        calls = -(-(n_programs * -(-n // piece)) // n_devices)
        return calls * (piece + _CALL_COST)

    return min(piece_sizes(largest), key=cost)  # the first of equals: the largest


def evaluate(
    config: StudyConfig | Prepared,
    controller: str | Controller,
    draws: dict[str, Any],
    *,
    disturbance_keys: Any,
    pad_to: int = 0,
    batch_like: int = 0,
    observe: Callable = e_pos_only,
    monitors: tuple = (),
) -> tuple[Any, ...]:
    """Run n trajectories with the given plant values and disturbance keys.

    The batch is cut into pieces of :func:`piece_size` samples (a multiple of 8), padded by
    repeating the last sample, and the pieces are dispatched round-robin over every local
    device, one thread per device. The program is compiled once and the same executable is
    loaded onto each device, so a sample's result depends on nothing but its own inputs: not
    on n, the padding or the device count. (An SPMD-partitioned ``jit`` changes the last
    bits, so it is not used: docs/performance.md.)

    Args:
        config: the prepared study (:func:`prepare`), or its ``StudyConfig``.
        controller: the study's controller, or its name.
        draws: parameter name -> [n] plant values (the other parameters stay nominal).
        disturbance_keys: [n] disturbance keys.
        pad_to: pad the batch to at least this many samples.
        batch_like: cut the batch into pieces as for a batch of at least this many samples,
            so that calls of different sizes (a study's nominal run, traces and chunks) run
            one compiled program.
        observe: what the rollout records at each kept step.
        monitors: requirement formulas (``config.monitors()``) whose rho the program computes.

    Returns:
        (Metrics of [n] numpy arrays, observe(signals) with leading axes [n, K]), and with
        ``monitors`` rho [n, R].
    """
    return _evaluate_many(
        prepare(config),
        [controller],
        draws,
        disturbance_keys,
        pad_to=pad_to,
        batch_like=batch_like,
        observe=observe,
        monitors=monitors,
    )[0]


def _evaluate_many(
    engine: Prepared,
    controllers: Any,
    draws: dict[str, Any],
    disturbance_keys: Any,
    *,
    pad_to: int,
    batch_like: int,
    observe: Callable,
    monitors: tuple = (),
) -> list[tuple[Any, ...]]:
    """:func:`evaluate` of the same samples under each controller, every piece of every
    controller dispatched over the devices together. Every engine call goes through here."""
    require_x64()
    controllers = [engine.controller(c) for c in controllers]
    devices = jax.local_devices()
    n = len(disturbance_keys)
    size = max(pad_to, n)
    piece = piece_size(
        max(size, batch_like),
        len(devices),
        len(controllers),
        largest=device_batch(devices[0].platform),
    )
    n_pieces = -(-size // piece)
    total = piece * n_pieces
    take = np.minimum(np.arange(total), n - 1)  # pad by repeating the last sample
    plants = plant_batch(engine, {k: np.asarray(v)[take] for k, v in draws.items()}, total)
    key_data = np.asarray(jax.random.key_data(disturbance_keys))[take]
    impl = jax.random.key_impl(disturbance_keys)
    shared = {c: (controller_params(engine, c), engine.path, engine.sensor) for c in controllers}
    grid = engine.grid
    jobs = [(c, j) for c in controllers for j in range(n_pieces)]
    used = devices[: min(len(devices), len(jobs))]

    def piece_args(c: Controller, j: int, device: Any) -> tuple:
        part = slice(j * piece, (j + 1) * piece)
        plants_j, keys_j, (cparams_j, path_j, sensor_j) = jax.device_put(
            (jax.tree_util.tree_map(lambda x: x[part], plants), key_data[part], shared[c]), device
        )
        keys_j = jax.random.wrap_key_data(keys_j, impl=impl)
        return plants_j, cparams_j, path_j, keys_j, sensor_j

    # A program compiled for the horizon where the formulas read the whole horizon's signals,
    # and at trace_every = 1: there XLA inlines the one-step block into the loop over blocks,
    # whose fusion then differs from the run-time loop's in the last bits (docs/performance.md,
    # "One forward program for every horizon").
    if monitors or grid.trace_every == 1:
        jitted, tag = _batch_jit, "rollout"
        static = dict(grid=grid, observe=observe, monitors=monitors)
        blocks = calls = 0
    else:  # one program for every horizon, run in calls of `blocks` kept steps each
        jitted, tag = _segment_jit, "forward"
        static = dict(
            trace_every=grid.trace_every, dt=grid.dt, substeps=grid.substeps, observe=observe
        )
        blocks = segment_blocks(grid.trace_every)
        calls = -(-grid.n_kept // blocks)
        steps = horizon(grid.n_steps, engine.dtype)
        blank = {c: _blank_carry(engine, c, piece) for c in controllers}

    def call_args(c: Controller, j: int, device: Any) -> tuple:
        args = piece_args(c, j, device)
        if not blocks:
            return args
        return args + jax.device_put((blank[c], np.int32(0), steps), device)

    requests = {
        c: (jitted, tag, call_args(c, 0, used[0]), static | {"controller": c}) for c in controllers
    }
    # job i runs on device i mod len(used): each program is loaded where its pieces run
    on = {
        c: list(dict.fromkeys(used[i % len(used)] for i, (ci, _) in enumerate(jobs) if ci is c))
        for c in controllers
    }
    programs.compile_ahead(list(requests.values()), [on[c] for c in controllers])
    exes = {
        (c, d.id): programs.executable(f, tag, args, static=static, device=d)
        for c, (f, tag, args, static) in requests.items()
        for d in on[c]
    }

    def run_piece(c: Controller, j: int, d: int) -> Any:
        exe, args = exes[c, used[d].id], call_args(c, j, used[d])
        if not blocks:
            return jax.tree_util.tree_map(np.asarray, exe(*args))
        *inputs, carry, _, steps_d = args
        recorded = []
        for i in range(calls):  # each call from the carry the last one left on the device
            start = jax.device_put(np.int32(i * blocks), used[d])
            carry, metrics, out = exe(*inputs, carry, start, steps_d)
            recorded.append(jax.tree_util.tree_map(np.asarray, out))
        kept = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *recorded)
        cut = jax.tree_util.tree_map(lambda x: x[:, : grid.n_kept], kept)
        return jax.tree_util.tree_map(np.asarray, metrics), cut

    def device_worker(d: int) -> list[tuple[int, Any]]:
        return [(i, run_piece(*jobs[i], d)) for i in range(d, len(jobs), len(used))]

    # One thread per device: a CPU device computes in the thread that waits for it, so one
    # dispatching thread would run the devices one after the other (docs/performance.md).
    with ThreadPoolExecutor(max_workers=len(used)) as pool:
        done = dict(r for rs in pool.map(device_worker, range(len(used))) for r in rs)
    results = []
    for ci in range(len(controllers)):
        outs = [done[ci * n_pieces + j] for j in range(n_pieces)]
        results.append(jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *outs))
    return results


def _blank_carry(engine: Prepared, controller: Controller, piece: int) -> Any:
    """Zeros in the shape of the forward program's carry for a piece of ``piece`` samples
    (its first call's carry argument, which it ignores)."""
    cparams = controller_params(engine, controller)
    # abstract plants: eval_shape then runs no device operation (an eager one compiles)
    one = jax.tree_util.tree_map(lambda _: jax.ShapeDtypeStruct((1,), engine.dtype), engine.plant)

    def carry(p: PlantParams) -> Any:
        return initial_carry(p, controller, cparams, path=engine.path)

    shapes = jax.eval_shape(jax.vmap(carry), one)
    return jax.tree_util.tree_map(lambda s: np.zeros((piece, *s.shape[1:]), s.dtype), shapes)


def _run(
    engine: Prepared,
    controller: str | Controller,
    indices: np.ndarray,
    pad_to: int,
    batch_like: int,
) -> tuple[Any, Any]:
    disturbance_keys, draws = _study_draws(engine, indices)
    return evaluate(
        engine,
        controller,
        draws,
        disturbance_keys=disturbance_keys,
        pad_to=pad_to,
        batch_like=batch_like,
        observe=_signals_and_e_pos,
    )


def run_samples(
    config: StudyConfig | Prepared,
    controller: str | Controller,
    indices: np.ndarray,
    *,
    pad_to: int = 0,
    batch_like: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Metrics (name -> [n]; NaN where status is not ok) and float32 e_pos [n, K] of Monte
    Carlo samples ``indices``.

    It runs the same program as :func:`run_traces` (:func:`_signals_and_e_pos`), so a study
    compiles one rollout per controller (docs/performance.md). The draws and the engine
    call each check for float64 (:func:`ductjax.base.jaxsetup.require_x64`)."""
    engine = prepare(config)
    samples, _ = run_chunk(engine, [controller], indices, pad_to=pad_to, batch_like=batch_like)
    return samples[engine.controller(controller).name]


def defined_metrics(m: Any) -> dict[str, np.ndarray]:
    """Metrics (name -> [n]) with NaN in every metric of a sample whose status is not ok.

    A diverged or non-finite trajectory's sums hold whatever its frozen state gave (inf, NaN
    or huge), so they are not metrics of anything (docs/model.md §7); NaN keeps them out of
    any statistic that forgets to filter on status, and the status says why."""
    out = {k: np.asarray(v) for k, v in m._asdict().items()}
    bad = out["status"] != STATUS_OK
    if bad.any():
        for k in out:
            if k != "status":
                out[k] = np.where(bad, np.nan, out[k])
    return out


def run_traces(
    config: StudyConfig | Prepared,
    controller: str | Controller,
    indices: np.ndarray,
    *,
    batch_like: int = 0,
) -> dict[str, np.ndarray]:
    """All signals (name -> [n, K]) of Monte Carlo samples ``indices`` (``/traces``)."""
    _, (sig, _) = _run(prepare(config), controller, indices, 0, batch_like)
    return dict(zip(SIGNAL_NAMES, sig))
