"""Gradient-based gain sensitivity of the Monte Carlo study (``ductjax sensitivity``).

For each controller, with the study's samples and disturbance sequences held fixed (common
random numbers, docs/model.md §8):

    J(g)       = (1 / n_ok) sum_{i ok} m_i(g, p_i)       m = ``[sensitivity] metric``
    dJ/dg                                                gradient w.r.t. each of its gains
    E_g        = g (dJ/dg) / J                           elasticity [-]
    dm_i/dp_i                                            per-sample local robustness sensitivity
                                                         to each uncertain plant parameter p

"ok" is status 0 (docs/model.md §7), as in ``/summary``. The gradients come from the batched
engine :func:`ductjax.engine.autodiff.batch_metrics` (reverse mode with checkpointing; its cost and
memory are in docs/performance.md). The command (``ductjax.commands.sensitivity``) writes the
result to ``/sensitivity/<controller>/``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from ductjax.base.progress import Progress, silent
from ductjax.engine.autodiff import (
    CHECKPOINT_EVERY,
    Batch,
    batch_metrics,
    chunk_ranges,
    controller_params,
    gains_array,
    gains_from,
    on_every_device,
)
from ductjax.engine.autodiff import compile_ahead as _compile_calls
from ductjax.engine.montecarlo import prepare
from ductjax.model.config import StudyConfig
from ductjax.model.metrics import STATUS_OK
from ductjax.model.params import GainSet

__all__ = [
    "PIECE",
    "piece_size",
    "mean_and_grad",
    "mean_metric",
    "central_differences",
    "compile_ahead",
    "relative_error",
    "GainSensitivity",
    "gain_sensitivity",
]


def _ok_weighted_sum(values: Any, status: Any, weight: Any) -> Any:
    """sum_i weight_i m_i over the samples with status 0 (``values`` has one row)."""
    return jnp.sum(weight * jnp.where(status == STATUS_OK, values[0], 0.0))


Task = Callable[[], Any]

#: Samples per gradient and forward pass at most: a fixed split of the study's samples (not
#: the chunk size nor the device count), so J and dJ/dg, summed piece by piece in order,
#: depend on neither; 64 costs the least per sample of the sizes measured
#: (docs/performance.md).
PIECE = 64


def piece_size(config: StudyConfig) -> int:
    """Samples per pass of the study's gradient: :data:`PIECE`, or the study's sample count
    rounded up to a multiple of 8 when that is smaller."""
    return min(PIECE, 8 * -(-config.study.n_samples // 8))


def _grad_tasks(
    config: StudyConfig, controller: str, gains: GainSet, n: int, metric: str
) -> tuple[list[Task], Callable[[list], tuple]]:
    """The pieces of :func:`mean_and_grad` as tasks, and the function that sums their
    results in piece order (so the sums do not depend on which device ran a piece)."""
    size, engine = piece_size(config), prepare(config)
    cparams = controller_params(engine, controller, gains)

    def chunk(r: tuple[int, int]) -> tuple:
        b = Batch.of(engine, controller, np.arange(*r), size=size)
        out = batch_metrics(cparams, b, (metric,), reduce=_ok_weighted_sum)
        return out.value, out.status, out.grad_gains, out.grad_params

    def combine(results: list) -> tuple:
        total, g_sum, n_ok = 0.0, np.zeros(len(gains)), 0
        params: dict[str, list[np.ndarray]] = {}
        for value, status, g_bar, p_bar in results:
            ok = status == STATUS_OK
            total, g_sum, n_ok = total + value, g_sum + g_bar, n_ok + int(ok.sum())
            for k, v in p_bar.items():
                params.setdefault(k, []).append(np.where(ok, v, np.nan))
        denom = max(n_ok, 1)
        return total / denom, g_sum / denom, n_ok, {k: np.concatenate(v) for k, v in params.items()}

    return [functools.partial(chunk, r) for r in chunk_ranges(n, size)], combine


def _metric_tasks(
    config: StudyConfig, controller: str, gains: GainSet, n: int, metric: str
) -> tuple[list[Task], Callable[[list], float]]:
    """The forward pieces of :func:`mean_metric` as tasks, and their sum in piece order."""
    size, engine = piece_size(config), prepare(config)
    cparams = controller_params(engine, controller, gains)

    def chunk(r: tuple[int, int]) -> tuple:
        out = batch_metrics(
            cparams, Batch.of(engine, controller, np.arange(*r), size=size), (metric,)
        )
        return out.values, out.status

    def combine(results: list) -> float:
        total, n_ok = 0.0, 0
        for values, status in results:
            ok = status == STATUS_OK
            total, n_ok = total + float(values[0][ok].sum()), n_ok + int(ok.sum())
        return total / max(n_ok, 1)

    return [functools.partial(chunk, r) for r in chunk_ranges(n, size)], combine


def _run_tasks(parts: list[tuple[list[Task], Callable]], progress: Progress | None) -> list:
    """Every task of ``parts`` [(tasks, combine)] over every device together (one progress
    update per task), then each part's ``combine`` of its own results, in order."""
    shown = silent(progress)
    tasks = [t for ts, _ in parts for t in ts]
    results = on_every_device(lambda t: t(), tasks, lambda _: shown.update())
    out, at = [], 0
    for ts, combine in parts:
        out.append(combine(results[at : at + len(ts)]))
        at += len(ts)
    return out


