"""``ductjax worst-case STUDY.toml``: the gradient search for each controller's worst plant in
the uncertainty box (:mod:`ductjax.analysis.worstcase`), written to ``/worst_case/<controller>/`` (a
metric's search) and ``/worst_case/<controller>/requirements/<name>/`` (a formula
requirement's, by its robustness rho)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from ductjax.analysis.worstcase import WorstCase, requirement_limits
from ductjax.commands._shared import run_analysis
from ductjax.model.config import StudyConfig, StudyError, did_you_mean

__all__ = [
    "main",
    "check_args",
    "check_requirement",
    "targets_of",
    "command_inputs",
    "format_worst_case",
    "format_formula_worst_case",
    "search_journal",
]


def _formula_names(config: StudyConfig) -> tuple[str, ...]:
    return tuple(n for n, _ in config.requirements.formulas)


def check_requirement(args: Any, config: StudyConfig) -> str | None:
    """``--requirement NAME`` (None when absent), checked to be a requirement of the study
    (a metric of ``[requirements]`` or a ``[requirements.<name>]`` formula) and not given
    with ``--metric``; else StudyError, which lists the study's requirements."""
    name = getattr(args, "requirement", None)
    if name is None:
        return None
    if getattr(args, "metric", None) is not None:
        raise StudyError("--requirement: give --requirement or --metric, not both")
    names = config.requirements.names
    if name not in names:
        known = ", ".join(names) if names else "none: the study has no [requirements]"
        raise StudyError(
            f"--requirement: unknown requirement {name!r} "
            f"({did_you_mean(name, names)}the study's requirements: {known})"
        )
    return name


def targets_of(args: Any, config: StudyConfig) -> tuple[str | None, tuple[str, ...]]:
    """(the metric to search into ``/worst_case/<controller>/``, or None; the formula
    requirements to search into its ``requirements/<name>/``).

    ``--requirement NAME``: that one (a scalar limit's metric, or a formula); ``--metric M``:
    M alone, as it always was; no flag: every requirement of the study, i.e. the first
    scalar limit's metric as before (pos_max for a study without requirements) and every
    formula. A study whose requirements are all formulas searches only them."""
    name = check_requirement(args, config)
    formulas = _formula_names(config)
    if name is not None:
        return (None, (name,)) if name in formulas else (name, ())
    if args.metric is not None:
        return args.metric, ()
    limits = requirement_limits(config)
    if limits:
        return next(iter(limits)), formulas
    return (None, formulas) if formulas else ("pos_max", ())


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


def _mc_max(
    metrics: dict[str, dict[str, np.ndarray]], controller: str, metric: str, sign: float = 1.0
) -> float:
    """The Monte Carlo max, a failed sample counting as +inf as in the search (a formula,
    ``sign`` -1: the Monte Carlo min of rho, a failed sample -inf); NaN (said as such)
    without samples."""
    from ductjax.analysis.worstcase import sample_objective

    v = sample_objective(metrics.get(controller), metric, sign)
    return sign * float(np.max(v)) if v is not None and len(v) else float("nan")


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
    lines.append("cross: row controller at column's worst plant")
    return "\n".join(lines + _cross_lines(results, cross, ""))


def _cross_lines(results: dict[str, WorstCase], cross: dict, indent: str) -> list[str]:
    """The cross table: a row per controller evaluated, a column per worst plant."""
    names = list(results)
    head = indent + " " * 18 + "".join(f"{n:>18s}" for n in names)
    return [head] + [
        f"{indent}{c:18s}" + "".join(f"{cross[c][w]:18.6g}" for w in names) for c in names
    ]


def format_formula_worst_case(
    name: str,
    results: dict[str, WorstCase],
    cross: dict[str, dict[str, float]],
    *,
    mc_min: dict[str, float],
) -> str:
    """The block of one formula requirement: each controller's worst rho (forward, exact)
    against the Monte Carlo min, and its cross table."""
    lines = [f"requirement {name}: worst robustness rho (< 0: violated)"]
    for c, wc in results.items():
        lines.append(
            f"  {c}: worst rho = {wc.value:.6g} (forward, exact) vs Monte Carlo min "
            f"{mc_min[c]:.6g}; {wc.n_simulations:.0f} simulations, {wc.seconds:.1f} s; "
            f"at {', '.join(f'{k} {v}' for k, v in wc.box.faces(wc.x).items()) or 'interior'}"
        )
    lines.append("  cross: row controller's rho at column's worst plant")
    return "\n".join(lines + _cross_lines(results, cross, "  "))


