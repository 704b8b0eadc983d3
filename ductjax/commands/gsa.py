"""``ductjax gsa STUDY.toml``: Sobol indices of a metric w.r.t. the uncertain parameters for
each controller (:mod:`ductjax.gsa`), written to ``/gsa/<controller>/``."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

import numpy as np

from ductjax.commands._shared import open_journal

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


def _check_flags(args: argparse.Namespace) -> None:
    from ductjax.config import StudyError
    from ductjax.metrics import METRIC_NAMES

    n = args.n_base
    if n < 2 or n & (n - 1):
        raise StudyError(f"--n-base: must be a power of 2 (>= 2), got {n}")
    if args.metric not in METRIC_NAMES or args.metric == "status":
        allowed = ", ".join(m for m in METRIC_NAMES if m != "status")
        raise StudyError(f"--metric: unknown metric {args.metric!r} (allowed: {allowed})")


def main(args: argparse.Namespace) -> int:
    import time

    from ductjax import budget, store
    from ductjax.config import load_study
    from ductjax.gsa import run_gsa
    from ductjax.progress import Progress

    config = load_study(args.study)
    _check_flags(args)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    n = args.n_base
    with store.analysis(config, args.out, args.study, group="gsa") as job:
        t0 = time.perf_counter()
        # The finished Saltelli blocks of a killed run with the same settings (ductjax.journal)
        key = {
            "n_base": n,
            "metric": args.metric,
            "controllers": list(config.controller_names),
            "chunk_size": config.study.chunk_size,  # the size of a block
        }
        journal = open_journal(job, key, "gsa", "Saltelli blocks")
        with Progress("gsa", quiet=args.quiet) as p:
            results = run_gsa(config, n, args.metric, p, journal=journal)
        job.write({c: dict(r) for c, r in results.items()})
    print(
        f"study {config.name}: global sensitivity, {time.perf_counter() - t0:.1f} s "
        f"(every run on the nominal disturbance sequence)"
    )
    print(format_gsa(results))
    print(f"wrote /gsa to {job.target}")
    return 0
