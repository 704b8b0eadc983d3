"""``ductjax gsa STUDY.toml``: Sobol indices of a metric w.r.t. the uncertain parameters for
each controller (:mod:`ductjax.analysis.gsa`), written to ``/gsa/<controller>/``."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

import numpy as np

from ductjax.commands._shared import AnalysisRun, run_analysis

__all__ = ["main", "format_gsa"]


def format_gsa(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One table per controller: S1 and ST with their 95% half-widths."""
    lines = []
    for c, r in results.items():
        a = r["attrs"]
        lines.append(
            f"{c}: Sobol indices of {a['metric']} (n_base = {a['n_base']}, "
            f"{a['n_evaluations']} runs, {a['n_not_ok']} not ok)"
        )
        w = max(9, *(len(n) for n in r["names"]))
        lines.append(f"  {'parameter':{w}s} {'S1':>8s} {'±95%':>7s} {'ST':>8s} {'±95%':>7s}")
        for i in np.argsort(-r["ST"], kind="stable"):
            lines.append(
                f"  {r['names'][i]:{w}s} {r['S1'][i]:8.3f} {r['S1_conf'][i]:7.3f} "
                f"{r['ST'][i]:8.3f} {r['ST_conf'][i]:7.3f}"
            )
        if a["fixed"]:
            lines.append(f"  held fixed (no spread): {a['fixed']}")
    return "\n".join(lines)


def _check_flags(args: argparse.Namespace, config: Any = None) -> None:
    from ductjax.model.config import StudyError
    from ductjax.model.metrics import VALUE, names

    n = args.n_base
    if n < 2 or n & (n - 1):
        raise StudyError(f"--n-base: must be a power of 2 (>= 2), got {n}")
    if args.metric not in names(kind=VALUE):
        allowed = ", ".join(names(kind=VALUE))
        raise StudyError(f"--metric: unknown metric {args.metric!r} (allowed: {allowed})")


def _compute(run: AnalysisRun) -> tuple[dict, tuple[dict, float]]:
    """The Sobol indices of every controller: the ``/gsa`` trees, and the results with the
    start time."""
    import time

    from ductjax.analysis.gsa import run_gsa

    args, config, t0 = run.args, run.config, time.perf_counter()
    # The finished Saltelli blocks of a killed run with the same settings (ductjax.store.journal)
    key = {
        "n_base": args.n_base,
        "metric": args.metric,
        "controllers": list(config.controller_names),
        "chunk_size": config.study.chunk_size,  # the size of a block
    }
    journal = run.journal(key, "Saltelli blocks")
    results = run_gsa(config, args.n_base, args.metric, progress=run.progress, journal=journal)
    return {c: dict(r) for c, r in results.items()}, (results, t0)


def _format(shown: tuple[dict, float], run: AnalysisRun) -> str:
    import time

    results, t0 = shown
    return (
        f"study {run.config.name}: global sensitivity, {time.perf_counter() - t0:.1f} s "
        f"(every run on the nominal disturbance sequence)\n" + format_gsa(results)
    )


def main(args: argparse.Namespace) -> int:
    return run_analysis(args, group="gsa", compute=_compute, format=_format, check=_check_flags)
