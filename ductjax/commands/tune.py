"""``ductjax tune STUDY.toml``: robust gain tuning of ``[tuning] controller`` on training
samples, checked on held-out ones (:mod:`ductjax.tuning`); writes
``/tuning/<controller>/``, the tuned gains as a study-file snippet and the figures."""

from __future__ import annotations

import argparse
import dataclasses

from ductjax.commands._shared import open_journal, write_group_figures
from ductjax.tuning import TuningResult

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


def main(args: argparse.Namespace) -> int:
    from ductjax import budget, store
    from ductjax.config import load_study
    from ductjax.progress import Progress
    from ductjax.tuning import gains_toml, tune

    config = load_study(args.study)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    with store.analysis(config, args.out, args.study, group="tuning") as job:
        # The finished descent steps of a killed run with the same settings (ductjax.journal)
        journal = open_journal(
            job, {"tuning": dataclasses.asdict(config.tuning)}, "tune", "descent steps"
        )
        with Progress("tune", quiet=args.quiet) as p:
            r = tune(config, progress=p, journal=journal)
        tree = job.write({r.controller: r.tree(config)})
    target = job.target
    snippet = target.with_name(f"{target.stem}_tuned_{r.controller}.toml")
    snippet.write_text(gains_toml(r))
    print(format_result(r))
    print(f"wrote /tuning/{r.controller} to {target}")
    print(f"wrote {snippet}")
    write_group_figures(config, "tuning", tree, target.parent)
    return 0
