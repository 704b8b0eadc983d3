"""Running studies: the nominal simulation and the resumable Monte Carlo study.

This module orchestrates the engine (:mod:`ductjax.engine.montecarlo`), the statistics
(:mod:`ductjax.base.stats`) and the store (:mod:`ductjax.store`); it does no I/O of its own beyond
progress lines.
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

import jax
import numpy as np

from ductjax import store
from ductjax.base.jaxsetup import require_x64, usable_cores
from ductjax.base.progress import Progress
from ductjax.engine import budget, distributed, verdicts
from ductjax.engine import montecarlo as mc
from ductjax.model import metrics as M
from ductjax.model.config import StudyConfig, StudyError, load_study
from ductjax.model.metrics import STATUS_OK

__all__ = [
    "simulate",
    "run_study",
    "summarize_metrics",
    "todo_ranges",
    "stop_check",
    "study_draws",
]

#: The bootstrap streams of /summary/paired: ``[seed, PAIRED_STREAM, metric stream(, k)]``
#: (docs/model.md §8); /summary/<controller> uses ``[seed, controller index, metric stream]``,
#: where a metric's stream is ``metrics.stream(name)`` (pinned by ``metrics.STREAM_ORDER``).
PAIRED_STREAM = 99


def __getattr__(name: str) -> object:
    # SUMMARY_METRICS, the summarised metrics, is read from the registry at each access
    # (ductjax.model.metrics), so that it cannot drift from it.
    if name == "SUMMARY_METRICS":
        return M.names(kind=M.VALUE)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _config(config: StudyConfig | str | os.PathLike | Mapping) -> StudyConfig:
    return config if isinstance(config, StudyConfig) else load_study(config)


def simulate(
    config: StudyConfig | str | os.PathLike | Mapping,
    out: str | os.PathLike | None = None,
    *,
    overwrite: bool = False,
    force: bool = False,
) -> tuple[Path, dict[str, tuple[dict, dict]]]:
    """The nominal run of each controller, written to ``out`` (root attrs and ``/nominal``).

    ``out`` is often the study's own results file (the default path is the same as
    ``run``'s). If a results file of the same configuration is there, its ``/nominal`` is
    added or refreshed in place (atomically) and every other group is kept; a results file of
    another configuration is refused unless ``overwrite``, which replaces it. Anything else
    at ``out`` (a folder, a file that is not a ductjax results file) is always refused. All
    of this is checked, under the study's writer lock, before anything is computed.

    ``force`` runs it even when :func:`ductjax.engine.budget.check` finds it too large.

    Returns:
        The file written and {controller: (metrics, signals)}.

    Raises:
        StudyError: ``out`` is refused (see above) or in use by another process.
        PrecisionError: ``jax_enable_x64`` is off (call :func:`ductjax.configure` first).
    """
    require_x64()
    config = _config(config)
    budget.check(config, force=force, nominal_only=True)
    out = Path(out) if out is not None else config.default_out()
    with store.writer_lock(out):
        existing = store.existing_config(out)
        same = existing is not None and existing.fingerprint() == config.fingerprint()
        if existing is not None and not same and not overwrite:
            raise StudyError(
                f"{out}: holds results of a different study configuration; use --overwrite "
                f"to replace it, or give another --out"
            )
        t0 = time.perf_counter()
        nominal, _ = mc.run_nominal_and_traces(config, config.controllers(), 0)
        if same:
            store.replace_nominal(out, nominal)
        else:
            store.write_file(
                out, config, store.provenance(time.perf_counter() - t0), nominal=nominal
            )
    return out, nominal


def missing_ranges(done: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    """The gaps [start, stop) of samples 0..n-1 not covered by ``done``: at most one more than
    there are committed chunks, however large n is."""
    out, pos = [], 0
    for start, stop in sorted(done) + [(n, n)]:
        if pos < start:
            out.append((pos, start))
        pos = max(pos, stop)
    return out


def iter_chunks(gaps: list[tuple[int, int]], chunk: int) -> Iterator[tuple[int, int]]:
    """The gaps cut into ranges of at most ``chunk`` samples, one at a time: nothing that
    grows with n_samples is built up front."""
    for start, stop in gaps:
        for a in range(start, stop, chunk):
            yield a, min(a + chunk, stop)


def todo_ranges(done: list[tuple[int, int]], n: int, chunk: int) -> list[tuple[int, int]]:
    """The sample ranges [start, stop) of at most ``chunk`` samples not yet in ``done``."""
    return list(iter_chunks(missing_ranges(done, n), chunk))


def summarize_metrics(
    config: StudyConfig, metrics: Mapping[str, Mapping[str, np.ndarray]]
) -> tuple[dict, dict]:
    """(/summary per controller, /summary/paired) from the per-sample metrics
    (docs/model.md, "Results file").

    The paired statistics compare every controller with the baseline, the first of the
    study's controllers: ``paired[c][metric]`` is of baseline − c over the samples where both
    are ok, so a positive mean and a win rate above 1/2 favour c.
    """
    from ductjax.base import stats

    seed = config.study.seed
    names = [c for c in config.controller_names if c in metrics]
    summarised = M.names(kind=M.VALUE)
    jobs: dict[tuple, Callable[[], dict]] = {}
    for ci, c in enumerate(metrics):
        ok = metrics[c]["status"] == STATUS_OK
        for m in summarised:
            rng = np.random.default_rng([seed, ci, M.stream(m)])
            jobs["summary", c, m] = partial(stats.summarize, metrics[c][m], ok, rng)
    for k, c in enumerate(names[1:]):
        a, b = metrics[names[0]], metrics[c]
        ok = (a["status"] == STATUS_OK) & (b["status"] == STATUS_OK)
        for m in summarised:
            rng = np.random.default_rng(_paired_seed(seed, M.stream(m), k))
            jobs["paired", c, m] = partial(stats.paired_difference, a[m], b[m], ok, rng=rng)
    # Each statistic draws from a generator of its own, so computing them side by side gives
    # the same bits; numpy drops the GIL in the resampling, the bulk of the work (a
    # 10,000-sample study: 4.6 s in one thread, 2.4 s in two).
    with ThreadPoolExecutor(max_workers=usable_cores()) as pool:
        done = dict(zip(jobs, pool.map(lambda job: job(), jobs.values())))
    summary = {c: {m: done["summary", c, m] for m in summarised} for c in metrics}
    if config.study.sampling == "sobol":
        _qmc_intervals(config, metrics, summary)
    paired = {c: {m: done["paired", c, m] for m in summarised} for c in names[1:]}
    return summary, paired


def _paired_seed(seed: int, metric_index: int, k: int) -> list[int]:
    """The bootstrap stream of the k-th compared controller (0 = the second of the list).

    k = 0 keeps the stream that the two-controller studies have always used, so their
    confidence intervals stay bitwise the same."""
    if k == 0:
        return [seed, PAIRED_STREAM, metric_index]
    return [seed, PAIRED_STREAM, metric_index, k]


def _qmc_intervals(config: StudyConfig, metrics: Mapping, summary: dict) -> None:
    """Sobol sampling: the samples are not independent, so the bootstrap CI of the mean is
    replaced by the Student-t interval over the R scrambles, and p95 gets one too
    (docs/model.md, "Quasi-Monte Carlo"); ``ci_method`` says which interval it is."""
    from ductjax.engine.qmc import replicate_interval

    R = config.study.qmc_replicates
    for c, ms in metrics.items():
        ok = ms["status"] == STATUS_OK
        for m in M.names(kind=M.VALUE):
            _, lo, hi = replicate_interval(ms[m], ok, R, stat=np.mean)
            _, plo, phi = replicate_interval(ms[m], ok, R, stat=lambda v: np.quantile(v, 0.95))
            summary[c][m] |= {
                "ci95_lo": lo,
                "ci95_hi": hi,
                "p95_ci95_lo": plo,
                "p95_ci95_hi": phi,
                "ci_method": f"Student t over {R} Sobol scrambles",
            }


def run_study(
    config: StudyConfig | str | os.PathLike | Mapping,
    out: str | os.PathLike | None = None,
    *,
    overwrite: bool = False,
    progress: bool = True,
    on_chunk: Callable[[int, int], None] | None = None,
    force: bool = False,
    on_drop: Callable[[str], None] | None = None,
) -> Path:
    """Run (or resume) a Monte Carlo study and write its results file (docs/results-format.md).

    Args:
        config: a :class:`StudyConfig`, a study-file path or a dict.
        out: the results file; default ``[study] out`` or ``results/<name>/<name>.h5``.
        overwrite: replace a finished file, and discard a partial study from another
            configuration.
        progress: show a progress bar (terminal) or progress lines (otherwise) on stderr.
        on_chunk: called with (start, stop) after each chunk is committed.
        force: run a study whose estimated memory or run time is over the limits of
            :func:`ductjax.engine.budget.check`.
        on_drop: called with one line when ``overwrite`` replaces a file whose analysis
            groups (``/sensitivity``, ``/gsa``, ``/worst_case``, ...) the new file cannot keep
            (see below); default :func:`warnings.warn`.

    ``overwrite`` keeps every analysis group of the file it replaces when their inputs are
    bit for bit unchanged: the same fingerprint, and ``/samples`` and ``/metrics`` bitwise
    those of the old file. Otherwise they are dropped, and ``on_drop`` names them.

    With several processes (:func:`ductjax.engine.distributed.initialize` first), every process
    calls this: each computes its share of every chunk, and process 0 alone commits the
    chunks and writes the file; the others return its path once their shares are handed over.

    Returns:
        The path of the finished file.

    Raises:
        StudyError: a finished file exists and ``overwrite`` is false, a partial study
            from another configuration is in the way, ``out`` is not a results file (never
            replaced), or another process is writing this study (its writer lock), or the study is
            too large to run (:func:`ductjax.engine.budget.check`) and ``force`` is false.
        PrecisionError: ``jax_enable_x64`` is off (call :func:`ductjax.configure` first).
    """
    require_x64()
    config = _config(config)
    out = Path(out) if out is not None else config.default_out()
    # Several processes (ductjax.engine.distributed): process 0 alone reads and writes the partial
    # directory and the results file, and tells the others which chunks remain; it alone
    # holds the writer lock, for the whole run.
    lead, several = jax.process_index() == 0, jax.process_count() > 1
    if not force:  # `ductjax run` judged it before any process connected, and gives force
        budget.check(config, out=out)  # before anything is written (docs/model.md §9)

    with contextlib.ExitStack() as held:
        try:
            if lead:
                held.enter_context(store.writer_lock(out))
        except StudyError as exc:
            if several:
                distributed.broadcast_from_0({"error": str(exc)})
            raise
        return _run_study(config, out, overwrite, progress, on_chunk, on_drop)


def _check_out(config: StudyConfig, out: Path, overwrite: bool) -> tuple[Path | None, bool]:
    """Whether ``run`` may write ``out``, checked before anything is computed; returns (the
    file whose other groups the new one keeps, or None; whether ``out`` is a file that
    ``overwrite`` replaces, whose analysis groups are kept only if their inputs are
    unchanged).

    A finished study is replaced only with ``overwrite``; a file of the same configuration
    without ``/metrics`` (written by ``simulate``, ``sensitivity --out``, ...) is completed,
    keeping its groups; a file of another configuration needs ``overwrite``; a folder or a
    file that is not a ductjax results file is always refused.
    """
    existing = store.existing_config(out)
    if existing is None:
        return None, False
    if existing.fingerprint() != config.fingerprint():
        if not overwrite:
            raise StudyError(
                f"{out}: already exists, from a different study configuration; use "
                f"--overwrite to replace it"
            )
        return None, True
    if store.has_metrics(out):
        if not overwrite:
            left = store.PartialStore(out).dir
            # A kill after the file was written but before its partial folder was removed.
            extra = f" (and clear the leftover {left.name}/)" if left.exists() else ""
            raise StudyError(f"{out}: already exists; use --overwrite to replace it{extra}")
        return None, True
    return out, False


#: The command that writes each analysis group, for the line that says a group was dropped.
_GROUP_COMMANDS = {
    "sensitivity": "sensitivity",
    "tuning": "tune",
    "gsa": "gsa",
    "worst_case": "worst-case",
    "margin": "margin",
    "rare": "rare",
}


def _carried(
    config: StudyConfig, out: Path, samples: Mapping, metrics: Mapping
) -> tuple[Path | None, str]:
    """(the file to keep groups from, the line that names what is dropped) when
    ``--overwrite`` replaces ``out``: its analysis groups are kept when their inputs, the
    fingerprint, ``/samples`` and ``/metrics``, are bit for bit unchanged; otherwise dropped."""
    if store.inputs_unchanged(out, config, samples, metrics=metrics):
        return out, ""
    dropped = store.analysis_groups(out)
    if not dropped:
        return None, ""
    rerun = [f"`ductjax {_GROUP_COMMANDS[g]}`" for g in dropped if g in _GROUP_COMMANDS]
    return None, (
        f"{out}: --overwrite dropped {', '.join('/' + g for g in dropped)}: computed from "
        f"other samples, metrics or model than the new file's"
        + (f"; rerun {', '.join(rerun)} to add them back" if rerun else "")
    )


def _run_study(
    config: StudyConfig,
    out: Path,
    overwrite: bool,
    progress: bool,
    on_chunk: Callable[[int, int], None] | None,
    on_drop: Callable[[str], None] | None = None,
) -> Path:
    """:func:`run_study` once process 0 holds the study's writer lock."""
    n, chunk = config.study.n_samples, config.study.chunk_size
    engine = mc.prepare(config)  # what the engine computes with, made once
    controllers = engine.controllers
    lead, several = jax.process_index() == 0, jax.process_count() > 1

    partial = store.PartialStore(out)
    gaps, keep, replaces = None, None, False
    if lead:
        try:
            keep, replaces = _check_out(config, out, overwrite)
            partial.open(config, discard=overwrite)
            gaps = missing_ranges(partial.completed(), n)
        except StudyError as exc:
            if several:
                distributed.broadcast_from_0({"error": str(exc)})
            raise
    if several:
        gaps = [tuple(r) for r in distributed.broadcast_from_0(gaps)]

    n_trace = config.n_trace
    need_nominal = lead and not partial.has("nominal")
    need_traces = lead and bool(n_trace) and not partial.has("traces")
    n_side = (n_trace if need_traces else 0) if need_nominal or need_traces else None

    def save_side(nominal: dict, traces: dict, seconds: float) -> None:
        if need_nominal:
            partial.save_nominal(nominal, seconds=seconds)
        if need_traces:
            partial.save_traces(traces, seconds=0.0 if need_nominal else seconds)

    def run_side_alone() -> None:  # in a batch of their own
        t0 = time.perf_counter()
        side = mc.run_nominal_and_traces(engine, controllers, n_side, batch_like=min(chunk, n))
        save_side(*side, seconds=time.perf_counter() - t0)

    # The nominal run and the traces ride in the padding of this session's last chunk when
    # they fit there (one process only), and otherwise run first in a batch of their own; on
    # the chunks' compiled program either way (docs/performance.md).
    last = _last_chunk(gaps, chunk) if n_side is not None and not several else None
    if last is not None and last[1] - last[0] + 1 + n_side > min(chunk, n):
        last = None
    # Compiling is a phase of the display, shown from its first second (docs/performance.md).
    bar = Progress(config.name, quiet=not (progress and lead))
    with bar, bar.showing_compiles():
        if n_side is not None and last is None:
            run_side_alone()
            n_side = None

        crit = config.study.stop_when
        stop_at, reason = None, ""
        if crit is not None and lead:
            # A resumed study replays the decision at every committed chunk boundary, so it
            # stops where the first run would have (the chunks are the same samples).
            stop_at, reason = _replay_stop(config, partial)
            if stop_at is not None:
                gaps = []
        if crit is not None and several:
            stop_at, reason = distributed.broadcast_from_0((stop_at, reason))
            gaps = [] if stop_at is not None else gaps

        # One phase of samples, resumed at what the partial file already holds.
        bar.phase("samples", n, "sample", done=n - sum(b - a for a, b in gaps))
        for start, stop in iter_chunks(gaps, chunk):
            t0 = time.perf_counter()
            side_here = n_side if (start, stop) == last else None
            results, side = _chunk_results(config, start, stop, side_here)
            note, decided = "", None
            if lead:
                partial.save_chunk(
                    start,
                    stop,
                    mc.draw_samples(engine, np.arange(start, stop)),
                    metrics={c: m for c, (m, _) in results.items()},
                    errors={c: e for c, (_, e) in results.items()}
                    if config.study.store_errors
                    else None,
                    seconds=time.perf_counter() - t0,
                )
                if side is not None:
                    save_side(*side, seconds=0.0)
                    n_side = None
                if crit is not None:
                    decided, note = _stop_after(config, partial, stop)
                bar.update(stop - start, **({"stop_when": note} if note else {}))
                if on_chunk is not None:
                    on_chunk(start, stop)
            if crit is not None:
                if several:
                    decided = distributed.broadcast_from_0(decided)
                if decided is not None:
                    stop_at, reason = decided
                    break
    if not lead:
        return out
    if n_side is not None:  # stopped (stop_when) before the chunk that was to carry them
        run_side_alone()

    root = {}
    if config.study.sampling == "sobol":
        root = {
            "sampling": "sobol",
            "qmc_replicates": config.study.qmc_replicates,
            "ci_method": "Student t over the replicates (independent scrambles)",
        }
    if stop_at is not None:
        partial.truncate(stop_at)
        root |= {"stop_reason": reason, "n_samples_cap": n, "stop_when": str(crit.as_table())}
    samples, metrics = partial.load_metrics()
    dropped = ""
    if replaces:
        # the metrics proper: a formula's rho (a chunk's "rho:" entries) is not in /metrics
        plain = {c: {k: ms[k] for k in M.names() if k in ms} for c, ms in metrics.items()}
        keep, dropped = _carried(config, out, samples, plain)
    summary, paired = summarize_metrics(config, metrics)
    groups = verdicts.verdict_groups(config, metrics)
    if "requirements" in groups:  # each formula's worst sample, for the report to draw
        from ductjax.engine.violations import add_worst

        add_worst(engine, groups["requirements"])
    partial.assemble(
        config,
        store.provenance(partial.elapsed()),
        summary,
        paired=paired,
        groups=groups,
        keep=keep,
        root_attrs=root,
        n_used=stop_at,
    )
    partial.remove()
    if dropped:
        if on_drop is None:
            warnings.warn(dropped, stacklevel=3)
        else:
            on_drop(dropped)
    return out


