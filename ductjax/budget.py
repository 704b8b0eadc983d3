"""What a study costs before it runs: memory, disk and RK4 steps, estimated from its
configuration alone, and the refusal of a study that cannot fit (docs/model.md §9).

A study of absurd size (10^12 samples, a nanosecond control period, 10^8 substeps) would
otherwise be accepted and then exhaust the memory, or die inside XLA, hours in. The estimate
counts what ductjax holds at once:

- the stored metrics: every sample's metrics and drawn values, loaded whole for the summary;
- one chunk: each controller's metrics and e_pos [chunk, K] float32 before it is committed,
  with the copy that concatenating the device pieces makes;
- one device batch: the scan's stacked outputs [K, piece] of each device call;
- the traces: all signals [K] float64 of the first trace_samples samples (and of the
  nominal run), padded to the 8 lanes of a device call;

and on disk the errors [n_samples, K] float32 of each controller, held twice while the file
is assembled (the partial chunks and the new file). The step count is exact:
(n_samples + trace samples + 1 nominal) x controllers x N x substeps, N = horizon /
control_dt.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

from ductjax.config import StudyConfig, StudyError
from ductjax.metrics import METRIC_NAMES
from ductjax.rollout import SIGNAL_NAMES

__all__ = ["STEPS_PER_SECOND", "MAX_SECONDS", "Estimate", "estimate", "check", "total_memory"]

#: Assumed throughput [RK4 trajectory-steps/s] for the time bound: the measured rate of one
#: CPU process on two cores (docs/scaling.md, 1.0e7). A GPU is faster, so the bound errs long.
STEPS_PER_SECOND = 1.0e7
#: Longest estimated run time [s] accepted without ``force``: 7 days at the assumed rate,
#: i.e. 6.048e12 RK4 steps.
MAX_SECONDS = 7 * 24 * 3600.0

_LANES, _DEVICE_BATCH = 8, 512  # as in ductjax.montecarlo (padding of a device call)


def _lanes(n: int) -> int:
    return _LANES * -(-n // _LANES)


@dataclasses.dataclass(frozen=True)
class Estimate:
    """What a study needs: ``memory`` [bytes] by part, ``disk`` [bytes] of the results file
    (counted twice while it is assembled), and ``steps`` (RK4 trajectory-steps)."""

    memory: dict[str, int]
    disk: int
    steps: int

    @property
    def memory_total(self) -> int:
        return sum(self.memory.values())

    @property
    def seconds(self) -> float:
        """Run time [s] at :data:`STEPS_PER_SECOND`."""
        return self.steps / STEPS_PER_SECOND


#: The keys that set each part of the memory estimate, for the refusal's message.
_MEMORY_KEYS = {
    "stored metrics": "[study] n_samples",
    "one chunk": "[study] chunk_size with [time] horizon / control_dt / trace_every",
    "one device batch": "[time] horizon / control_dt / trace_every",
    "traces": "[study] trace_samples with [time] horizon / control_dt / trace_every",
}


def estimate(config: StudyConfig, *, nominal_only: bool = False) -> Estimate:
    """The memory, disk and steps of ``ductjax run`` on ``config`` (or, with
    ``nominal_only``, of ``ductjax simulate``)."""
    s, t = config.study, config.time
    n_ctrl = len(s.controllers)
    n_steps = t.n_steps
    k = -(-n_steps // s.trace_every)  # kept steps K
    word = 4 if s.dtype == "float32" else 8
    signals = len(SIGNAL_NAMES) * k * word  # one trajectory's traces [bytes]
    nominal = n_ctrl * _LANES * signals
    per_step = n_steps * t.substeps
    if nominal_only:
        return Estimate({"traces": nominal}, disk=n_ctrl * signals, steps=n_ctrl * per_step)

    n = s.n_samples
    chunk = min(s.chunk_size, n)
    piece = _lanes(min(_DEVICE_BATCH, chunk))
    n_metrics = len(METRIC_NAMES)
    row = n_metrics * 8  # one sample's metrics of one controller [bytes]
    n_trace = config.n_trace
    traces = nominal + (n_ctrl * _lanes(n_trace) * signals if n_trace else 0)
    memory = {
        # the metrics, the drawn values and the sample index, then a copy for the summary
        "stored metrics": 2 * n * (n_ctrl * row + 8 * (len(config.uncertainty) + 1)),
        # Every row of a chunk returns its signals, since one program serves the samples, the
        # nominal run and the traces; they are concatenated over the device calls (a copy).
        "one chunk": 2 * n_ctrl * _lanes(chunk) * (signals + 4 * k + row),
        "one device batch": piece * (signals + 4 * k + row),
        "traces": traces,
    }
    errors = n * n_ctrl * 4 * k if s.store_errors else 0
    disk = 2 * (errors + n * n_ctrl * row) + n_ctrl * (n_trace + 1) * signals
    steps = (n + n_trace + 1) * n_ctrl * per_step
    return Estimate(memory, disk, steps)


def total_memory() -> int:
    """This machine's physical memory [bytes] (0 where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not a POSIX sysconf
        return 0


def _free_disk(path: Path) -> int:
    """Free bytes on the file system that will hold ``path`` (its nearest existing folder)."""
    folder = path.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return 0  # unknown: not checked


def _size(b: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if b < 1000 or unit == "PB":
            return f"{b:.3g} {unit}"
        b /= 1000
    return ""  # pragma: no cover


def _duration(s: float) -> str:
    for unit, length in (("years", 365 * 86400), ("days", 86400), ("hours", 3600), ("min", 60)):
        if s >= length:
            return f"{s / length:.3g} {unit}"
    return f"{s:.3g} s"


def check(
    config: StudyConfig,
    *,
    force: bool = False,
    out: str | os.PathLike | None = None,
    nominal_only: bool = False,
) -> Estimate:
    """Refuse a study that cannot fit this machine's memory (or the free disk at ``out``) or
    would run longer than :data:`MAX_SECONDS` at :data:`STEPS_PER_SECOND`; ``force`` skips
    the check.

    Returns:
        The :func:`estimate`.

    Raises:
        StudyError: naming the keys and the estimate.
    """
    est = estimate(config, nominal_only=nominal_only)
    if force:
        return est
    s, t = config.study, config.time
    how = "use --force (run_study(force=True)) to run it anyway"
    if est.seconds > MAX_SECONDS:
        n = (
            "1 (nominal)"
            if nominal_only
            else (f"({s.n_samples} + {config.n_trace} traced + 1 nominal)")
        )
        raise StudyError(
            f"[study] n_samples x controllers x [time] horizon / control_dt x substeps = "
            f"{n} x {len(s.controllers)} x {t.n_steps} x {t.substeps} = {est.steps:.3g} RK4 "
            f"steps, about {_duration(est.seconds)} at an assumed {STEPS_PER_SECOND:.3g} "
            f"steps/s; the limit is {_duration(MAX_SECONDS)}: {how}"
        )
    ram = total_memory()
    if ram and est.memory_total > ram:
        part = max(est.memory, key=est.memory.get)
        raise StudyError(
            f"{_MEMORY_KEYS[part]}: the study needs an estimated {_size(est.memory_total)} of "
            f"memory ({part}: {_size(est.memory[part])}), more than this machine's "
            f"{_size(ram)}: {how}"
        )
    if out is not None:
        free = _free_disk(Path(out))
        if free and est.disk > free:
            keys = "[study] n_samples, store_errors, [time] horizon / control_dt / trace_every"
            raise StudyError(
                f"{keys}: the results need an estimated {_size(est.disk)} of disk, more than "
                f"the {_size(free)} free for {out}: {how}"
            )
    return est
