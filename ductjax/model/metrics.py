"""Per-trajectory metrics (docs/model.md §7), accumulated in the scan carry so that no trajectory is kept.

A metric is one :class:`Metric` declaration in :data:`METRICS`: its name, unit and meaning,
the running state it keeps over the control steps (``init``, ``update``) and how that state
becomes its value (``finish``). Everything else reads the list from here: the rollout's scan
carry (:func:`accumulator_init`, :func:`accumulate`, :func:`finalize`), ``/metrics``,
``/nominal`` and ``/summary`` of the results file, the study file's metric keys, the report,
``to_pandas`` and the peers' cross-check. Adding a metric is appending one declaration.

Each metric is taken over the control steps k = 0..N-1 with e_pos = sqrt(e_x^2 + e_y^2),
on the true state (not the controller's noisy measurement) and the *applied* torque, i.e.
after the motor saturation clip (so tau_peak <= tau_max):

    pos_rms     sqrt(mean e_pos^2)                       [m]
    pos_max     max e_pos                                [m]
    pos_ss      mean e_pos over t_k >= 2T/3              [m]
    pos_final   e_pos at k = N-1                         [m]
    heading_rms sqrt(mean e_phi^2)                       [rad]
    vel_rms     sqrt(mean (v_c1 - v)^2)                  [m/s]
    omega_rms   sqrt(mean (v_c2 - omega)^2)              [rad/s]
    effort      sum (tau_R^2 + tau_L^2) dt               [N^2 m^2 s]
    tau_peak    max_k max(|tau_R|, |tau_L|)              [N m]
    sat_fraction  share of samples with |tau_R| or |tau_L| at tau_max   [-]
    status      0 ok, 1 a non-finite value, 2 diverged (e_pos > 1 m)
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np

from ductjax.base import lazyjax
from ductjax.base.lazyjax import jax, jnp

__all__ = [
    "METRICS",
    "METRIC_NAMES",  # noqa: F822 - read from METRICS by the module's __getattr__
    "METRIC_UNITS",  # noqa: F822
    "STREAM_ORDER",
    "VALUE",
    "STATUS",
    "STATUS_OK",
    "STATUS_NONFINITE",
    "STATUS_DIVERGED",
    "DIVERGENCE_LIMIT",
    "Metric",
    "Step",
    "Window",
    "Accumulator",
    "Metrics",
    "names",
    "units",
    "metric",
    "stream",
    "accumulator_init",
    "accumulate",
    "finalize",
    "ss_start",
    "reciprocals",
    "safe_sqrt",
]

STATUS_OK, STATUS_NONFINITE, STATUS_DIVERGED = 0, 1, 2
DIVERGENCE_LIMIT = 1.0  # e_pos above this [m] marks a trajectory as diverged

#: The kinds of metric: a value (summarised in ``/summary``, a possible ``[requirements]``
#: key, with a bootstrap stream) or the status (the ok flag every statistic filters on).
VALUE, STATUS = "value", "status"


class Step(NamedTuple):
    """What a metric sees of control step k: the true state's errors and the applied torque
    (scalars, but ``tau``)."""

    k: Any  # the step index (int32)
    in_ss: Any  # bool: t_k >= 2T/3, the steady-state window (3k >= 2N)
    e_pos: Any  # sqrt(e_x^2 + e_y^2) [m]
    ephi: Any  # heading error [rad]
    ev: Any  # v_c1 - v [m/s]
    ew: Any  # v_c2 - omega [rad/s]
    tau: Any  # [2] applied (clipped) torque (tau_R, tau_L) [N m]
    saturated: Any  # bool: either side's command at the torque limit


class Window(NamedTuple):
    """The horizon a metric finishes over: N control steps of period dt.

    N is a Python int for a program compiled for one horizon, and a run-time int32 for the
    forward program that serves every horizon (docs/model.md §5); then ``n`` and ``n_ss``
    are run-time values too. A mean multiplies by ``inv_n`` rather than dividing by ``n``:
    XLA turns a division by a constant into that product, so a run-time N keeps the bits of
    a compiled-in one only if the reciprocal is taken on the host (:func:`reciprocals`).
    """

    n_steps: Any  # N
    n: Any  # N as a float
    n_ss: Any  # number of steps in the steady-state window t_k >= 2T/3
    dt: Any  # [s]
    inv_n: Any  # 1 / N in the study dtype
    inv_ss: Any  # 1 / n_ss in the study dtype


def _zero(dtype: Any) -> Any:
    return jnp.zeros((), dtype)


def _same(state: Any, window: Window) -> Any:
    return state


def _kept(state: Any, step: Step) -> Any:
    return state


def _root_mean(state: Any, window: Window) -> Any:
    return safe_sqrt(state * window.inv_n)


def _mean(state: Any, window: Window) -> Any:
    return state * window.inv_n


@dataclasses.dataclass(frozen=True)
class Metric:
    """One metric of a trajectory: the one place its facts are written down.

    Attributes:
        name: its name in ``/metrics``, ``/summary``, the study file and every table.
        unit: its unit (the ``units`` attribute of its datasets; "1" for a ratio).
        doc: what it means, in one line.
        update: ``(state, step) -> state``: the running state after control step ``step``
            (a :class:`Step`); traced inside the rollout's ``lax.scan``, so pure jnp.
        finish: ``(state, window) -> value``: the metric from its final running state
            (a :class:`Window`); the identity by default.
        init: ``dtype -> state``: the running state before step 0, in the study's float
            dtype (a float64 zero would promote a float32 carry); a zero by default.
        kind: :data:`VALUE`, or :data:`STATUS` for the status (set by the rollout, not by
            ``update``; the one metric that is not summarised).
    """

    name: str
    unit: str
    doc: str
    update: Callable[[Any, Step], Any] = _kept
    finish: Callable[[Any, Window], Any] = _same
    init: Callable[[Any], Any] = _zero
    kind: str = VALUE

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or self.name.startswith("_"):
            raise ValueError(f"metric name {self.name!r}: must be a public Python identifier")
        if self.kind not in (VALUE, STATUS):
            raise ValueError(f"metric {self.name}: kind must be {VALUE!r} or {STATUS!r}")


#: Every metric, in the order of ``/metrics``, the tables and :class:`Metrics`. Each
#: ``update`` is the exact expression the sums have always used, so the bits are today's.
METRICS: tuple[Metric, ...] = (
    Metric(
        "pos_rms",
        "m",
        "root mean square of the position error e_pos over the control steps",
        update=lambda s, x: s + x.e_pos * x.e_pos,
        finish=_root_mean,
    ),
    Metric("pos_max", "m", "largest e_pos", update=lambda s, x: jnp.maximum(s, x.e_pos)),
    Metric(
        "pos_ss",
        "m",
        "mean e_pos over the steady-state window t_k >= 2T/3",
        update=lambda s, x: s + jnp.where(x.in_ss, x.e_pos, 0.0),
        finish=lambda s, w: s * w.inv_ss,
    ),
    Metric("pos_final", "m", "e_pos at the last control step", update=lambda s, x: x.e_pos),
    Metric(
        "heading_rms",
        "rad",
        "root mean square of the heading error",
        update=lambda s, x: s + x.ephi * x.ephi,
        finish=_root_mean,
    ),
    Metric(
        "vel_rms",
        "m/s",
        "root mean square of v_c1 - v",
        update=lambda s, x: s + x.ev * x.ev,
        finish=_root_mean,
    ),
    Metric(
        "omega_rms",
        "rad/s",
        "root mean square of v_c2 - omega",
        update=lambda s, x: s + x.ew * x.ew,
        finish=_root_mean,
    ),
    Metric(
        "effort",
        "N^2 m^2 s",
        "control effort: sum of tau_R^2 + tau_L^2 times dt",
        update=lambda s, x: s + x.tau[0] * x.tau[0] + x.tau[1] * x.tau[1],
        finish=lambda s, w: s * w.dt,
    ),
    Metric(
        "tau_peak",
        "N m",
        "largest applied torque magnitude, either side",
        update=lambda s, x: jnp.maximum(s, jnp.max(jnp.abs(x.tau))),
    ),
    Metric(
        "sat_fraction",
        "1",
        "share of the control steps with either torque at the motor limit",
        update=lambda s, x: s + jnp.where(x.saturated, 1.0, 0.0),
        finish=_mean,
    ),
    Metric(
        "status",
        "",
        "0 ok, 1 a non-finite value, 2 diverged (e_pos > 1 m)",
        init=lambda dtype: jnp.int8(STATUS_OK),
        kind=STATUS,
    ),
)

#: The bootstrap streams of ``/summary`` (docs/model.md §8): metric j of this tuple resamples
#: from ``[seed, controller index, j]`` (and ``/summary/paired`` from ``[seed, 99, j(, k)]``),
#: so its position fixes every study's confidence intervals. Never reorder it or insert into
#: it. A metric not named here (a new one) takes its stream from its name (:func:`stream`),
#: so a new metric changes no existing bits wherever it is declared.
STREAM_ORDER: tuple[str, ...] = (
    "pos_rms",
    "pos_max",
    "pos_ss",
    "pos_final",
    "heading_rms",
    "vel_rms",
    "omega_rms",
    "effort",
    "tau_peak",
    "sat_fraction",
)
_NAMED_STREAMS = 1 << 32  # above every pinned index: a name's stream never meets one


def names(*, kind: str | None = None) -> tuple[str, ...]:
    """The declared metrics' names in :data:`METRICS` order; with ``kind``
    (:data:`VALUE` or :data:`STATUS`), those of that kind only. ``names(kind=VALUE)`` is
    every metric but status: the summarised ones, the possible requirement keys."""
    return tuple(m.name for m in METRICS if kind is None or m.kind == kind)


def units() -> dict[str, str]:
    """Metric name -> unit, for every declared metric."""
    return {m.name: m.unit for m in METRICS}


def metric(name: str) -> Metric:
    """The declaration of metric ``name``.

    Raises:
        KeyError: no metric of that name is declared.
    """
    for m in METRICS:
        if m.name == name:
            return m
    raise KeyError(f"unknown metric {name!r} (declared: {', '.join(names())})")


def stream(name: str) -> int:
    """The bootstrap stream index of metric ``name``: its position in :data:`STREAM_ORDER`,
    or, for a metric not pinned there, a number fixed by its name alone (CRC-32, offset past
    every pinned index)."""
    if name in STREAM_ORDER:
        return STREAM_ORDER.index(name)
    return _NAMED_STREAMS + zlib.crc32(name.encode("utf-8"))


def __getattr__(name: str) -> Any:
    # METRIC_NAMES and METRIC_UNITS are read from METRICS at each access, not copied, so
    # they cannot drift from it (a plain module constant would keep the list of import time).
    if name == "METRIC_NAMES":
        return names()
    if name == "METRIC_UNITS":
        return units()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _Record:
    """Values keyed by metric name, in declaration order: used as a NamedTuple whose fields
    are the declared metrics (iteration and integer indexing over the values, ``_fields``,
    ``_asdict``, ``_replace``, attribute access), plus ``record["name"]``. A JAX pytree whose
    names are its static structure, so it goes through ``jit``, ``vmap``, ``grad`` and a
    ``lax.scan`` carry like the NamedTuple it replaces."""

    __slots__ = ("_fields", "_values")

    def __init__(self, values: Mapping[str, Any]) -> None:
        object.__setattr__(self, "_fields", tuple(values))
        object.__setattr__(self, "_values", tuple(values.values()))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # _fields, _values before __init__ (copy, pickle)
            raise AttributeError(name)
        try:
            return self._values[self._fields.index(name)]
        except ValueError:
            raise AttributeError(f"{type(self).__name__} has no metric {name!r}") from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable; use _replace")

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, str):
            try:
                return self._values[self._fields.index(key)]
            except ValueError:
                raise KeyError(key) from None
        return self._values[key]

    def __iter__(self) -> Iterator[Any]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={v!r}" for k, v in zip(self._fields, self._values))
        return f"{type(self).__name__}({inner})"

    def __reduce__(self) -> tuple:
        return type(self), (self._asdict(),)

    def _asdict(self) -> dict[str, Any]:
        return dict(zip(self._fields, self._values))

    def _replace(self, **changes: Any) -> Any:
        unknown = set(changes) - set(self._fields)
        if unknown:
            raise ValueError(f"{type(self).__name__}: no metrics {sorted(unknown)}")
        return type(self)({k: changes.get(k, v) for k, v in zip(self._fields, self._values)})


class Metrics(_Record):
    """The metrics of one trajectory, name -> scalar ([batch] once vmapped), in
    :data:`METRICS` order (``m.pos_rms``, ``m["pos_rms"]``, ``m._asdict()``)."""


class Accumulator(_Record):
    """The running state of each metric over the control steps, name -> its state."""


def _register_records(classes: tuple[type, ...]) -> None:
    for cls in classes:
        jax.tree_util.register_pytree_with_keys(
            cls,
            lambda r: (tuple(zip(map(jax.tree_util.GetAttrKey, r._fields), r._values)), r._fields),
            lambda fields, values, cls=cls: cls(dict(zip(fields, values))),
            flatten_func=lambda r: (r._values, r._fields),
        )


lazyjax.when_imported(functools.partial(_register_records, (Metrics, Accumulator)))


def safe_sqrt(x: Any) -> Any:
    """sqrt(x) with derivative 0 instead of inf at x = 0; the value is unchanged everywhere.

    e_pos is exactly 0 at t = 0 (the robot starts on the reference, docs/model.md §5), and
    d sqrt/dx = inf there turns the zero tangent or cotangent into 0 * inf = NaN (the
    "double where" trick, JAX FAQ "gradients contain NaN where using where").
    """
    zero = x == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, x)))


def ss_start(n_steps: Any) -> Any:
    """First k of the steady-state window t_k >= 2T/3, i.e. 3k >= 2N (exact in integers; N
    a Python int or a run-time integer array)."""
    return (2 * n_steps + 2) // 3


def reciprocals(n_steps: int, dtype: Any) -> tuple[Any, Any]:
    """(1 / N, 1 / n_ss) as ``dtype`` scalars, rounded once from the ``dtype`` values of N and
    n_ss, as XLA folds the reciprocal of a constant divisor: a mean computed with them has
    the bits of a division by the compiled-in N (:class:`Window`)."""
    one = np.ones((), dtype)
    return one / np.asarray(n_steps, dtype), one / np.asarray(n_steps - ss_start(n_steps), dtype)


def accumulator_init(dtype: Any) -> Accumulator:
    """Every declared metric's running state before step 0, in float ``dtype``."""
    return Accumulator({m.name: m.init(dtype) for m in METRICS})