def _prefix(partial: store.PartialStore) -> list[int]:
    """The chunk ends k at which samples [0, k) are all committed, ascending."""
    ends, pos = [], 0
    for a, b in partial.completed():
        if a != pos:
            break
        ends.append(pos := b)
    return ends


def _stop_after(
    config: StudyConfig, partial: store.PartialStore, k: int
) -> tuple[tuple[int, str] | None, str]:
    """((k, reason) if stop_when holds on samples [0, k), else None; the progress note)."""
    if k not in _prefix(partial):
        return None, ""
    _, metrics = partial.load_metrics()
    holds, line = stop_check(
        config, {c: {m: v[:k] for m, v in ms.items()} for c, ms in metrics.items()}
    )
    return (
        (k, f"stopped at {k} of {config.study.n_samples} samples: {line}") if holds else None
    ), line


def _replay_stop(config: StudyConfig, partial: store.PartialStore) -> tuple[int | None, str]:
    ends = _prefix(partial)
    if not ends:
        return None, ""
    _, metrics = partial.load_metrics()
    for k in ends:
        holds, line = stop_check(
            config, {c: {m: v[:k] for m, v in ms.items()} for c, ms in metrics.items()}
        )
        if holds:
            return k, f"stopped at {k} of {config.study.n_samples} samples: {line}"
    return None, ""


