"""``ductjax tune STUDY.toml``: robust gain tuning of ``[tuning] controller`` on training
samples, checked on held-out ones (:mod:`ductjax.analysis.tuning`); writes
``/tuning/<controller>/``, the tuned gains as a study-file snippet and the figures."""

from __future__ import annotations

import argparse
import dataclasses

from ductjax.analysis.tuning import TuningResult
from ductjax.commands._shared import AnalysisRun, run_analysis

__all__ = ["main", "format_result"]


def format_result(r: TuningResult) -> str:
    s = r.heldout_stats
    unit = r.metric
    lines = [
        f"{r.controller}: training objective {r.history[0]:.6g} -> {r.history[r.tuned_step]:.6g} "
        f"(step {r.tuned_step} of {len(r.history) - 1}, {r.seconds:.0f} s)",
        f"  {'gain':5s} {'initial':>10s} {'tuned':>10s}",
    ]
    for k, a, b in zip(r.gain_names, r.initial, r.tuned):
        lines.append(f"  {k:5s} {a:10.4g} {b:10.4g}")
    lines += [
        f"  held-out {unit} ({len(r.heldout)} samples {r.heldout[0]}..{r.heldout[-1]}, "
        f"disjoint from training 0..{r.train[-1]}):",
        f"    initial {s['heldout_J_initial']:.6g} [{s['heldout_J_initial_ci95_lo']:.6g}, "
        f"{s['heldout_J_initial_ci95_hi']:.6g}]",
        f"    tuned   {s['heldout_J_tuned']:.6g} [{s['heldout_J_tuned_ci95_lo']:.6g}, "
        f"{s['heldout_J_tuned_ci95_hi']:.6g}]",
        f"    improvement (paired) {s['heldout_improvement']:.4g} "
        f"[{s['heldout_improvement_ci95_lo']:.4g}, {s['heldout_improvement_ci95_hi']:.4g}] "
        f"= {100 * s['heldout_improvement'] / s['heldout_J_initial']:.1f} %, tuned better on "
        f"{100 * s['heldout_win_rate']:.0f} % of samples; CI excludes 0: "
        f"{'yes' if s['heldout_improvement_ci95_lo'] > 0 else 'no'}",
    ]
    return "\n".join(lines)


def _compute(run: AnalysisRun) -> tuple[dict, TuningResult]:
    """The tuning of ``[tuning] controller``: its ``/tuning`` tree and the result; the gains
    snippet is written next to the target."""
    from ductjax.analysis.tuning import gains_toml, tune

    config = run.config
    # The finished descent steps of a killed run with the same settings (ductjax.store.journal)
    journal = run.journal({"tuning": dataclasses.asdict(config.tuning)}, "descent steps")
    r = tune(config, progress=run.progress, journal=journal)
    target = run.job.target
    run.written = f"/tuning/{r.controller}"
    run.files[target.with_name(f"{target.stem}_tuned_{r.controller}.toml")] = gains_toml(r)
    return {r.controller: r.tree(config)}, r


def main(args: argparse.Namespace) -> int:
    return run_analysis(
        args, group="tuning", compute=_compute, format=lambda r, _: format_result(r), figures=True
    )
