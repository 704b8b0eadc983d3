"""``ductjax worst-case STUDY.toml``: the gradient search for each controller's worst plant in
the uncertainty box (:mod:`ductjax.analysis.worstcase`), written to ``/worst_case/<controller>/``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from ductjax.analysis.worstcase import WorstCase, requirement_limits
from ductjax.commands._shared import run_analysis
from ductjax.model.config import StudyConfig, StudyError

__all__ = [
    "main",
    "check_args",
    "command_inputs",
    "format_worst_case",
    "search_journal",
]


def _metric_of(args: Any, config: StudyConfig) -> str:
    if args.metric is not None:
        return args.metric
    limits = requirement_limits(config)
    return next(iter(limits)) if limits else "pos_max"


def check_args(args: Any, config: StudyConfig) -> tuple[str, ...]:
    """The controllers to search; bad flags raise StudyError before anything runs."""
    from ductjax.model.metrics import VALUE, names

    allowed = names(kind=VALUE)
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
    from ductjax.analysis.worstcase import sample_values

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


def search_journal(run: Any, settings: dict[str, Any], inputs: Any, *, what: str) -> Any:
    """The opened journal (:func:`ductjax.commands._shared.open_journal`) of a worst-case or
    margin ``run``, keyed by the study's fingerprint, the ``[worst_case]`` settings, the
    command's ``settings`` (flags, controllers) and a digest of the results-file ``inputs``
    it reads."""
    import dataclasses

    key = {"worst_case": dataclasses.asdict(run.config.worst_case), "inputs": _digest(inputs)}
    return run.journal(key | settings, what)


def _held_plants(
    config: StudyConfig, metric: str, held: dict[str, Any] | None, searched: Sequence[str]
) -> dict[str, np.ndarray]:
    """The worst plants x [d] (in :func:`ductjax.analysis.worstcase.support_box`'s parameter order)
    of the controllers that ``/worst_case`` as the file holds it (``held``) keeps from an
    earlier run: study controllers not ``searched`` now, searched for the same ``metric``
    over the same uncertain parameters."""
    from ductjax.analysis.worstcase import support_box

    names = support_box(config).names
    out = {}
    for c in config.controller_names:
        g = (held or {}).get(c, {})
        x = g.get("params", {}).get("attrs", {})
        if (
            c not in searched
            and g.get("attrs", {}).get("metric") == metric
            and set(x) == set(names)
        ):
            out[c] = np.array([float(x[n]) for n in names])
    return out


def _cross_with_held(
    config: StudyConfig,
    metric: str,
    results: dict[str, WorstCase],
    cross: dict[str, dict[str, float]],
    held: dict[str, Any] | None,
) -> dict[str, Any]:
    """The cross table across the controllers searched now and those ``/worst_case`` keeps
    (``held``, the group as the file holds it under the lock): each searched row ``cross[c]``
    gains c's value at every kept worst plant, and each kept controller's subgroup (returned,
    to be written again as it is but for its ``cross``) gains its value at every new worst
    plant, so that a ``--controller`` run loses no entry of the table."""
    from ductjax.analysis.worstcase import forward_values, support_box

    box, kept = support_box(config), _held_plants(config, metric, held, tuple(results))

    def f(c: str, x: np.ndarray) -> float:
        return float(forward_values(config, c, box, x=x[None], metric=metric)[0])

    for c in results:
        cross[c] |= {w: f(c, x) for w, x in kept.items()}
    trees = {}
    for w in kept:
        tree = dict(held[w])
        row = dict(tree.get("cross", {}).get("attrs", {}))
        tree["cross"] = {"attrs": row | {c: f(w, wc.x) for c, wc in results.items()}}
        trees[w] = tree
    return trees


def _checked(args: Any, config: StudyConfig) -> tuple[tuple[str, ...], str]:
    return check_args(args, config), _metric_of(args, config)


def _compute(run: Any) -> tuple[dict, tuple]:
    """The search of each controller of ``run.checked``, the cross table and the signals at
    the worst plants: the ``/worst_case`` trees (a kept controller's with its cross row
    completed) and what the table prints."""
    from ductjax.analysis.worstcase import run_worst_case, worst_case_signals, worst_case_tree

    config, (ctrls, metric) = run.config, run.checked
    samples, metrics, extra = command_inputs(run.job)
    journal = search_journal(
        run,
        {"controllers": ctrls, "metric": metric},
        {"samples": samples, "metrics": metrics},
        what="searches",
    )
    results, cross = run_worst_case(
        config,
        ctrls,
        metric,
        samples=samples,
        metrics=metrics,
        progress=run.progress,
        journal=journal,
    )
    mc_max = {c: _mc_max(metrics, c, metric) for c in ctrls}
    kept = _cross_with_held(config, metric, results, cross, extra.get("worst_case"))
    signals = worst_case_signals(config, results)
    trees = {c: worst_case_tree(results[c], mc_max[c], cross[c], signals=signals[c]) for c in ctrls}
    return trees | kept, (results, cross, mc_max)


def main(args: argparse.Namespace) -> int:
    return run_analysis(
        args,
        group="worst_case",
        compute=_compute,
        format=lambda shown, _: format_worst_case(*shown),
        check=_checked,
    )
