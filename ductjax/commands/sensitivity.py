"""``ductjax sensitivity STUDY.toml``: the gradient of each controller's mean metric w.r.t.
its gains, the elasticities, the finite-difference check and the per-sample parameter
gradients (:mod:`ductjax.analysis.sensitivity`), written to ``/sensitivity/<controller>/``."""

from __future__ import annotations

import argparse

import numpy as np

from ductjax.analysis.sensitivity import GainSensitivity
from ductjax.commands._shared import AnalysisRun, run_analysis
from ductjax.model.config import StudyConfig

__all__ = ["main", "format_table"]


def format_table(r: GainSensitivity, config: StudyConfig) -> str:
    """Gains ranked by |elasticity|, then the uncertain parameters ranked by
    mean |dm/dp| x sd(p) / J (the relative change of m per one standard deviation of p)."""
    from ductjax.model.metrics import METRIC_UNITS

    unit = METRIC_UNITS[r.metric]
    lines = [
        f"{r.controller}: J = mean {r.metric} = {r.J:.6g} {unit} over {r.n_ok} of "
        f"{r.n_samples} samples; FD check on {r.fd_samples} samples, "
        f"max rel err {r.fd_max_rel_err:.2e}",
        f"  {'gain':5s} {'value':>9s} {'dJ/dg':>12s} {'elasticity':>11s} | FD set: "
        f"{'AD dJ/dg':>12s} {'FD dJ/dg':>12s} {'rel err':>9s}",
    ]
    for j in sorted(range(len(r.gain_names)), key=lambda j: -abs(r.elasticity[j])):
        lines.append(
            f"  {r.gain_names[j]:5s} {r.gains[j]:9.4g} {r.grad[j]:12.4e} {r.elasticity[j]:11.4f} |"
            f"         {r.fd_grad_ad[j]:12.4e} {r.fd_grad[j]:12.4e} {r.fd_rel_err[j]:9.1e}"
        )
    from ductjax.engine.montecarlo import draw_samples

    samples = draw_samples(config, np.arange(r.n_samples))
    rows = []
    for k, g in r.param_grad.items():
        mean_abs = float(np.nanmean(np.abs(g)))
        rows.append((k, mean_abs, mean_abs * float(np.std(samples[k])) / r.J))
    lines.append(f"  {'parameter':15s} {'mean |dm/dp|':>13s} {'x sd(p) / J':>12s}")
    for k, mean_abs, rel in sorted(rows, key=lambda x: -x[2]):
        lines.append(f"  {k:15s} {mean_abs:13.4e} {rel:12.4f}")
    return "\n".join(lines)


def _compute(run: AnalysisRun) -> tuple[dict, dict[str, GainSensitivity]]:
    """Every controller's gain sensitivity: the ``/sensitivity`` trees and the results."""
    from ductjax.analysis.sensitivity import compile_ahead, gain_sensitivity

    config = run.config
    compile_ahead(config, config.controller_names)
    results = {c: gain_sensitivity(config, c, run.progress) for c in config.controller_names}
    return {c: r.tree() for c, r in results.items()}, results


def _format(results: dict[str, GainSensitivity], run: AnalysisRun) -> str:
    return "\n".join(format_table(r, run.config) for r in results.values())


def main(args: argparse.Namespace) -> int:
    return run_analysis(args, group="sensitivity", compute=_compute, format=_format, figures=True)
