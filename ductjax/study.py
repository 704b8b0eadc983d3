"""Running studies: the nominal simulation and the resumable Monte Carlo study.

This module orchestrates the engine (:mod:`ductjax.montecarlo`), the statistics
(:mod:`ductjax.stats`) and the store (:mod:`ductjax.store`); it does no I/O of its own beyond
progress lines.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import jax
import numpy as np

from ductjax import distributed as dist
from ductjax import montecarlo as mc
from ductjax import store
from ductjax.config import StudyConfig, StudyError, load_study
from ductjax.metrics import METRIC_NAMES, STATUS_OK

__all__ = ["simulate", "run_study", "summarize_metrics", "provenance", "todo_ranges"]

SUMMARY_METRICS = tuple(m for m in METRIC_NAMES if m != "status")


def provenance(wall_time_s: float) -> store.Provenance:
    from ductjax import __version__

    return store.Provenance(
        ductjax_version=__version__,
        jax_version=jax.__version__,
        backend=jax.default_backend(),
        devices=dist.device_count(),
        wall_time_s=wall_time_s,
    )


def _config(config: StudyConfig | str | os.PathLike | Mapping) -> StudyConfig:
    return config if isinstance(config, StudyConfig) else load_study(config)


def simulate(
    config: StudyConfig | str | os.PathLike | Mapping, out: str | os.PathLike | None = None
) -> tuple[Path, dict[str, tuple[dict, dict]]]:
    """The nominal run of each controller, written to ``out`` (root attrs and ``/nominal``).

    Returns:
        The file written and {controller: (metrics, signals)}.
    """
    config = _config(config)
    out = Path(out) if out is not None else config.default_out()
    t0 = time.perf_counter()
    nominal, _ = mc.run_nominal_and_traces(config, config.study.controllers, 0)
    store.write_file(out, config, provenance(time.perf_counter() - t0), nominal)
    return out, nominal


def todo_ranges(done: list[tuple[int, int]], n: int, chunk: int) -> list[tuple[int, int]]:
    """The sample ranges [start, stop) of at most ``chunk`` samples not yet in ``done``."""
    out, pos = [], 0
    for start, stop in sorted(done) + [(n, n)]:
        while pos < start:
            out.append((pos, min(pos + chunk, start)))
            pos = out[-1][1]
        pos = max(pos, stop)
    return out


def summarize_metrics(
    config: StudyConfig, metrics: Mapping[str, Mapping[str, np.ndarray]]
) -> tuple[dict, dict]:
    """(/summary per controller, /summary/paired) of spec §9 from the per-sample metrics."""
    from ductjax import stats

    seed = config.study.seed
    summary: dict[str, dict[str, dict]] = {}
    for ci, c in enumerate(metrics):
        ok = metrics[c]["status"] == STATUS_OK
        summary[c] = {
            m: stats.summarize(metrics[c][m], ok, np.random.default_rng([seed, ci, mi]))
            for mi, m in enumerate(SUMMARY_METRICS)
        }
    paired: dict[str, dict] = {}
    if "backstepping" in metrics and "backstepping_ipd" in metrics:
        a, b = metrics["backstepping"], metrics["backstepping_ipd"]
        ok = (a["status"] == STATUS_OK) & (b["status"] == STATUS_OK)
        paired = {
            m: stats.paired_difference(a[m], b[m], ok, np.random.default_rng([seed, 99, mi]))
            for mi, m in enumerate(SUMMARY_METRICS)
        }
    return summary, paired


class _Progress:
    """A tqdm bar on a terminal; plain lines otherwise (a log file, CI)."""

    def __init__(self, total: int, done: int, name: str, stream=None):
        self.stream = stream or sys.stderr
        self.total, self.done, self.name = total, done, name
        self.t0, self.start_done = time.perf_counter(), done
        self.bar = None
        if self.stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(
                total=total, initial=done, unit="sample", desc=name, file=self.stream,
                dynamic_ncols=True,
            )

    def update(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            return
        elapsed = time.perf_counter() - self.t0
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else float("nan")
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        print(
            f"[{self.name}] {self.done}/{self.total} samples ({100 * self.done / self.total:.1f}%)"
            f", {rate:.1f} samples/s, ETA {eta:.0f} s",
            file=self.stream,
            flush=True,
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_study(
    config: StudyConfig | str | os.PathLike | Mapping,
    out: str | os.PathLike | None = None,
    *,
    overwrite: bool = False,
    progress: bool = True,
    on_chunk: Callable[[int, int], None] | None = None,
) -> Path:
    """Run (or resume) a Monte Carlo study and write its results file (spec §9).

    Args:
        config: a :class:`StudyConfig`, a study-file path or a dict.
        out: the results file; default ``[study] out`` or ``results/<name>/<name>.h5``.
        overwrite: replace a finished file, and discard a partial study from another
            configuration.
        progress: show a progress bar (terminal) or progress lines (otherwise) on stderr.
        on_chunk: called with (start, stop) after each chunk is committed.

    With several processes (:func:`ductjax.distributed.initialize` first), every process
    calls this: each computes its share of every chunk, and process 0 alone commits the
    chunks and writes the file; the others return its path once their shares are handed over.

    Returns:
        The path of the finished file.

    Raises:
        StudyError: a finished file exists and ``overwrite`` is false, or a partial study
            from another configuration is in the way.
    """
    config = _config(config)
    out = Path(out) if out is not None else config.default_out()
    n, chunk = config.study.n_samples, config.study.chunk_size
    controllers = config.study.controllers
    # Several processes (ductjax.distributed): process 0 alone reads and writes the partial
    # directory and the results file, and tells the others which chunks remain.
    lead, several = jax.process_index() == 0, jax.process_count() > 1

    partial = store.PartialStore(out)
    todo = None
    if lead:
        try:
            if out.exists() and not overwrite:
                raise StudyError(f"{out}: already exists; use --overwrite to replace it")
            partial.open(config, discard=overwrite)
            todo = todo_ranges(partial.completed(), n, chunk)
        except StudyError as exc:
            if several:
                dist.broadcast_from_0({"error": str(exc)})
            raise
    if several:
        todo = [tuple(r) for r in dist.broadcast_from_0(todo)]

    n_trace = config.n_trace
    need_nominal = lead and not partial.has("nominal")
    need_traces = lead and bool(n_trace) and not partial.has("traces")
    if need_nominal or need_traces:
        # One batch per controller, on the chunks' compiled program (docs/performance.md).
        t0 = time.perf_counter()
        nominal, traces = mc.run_nominal_and_traces(
            config, controllers, n_trace if need_traces else 0, batch_like=min(chunk, n))
        seconds = time.perf_counter() - t0
        if need_nominal:
            partial.save_nominal(nominal, seconds=seconds)
        if need_traces:
            partial.save_traces(traces, seconds=0.0 if need_nominal else seconds)

    show = progress and lead
    bar = _Progress(n, n - sum(b - a for a, b in todo), config.name) if show else None
    try:
        for start, stop in todo:
            t0 = time.perf_counter()
            results = _chunk_results(config, start, stop)
            if not lead:
                continue
            partial.save_chunk(
                start,
                stop,
                mc.draw_samples(config, np.arange(start, stop)),
                {c: m for c, (m, _) in results.items()},
                {c: e for c, (_, e) in results.items()} if config.study.store_errors else None,
                seconds=time.perf_counter() - t0,
            )
            if bar is not None:
                bar.update(stop - start)
            if on_chunk is not None:
                on_chunk(start, stop)
    finally:
        if bar is not None:
            bar.close()
    if not lead:
        return out

    _, metrics = partial.load_metrics()
    summary, paired = summarize_metrics(config, metrics)
    partial.assemble(config, provenance(partial.elapsed()), summary, paired)
    partial.remove()
    return out


def _chunk_results(
    config: StudyConfig, start: int, stop: int
) -> dict[str, tuple[dict[str, np.ndarray], np.ndarray]] | None:
    """controller -> (metrics, e_pos) of samples [start, stop); ``None`` on processes other
    than 0, which compute their share and hand it to process 0."""
    chunk, n = config.study.chunk_size, config.study.n_samples
    if jax.process_count() == 1:
        idx = np.arange(start, stop)
        return {c: mc.run_samples(config, c, idx, pad_to=chunk, batch_like=min(chunk, n))
                for c in config.study.controllers}
    idx, n_real, pad_to = dist.share(start, stop, chunk)
    mine = {c: mc.run_samples(config, c, idx, pad_to=pad_to, batch_like=pad_to)
            for c in config.study.controllers}
    return dist.gather_to_0(mine, n_real)
