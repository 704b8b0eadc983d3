"""What a study costs before it runs: memory, disk and RK4 steps, estimated from its
configuration alone, and the refusal of a study that cannot fit (docs/model.md §9).

A study of absurd size (10^12 samples, a nanosecond control period, 10^8 substeps) would
otherwise be accepted and then exhaust the memory, or die inside XLA, hours in. The estimate
counts what ductjax holds at once:

- the stored metrics: every sample's metrics and drawn values, loaded whole for the summary;
- one chunk: each controller's metrics and e_pos [chunk, K] float32 before it is committed,
  with the copy that concatenating the device pieces makes;
- one device batch: the scan's stacked outputs [K, piece] of each device call;
- the stage times: the CM shift at the 2 substeps + 1 stage times of a control period,
  computed in one vector op (``plant.integrate``), per sample of each device call;
- the traces: all signals [K] float64 of the first trace_samples samples (and of the
  nominal run), padded to the 8 lanes of a device call;

and on disk the errors [n_samples, K] float32 of each controller, held twice while the file
is assembled (the partial chunks and the new file). The step count is exact:
(n_samples + trace samples + 1 nominal) x controllers x N x substeps, N = horizon /
control_dt.

The analysis commands (``sensitivity``, ``tune``, ``gsa``, ``worst-case``, ``margin``,
``rare``) are judged the same way by :func:`check_command`: the largest batch each runs at
once, forward or with its gradient tape (:data:`TAPE_FACTOR`), the arrays it keeps on the
host, and its simulations in RK4 steps, a gradient trajectory counted as
:data:`GRADIENT_COST` forward ones.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from pathlib import Path
from typing import Any

import jax

from ductjax.engine import montecarlo as mc
from ductjax.engine.autodiff import CHECKPOINT_EVERY
from ductjax.model.config import StudyConfig, StudyError
from ductjax.model.metrics import METRIC_NAMES
from ductjax.model.params import PlantParams
from ductjax.model.rollout import SIGNAL_NAMES

__all__ = [
    "STEPS_PER_SECOND",
    "MAX_SECONDS",
    "STAGE_WORDS",
    "TAPE_FACTOR",
    "GRADIENT_COST",
    "Estimate",
    "estimate",
    "check",
    "analysis_estimate",
    "check_command",
    "out_of_memory_message",
    "total_memory",
]

#: Assumed throughput [RK4 trajectory-steps/s] for the time bound: the measured rate of one
#: CPU process on two cores (docs/scaling.md, 1.0e7). A GPU is faster, so the bound errs long.
STEPS_PER_SECOND = 1.0e7
#: Longest estimated run time [s] accepted without ``force``: 7 days at the assumed rate,
#: i.e. 6.048e12 RK4 steps.
MAX_SECONDS = 7 * 24 * 3600.0

_LANES, _DEVICE_BATCH = 8, 512  # as in ductjax.engine.montecarlo (padding of a device call)

#: Words per RK4 substep per sample that a device call holds for the stage times of one
#: control period: ``plant.integrate`` computes the CM shift at all 2 substeps + 1 stage
#: times in one vector op. ``compiled.memory_analysis()`` of the study's rollout (jax 0.10.2,
#: CPU) gave 25.0 bytes per substep per sample in float64 and 12.5 in float32, from 10^5 to
#: 10^8 substeps; at 10^8 substeps a 16-sample, 2 s study asked XLA for 59.2 GB (a device
#: call of 24 rows, 24.7 bytes per substep each) and died with RESOURCE_EXHAUSTED.
STAGE_WORDS = 3.125

#: The gradient engine's memory per sample (``autodiff``: reverse mode, ``jax.checkpoint``
#: every CHECKPOINT_EVERY control steps), in words: a base, each RK4 substep of the block
#: recomputed in the reverse pass, each control step's share of the checkpointed carries.
#: ``compiled.memory_analysis()`` of the gradient program (jax 0.10.2, CPU, float64) gave
#: 8.6 kB + 7.93 kB per substep + 4.6 B per control step per sample, against 1.1 kB for the
#: forward pass; :data:`TAPE_FACTOR` scales it to what the process holds.
_TAPE_WORDS = (1075.0, 99.2 / CHECKPOINT_EVERY, 0.575)
#: Measured peak RSS over the compiler's count: ``/usr/bin/time -v ductjax sensitivity`` on
#: a 64-sample, 2 s, backstepping study (one gradient piece of 64) peaked at 822.5 MB with
#: substeps = 10 and 882.2 MB with substeps = 100: 59.7 MB more, where memory_analysis() of
#: the program grew by 45.7 MB, so 1.31.
TAPE_FACTOR = 1.31

#: Forward runs one gradient trajectory costs in time (``worstcase.GRADIENT_COST``: the
#: checkpointed reverse pass against the forward pass, measured in docs/performance.md).
GRADIENT_COST = 4.3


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
    "stage times": "[time] substeps with [study] chunk_size / trace_samples (the rows of a "
    "device call)",
}


def _device_count() -> int:
    """The devices a command's device calls run on at once: the CPU device count that
    ``ductjax.configure`` set (read from JAX's config, so the backend need not start: ``run``
    judges the study before ``jax.distributed`` starts it), else 1."""
    n = jax.config.jax_num_cpu_devices
    return n if n > 0 else 1


def _word(config: StudyConfig) -> int:
    return 4 if config.study.dtype == "float32" else 8


def _stage_bytes(config: StudyConfig) -> int:
    """The stage times one sample of a device call holds [bytes] (:data:`STAGE_WORDS`)."""
    return math.ceil(STAGE_WORDS * _word(config) * config.time.substeps)


def _tape_bytes(config: StudyConfig) -> int:
    """One sample's gradient tape [bytes] (:data:`_TAPE_WORDS`, :data:`TAPE_FACTOR`)."""
    base, per_substep, per_step = _TAPE_WORDS
    t = config.time
    words = base + per_substep * CHECKPOINT_EVERY * t.substeps + per_step * t.n_steps
    return math.ceil(TAPE_FACTOR * _word(config) * words)


