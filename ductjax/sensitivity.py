"""Gradient-based gain sensitivity of the Monte Carlo study (``ductjax sensitivity``).

For each controller, with the study's samples and disturbance sequences held fixed (common
random numbers, docs/model.md §8):

    J(g)       = (1 / n_ok) sum_{i ok} m_i(g, p_i)       m = ``[sensitivity] metric``
    dJ/dg                                                gradient w.r.t. each of its gains
    E_g        = g (dJ/dg) / J                           elasticity [-]
    dm_i/dp_i                                            per-sample local robustness sensitivity
                                                         to each uncertain plant parameter p

"ok" is status 0 (docs/model.md §7), as in ``/summary``. The gradients come from the batched
engine :func:`ductjax.autodiff.batch_metrics` (reverse mode with checkpointing; its cost and
memory are in docs/performance.md). The command (``ductjax.commands.sensitivity``) writes the
result to ``/sensitivity/<controller>/``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax.numpy as jnp
import numpy as np

from ductjax.autodiff import (
    CHECKPOINT_EVERY,
    Batch,
    batch_metrics,
    chunk_ranges,
    controller_params,
    gains_array,
    gains_from,
    on_every_device,
)
from ductjax.config import StudyConfig
from ductjax.metrics import STATUS_OK
from ductjax.params import GainSet
from ductjax.progress import Progress, silent

__all__ = [
    "mean_and_grad",
    "mean_metric",
    "central_differences",
    "relative_error",
    "GainSensitivity",
    "gain_sensitivity",
]


def _ok_weighted_sum(values: Any, status: Any, weight: Any) -> Any:
    """sum_i weight_i m_i over the samples with status 0 (``values`` has one row)."""
    return jnp.sum(weight * jnp.where(status == STATUS_OK, values[0], 0.0))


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

    cparams = controller_params(config, controller, gains)

    def chunk(r: tuple[int, int]) -> tuple:
        b = Batch.of(config, controller, np.arange(*r), size)
        out = batch_metrics(cparams, b, (metric,), _ok_weighted_sum)
        return out.value, out.status, out.grad_gains, out.grad_params

    shown = silent(progress)
    done = [0]

    def finished(r: tuple[int, int]) -> None:
        done[0] += r[1] - r[0]
        shown.update(samples=done[0])

    # Accumulated in chunk order, whichever device ran a chunk: the same sums, bit for bit.
    for value, status, g_bar, p_bar in on_every_device(chunk, chunk_ranges(n, size), finished):
        ok = status == STATUS_OK
        total, g_sum, n_ok = total + value, g_sum + g_bar, n_ok + int(ok.sum())
        for k, v in p_bar.items():
            params.setdefault(k, []).append(np.where(ok, v, np.nan))
    denom = max(n_ok, 1)
    return total / denom, g_sum / denom, n_ok, {k: np.concatenate(v) for k, v in params.items()}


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

    cparams = controller_params(config, controller, gains)

    def chunk(r: tuple[int, int]) -> tuple:
        out = batch_metrics(cparams, Batch.of(config, controller, np.arange(*r), size), (metric,))
        return out.values, out.status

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
