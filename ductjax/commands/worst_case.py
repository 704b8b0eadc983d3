"""``ductjax worst-case STUDY.toml``: the gradient search for each controller's worst plant in
the uncertainty box (:mod:`ductjax.worstcase`), written to ``/worst_case/<controller>/``."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from ductjax.config import StudyConfig, StudyError
from ductjax.worstcase import WorstCase, requirement_limits

__all__ = [
    "main",
    "check_args",
    "command_inputs",
    "format_worst_case",
    "open_journal",
]


def _metric_of(args: Any, config: StudyConfig) -> str:
    if args.metric is not None:
        return args.metric
    limits = requirement_limits(config)
    return next(iter(limits)) if limits else "pos_max"


def check_args(args: Any, config: StudyConfig) -> tuple[str, ...]:
    """The controllers to search; bad flags raise StudyError before anything runs."""
    from ductjax.metrics import METRIC_NAMES

    allowed = tuple(m for m in METRIC_NAMES if m != "status")
    if args.metric is not None and args.metric not in allowed:
        raise StudyError(
            f"--metric: unknown metric {args.metric!r} (allowed: {', '.join(allowed)})"
        )
    ctrls = config.controller_names
    only = _only_controllers(args)
    for c in only or ():
        if c not in ctrls:
            raise StudyError(
                f"--controller: {c!r} is not a controller of the study "
                f"(study controllers: {', '.join(ctrls)})"
            )
    limit = getattr(args, "limit", None)
    if limit is not None and (not np.isfinite(limit) or limit <= 0):
        raise StudyError(f"--limit: must be a finite number > 0, got {args.limit!r}")
    if not config.uncertainty:
        raise StudyError("[uncertainty]: the study has no uncertain parameter to search")
    return ctrls if only is None else only


def _only_controllers(args: Any) -> tuple[str, ...] | None:
    """``--controller`` (repeatable; a plain string from a caller of :func:`check_args`
    counts once), each name once, in the order given; None when absent."""
    only = getattr(args, "controller", None)
    if only is None:
        return None
    return tuple(dict.fromkeys([only] if isinstance(only, str) else only))


def _mc_max(metrics: dict[str, dict[str, np.ndarray]], controller: str, metric: str) -> float:
    """The Monte Carlo max, a failed sample counting as +inf as in the search; NaN (said
    as such) without samples."""
    from ductjax.worstcase import sample_values

    v = sample_values(metrics.get(controller), metric)
    return float(np.max(v)) if v is not None and len(v) else float("nan")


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


def command_inputs(job: Any) -> tuple[dict, dict, dict]:
    """(samples, metrics, extra groups) of the target of a worst-case or margin job
    (:func:`ductjax.store.analysis`), read under its lock; empty where the file has none."""
    r = job.results()
    return ({}, {}, {}) if r is None else (r.samples, r.metrics, r.extra)


# -- the journal of a worst-case or margin run ---------------------------------------------


def _digest(tree: Any) -> str:
    """sha256 of a tree of arrays and attributes (the results-file inputs a search reads)."""
    import hashlib

    h = hashlib.sha256()

    def walk(t: Any) -> None:
        if isinstance(t, dict):
            for k in sorted(t):
                h.update(repr(k).encode())
                walk(t[k])
        else:
            a = np.asarray(t)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes() if a.dtype.kind not in "OU" else repr(a.tolist()).encode())

    walk(tree)
    return h.hexdigest()


def open_journal(job: Any, settings: dict[str, Any], inputs: Any) -> Any:
    """The opened :class:`ductjax.journal.Journal` of a worst-case or margin ``job``
    (:func:`ductjax.store.analysis`), keyed by the study's fingerprint, the ``[worst_case]``
    settings, the command's ``settings`` (flags, controllers) and a digest of the
    results-file ``inputs`` it reads; one stderr line when it resumes finished units. The
    job's write removes it."""
    import dataclasses
    import sys

    name = job.group
    journal = job.journal(
        {"worst_case": dataclasses.asdict(job.config.worst_case), "inputs": _digest(inputs)}
        | settings
    )
    if journal.units():
        units = journal.units()
        ascents = sum(u.endswith(".ascent") for u in units)
        searches = sum(  # the other units: cross-table rows, the nominal plant's value
            not u.endswith((".ascent", ".nominal")) and not u.startswith("cross.") for u in units
        )
        what = "bisection steps" if name == "margin" else "searches"
        print(
            f"resuming {name.replace('_', '-')}: {searches} finished {what}"
            + (f", {ascents} ascent(s) in progress" if ascents else ""),
            file=sys.stderr,
        )
    return journal


def main(args: argparse.Namespace) -> int:
    from ductjax import budget, store
    from ductjax.config import load_study
    from ductjax.progress import Progress
    from ductjax.worstcase import run_worst_case, worst_case_signals, worst_case_tree

    config = load_study(args.study)
    ctrls, metric = check_args(args, config), _metric_of(args, config)
    budget.check_command(config, args)  # before anything runs (docs/model.md §9)
    with store.analysis(config, args.out, args.study, group="worst_case") as job:
        samples, metrics, _ = command_inputs(job)
        journal = open_journal(
            job, {"controllers": ctrls, "metric": metric}, {"samples": samples, "metrics": metrics}
        )
        with Progress("worst-case", quiet=args.quiet) as p:
            results, cross = run_worst_case(
                config, ctrls, metric, samples, metrics, p, journal=journal
            )
        mc_max = {c: _mc_max(metrics, c, metric) for c in ctrls}
        signals = worst_case_signals(config, results)
        job.write({c: worst_case_tree(results[c], mc_max[c], cross[c], signals[c]) for c in ctrls})
    print(format_worst_case(results, cross, mc_max))
    print(f"wrote /worst_case to {job.target}")
    return 0