def stop_check(
    config: StudyConfig, metrics: Mapping[str, Mapping[str, np.ndarray]]
) -> tuple[bool, str]:
    """Whether ``[study] stop_when`` holds on these samples' metrics (controller -> metric
    -> [k]), and a one-line account: the current value against the target, worst
    controller first.

    "ci_halfwidth": the 95% CI of the mean computed exactly as ``/summary`` does (the
    bootstrap with the same resamples; under Sobol sampling the Student t over the
    scrambles), so the summary of a stopped study shows the half-width that stopped it.
    "p_fail_upper": every controller is certified (exact one-sided upper bound at
    ``[requirements] confidence`` below the target) or shown above it (exact two-sided
    lower bound above it)."""
    from ductjax.base import stats
    from ductjax.engine.verdicts import clopper_pearson, margins, upper_bound

    crit = config.study.stop_when
    seed = config.study.seed
    if crit.kind == "ci_halfwidth":
        mi = M.stream(crit.name)
        halves = []
        for ci, c in enumerate(metrics):
            ok = metrics[c]["status"] == STATUS_OK
            values = metrics[c][crit.name]
            if config.study.sampling == "sobol":  # /summary's interval: over the scrambles
                from ductjax.engine.qmc import replicate_interval

                _, lo, hi = replicate_interval(
                    values, ok, config.study.qmc_replicates, stat=np.mean
                )
            else:
                s = stats.summarize(values, ok, np.random.default_rng([seed, ci, mi]))
                lo, hi = s["ci95_lo"], s["ci95_hi"]
            halves.append(0.5 * (hi - lo))
        worst = float(np.nanmax(halves)) if halves else float("inf")
        holds = bool(np.isfinite(worst) and worst <= crit.target)
        return holds, (f"{crit.name} 95% CI half-width {worst:.4g} (target {crit.target:g})")
    req = config.requirements
    parts, decided = [], True
    for c, ms in metrics.items():
        fail = margins(ms, req.limits, req.formulas)[crit.name] > 0
        k, n = int(fail.sum()), len(fail)
        ub = upper_bound(k, n, req.confidence)
        lo, _ = clopper_pearson(k, n, req.confidence)
        state = (
            "certified"
            if ub < crit.target
            else "shown above target"
            if lo > crit.target
            else "undecided"
        )
        decided &= state != "undecided"
        parts.append(f"{c} p_fail {k}/{n}, upper bound {ub:.4g}, lower {lo:.4g}: {state}")
    return decided, (f"{crit.name} p_fail against {crit.target:g}: " + "; ".join(parts))


