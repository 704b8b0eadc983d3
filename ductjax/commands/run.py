"""``ductjax run STUDY.toml``: the Monte Carlo study of every controller on common random
numbers, its summary and its report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "format_summary"]


def format_summary(results) -> str:
    """The study summary: per controller mean [95% CI], p50, p95; then each controller's
    paired comparison with the baseline (the first of the study's controllers)."""
    from ductjax.analysis.study import SUMMARY_METRICS
    from ductjax.engine.verdicts import format_verdicts
    from ductjax.model.metrics import STATUS_OK

    # The verdicts open the summary: "does it meet the requirements" comes first.
    out = [format_verdicts(results.requirements)] if results.requirements else []
    if "stop_reason" in results.attrs:  # a [study] stop_when study that stopped early
        out.append(str(results.attrs["stop_reason"]))
    for c in results.in_order(results.summary):
        ms = results.summary[c]
        n_ok = next(iter(ms.values()))["n_ok"] if ms else 0
        out.append(f"{c}  (n_ok = {n_ok} of {results.attrs['n_samples']})")
        out.append(f"  {'metric':12s} {'mean':>11s} {'95% CI':>25s} {'p50':>11s} {'p95':>11s}")
        for m in (m for m in SUMMARY_METRICS if m in ms):
            s = ms[m]
            ci = f"[{s['ci95_lo']:.4g}, {s['ci95_hi']:.4g}]"
            out.append(f"  {m:12s} {s['mean']:11.4g} {ci:>25s} {s['p50']:11.4g} {s['p95']:11.4g}")
    base = results.controllers[0] if results.controllers else ""
    for c in [c for c in results.controllers[1:] if c in results.paired]:
        out.append(f"paired: {base} − {c} per sample (common random numbers); wins: {c} lower")
        out.append(f"  {'metric':12s} {'mean diff':>11s} {'95% CI':>25s} {'wins':>9s}")
        for m in (m for m in SUMMARY_METRICS if m in results.paired[c]):
            s = results.paired[c][m]
            ci = f"[{s['ci95_lo']:.4g}, {s['ci95_hi']:.4g}]"
            out.append(f"  {m:12s} {s['mean']:11.4g} {ci:>25s} {100 * s['win_rate']:8.1f}%")
    n = results.attrs["n_samples"]
    for c in results.in_order(results.metrics):
        ms = results.metrics[c]
        status = ms["status"]
        bad = int((status != STATUS_OK).sum())
        out.append(
            f"{c}: {bad} of {n} samples not ok "
            f"({int((status == 1).sum())} non-finite, {int((status == 2).sum())} diverged)"
        )
    return "\n".join(out)


def main(args: argparse.Namespace) -> int:
    from ductjax.analysis.study import run_study
    from ductjax.engine import budget, distributed
    from ductjax.model.config import load_study

    config = load_study(args.study)  # a bad study exits 2 before any process connects
    budget.check(config, force=args.force, out=args.out or config.default_out())
    # Before any JAX computation: jax.distributed must see the backend start.
    distributed.initialize(
        args.coordinator,
        args.num_processes,
        args.process_id,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )
    import jax

    report = not args.no_report
    if report and not args.overwrite and jax.process_count() == 1:
        # A finished study whose report was interrupted (Ctrl-C, a kill): finish the report.
        from ductjax.figures.report import report_is_current
        from ductjax.store import existing_config, has_metrics

        out = args.out if args.out is not None else config.default_out()
        done = existing_config(out)
        if (
            done is not None
            and done.fingerprint() == config.fingerprint()
            and has_metrics(out)
            and not report_is_current(out)
        ):
            return _summary_and_report(config, out, report)
    out = run_study(
        config,
        args.out,
        overwrite=args.overwrite,
        force=True,  # budget.check ran above, before any process connected
        progress=not args.quiet,
        on_drop=lambda line: print(f"ductjax: warning: {line}", file=sys.stderr),
    )
    if jax.process_index() != 0:
        print(
            f"ductjax: process {jax.process_index()} of {jax.process_count()}: share "
            f"computed; process 0 wrote {out}",
            file=sys.stderr,
        )
        return 0
    return _summary_and_report(config, out, report)


def _summary_and_report(config, out: Path, report: bool) -> int:
    """Print the summary of the finished study ``out`` and write its report."""
    from ductjax.store import open_results

    results = open_results(out)
    print(
        f"study {config.name}: {int(results.attrs['n_samples'])} samples × "
        f"{len(config.study.controllers)} controllers, "
        f"wall time {results.attrs['wall_time_s']:.1f} s"
    )
    print(format_summary(results))
    print(f"wrote {out}")
    if report:
        from ductjax.commands import load_views
        from ductjax.figures.report import write_report

        load_views()  # a command of one's own may register its group's view
        page = write_report(results, out.parent)
        print(f"wrote {page}")
    return 0