def command_inputs(job: Any) -> tuple[dict, dict, dict]:
    """(samples, metrics, extra groups) of the target of a worst-case or margin job
    (:func:`ductjax.store.analysis`), read under its lock; empty where the file has none.
    A formula requirement's per-sample rho (``/requirements/<controller>/<name>/rho``) is in
    ``metrics[controller]`` under ``RHO_PREFIX + name``, where the file has one."""
    from ductjax.model.signals import RHO_PREFIX

    r = job.results()
    if r is None:
        return {}, {}, {}
    rho = {
        c: {RHO_PREFIX + n: g["rho"] for n, g in reqs.items() if isinstance(g, dict) and "rho" in g}
        for c, reqs in r.requirements.items()
        if c in r.metrics and isinstance(reqs, dict)
    }
    metrics = r.metrics
    if any(rho.values()):  # a file without formulas: its metrics as they are
        metrics = {c: dict(m) | rho.get(c, {}) for c, m in metrics.items()}
    return r.samples, metrics, r.extra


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


def _checked(
    args: Any, config: StudyConfig
) -> tuple[tuple[str, ...], tuple[str | None, tuple[str, ...]]]:
    return check_args(args, config), targets_of(args, config)


def _with_held(
    config: StudyConfig, tree: dict[str, Any], held: dict[str, Any] | None, metric_now: bool
) -> dict[str, Any]:
    """A searched controller's ``/worst_case/<controller>/`` tree: what this run searched
    (``tree``), and what the file holds (``held``) of what it did not: the metric search
    when ``metric_now`` is false, the study's other formula requirements' searches."""
    held = held or {}
    out = dict(tree) if metric_now else {k: v for k, v in held.items() if k != "requirements"}
    formulas = set(_formula_names(config))
    reqs = {k: v for k, v in held.get("requirements", {}).items() if k in formulas}
    reqs |= tree.get("requirements", {})
    if reqs:
        out["requirements"] = reqs
    return out


def _compute(run: Any) -> tuple[dict, tuple]:
    """The search of each controller of ``run.checked``, the cross table and the signals at
    the worst plants: the ``/worst_case`` trees (a kept controller's with its cross row
    completed) and what the table prints."""
    from ductjax.analysis.worstcase import (
        run_worst_case,
        sign_of,
        worst_case_signals,
        worst_case_tree,
    )

    config, (ctrls, (metric, formulas)) = run.config, run.checked
    samples, metrics, extra = command_inputs(run.job)
    settings: dict[str, Any] = {"controllers": ctrls, "metric": metric}
    if formulas:  # (a run of a metric alone keeps the journal key it always had)
        settings["requirements"] = formulas
    journal = search_journal(
        run, settings, {"samples": samples, "metrics": metrics}, what="searches"
    )
    held = extra.get("worst_case") or {}
    trees: dict[str, Any] = {}
    kept: dict[str, Any] = {}
    shown: list[Any] = [None, []]
    if metric is not None:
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
        kept = _cross_with_held(config, metric, results, cross, held)
        signals = worst_case_signals(config, results)
        trees = {
            c: worst_case_tree(results[c], mc_max[c], cross[c], signals=signals[c]) for c in ctrls
        }
        shown[0] = (results, cross, mc_max)
    text = dict(config.requirements.formulas)
    for name in formulas:
        results, cross = run_worst_case(
            config,
            ctrls,
            name,
            samples=samples,
            metrics=metrics,
            progress=run.progress,
            journal=journal,
        )
        mc_min = {c: _mc_max(metrics, c, name, sign_of(config, name)) for c in ctrls}
        signals = worst_case_signals(config, results)
        for c in ctrls:
            tree = worst_case_tree(
                results[c], mc_min[c], cross[c], signals=signals[c], formula=text[name]
            )
            trees.setdefault(c, {}).setdefault("requirements", {})[name] = tree
        shown[1].append((name, results, cross, mc_min))
    trees = {c: _with_held(config, trees[c], held.get(c), metric is not None) for c in ctrls}
    return trees | kept, tuple(shown)


def _format(shown: tuple) -> str:
    metric, formulas = shown
    blocks = [] if metric is None else [format_worst_case(*metric)]
    return "\n".join(
        blocks + [format_formula_worst_case(n, r, c, mc_min=m) for n, r, c, m in formulas]
    )


def main(args: argparse.Namespace) -> int:
    return run_analysis(
        args,
        group="worst_case",
        compute=_compute,
        format=lambda shown, _: _format(shown),
        check=_checked,
    )
