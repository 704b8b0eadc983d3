"""``ductjax margin STUDY.toml``: the largest scaling of the uncertainty box at which each
controller's worst case still meets each requirement (:mod:`ductjax.analysis.margin`), written to
``/margin/<controller>/<metric>/`` (a formula requirement: ``/margin/<controller>/<name>/``,
against rho >= 0)."""

from __future__ import annotations

import argparse
from typing import Any

from ductjax.commands._shared import run_analysis
from ductjax.model.config import StudyError

__all__ = ["requirements_of", "format_margins", "main"]


def requirements_of(args: Any, config: Any) -> dict[str, float]:
    """metric -> limit to bracket (a formula requirement's name -> 0, the rho its worst case
    must stay above): ``--requirement NAME`` alone, ``--metric``/``--limit`` when given, else
    every ``[requirements]`` entry, the scalar limits then the formulas.

    Raises:
        StudyError: no limit to use, or an unknown ``--requirement``.
    """
    from ductjax.analysis.worstcase import requirement_limits
    from ductjax.commands.worst_case import check_requirement

    limits = requirement_limits(config)
    formulas = {name: 0.0 for name, _ in config.requirements.formulas}
    name = check_requirement(args, config)
    if name is not None:
        if name in formulas and args.limit is not None:
            raise StudyError(
                f"--limit: {name!r} is a formula requirement, whose margin is against rho >= 0"
            )
        if name in formulas:
            return {name: 0.0}
        return {name: float(args.limit) if args.limit is not None else limits[name]}
    if args.limit is not None:
        metric = args.metric or (next(iter(limits)) if limits else "pos_max")
        return {metric: float(args.limit)}
    if args.metric is not None:
        if args.metric not in limits:
            raise StudyError(f"--metric: no [requirements] limit for {args.metric!r}; give --limit")
        return {args.metric: limits[args.metric]}
    if not limits and not formulas:
        raise StudyError(
            "[requirements]: the study has no requirement; give --limit (and --metric)"
        )
    return limits | formulas


def _head(k: str, m: Any) -> str:
    return f"{k} >= 0" if m.formula else f"{k} <= {m.limit:g}"


def _fmt(m: Any) -> str:
    if m.alpha_hi is None:
        return "meets at 1 (>= 1)"
    return f"[{m.alpha_lo:.3f}, {m.alpha_hi:.3f}]"


def format_margins(
    rows: dict[str, dict[str, Any]],
    per: dict[str, dict[str, dict[str, Any]]],
    ranking: dict[str, str],
) -> str:
    """One table: controller x requirement -> the bracket of alpha; then per parameter."""
    reqs = list(next(iter(rows.values())))
    lines = [
        "margin alpha (scaling of the uncertainty box about the nominal plant)",
        f"{'controller':18s}"
        + "".join(f"{_head(k, rows[next(iter(rows))][k]):>24s}" for k in reqs),
    ]
    for c, ms in rows.items():
        lines.append(f"{c:18s}" + "".join(f"{_fmt(ms[k]):>24s}" for k in reqs))
    for c, by_req in per.items():
        for k, by_p in by_req.items():
            if not by_p:
                continue
            lines.append(f"{c}, {k}, one parameter uncertain at a time (ranked by {ranking[c]}):")
            for p, m in by_p.items():
                lines.append(f"  {p:15s} {_fmt(m):>24s}")
    return "\n".join(lines)


def _checked(args: Any, config: Any) -> tuple[tuple[str, ...], dict[str, float]]:
    """The controllers and the requirements (metric -> limit) to bracket; bad flags raise
    StudyError before anything runs."""
    from ductjax.commands.worst_case import check_args

    if args.parameters < 0:
        raise StudyError(f"--parameters: must be >= 0, got {args.parameters!r}")
    return check_args(args, config), requirements_of(args, config)


def _compute(run: Any) -> tuple[dict, tuple]:
    """The margins of each controller of ``run.checked``: the ``/margin`` trees and what the
    table prints."""
    from ductjax.analysis.margin import run_margins
    from ductjax.commands.worst_case import command_inputs, search_journal

    (ctrls, reqs), n_params = run.checked, run.args.parameters
    samples, metrics, extra = command_inputs(run.job)
    journal = search_journal(
        run,
        {"controllers": ctrls, "requirements": reqs, "parameters": n_params},
        {
            "samples": samples,
            "metrics": metrics,
            "seeds": {g: extra.get(g, {}) for g in ("worst_case", "gsa")},
        },
        what="bisection steps",
    )
    rows, per, ranking, trees = run_margins(
        run.config,
        ctrls,
        reqs,
        samples=samples,
        metrics=metrics,
        extra=extra,
        n_parameters=n_params,
        progress=run.progress,
        journal=journal,
    )
    return trees, (rows, per, ranking)


def main(args: argparse.Namespace) -> int:
    return run_analysis(
        args,
        group="margin",
        compute=_compute,
        format=lambda shown, _: format_margins(*shown),
        check=_checked,
    )