def _last_chunk(gaps: list[tuple[int, int]], chunk: int) -> tuple[int, int] | None:
    """The last (start, stop) :func:`iter_chunks` gives, or None when it gives none."""
    if not gaps:
        return None
    start, stop = gaps[-1]
    first = start + (stop - start - 1) // chunk * chunk
    return first, min(first + chunk, stop)


def _chunk_results(
    config: StudyConfig, start: int, stop: int, n_trace: int | None = None
) -> tuple[dict[str, tuple[dict[str, np.ndarray], np.ndarray]] | None, tuple | None]:
    """(controller -> (metrics, e_pos) of samples [start, stop), the nominal run and traces
    when ``n_trace`` is given (one process only: see :func:`ductjax.engine.montecarlo.run_chunk`));
    the first is ``None`` on processes other than 0, which compute their share and hand it to
    process 0."""
    # Pad a short last chunk to the full chunk's shape (one compiled program), but never past
    # the study: a chunk_size above n_samples would only be padding.
    chunk = min(config.study.chunk_size, config.study.n_samples)
    engine = mc.prepare(config)  # the study's, prepared once (montecarlo.prepare keeps it)
    if jax.process_count() == 1:
        idx = np.arange(start, stop)
        return mc.run_chunk(
            engine, engine.controllers, idx, pad_to=chunk, batch_like=chunk, n_trace=n_trace
        )
    idx, n_real, pad_to = distributed.share(start, stop, chunk)
    mine, _ = mc.run_chunk(engine, engine.controllers, idx, pad_to=pad_to, batch_like=pad_to)
    return distributed.gather_to_0(mine, n_real), None


def study_draws(config: StudyConfig) -> dict[str, np.ndarray]:
    """Every Monte Carlo draw of ``config``'s study: parameter -> [n_samples], the
    ``/samples`` of its results file (docs/model.md §8); what the store writes into a results
    file it makes from nothing (``store.analysis(..., draws=study_draws)``)."""
    return mc.draw_samples(config, np.arange(config.study.n_samples))