def accumulate(
    acc: Accumulator,
    k: Any,
    e_pos: Any,
    *,
    ephi: Any,
    ev: Any,
    ew: Any,
    tau: Any,
    n_steps: int,
    saturated: Any = False,
) -> Accumulator:
    """Add control step k. ``tau`` [2] is the applied torque, ``saturated`` whether either
    side was at the limit; ``n_steps`` (N) is a Python int or a run-time int32."""
    step = Step(k, 3 * k >= 2 * n_steps, e_pos, ephi, ev, ew, tau, saturated)
    return Accumulator({n: metric(n).update(s, step) for n, s in zip(acc._fields, acc)})


def finalize(acc: Accumulator, n_steps: Any, dt: Any, *, inverse: tuple | None = None) -> Metrics:
    """Metrics from the running states over N = ``n_steps`` samples of period ``dt`` [s].

    N is a Python int, or a run-time int32 with ``inverse``, its :func:`reciprocals` made on
    the host (in the dtype of ``dt``)."""
    n_ss = n_steps - ss_start(n_steps)
    if inverse is None:
        inverse = reciprocals(n_steps, jnp.result_type(dt))
        window = Window(n_steps, float(n_steps), float(n_ss), dt, *inverse)
    else:
        as_float = jnp.result_type(dt)
        window = Window(n_steps, n_steps.astype(as_float), n_ss.astype(as_float), dt, *inverse)
    return Metrics({n: metric(n).finish(s, window) for n, s in zip(acc._fields, acc)})