def mean_and_grad(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    *,
    n: int,
    metric: str,
    progress: Progress | None = None,
) -> tuple[float, np.ndarray, int, dict[str, np.ndarray]]:
    """J over samples 0..n-1 (status 0 only) and its gradient, accumulated over pieces of
    :func:`piece_size` samples so that memory does not grow with n. ``progress`` (if
    given, in a phase the caller started) gets one update per piece.

    Returns:
        (J, dJ/dg [n_gains] in the controller's order, n_ok, dm_i/dp_i [n] per uncertain parameter; NaN
        where sample i is not ok).
    """
    return _run_tasks([_grad_tasks(config, controller, gains, n, metric)], progress)[0]


def mean_metric(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    *,
    n: int,
    metric: str,
    progress: Progress | None = None,
) -> float:
    """J over samples 0..n-1 (status 0 only), forward only, in pieces of :func:`piece_size`
    samples (one ``progress`` update per piece)."""
    return _run_tasks([_metric_tasks(config, controller, gains, n, metric)], progress)[0]


def _fd_points(gains: GainSet, step: float) -> tuple[list[GainSet], np.ndarray]:
    """The gains g + h e_j and g - h e_j of each gain j (in that order), and the h [n_gains]."""
    g0 = gains_array(gains)
    points, hs = [], np.zeros(len(g0))
    for j in range(len(g0)):
        hs[j] = step * (abs(g0[j]) or 1.0)
        plus, minus = g0.copy(), g0.copy()
        plus[j] += hs[j]
        minus[j] -= hs[j]
        points += [gains_from(gains, plus), gains_from(gains, minus)]
    return points, hs


def _fd_quotients(js: list[float], hs: np.ndarray) -> np.ndarray:
    out = np.full(len(hs), np.nan)
    for j in range(len(hs)):
        out[j] = (js[2 * j] - js[2 * j + 1]) / (2.0 * hs[j])
    return out


def central_differences(
    config: StudyConfig,
    controller: str,
    gains: GainSet,
    *,
    n: int,
    metric: str,
    step: float,
    progress: Progress | None = None,
) -> np.ndarray:
    """(J(g + h e_j) - J(g - h e_j)) / 2h for each of the controller's gains, with
    h = step |g_j| (step itself where g_j = 0); ``progress`` gets one update per forward
    piece (2 n_gains ceil(n / piece_size) of them), every piece of every J over every
    device together."""
    points, hs = _fd_points(gains, step)
    parts = [_metric_tasks(config, controller, g, n, metric) for g in points]
    return _fd_quotients(_run_tasks(parts, progress), hs)


def compile_ahead(config: StudyConfig, controllers: list[str] | tuple[str, ...]) -> None:
    """Compile the gradient and forward programs :func:`gain_sensitivity` runs for
    ``controllers`` (one of each per controller: every pass is one piece), all at once over
    the device threads (each once per process)."""
    metric, size, engine = config.sensitivity.metric, piece_size(config), prepare(config)
    calls = []
    for c in controllers:
        cparams = controller_params(engine, c, config.gains_of(c))
        b = Batch.of(engine, c, np.arange(min(size, config.study.n_samples)), size=size)
        calls += [
            (cparams, b, (metric,), _ok_weighted_sum, None),
            (cparams, b, (metric,), None, None),
        ]
    _compile_calls(calls)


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
    reverse pass, one step per piece of :func:`piece_size` samples) and ``<controller>: fd
    check`` (the gradient of a partial last piece of the FD samples, if any, and the forward
    passes of the central differences, one step per piece, all over every device
    together)."""
    t0 = time.perf_counter()
    p = silent(progress)
    s = config.sensitivity
    n = config.study.n_samples
    gains = config.gains_of(controller)
    m = n if s.fd_samples == 0 else min(s.fd_samples, n)
    compile_ahead(config, [controller])  # nothing to do when the command did it
    tasks, combine = _grad_tasks(config, controller, gains, n, s.metric)
    p.phase(f"{controller}: gradient", len(tasks), "piece")
    done_n = on_every_device(lambda t: t(), tasks, lambda _: p.update())
    J, grad, n_ok, params = combine(done_n)
    # The FD check's gradient over its m samples reuses every piece the two share (all but a
    # partial last one); its forward passes run together with that piece, if any.
    points, hs = _fd_points(gains, s.fd_step)
    parts = [_metric_tasks(config, controller, g, m, s.metric) for g in points]
    size = piece_size(config)
    pieces_n = chunk_ranges(n, size)
    tasks_m, combine_m = _grad_tasks(config, controller, gains, m, s.metric)
    shared = [r == pieces_n[j] for j, r in enumerate(chunk_ranges(m, size))]
    parts.insert(0, ([t for t, sh in zip(tasks_m, shared) if not sh], list))
    p.phase(f"{controller}: fd check", sum(len(ts) for ts, _ in parts), "piece")
    done = _run_tasks(parts, p)
    own = iter(done.pop(0))
    grad_m = combine_m([done_n[j] if sh else next(own) for j, sh in enumerate(shared)])[1]
    fd = _fd_quotients(done, hs)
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