#: [N] arrays that one windowed operator of a formula holds while it is evaluated, over the
#: signals themselves: its argument, its shifted copy and the doubling's running block
#: (``stl._window``); ``until`` holds a pair of each.
MONITOR_ARRAYS = 3


def _timed_nodes(node: Any) -> int:
    from ductjax.model import stl

    own = 2 if isinstance(node, stl.Until) else int(isinstance(node, stl.Always | stl.Eventually))
    kids = [getattr(node, f) for f in ("arg", "left", "right") if hasattr(node, f)]
    return own + sum(_timed_nodes(k) for k in kids)


def _monitor_bytes(config: StudyConfig) -> int:
    """One sample's full-rate requirement signals and its monitors' working arrays [bytes]:
    (signals read + MONITOR_ARRAYS per windowed operator) x N words."""
    monitors = config.monitors()
    n_signals = len({name for m in monitors for name in m.signals})
    arrays = n_signals + MONITOR_ARRAYS * max((_timed_nodes(m.tree) for m in monitors), default=0)
    return arrays * config.time.n_steps * _word(config)


def _in_flight(rows: int, n_programs: int, per_sample: int) -> int:
    """Bytes that the device calls of ``n_programs`` programs on ``rows`` samples each hold
    at once: every device runs one piece (``montecarlo.piece_size``) at a time."""
    devices = _device_count()
    piece = mc.piece_size(rows, devices, n_programs)
    return min(devices, n_programs * -(-max(rows, 1) // piece)) * piece * per_sample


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
        memory = {"traces": nominal, "stage times": _in_flight(1, n_ctrl, _stage_bytes(config))}
        return Estimate(memory, disk=n_ctrl * signals, steps=n_ctrl * per_step)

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
        # A device call's rows: a chunk, or the nominal run and the traces in a batch of
        # their own when they do not fit in its padding (study.run_study).
        "stage times": _in_flight(max(chunk, n_trace + 1), n_ctrl, _stage_bytes(config)),
    }
    if config.requirements.formulas:
        # Each formula's rho per sample rides with the metrics; the signals the formulas
        # read are held at the control rate for every sample of a device call while the
        # monitors run (docs/model.md, "Requirements as formulas": evaluated on the device).
        rho = 8 * len(config.requirements.formulas)
        memory["stored metrics"] += 2 * n * n_ctrl * rho
        memory["requirement signals"] = _in_flight(
            max(chunk, n_trace + 1), n_ctrl, _monitor_bytes(config)
        )
        row += rho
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


def _check_memory(est: Estimate, keys: dict[str, str], who: str, how: str) -> None:
    """Refuse an estimate over this machine's memory, naming the keys of its largest part."""
    ram = total_memory()
    if ram and est.memory_total > ram:
        part = max(est.memory, key=est.memory.get)
        raise StudyError(
            f"{keys[part]}: {who} needs an estimated {_size(est.memory_total)} of memory "
            f"({part}: {_size(est.memory[part])}), more than this machine's {_size(ram)}: {how}"
        )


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
    _check_memory(est, _MEMORY_KEYS, "the study", how)
    if out is not None:
        free = _free_disk(Path(out))
        if free and est.disk > free:
            keys = "[study] n_samples, store_errors, [time] horizon / control_dt / trace_every"
            raise StudyError(
                f"{keys}: the results need an estimated {_size(est.disk)} of disk, more than "
                f"the {_size(free)} free for {out}: {how}"
            )
    return est


# ----------------------------------------------------------------------------------------
# The analysis commands

#: Samples per gradient pass of ``sensitivity`` (``sensitivity.PIECE``) and of ``tune``
#: (``tuning.TRAIN_PIECE``); the searches of ``margin`` per bisection: alpha = 1, then
#: ceil(log2(1 / worstcase.ALPHA_TOL)) = 7 halvings; the bootstrap resamples of ``gsa``
#: (``gsa.NUM_RESAMPLES``). The analysis modules sit above this one (tests/test_layers.py),
#: so tests/test_reliability_config.py checks these against them.
_PIECES = {"sensitivity": 64, "tune": 32}
_MARGIN_SEARCHES = 8
_GSA_RESAMPLES = 200

#: Host bytes per row of an engine batch (``montecarlo.evaluate``): the plant's fields, the
#: disturbance key and the returned metrics, in float64.
_HOST_ROW = 8 * (len(dataclasses.fields(PlantParams)) + 2 + len(METRIC_NAMES))


@dataclasses.dataclass(frozen=True)
class _Part:
    """One memory part of an analysis [bytes] and the keys that set it."""

    bytes: int
    keys: str


def _forward_sample(config: StudyConfig) -> int:
    """One sample of an analysis's forward device call [bytes]: its metrics, the float32
    e_pos it may record, the stage times."""
    return 8 * len(METRIC_NAMES) + 4 * config.time.n_steps + _stage_bytes(config)


def _forward(config: StudyConfig, rows: int, keys: str) -> _Part:
    """A forward batch of ``rows`` samples (``montecarlo.evaluate``): its pieces on every
    device at once, and the host arrays of every row."""
    return _Part(_in_flight(rows, 1, _forward_sample(config)) + rows * _HOST_ROW, keys)


def _gradient(config: StudyConfig, rows: int, keys: str) -> _Part:
    """Gradient tapes of ``rows`` samples held at once."""
    return _Part(rows * _tape_bytes(config), keys)


def _ceil_to(n: int, m: int) -> int:
    return m * -(-n // m)


def _controllers(config: StudyConfig, args: Any) -> int:
    """How many controllers the command runs: ``--controller`` (once or repeated) or all."""
    only = getattr(args, "controller", None)
    if only is None:
        return len(config.study.controllers)
    return len(only) if isinstance(only, list) else 1


_HORIZON = "[time] horizon / control_dt x substeps"
Plan = tuple[float, str, dict[str, _Part]]


def _sensitivity(config: StudyConfig, args: Any) -> Plan:
    n, d = config.study.n_samples, len(config.uncertainty)
    m = n if config.sensitivity.fd_samples == 0 else min(config.sensitivity.fd_samples, n)
    piece = min(_PIECES["sensitivity"], _ceil_to(n, _LANES))
    n_gains = max(len(config.gains_of(c)) for c in config.controller_names)
    own = m if m < n and m % piece else 0  # the FD check's partial last piece, if any
    sims = _controllers(config, args) * (GRADIENT_COST * (n + own) + 2 * n_gains * m)
    tapes = min(_device_count(), -(-n // piece)) * piece
    return (
        sims,
        f"controllers x ([study] n_samples x {GRADIENT_COST} (a gradient) + 2 x gains x "
        "[sensitivity] fd_samples)",
        {
            "gradient tapes": _gradient(
                config, tapes, f"[study] n_samples with {_HORIZON} (pieces of {piece} samples)"
            ),
            "per-sample gradients": _Part(8 * n * (2 * d + 2), "[study] n_samples"),
        },
    )


def _tune(config: StudyConfig, args: Any) -> Plan:
    t = config.tuning
    train = _ceil_to(t.n_train, _PIECES["tune"])
    sims = (t.steps + 1) * t.n_train * GRADIENT_COST + 2 * t.n_heldout
    return (
        sims,
        f"([tuning] steps + 1) x n_train x {GRADIENT_COST} (a gradient) + 2 x n_heldout",
        {
            # CVaR couples the training samples: every piece's tape is held until the
            # objective's cotangent is known (tuning._objective_and_grad)
            "gradient tapes": _gradient(config, train, f"[tuning] n_train with {_HORIZON}"),
            "held-out batch": _forward(
                config,
                min(config.study.chunk_size, t.n_heldout),
                f"[study] chunk_size, [tuning] n_heldout with {_HORIZON}",
            ),
            "history": _Part(8 * (t.steps + 1) * 32, "[tuning] steps"),
        },
    )


def _gsa(config: StudyConfig, args: Any) -> Plan:
    n_base = int(getattr(args, "n_base", 64))
    d = sum(not u.dist.fixed for u in config.uncertainty)  # the parameters the design varies
    rows = n_base * (d + 2)
    return (
        _controllers(config, args) * rows,
        "controllers x --n-base x ([uncertainty] parameters + 2) (the Saltelli design)",
        {
            "Saltelli design": _Part(
                8 * rows * (d + 2 * len(METRIC_NAMES)) + 8 * 4 * n_base * _GSA_RESAMPLES * d,
                "--n-base x ([uncertainty] parameters + 2)",
            ),
            "one batch": _forward(
                config, config.study.chunk_size, f"[study] chunk_size, {_HORIZON}"
            ),
        },
    )


def _search(config: StudyConfig, starts: str, steps: str) -> tuple[float, dict[str, _Part]]:
    """(simulations, memory parts) of one worst-case search with the ``[worst_case]`` keys
    ``starts`` starts and ``steps`` Adam steps: every start's gradient over the R shared draws
    in one device call, the history [steps, starts], the forward re-evaluation padded to
    n_starts x R (``worstcase.search``)."""
    w = config.worst_case
    s, k, r, d = getattr(w, starts), getattr(w, steps), w.n_disturbances, len(config.uncertainty)
    batch = s * r
    draws = f"[worst_case] {starts} x n_disturbances"
    return k * batch * GRADIENT_COST + batch, {
        "gradient batch": _gradient(config, batch, f"{draws} with {_HORIZON} (one batch)"),
        "forward batch": _forward(
            config, w.n_starts * r, f"[worst_case] n_starts x n_disturbances with {_HORIZON}"
        ),
        "candidates": _Part(8 * batch * (d + 2), draws),
        "history": _Part(8 * k * s, f"[worst_case] {steps} x {starts}"),
    }


def _worst_case(config: StudyConfig, args: Any) -> Plan:
    w, n_ctrl = config.worst_case, _controllers(config, args)
    sims, memory = _search(config, "n_starts", "steps")
    return (
        n_ctrl * sims + n_ctrl * n_ctrl * w.n_disturbances,
        f"controllers x [worst_case] steps x n_starts x n_disturbances x {GRADIENT_COST} "
        "(a gradient)",
        memory,
    )


def _margin(config: StudyConfig, args: Any) -> Plan:
    w, n_ctrl = config.worst_case, _controllers(config, args)
    one = getattr(args, "metric", None) is not None or getattr(args, "limit", None) is not None
    n_req = 1 if one else max(1, len(config.requirements.limits))
    searches = n_req * (1 + max(0, int(getattr(args, "parameters", 3)))) * _MARGIN_SEARCHES
    sims, memory = _search(config, "margin_starts", "margin_steps")
    return (
        n_ctrl * searches * (sims + w.n_disturbances),
        f"controllers x requirements x (1 + --parameters) x {_MARGIN_SEARCHES} searches x "
        f"[worst_case] margin_steps x margin_starts x n_disturbances x {GRADIENT_COST}",
        memory,
    )


def _rare(config: StudyConfig, args: Any) -> Plan:
    r, d = config.rare, len(config.uncertainty)
    n = r.n_per_level
    # The levels it runs for certain: level 0, and those down to curve_down_to; the rest
    # depends on where the failure region lies (max_levels is a cap, not a plan).
    below = 1 + math.ceil(math.log(r.curve_down_to) / math.log(r.p0)) if r.curve_down_to < 1 else 1
    levels = min(r.max_levels, below)
    keys = "[rare] n_per_level with [uncertainty] parameters"
    return (
        _controllers(config, args) * levels * n,
        "controllers x [rare] n_per_level x levels (level 0, and those down to curve_down_to)",
        {
            # each level's z, keys and g, kept with every sample seen, and concatenated
            "levels": _Part(3 * 8 * levels * n * (d + 2), keys),
            "one level's batch": _forward(config, n, f"[rare] n_per_level with {_HORIZON}"),
        },
    )


_PLANS = {
    "sensitivity": _sensitivity,
    "tune": _tune,
    "gsa": _gsa,
    "worst-case": _worst_case,
    "margin": _margin,
    "rare": _rare,
}


def analysis_estimate(config: StudyConfig, command: str, args: Any = None) -> Estimate:
    """The peak memory and the RK4 steps of analysis ``command`` (``sensitivity``,
    ``tune``, ``gsa``, ``worst-case``, ``margin``, ``rare``) on ``config``, with its command
    line flags ``args`` (``--controller``, ``--n-base``, ...; None: the defaults)."""
    sims, _, parts = _PLANS[command](config, args)
    memory = {k: p.bytes for k, p in parts.items()}
    return Estimate(
        memory, disk=0, steps=math.ceil(sims * config.time.n_steps * config.time.substeps)
    )


def check_command(config: StudyConfig, args: Any) -> Estimate | None:
    """Refuse analysis command ``args.command`` on ``config`` before it computes anything,
    when it cannot fit this machine's memory or would run longer than :data:`MAX_SECONDS`;
    ``args.force`` skips the check. Other commands pass (``run`` and ``simulate`` call
    :func:`check`).

    Raises:
        StudyError: one line naming the keys, the estimate and ``--force``.
    """
    command = getattr(args, "command", None)
    if command not in _PLANS:
        return None
    sims, sims_keys, parts = _PLANS[command](config, args)
    est = analysis_estimate(config, command, args)
    if getattr(args, "force", False):
        return est
    how = "use --force to run it anyway"
    t = config.time
    if est.seconds > MAX_SECONDS:
        raise StudyError(
            f"{sims_keys} = {sims:.3g} simulations of {t.n_steps} x {t.substeps} RK4 steps "
            f"([time] horizon / control_dt x substeps) = {est.steps:.3g} RK4 steps, about "
            f"{_duration(est.seconds)} at an assumed {STEPS_PER_SECOND:.3g} steps/s; the limit "
            f"is {_duration(MAX_SECONDS)}: {how}"
        )
    _check_memory(est, {k: p.keys for k, p in parts.items()}, command, how)
    return est


def out_of_memory_message(args: Any, error: BaseException) -> str:
    """The one line of a command that ran out of memory (XLA's ``RESOURCE_EXHAUSTED``, or a
    numpy ``MemoryError``) although its estimate let it start: what ran out, the estimate,
    the study's size keys to make smaller, and whether ``--force`` skipped the check."""
    from ductjax.model.config import load_study

    text = str(error).strip()
    lines = text.splitlines() or [type(error).__name__]
    detail = next((x for x in lines if "memory" in x.lower() or "allocate" in x), lines[0])
    detail = detail.split("RESOURCE_EXHAUSTED:")[-1].strip().rstrip(".")[:160]
    command = getattr(args, "command", "")
    keys = "[study] n_samples / chunk_size, [time] horizon / control_dt / substeps"
    estimated = "no estimate"
    try:
        config = load_study(args.study)
        if command in _PLANS:
            parts = {k: p.keys for k, p in _PLANS[command](config, args)[2].items()}
            est = analysis_estimate(config, command, args)
        else:
            parts = _MEMORY_KEYS
            est = estimate(config, nominal_only=command == "simulate")
        part = max(est.memory, key=est.memory.get)
        keys = parts[part]
        estimated = f"an estimated {_size(est.memory_total)} ({part}: {_size(est.memory[part])})"
    except Exception:  # noqa: BLE001 - the line is said without the estimate
        pass
    ram = total_memory()
    of = f" of this machine's {_size(ram)}" if ram else ""
    check = (
        "--force skipped the size check"
        if getattr(args, "force", False)
        else "the size check (skipped by --force) let it start"
    )
    return (
        f"{command} ran out of memory ({detail}) at {estimated}{of}, {check}: make {keys} smaller"
    )
