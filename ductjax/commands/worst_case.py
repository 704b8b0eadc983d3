"""``ductjax worst-case STUDY.toml``: the gradient search for each controller's worst plant in
the uncertainty box (:mod:`ductjax.worstcase`), written to ``/worst_case/<controller>/``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from ductjax.commands._shared import add_force_argument, add_target_arguments, merged_group
from ductjax.config import StudyConfig, StudyError
from ductjax.worstcase import WorstCase, requirement_limits

__all__ = ["HELP", "add_arguments", "main", "command_inputs", "format_worst_case"]

HELP = "gradient worst-case plant of each controller in the uncertainty box (/worst_case)"


def add_arguments(p: Any) -> None:
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--controller", help="search only this controller (default: every one)")
    p.add_argument(
        "--metric",
        help="metric to maximise (default: the first requirement's metric, else pos_max)",
    )
    add_target_arguments(p)
    add_force_argument(p)


def _mc_data(
    path: Path,
) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]], dict[str, Any]]:
    """(samples, metrics, extra groups) of a results file (empty where absent)."""
    from ductjax import store

    r = store.open_results(path)
    return r.samples, r.metrics, r.extra


def _metric_of(args: Any, config: StudyConfig) -> str:
    if args.metric is not None:
        return args.metric
    limits = requirement_limits(config)
    return next(iter(limits)) if limits else "pos_max"


def _check_args(args: Any, config: StudyConfig) -> tuple[str, ...]:
    """The controllers to search; bad flags raise StudyError before anything runs."""
    from ductjax.metrics import METRIC_NAMES

    allowed = tuple(m for m in METRIC_NAMES if m != "status")
    if args.metric is not None and args.metric not in allowed:
        raise StudyError(
            f"--metric: unknown metric {args.metric!r} (allowed: {', '.join(allowed)})"
        )
    ctrls = config.controller_names
    if args.controller is not None and args.controller not in ctrls:
        raise StudyError(
            f"--controller: {args.controller!r} is not a controller of the study "
            f"(study controllers: {', '.join(ctrls)})"
        )
    limit = getattr(args, "limit", None)
    if limit is not None and (not np.isfinite(limit) or limit <= 0):
        raise StudyError(f"--limit: must be a finite number > 0, got {args.limit!r}")
    if not config.uncertainty:
        raise StudyError("[uncertainty]: the study has no uncertain parameter to search")
    return ctrls if args.controller is None else (args.controller,)


def _mc_max(metrics: dict[str, dict[str, np.ndarray]], controller: str, metric: str) -> float:
    v = metrics.get(controller, {}).get(metric)
    return float(np.nanmax(v)) if v is not None and len(v) else float("nan")


def format_worst_case(
    results: dict[str, WorstCase], cross: dict[str, dict[str, float]], mc_max: dict[str, float]
) -> str:
    """One block per controller: value, MC max, simulations, faces, the worst plant; then the
    cross table (row: controller evaluated, column: whose worst plant)."""
    lines = []
    for c, wc in results.items():
        faces = wc.box.faces(wc.x)
        lines.append(
            f"{c}: worst {wc.metric} = {wc.value:.6g} (forward) vs Monte Carlo max "
            f"{mc_max[c]:.6g}; {wc.n_simulations:.0f} simulations, {wc.seconds:.1f} s"
        )
        for n, v in wc.params.items():
            lines.append(f"  {n:15s} {v:12.6g}  {faces.get(n, '')}")
    names = list(results)
    lines.append("cross: row controller at column's worst plant")
    lines.append(" " * 18 + "".join(f"{n:>18s}" for n in names))
    for c in names:
        lines.append(f"{c:18s}" + "".join(f"{cross[c][w]:18.6g}" for w in names))
    return "\n".join(lines)


def command_inputs(args: Any) -> tuple[StudyConfig, Path, tuple[str, ...], Any, Any, Any]:
    """(config, target file, controllers, samples, metrics, extra groups of the target) of a
    worst-case or margin command; bad flags or a bad target raise StudyError first."""
    from ductjax import budget, store
    from ductjax.config import load_study

    config = load_study(args.study)
    ctrls = _check_args(args, config)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    target = store.target_file(config, args.out, args.study)
    if target.exists():
        samples, metrics, extra = _mc_data(target)
    else:
        samples, metrics, extra = {}, {}, {}
    return config, target, ctrls, samples, metrics, extra


def main(args: argparse.Namespace) -> int:
    from ductjax import store
    from ductjax.progress import Progress
    from ductjax.worstcase import run_worst_case, worst_case_signals, worst_case_tree

    config, target, ctrls, samples, metrics, extra = command_inputs(args)
    metric = _metric_of(args, config)
    with Progress("worst-case", quiet=args.quiet) as p:
        results, cross = run_worst_case(config, ctrls, metric, samples, metrics, p)
    mc_max = {c: _mc_max(metrics, c, metric) for c in ctrls}
    signals = worst_case_signals(config, results)
    trees = {c: worst_case_tree(results[c], mc_max[c], cross[c], signals[c]) for c in ctrls}
    store.write_group(
        store.ensure_study_file(config, target),
        "worst_case",
        merged_group(extra, "worst_case", trees),
    )
    print(format_worst_case(results, cross, mc_max))
    print(f"wrote /worst_case to {target}")
    return 0
